"""Algebra of SE(2) over random batches: identity, inverse, composition, wrapping."""

import ast
import re
from pathlib import Path

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from server.core import se2
from server.protocol import angles as protocol_angles

finite = st.floats(-50.0, 50.0, allow_nan=False)
angles = st.floats(-10.0, 10.0, allow_nan=False)


def poses(n: int) -> st.SearchStrategy[np.ndarray]:
    return st.tuples(
        arrays(np.float64, (n, 2), elements=finite), arrays(np.float64, (n,), elements=angles)
    ).map(lambda t: np.column_stack([t[0], se2.wrap_angle(t[1])]))


def close(a: np.ndarray, b: np.ndarray, atol: float = 1e-9) -> bool:
    d = a - b
    d[..., 2] = se2.wrap_angle(d[..., 2])
    return bool(np.allclose(d, 0.0, atol=atol))


@given(arrays(np.float64, st.integers(1, 20), elements=st.floats(-1e3, 1e3)))
def test_wrap_angle_range_and_equivalence(a: np.ndarray) -> None:
    w = se2.wrap_angle(a)
    assert np.all(w > -np.pi) and np.all(w <= np.pi)
    assert np.allclose(np.sin(w), np.sin(a), atol=1e-9) and np.allclose(
        np.cos(w), np.cos(a), atol=1e-9
    )


def test_wrap_angle_boundaries() -> None:
    assert se2.wrap_angle(np.pi) == np.pi
    assert se2.wrap_angle(-np.pi) == np.pi
    assert se2.wrap_angle(3 * np.pi) == np.pi
    assert se2.wrap_angle(0.0) == 0.0


@settings(max_examples=50)
@given(poses(8))
def test_compose_with_inverse_is_identity(T: np.ndarray) -> None:
    assert close(se2.compose(T, se2.inverse(T)), np.zeros_like(T), atol=1e-8)
    assert close(se2.compose(se2.inverse(T), T), np.zeros_like(T), atol=1e-8)


@settings(max_examples=50)
@given(poses(5), poses(5), poses(5))
def test_compose_is_associative(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> None:
    assert close(se2.compose(se2.compose(a, b), c), se2.compose(a, se2.compose(b, c)), atol=1e-7)


@settings(max_examples=50)
@given(poses(6), poses(6))
def test_relative_recovers_increment(a: np.ndarray, b: np.ndarray) -> None:
    assert close(se2.compose(a, se2.relative(a, b)), b, atol=1e-7)


def test_compose_broadcasts_single_pose_over_batch() -> None:
    T = np.array([1.0, 2.0, np.pi / 2])
    batch = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, np.pi / 2]])
    out = se2.compose(T, batch)
    assert out.shape == (2, 3)
    assert np.allclose(out[0], [1.0, 3.0, np.pi / 2])
    assert np.allclose(out[1], [0.0, 2.0, np.pi])


def test_transform_points_matches_compose() -> None:
    T = np.array([0.5, -1.0, 0.3])
    p = np.array([[2.0, 1.0], [-1.0, 4.0]])
    via_pose = se2.compose(T, np.column_stack([p, np.zeros(2)]))[:, :2]
    assert np.allclose(se2.transform_points(T, p), via_pose)


def test_circular_mean_across_the_branch_cut() -> None:
    a = np.array([np.pi - 0.1, -np.pi + 0.1])
    assert abs(abs(se2.circular_mean(a)) - np.pi) < 1e-12
    assert np.isclose(se2.circular_mean(np.array([0.1, 0.3])), 0.2)


def test_circular_mean_weighted_and_resultant() -> None:
    a = np.array([0.0, np.pi / 2])
    assert np.isclose(se2.circular_mean(a, np.array([1.0, 0.0])), 0.0)
    assert np.isclose(se2.circular_mean(a, np.array([1.0, 1.0])), np.pi / 4)
    assert np.isclose(se2.circular_resultant(np.full(5, 1.3)), 1.0)
    assert se2.circular_resultant(np.array([0.0, np.pi])) < 1e-12


@settings(max_examples=30)
@given(arrays(np.float64, (30,), elements=st.floats(-0.5, 0.5)), angles)
def test_circular_mean_is_rotation_equivariant(offsets: np.ndarray, shift: float) -> None:
    base = se2.circular_mean(offsets)
    shifted = se2.circular_mean(offsets + shift)
    assert abs(se2.wrap_angle(shifted - base - shift)) < 1e-9


# The protocol layer's wrap (for the protocol and the clients, which may not import the
# core) follows the same convention, bit for bit, as the core's.
EDGES = np.array(
    [
        *(np.pi, -np.pi, 3 * np.pi, -3 * np.pi, 2 * np.pi, -2 * np.pi, 0.0, -0.0, 1e-300),
        *(-1e-300, np.nextafter(np.pi, 0.0), np.nextafter(-np.pi, 0.0), 7.0, -7.0, 1e6, -1e6),
    ]
)


def test_every_wrap_maps_plus_and_minus_pi_to_pi() -> None:
    for wrap in (se2.wrap_angle, protocol_angles.wrap_angle, protocol_angles.wrap_scalar):
        assert float(wrap(np.pi)) == np.pi, wrap
        assert float(wrap(-np.pi)) == np.pi, wrap
        assert float(wrap(np.nextafter(-np.pi, 0.0))) == np.nextafter(-np.pi, 0.0), wrap


@given(arrays(np.float64, st.integers(1, 20), elements=st.floats(-1e3, 1e3)))
def test_the_protocol_wraps_are_the_cores_bit_for_bit(a: np.ndarray) -> None:
    for x in (a, EDGES):
        want = se2.wrap_angle(x)
        assert np.array_equal(protocol_angles.wrap_angle(x), want)
        scalars = np.array([protocol_angles.wrap_scalar(float(v)) for v in x])
        assert scalars.tobytes() == want.tobytes()
        assert np.all(want > -np.pi) and np.all(want <= np.pi)


def test_the_wraps_are_the_cores_and_the_protocols_only() -> None:
    """No layer defines an angle wrap of its own (a copy drifts to the other convention)."""
    root = Path(__file__).resolve().parents[1]
    found = sorted(
        f"{path.relative_to(root).as_posix()}:{node.name}"
        for top in ("server", "clients", "web", "beaconloc")
        for path in (root / top).rglob("*.py")
        for node in ast.walk(ast.parse(path.read_text()))
        if isinstance(node, ast.FunctionDef) and re.fullmatch(r"_?wrap(_angle|_scalar)?", node.name)
    )
    assert found == [
        "server/core/se2.py:wrap_angle",
        "server/protocol/angles.py:wrap_angle",
        "server/protocol/angles.py:wrap_scalar",
    ]
