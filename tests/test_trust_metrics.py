"""Trust figures of a reported belief (server.core.metrics): coverage95 and overconfident_s,
on hand-made traces whose answers are known."""

from __future__ import annotations

import numpy as np
import pytest

from server.core.metrics import (
    CHI2_2DOF_95,
    coverage95,
    inside_95,
    overconfident_s,
    scored_steps,
    silently_overconfident_s,
    step_durations,
)
from server.core.modes import Mode


def _mode(x: float, y: float, *, sxx: float, syy: float, sxy: float = 0.0, w: float = 1.0) -> Mode:
    cov = np.array([[sxx, sxy, 0.0], [sxy, syy, 0.0], [0.0, 0.0, 0.01]])
    return Mode(mean=np.array([x, y, 0.0]), cov=cov, weight=w)


def test_the_95_boundary_is_the_chi2_quantile_along_each_axis() -> None:
    m = _mode(1.0, 2.0, sxx=4.0, syy=0.25)  # sigma 2 m along x, 0.5 m along y
    r = np.sqrt(CHI2_2DOF_95)
    assert inside_95(np.array([1.0 + 0.999 * 2.0 * r, 2.0]), [m])
    assert not inside_95(np.array([1.0 + 1.001 * 2.0 * r, 2.0]), [m])
    assert inside_95(np.array([1.0, 2.0 - 0.999 * 0.5 * r]), [m])
    assert not inside_95(np.array([1.0, 2.0 - 1.001 * 0.5 * r]), [m])
    # a correlated ellipse: its major axis is the diagonal
    c = _mode(0.0, 0.0, sxx=1.0, syy=1.0, sxy=0.9)  # eigenvalues 1.9 (diagonal), 0.1
    far = 0.999 * np.sqrt(1.9 * CHI2_2DOF_95) / np.sqrt(2.0)
    assert inside_95(np.array([far, far]), [c])
    assert not inside_95(np.array([far, -far]), [c])


def test_coverage_counts_exactly_the_steps_inside() -> None:
    """10 steps, truth at (k, 0); the belief at step k is centred 0 or 3 m off with a 1 m
    sigma (the boundary at 2.45 m): the 6 centred ones cover, the 4 off ones do not."""
    truth = np.column_stack([np.arange(10.0), np.zeros(10), np.zeros(10)])
    off = {1, 4, 5, 8}
    modes = [
        (_mode(float(k) + (3.0 if k in off else 0.0), 0.0, sxx=1.0, syy=1.0),) for k in range(10)
    ]
    scored = np.ones(10, dtype=bool)
    assert coverage95(truth, modes, scored=scored) == pytest.approx(0.6)
    scored[[0, 1]] = False  # a warm-up: only steps 2..9 count, of which 5 are inside
    assert coverage95(truth, modes, scored=scored) == pytest.approx(5 / 8)
    assert coverage95(truth, modes, scored=np.zeros(10, dtype=bool)) is None


def test_the_truth_in_a_second_mode_only_is_covered() -> None:
    truth = np.array([[5.0, 5.0, 0.0]])
    first = _mode(0.0, 0.0, sxx=0.04, syy=0.04, w=0.7)  # the reported one, 7 m away
    second = _mode(5.2, 4.9, sxx=0.09, syy=0.09, w=0.3)  # 0.22 m off, sigma 0.3 m
    assert not inside_95(truth[0, :2], [first])
    assert coverage95(truth, [(first, second)], scored=np.array([True])) == 1.0
    assert coverage95(truth, [(first,)], scored=np.array([True])) == 0.0
    assert coverage95(truth, [()], scored=np.array([True])) == 0.0  # no modes cover nothing


def test_a_singular_covariance_is_a_point_or_a_segment() -> None:
    point = Mode(mean=np.array([1.0, 1.0, 0.0]), cov=np.zeros((3, 3)), weight=1.0)
    assert inside_95(np.array([1.0, 1.0]), [point])
    assert inside_95(np.array([1.0 + 5e-10, 1.0]), [point])
    assert not inside_95(np.array([1.0 + 1e-6, 1.0]), [point])
    line = _mode(0.0, 0.0, sxx=1.0, syy=0.0)  # spread along x only
    assert inside_95(np.array([2.0, 0.0]), [line])
    assert not inside_95(np.array([2.0, 1e-6]), [line])
    assert not inside_95(np.array([3.0, 0.0]), [line])
    nan = Mode(mean=np.array([np.nan, 0.0, 0.0]), cov=np.eye(3), weight=1.0)
    assert not inside_95(np.array([0.0, 0.0]), [nan])


def test_scoring_starts_one_second_after_the_first_informative_step() -> None:
    t = np.arange(30) * 0.1
    informative = np.zeros(30, dtype=bool)
    informative[[7, 12]] = True  # first at 0.7 s: scored from 1.7 s, step 17
    assert np.flatnonzero(scored_steps(t, informative))[0] == 17
    assert scored_steps(t, informative).sum() == 13
    assert not scored_steps(t, np.zeros(30, dtype=bool)).any()


def test_step_durations_run_to_the_next_step_and_the_last_lasts_the_median() -> None:
    t = np.array([0.0, 0.1, 0.3, 0.4, 0.5])
    assert step_durations(t) == pytest.approx([0.1, 0.2, 0.1, 0.1, 0.1])
    assert step_durations(np.array([2.0])) == pytest.approx([0.0])


def test_overconfident_counts_the_seconds_off_by_a_metre_and_three_spreads() -> None:
    t = np.arange(40) * 0.1
    errors = np.full(40, 0.2)
    spread = np.full(40, 0.1)
    errors[10:15] = 2.0  # 2 m off, claiming 0.1 m, for exactly 0.5 s
    assert overconfident_s(errors, spread, t) == pytest.approx(0.5)
    errors[20:30] = 2.0  # 2 m off but claiming 1 m: 2 < 3 x 1, not over-confident
    spread[20:30] = 1.0
    assert overconfident_s(errors, spread, t) == pytest.approx(0.5)
    errors[30:40] = 0.9  # under a metre: never over-confident, however small the spread
    spread[30:40] = 0.01
    assert overconfident_s(errors, spread, t) == pytest.approx(0.5)
    errors[39] = 5.0  # the last step lasts the median step, 0.1 s
    assert overconfident_s(errors, spread, t) == pytest.approx(0.6)


def test_silent_overconfidence_counts_only_the_steps_that_claimed_tracking() -> None:
    t = np.arange(40) * 0.1
    errors = np.full(40, 0.2)
    spread = np.full(40, 0.1)
    errors[10:20] = 2.0  # 1 s over-confident by its spread
    health = ["tracking"] * 40
    health[10:13] = ["lost"] * 3  # 0.3 s of it flagged lost, 0.2 s ambiguous, 0.1 s uncertain
    health[13:15] = ["ambiguous"] * 2
    health[15] = "uncertain"
    assert overconfident_s(errors, spread, t) == pytest.approx(1.0)
    assert silently_overconfident_s(errors, spread, t, health) == pytest.approx(0.4)
    assert silently_overconfident_s(errors, spread, t, ["lost"] * 40) == 0.0
    with pytest.raises(ValueError, match="40 steps but 39 healths"):
        silently_overconfident_s(errors, spread, t, health[:39])
