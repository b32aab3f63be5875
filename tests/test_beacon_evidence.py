"""Beacon detections that the whole cloud contradicts (:mod:`server.core.beacon_evidence`):
the ratio each detection scores, the per-beacon sum that fires on a few detections close
together and not on one false detection, and, in the filter, a tight cloud at the wrong
place that the beacons move where the paper's re-spread (which waits for the cloud to
spread) never would."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from server.core.beacon_evidence import BeaconEvidenceConfig, detection_surprise, update
from server.core.beacon_model import IrBeaconModel, RadioBeaconModel
from server.core.localizer import Localizer, config_for_strategy
from server.core.localizer_io import BeaconReadings, LandmarkReadings, StepResult
from server.core.maps import BeaconMap, LandmarkMap

IR = IrBeaconModel(miss_rate=0.05, false_rate=0.01)
RADIO = RadioBeaconModel()
BEACONS = BeaconMap.from_arrays(("a", "b"), [[2.0, 2.0], [10.0, 2.0]], [1.0, 1.0], ("ir", "radio"))


def _cloud(center: tuple[float, float], n: int = 400, spread: float = 0.05) -> np.ndarray:
    rng = np.random.default_rng(0)
    return np.asarray(center) + rng.normal(0.0, spread, (n, 2))


def _surprise(xy: np.ndarray, k: int = 0, rssi: float = math.nan) -> float:
    return detection_surprise(xy, np.zeros(xy.shape[0]), BEACONS, k, rssi, ir=IR, radio=RADIO)


def test_an_ir_detection_far_from_every_particle_scores_the_detection_ratio() -> None:
    far = _surprise(_cloud((8.0, 8.0)))
    assert far == pytest.approx(math.log(0.95 / 0.01), abs=1e-6)
    assert _surprise(_cloud((2.0, 2.0))) == pytest.approx(0.0, abs=1e-3)


def test_a_cloud_with_a_tenth_inside_scores_what_it_predicts() -> None:
    xy = np.vstack([_cloud((2.0, 2.0), 40), _cloud((8.0, 8.0), 360)])
    predicted = 0.1 * 0.95 + 0.9 * 0.01  # a tenth detects it, the rest falsely
    assert _surprise(xy) == pytest.approx(math.log(0.95 / predicted), abs=1e-3)


def test_a_cloud_next_to_the_scope_is_no_evidence_about_the_pose() -> None:
    """1.5 m outside the scope: a beacon registered a metre or two off (the agreement
    tallies' question), not a wrong pose."""
    beside = _cloud((2.0, 4.5))  # 2.5 m from the beacon, radius 1
    lw = np.zeros(beside.shape[0])
    assert detection_surprise(beside, lw, BEACONS, 0, math.nan, ir=IR, radio=RADIO) > 4.0
    near = BeaconEvidenceConfig().near_m
    assert near == 2.0
    assert detection_surprise(
        beside, lw, BEACONS, 0, math.nan, ir=IR, radio=RADIO, near_m=near
    ) == pytest.approx(0.0, abs=1e-3)


def test_a_radio_detection_scores_against_the_distance_its_rssi_says() -> None:
    rssi = float(RADIO.mean_rssi(np.array(1.0)))  # read as if 1 m away
    near = _surprise(_cloud((11.0, 2.0)), k=1, rssi=rssi)  # 1 m away: as good as it gets
    far = _surprise(_cloud((10.0, 9.0)), k=1, rssi=rssi)  # 7 m away: 17 dB too weak
    assert near == pytest.approx(0.0, abs=0.05)
    assert far > 4.0
    # with the 2 m margin a radio beacon's particles move toward the RSSI's distance, never
    # past it: a cloud where the robot is stays no evidence (it was, when the margin only
    # moved them nearer: a cloud 1 m away then "predicted" 20 dB too strong a reading)
    lw = np.zeros(400)
    for at in ((11.0, 2.0), (10.2, 2.0), (12.5, 2.0)):
        got = detection_surprise(_cloud(at), lw, BEACONS, 1, rssi, ir=IR, radio=RADIO, near_m=2.0)
        assert got == pytest.approx(0.0, abs=0.05), at
    assert (
        detection_surprise(
            _cloud((10.0, 9.0)), lw, BEACONS, 1, rssi, ir=IR, radio=RADIO, near_m=2.0
        )
        > 3.0
    )


def _sums_after(steps: list[bool], xy: np.ndarray, cfg: BeaconEvidenceConfig) -> list[int]:
    sums: dict[str, float] = {}
    fired = []
    for det in steps:
        detected = np.array([det, False])
        fired.append(
            update(
                sums,
                xy,
                np.zeros(xy.shape[0]),
                BEACONS,
                detected,
                np.full(2, np.nan),
                ir=IR,
                radio=RADIO,
                config=cfg,
            )
        )
    return fired


def test_three_contradicting_detections_fire_and_one_false_detection_does_not() -> None:
    cfg = BeaconEvidenceConfig()
    far = _cloud((8.0, 8.0))
    # each scores about 4.55 - 0.5 = 4.05 nats: the third reaches 10
    assert _sums_after([True, True, True], far, cfg) == [-1, -1, 0]
    # a detection now and then (a false one every 2 s at 10 Hz): the misses around it
    # (log(0.05 / 0.99) - 0.5 each) take it back at once
    assert set(_sums_after(([True] + [False] * 19) * 20, far, cfg)) == {-1}
    assert set(_sums_after([True, False, False] * 50, far, cfg)) == {-1}
    # a robot at the edge of the scope, detecting it two steps in three, gets there
    assert 0 in _sums_after([True, True, False] * 10, far, cfg)
    # the sum restarts after firing
    assert _sums_after([True] * 6, far, cfg) == [-1, -1, 0, -1, -1, 0]
    # detections the cloud explains never add up
    assert set(_sums_after([True] * 200, _cloud((2.0, 2.0)), cfg)) == {-1}


@pytest.mark.parametrize(
    "kwargs",
    [{"drift": -1.0}, {"decay": math.nan}, {"threshold": 0.0}, {"inject_fraction": 0.0}],
)
def test_absurd_settings_are_refused(kwargs: dict[str, float]) -> None:
    with pytest.raises(ValueError, match=next(iter(kwargs))):
        BeaconEvidenceConfig(**kwargs)


# -- in the filter --------------------------------------------------------------------------

ROOM = (0.0, 0.0, 20.0, 10.0)
ONE_BEACON = BeaconMap.from_arrays(("door",), [[16.0, 5.0]], [1.5], ("ir",))


def _run(
    evidence: BeaconEvidenceConfig | None, detect: list[bool], seed: int = 0
) -> list[StepResult]:
    """A robot standing at the beacon (16, 5) whose cloud was set, tight, at (4, 5)."""
    cfg = replace(config_for_strategy("full", 1000), beacon_evidence=evidence)
    loc = Localizer(
        cfg,
        landmarks=LandmarkMap.from_arrays(np.array([0], dtype=np.int64), np.array([[0.5, 0.5]])),
        beacons=ONE_BEACON,
        room=ROOM,
        rng=np.random.default_rng(seed),
    )
    rng = np.random.default_rng(seed + 100)
    loc.reset(np.array([4.0, 5.0, 0.0]) + rng.normal(0.0, [0.05, 0.05, 0.02], (1000, 3)))
    results = [
        loc.step(
            np.zeros(3),
            LandmarkReadings.empty(),
            BeaconReadings(detected=np.array([d]), rssi=np.array([np.nan])),
        )
        for d in detect
    ]
    return results


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_detections_the_tight_cloud_contradicts_bring_a_hypothesis_into_the_scope(
    seed: int,
) -> None:
    steps = _run(BeaconEvidenceConfig(), [True] * 20, seed)
    fired = [k for k, r in enumerate(steps) if r.contradicted is not None]
    assert fired and fired[0] == 2, fired
    assert steps[2].contradicted == "door" and steps[2].injected == 250
    end = steps[-1].estimate.mean
    assert math.hypot(end[0] - 16.0, end[1] - 5.0) <= 1.5, end
    # without it the tight cloud stays where it was set: every particle is equally far
    # from the scope, so the detections reweigh nothing, and it never spreads past r/2
    kept = _run(None, [True] * 20, seed)[-1].estimate.mean
    assert math.hypot(kept[0] - 4.0, kept[1] - 5.0) < 0.5, kept


def test_a_lone_false_detection_moves_nothing() -> None:
    steps = _run(BeaconEvidenceConfig(), [False] * 5 + [True] + [False] * 30)
    assert all(r.contradicted is None and r.injected == 0 for r in steps)
    end = steps[-1].estimate.mean
    assert math.hypot(end[0] - 4.0, end[1] - 5.0) < 0.5, end


def test_only_full_weighs_the_evidence() -> None:
    assert config_for_strategy("full", 1000).beacon_evidence == BeaconEvidenceConfig()
    assert config_for_strategy("paper", 1000).beacon_evidence is None
    assert config_for_strategy("none", 1000).beacon_evidence is None


def test_a_detection_known_to_score_nothing_is_not_computed_and_would_score_nothing() -> None:
    """The shortcut of :func:`update` (a cloud judged at the detection's peak, whose ``c``
    is 0 up to rounding and whose sum restarts below zero anyway) holds where it is taken:
    the computed surprise is within the bound; a cloud far from the scope does not take
    it, and the memoized probe is the computed one."""
    from server.core import beacon_evidence as be

    rng = np.random.default_rng(5)
    taken = 0
    for _ in range(400):
        k = int(rng.integers(2))
        xy = BEACONS.xy[k] + rng.normal(0.0, 2.0, 2) + rng.normal(0.0, 0.3, (200, 2))
        lw = rng.normal(0.0, 3.0, 200)
        rssi = float(RADIO.mean_rssi(np.array(rng.uniform(0.5, 5.0)))) if k else math.nan
        if be._surprise_is_nil(xy, BEACONS, k, rssi, ir=IR, radio=RADIO, near_m=2.0):
            taken += 1
            got = detection_surprise(xy, lw, BEACONS, k, rssi, ir=IR, radio=RADIO, near_m=2.0)
            assert 0.0 <= got <= be._NEGLIGIBLE_NATS
    assert 50 < taken < 400
    assert not be._surprise_is_nil(
        _cloud((8.0, 8.0)), BEACONS, 0, math.nan, ir=IR, radio=RADIO, near_m=2.0
    )
    best = be.beacon_term(be._PROBE_DISTANCES, BEACONS, 0, True, math.nan, ir=IR, radio=RADIO)
    assert be.probe_best(BEACONS, 0, math.nan, ir=IR, radio=RADIO) == (
        True,
        float(best.max()),
        float(be._PROBE_DISTANCES[int(np.argmax(best))]),
    )
