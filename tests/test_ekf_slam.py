"""EKF-SLAM: Jacobians, a hand-computed update, consistency, association and map upkeep."""

from __future__ import annotations

import numpy as np
import pytest

from server.core.ekf_slam import (
    BY_GATE,
    BY_ID,
    NEW,
    REJECTED,
    EkfSlam,
    EkfSlamConfig,
    SlamReadings,
)
from server.core.landmark_model import RangeBearingSensor, jacobian_measurement, measure
from server.core.motion import OdometryNoise, motion_model
from server.core.se2 import wrap_angle
from server.core.stats import chi2_interval, chi2_quantile

EPS = 1e-6
SENSOR = RangeBearingSensor()  # the paper's: 6 m, ±45°, 0.008 m, 1°
ODOMETRY = OdometryNoise()  # the paper's: 0.005 m, 2° per step
TEXTBOOK = EkfSlamConfig(iterations=1, first_estimates=False)


def numeric_jacobian(f, x: np.ndarray, wrap_rows: tuple[int, ...] | slice = ()) -> np.ndarray:  # type: ignore[no-untyped-def]
    """Central differences of f at x; rows in ``wrap_rows`` are angles (wrapped)."""
    cols = []
    for i in range(x.size):
        dx = np.zeros_like(x)
        dx[i] = EPS
        hi, lo = f(x + dx), f(x - dx)
        d = hi - lo
        d[wrap_rows] = wrap_angle(d[wrap_rows])
        cols.append(d / (2 * EPS))
    return np.column_stack(cols)


def filter_with(
    landmarks: np.ndarray,
    *,
    pose: tuple[float, float, float] = (0.0, 0.0, 0.0),
    start_cov: np.ndarray | None = None,
    config: EkfSlamConfig = TEXTBOOK,
) -> EkfSlam:
    """A filter at ``pose`` that has initialized ``landmarks`` (L, 2) with ids 0..L-1."""
    ekf = EkfSlam(
        odometry=ODOMETRY,
        sensor=SENSOR,
        start_pose=pose,
        start_cov=np.diag([1e-4, 1e-4, 4e-4]) if start_cov is None else start_cov,
        config=config,
    )
    z = measure(np.asarray(pose), landmarks)
    ekf.update(SlamReadings(z, np.arange(len(landmarks))))
    return ekf


LANDMARKS = np.array([[3.0, 0.4], [4.0, -1.2], [2.5, 1.5]])


# --------------------------------------------------------------------------- Jacobians


@pytest.mark.parametrize("seed", range(3))
def test_predict_is_the_linearized_propagation_of_the_whole_state(seed: int) -> None:
    rng = np.random.default_rng(seed)
    ekf = filter_with(LANDMARKS, pose=(0.3, -0.2, float(rng.uniform(-3, 3))))
    x, P = ekf.state, ekf.covariance
    u = np.array([*rng.uniform(-0.1, 0.1, 2), rng.uniform(-0.2, 0.2)])

    def f_full(v: np.ndarray, d: np.ndarray = u) -> np.ndarray:
        out = v.copy()
        out[:3] = motion_model(v[:3], d)
        return out

    F = numeric_jacobian(f_full, x, (2,))
    G = numeric_jacobian(lambda d: f_full(x, d), u, (2,))
    ekf.predict(u)
    assert np.allclose(ekf.state, f_full(x))
    expected = F @ P @ F.T + G @ ODOMETRY.covariance() @ G.T
    assert np.allclose(ekf.covariance, expected, rtol=1e-6, atol=1e-12)


@pytest.mark.parametrize("seed", range(3))
def test_update_is_the_dense_kalman_update_with_a_numeric_jacobian(seed: int) -> None:
    rng = np.random.default_rng(seed)
    ekf = filter_with(LANDMARKS, pose=(0.0, 0.0, 0.1))
    for _ in range(3):
        ekf.predict(np.array([0.04, 0.0, 0.02]))
    x, P = ekf.state, ekf.covariance
    ids = np.array([0, 2])
    truth = x[:3] + rng.normal(0, [0.01, 0.01, 0.02])
    z = measure(truth, LANDMARKS[ids]) + rng.normal(0, [0.008, 0.017], (2, 2))

    def h_full(v: np.ndarray) -> np.ndarray:
        lms = v[3:].reshape(-1, 2)[ids]
        return measure(v[:3], lms).ravel()

    H = numeric_jacobian(h_full, x, slice(1, None, 2))
    R = np.kron(np.eye(2), SENSOR.covariance())
    nu = z.ravel() - h_full(x)
    nu[1::2] = wrap_angle(nu[1::2])
    S = H @ P @ H.T + R
    K = P @ H.T @ np.linalg.inv(S)
    I_KH = np.eye(x.size) - K @ H
    result = ekf.update(SlamReadings(z, ids))
    assert np.allclose(ekf.state, x + K @ nu, atol=1e-9)
    assert np.allclose(ekf.covariance, I_KH @ P @ I_KH.T + K @ R @ K.T, rtol=1e-6, atol=1e-12)
    assert result.nis == pytest.approx(float(nu @ np.linalg.solve(S, nu)), rel=1e-6)
    assert result.dof == 4 and list(result.kind) == [BY_ID, BY_ID]


def test_filter_jacobians_are_the_core_jacobians_without_fej() -> None:
    ekf = filter_with(LANDMARKS, pose=(0.5, 0.2, 0.3))
    h, H = ekf.measurement_jacobian([1])
    H_x, H_l = jacobian_measurement(ekf.pose, ekf.landmarks().xy[1])
    assert np.allclose(h, measure(ekf.pose, ekf.landmarks().xy[1:2]).ravel())
    assert np.allclose(H[:, :3], H_x) and np.allclose(H[:, 5:7], H_l)
    assert np.allclose(np.delete(H, [0, 1, 2, 5, 6], axis=1), 0.0)


def test_vectorized_gating_covariances_match_the_core_jacobians() -> None:
    ekf = filter_with(LANDMARKS, pose=(0.1, 0.0, 0.2))
    ekf.predict(np.array([0.05, 0.01, 0.03]))
    z_hat, S, H_blocks = ekf._innovation_covariances()
    P = ekf.covariance
    for j in range(len(LANDMARKS)):
        _, H = ekf.measurement_jacobian([j])
        assert np.allclose(S[j], H @ P @ H.T + SENSOR.covariance(), rtol=1e-9)
        assert np.allclose(H_blocks[j], H[:, [0, 1, 2, 3 + 2 * j, 4 + 2 * j]])
    assert np.allclose(z_hat, measure(ekf.pose, ekf.landmarks().xy))


def test_first_estimates_jacobians_keep_the_unobservable_rotation() -> None:
    """FEJ: H N = 0 and F N_k = N_{k+1} for the global-rotation direction N, even after the
    landmarks and the robot have moved away from their first estimates."""
    rng = np.random.default_rng(4)
    ekf = filter_with(LANDMARKS, config=EkfSlamConfig())
    truth = np.zeros(3)
    for _ in range(15):
        u = np.array([0.04, 0.0, 0.03])
        truth = motion_model(truth, u)
        ekf.predict(u + rng.normal(0, [0.005, 0.005, 0.035]))
        z = measure(truth, LANDMARKS) + rng.normal(0, [0.008, 0.017], (3, 2))
        ekf.update(SlamReadings(z, np.arange(3)))
    assert np.abs(ekf.landmarks().xy - ekf._l_first).max() > 1e-3  # they did move

    def rotation_direction(p: np.ndarray, lms: np.ndarray) -> np.ndarray:
        J = np.array([[0.0, -1.0], [1.0, 0.0]])
        return np.concatenate([J @ p, [1.0], (lms @ J.T).ravel()])

    N = rotation_direction(ekf._p_lin, ekf._l_first)
    _, H = ekf.measurement_jacobian([0, 1, 2])
    assert np.allclose(H @ N, 0.0, atol=1e-12)
    u = np.array([0.04, 0.01, 0.05])
    F, _ = ekf.motion_jacobians(u)
    F_full = np.eye(ekf.state.size)
    F_full[:3, :3] = F
    ekf.predict(u)
    N_next = rotation_direction(ekf._p_lin, ekf._l_first)
    assert np.allclose(F_full @ N, N_next, atol=1e-12)


# --------------------------------------------------------------------------- hand-computed


def test_one_landmark_posterior_matches_a_hand_computed_kalman_update() -> None:
    """Pose (0, 0, 0) with P_rr = diag(1e-4, 1e-4, 4e-4); a landmark initialized from
    z₀ = (2, 0), then one update with z₁ = (2.01, 0.005). Every matrix written out."""
    ekf = EkfSlam(
        odometry=ODOMETRY,
        sensor=SENSOR,
        start_pose=(0.0, 0.0, 0.0),
        start_cov=np.diag([1e-4, 1e-4, 4e-4]),
        config=EkfSlamConfig(iterations=1),
    )
    ekf.update(SlamReadings([[2.0, 0.0]], [7]))
    sb2 = np.deg2rad(1.0) ** 2
    R = np.diag([0.008**2, sb2])
    # Initialization at φ = 0, r = 2: G_x = [[1, 0, 0], [0, 1, 2]], G_z = [[1, 0], [0, 2]].
    P_rr = np.diag([1e-4, 1e-4, 4e-4])
    P_lr = np.array([[1e-4, 0.0, 0.0], [0.0, 1e-4, 8e-4]])
    P_ll = np.array([[1e-4 + 0.008**2, 0.0], [0.0, 1e-4 + 4 * 4e-4 + 4 * sb2]])
    P0 = np.block([[P_rr, P_lr.T], [P_lr, P_ll]])
    assert np.allclose(ekf.state, [0.0, 0.0, 0.0, 2.0, 0.0])
    assert np.allclose(ekf.covariance, P0, rtol=1e-12, atol=1e-18)
    # Update: d = (2, 0), r = 2, q = 4 → H = [[-1, 0, 0, 1, 0], [0, -0.5, -1, 0, 0.5]].
    H = np.array([[-1.0, 0.0, 0.0, 1.0, 0.0], [0.0, -0.5, -1.0, 0.0, 0.5]])
    nu = np.array([2.01 - 2.0, 0.005 - 0.0])
    S = H @ P0 @ H.T + R
    K = P0 @ H.T @ np.linalg.inv(S)
    x1 = np.array([0.0, 0.0, 0.0, 2.0, 0.0]) + K @ nu
    I_KH = np.eye(5) - K @ H
    P1 = I_KH @ P0 @ I_KH.T + K @ R @ K.T
    result = ekf.update(SlamReadings([[2.01, 0.005]], [7]))
    assert np.allclose(ekf.state, x1, rtol=1e-10, atol=1e-14)
    assert np.allclose(ekf.covariance, P1, rtol=1e-9, atol=1e-18)
    assert result.nis == pytest.approx(float(nu @ np.linalg.solve(S, nu)))
    lm = ekf.landmarks()
    assert lm.ids.tolist() == [7] and lm.observations.tolist() == [2]
    assert np.allclose(lm.cov[0], P1[3:, 3:])
    assert np.allclose(ekf.pose_cov, P1[:3, :3])
    assert np.array_equal(ekf.P, ekf.covariance) and np.array_equal(ekf.x, ekf.state)
    with pytest.raises(ValueError, match="read-only"):
        ekf.P[0, 0] = 1.0


# --------------------------------------------------------------------------- consistency


def _run(rng: np.random.Generator, steps: int, config: EkfSlamConfig) -> tuple[float, list[float]]:
    """A robot circling inside a ring of landmarks with the paper's noise; returns the final
    NEES and the per-update NIS/dof."""
    angles = np.linspace(0, 2 * np.pi, 12, endpoint=False)
    landmarks = np.column_stack([4.0 * np.cos(angles), 4.0 * np.sin(angles)])
    truth = np.array([0.0, -1.5, 0.0])
    ekf = EkfSlam(odometry=ODOMETRY, sensor=SENSOR, start_pose=truth, config=config)
    sigma_u = np.array([ODOMETRY.sigma_xy, ODOMETRY.sigma_xy, ODOMETRY.sigma_theta])
    nis = []
    for k in range(steps):
        if k:
            u = np.array([0.04, 0.0, 0.04 / 1.5])
            truth = motion_model(truth, u + rng.normal(0, sigma_u))
            ekf.predict(u)
        z_true = measure(truth, landmarks)
        seen = (z_true[:, 0] <= SENSOR.max_range) & (np.abs(z_true[:, 1]) <= SENSOR.fov / 2)
        z = z_true[seen] + rng.normal(
            0, [SENSOR.sigma_range, SENSOR.sigma_bearing], (seen.sum(), 2)
        )
        res = ekf.update(SlamReadings(z, np.flatnonzero(seen)))
        if res.dof:
            nis.append(res.nis / res.dof)
    return ekf.nees(truth), nis


def test_pose_nees_is_chi2_over_seeded_monte_carlo_runs() -> None:
    runs = 30
    rng = np.random.default_rng(2024)
    nees, nis = [], []
    for _ in range(runs):
        e, n = _run(rng, 120, EkfSlamConfig())
        nees.append(e)
        nis += n
    # The sum of independent final-step NEES is χ²(3 runs) for a consistent filter.
    lo, hi = chi2_interval(3 * runs, 0.998)
    assert lo <= sum(nees) <= hi, (sum(nees), lo, hi)
    assert 0.85 < np.mean(nis) < 1.15


# --------------------------------------------------------------------------- association


CLOSE = np.array([[3.0, 0.0], [3.0, 0.3]])


def _uncertain(ekf: EkfSlam, steps: int) -> None:
    for _ in range(steps):
        ekf.predict(np.zeros(3))


def test_two_close_landmarks_with_known_ids_never_swap() -> None:
    rng = np.random.default_rng(1)
    ekf = filter_with(CLOSE, config=EkfSlamConfig())
    for _ in range(30):
        ekf.predict(np.zeros(3))
        z = measure(np.zeros(3), CLOSE) + rng.normal(0, [0.008, 0.017], (2, 2))
        res = ekf.update(SlamReadings(z[::-1], [1, 0]))
        assert res.landmark_id.tolist() == [1, 0]
        assert res.kind.tolist() == [BY_ID, BY_ID]
    xy = ekf.landmarks().xy
    assert np.linalg.norm(xy - CLOSE, axis=1).max() < 0.05


def test_unknown_ids_two_readings_never_claim_one_landmark() -> None:
    """Both readings fall in both landmarks' gates (heading σ ≈ 8°, the landmarks 5.7°
    apart): the assignment gives each landmark at most one reading, the nearer one."""
    ekf = filter_with(CLOSE, config=EkfSlamConfig())
    _uncertain(ekf, 16)
    assert np.sqrt(ekf.pose_cov[2, 2]) > np.deg2rad(7)
    z = measure(np.zeros(3), CLOSE)
    res = ekf.update(SlamReadings(z, [-1, -1]))
    assert sorted(res.kind.tolist()) == [BY_GATE, BY_GATE]
    assert res.landmark_id.tolist() == [0, 1]
    assert ekf.association_stats.by_gate == 2


def test_unknown_ids_two_readings_that_fit_one_landmark_are_both_ambiguous() -> None:
    """Only the first landmark is mapped; readings of it and of an unmapped neighbour 0.3 m
    away both fit it. They cannot both claim it, and since either could be it, neither is
    matched and neither starts a landmark."""
    ekf = filter_with(CLOSE[:1], config=EkfSlamConfig())
    _uncertain(ekf, 16)
    z = measure(np.zeros(3), CLOSE)
    res = ekf.update(SlamReadings(z, [-1, -1]))
    assert res.kind.tolist() == [REJECTED, REJECTED]
    assert ekf.n_landmarks == 1 and ekf.association_stats.rejected == 2
    # Well localized, the same pair is clear: one matches, the other is ambiguous (between
    # the gates), so still no duplicate.
    ekf = filter_with(CLOSE[:1], config=EkfSlamConfig())
    res = ekf.update(SlamReadings(z, [-1, -1]))
    assert res.kind.tolist() == [BY_GATE, REJECTED] and res.landmark_id.tolist() == [0, -1]


def test_unknown_ids_joint_compatibility_resolves_a_common_heading_error() -> None:
    """The robot's heading is 6° off and uncertain by 8°: one reading alone would fit either
    of two landmarks 6° apart, but the pair of readings fits only one assignment."""
    ekf = filter_with(CLOSE, config=EkfSlamConfig())
    _uncertain(ekf, 16)
    off = np.array([0.0, 0.0, -np.arctan2(0.3, 3.0)])  # true heading: rotated onto B
    z = measure(off, CLOSE)
    res = ekf.update(SlamReadings(z, [-1, -1]))
    assert res.landmark_id.tolist() == [0, 1]
    lone = filter_with(CLOSE, config=EkfSlamConfig())
    _uncertain(lone, 16)
    res = lone.update(SlamReadings(z[:1], [-1]))
    assert res.kind.tolist() == [REJECTED]  # alone it is ambiguous: A, or B with 6° less


def test_unknown_ids_far_reading_starts_a_landmark_and_ids_continue() -> None:
    ekf = filter_with(LANDMARKS, config=EkfSlamConfig())
    z = measure(np.zeros(3), np.array([[2.0, -2.5]]))
    res = ekf.update(SlamReadings(z, [-1]))
    assert res.kind.tolist() == [NEW] and res.landmark_id.tolist() == [3]
    assert ekf.n_landmarks == 4 and not ekf.landmarks().confirmed[3]


def test_descriptors_restrict_the_candidates() -> None:
    ekf = EkfSlam(odometry=ODOMETRY, sensor=SENSOR, start_cov=np.diag([1e-4, 1e-4, 4e-4]))
    a, b = np.eye(8)[0], np.eye(8)[1]
    ekf.update(SlamReadings(measure(np.zeros(3), CLOSE), [0, 1], [a, b]))
    _uncertain(ekf, 16)
    # A reading exactly at landmark 0's prediction, but carrying landmark 1's descriptor.
    z = measure(np.zeros(3), CLOSE[:1])
    res = ekf.update(SlamReadings(z, [-1], [b]))
    assert res.landmark_id.tolist() == [1] and res.kind.tolist() == [BY_GATE]
    # A descriptor like neither: no candidate is left, so it starts a landmark.
    res = ekf.update(SlamReadings(z, [-1], [np.eye(8)[5]]))
    assert res.kind.tolist() == [NEW]
    # Binary descriptors are compared bitwise.
    ekf2 = EkfSlam(odometry=ODOMETRY, sensor=SENSOR, config=EkfSlamConfig(descriptor_max_hamming=4))
    ekf2.update(SlamReadings(z, [3], [bytes(32)]))
    close = bytes([0b111] + [0] * 31)
    far = bytes([0xFF] * 32)
    assert ekf2.update(SlamReadings(z, [-1], [close])).kind.tolist() == [BY_GATE]
    assert ekf2.update(SlamReadings(z, [-1], [far])).kind.tolist() == [NEW]


def test_known_id_gate_rejects_an_outlier() -> None:
    ekf = filter_with(LANDMARKS, config=EkfSlamConfig(id_gate=16.0))
    z = measure(np.zeros(3), LANDMARKS[:1]) + np.array([[0.5, 0.0]])
    res = ekf.update(SlamReadings(z, [0]))
    assert res.kind.tolist() == [REJECTED] and np.isnan(res.nis)
    assert ekf.association_stats.rejected == 1


# --------------------------------------------------------------------------- upkeep


def test_tentative_landmark_is_confirmed_after_n_sightings() -> None:
    ekf = filter_with(LANDMARKS[:1], config=EkfSlamConfig(confirm_after=3))
    z = measure(np.zeros(3), LANDMARKS[:1])
    assert not ekf.landmarks().confirmed[0]
    ekf.update(SlamReadings(z, [0]))
    assert not ekf.landmarks().confirmed[0]
    ekf.update(SlamReadings(z, [0]))
    assert ekf.landmarks().confirmed[0] and ekf.landmarks().observations[0] == 3


def test_unconfirmed_landmark_unseen_while_visible_is_deleted_with_its_rows() -> None:
    cfg = EkfSlamConfig(confirm_after=2, delete_after=3)
    ekf = filter_with(LANDMARKS[:2], config=cfg)
    keep = measure(np.zeros(3), LANDMARKS[:2])
    ekf.update(SlamReadings(keep, [0, 1]))  # both confirmed
    ekf.update(SlamReadings(measure(np.zeros(3), np.array([[2.0, -1.0]])), [-1]))  # spurious
    assert ekf.n_landmarks == 3
    before = ekf.covariance[:7, :7]
    deleted: tuple[int, ...] = ()
    for _ in range(3):
        deleted = ekf.update(SlamReadings(np.zeros((0, 2)))).deleted or deleted
    assert deleted == (2,)
    assert ekf.n_landmarks == 2 and ekf.state.shape == (7,) and ekf.covariance.shape == (7, 7)
    assert np.allclose(ekf.covariance, before)  # deletion marginalizes: the rest is unchanged
    assert ekf.association_stats.deleted_landmarks == 1
    assert ekf.landmarks().ids.tolist() == [0, 1]


def test_landmark_out_of_view_is_not_counted_as_missed() -> None:
    cfg = EkfSlamConfig(confirm_after=5, delete_after=2)
    ekf = filter_with(np.array([[3.0, 0.0]]), config=cfg)
    for _ in range(4):
        ekf.update(SlamReadings(np.zeros((0, 2))))  # predicted visible, not seen
        ekf.predict(np.array([0.0, 0.0, 0.0]))
    assert ekf.n_landmarks == 0
    ekf = filter_with(np.array([[-3.0, 0.0]]), config=cfg)  # behind the robot
    for _ in range(4):
        ekf.update(SlamReadings(np.zeros((0, 2))))
    assert ekf.n_landmarks == 1


# --------------------------------------------------------------------------- validation


@pytest.mark.parametrize(
    ("z", "ids", "message"),
    [
        ([[np.nan, 0.1]], [0], "range and bearing must be finite"),
        ([[2.0, np.inf]], [0], "must be finite"),
        ([[-1.0, 0.1]], [0], "must be > 0"),
        ([[0.0, 0.1]], [0], "must be > 0"),  # a zero range too (the docstring said ≥ 0)
        ([2.0, 0.1], None, "shape (K, 2)"),
        ([[2.0, 0.1, 0.0]], None, "shape (K, 2)"),
        ([[2.0, 0.1]], [0, 1], "ids must have shape (1,)"),
        ([[2.0, 0.1]], [0.5], "must be integers"),
        ([[2.0, 0.1]], [-2], ">= -1"),
    ],
)
def test_malformed_readings_are_rejected(z: object, ids: object, message: str) -> None:
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        SlamReadings(z, ids)  # type: ignore[arg-type]


def test_malformed_inputs_to_the_filter_are_rejected() -> None:
    ekf = filter_with(LANDMARKS)
    with pytest.raises(ValueError, match="descriptors must have 1 entries"):
        SlamReadings([[2.0, 0.1]], [0], [b"a", b"b"])
    with pytest.raises(ValueError, match="1-D and non-empty"):
        SlamReadings([[2.0, 0.1]], [0], [np.zeros((2, 2))])
    with pytest.raises(ValueError, match="odometry u must be 3 finite numbers"):
        ekf.predict([0.1, np.nan, 0.0])
    with pytest.raises(ValueError, match="odometry u must be 3 finite numbers"):
        ekf.predict([0.1, 0.0])
    with pytest.raises(TypeError, match="SlamReadings"):
        ekf.update(np.array([[2.0, 0.1]]))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="true_pose must have shape"):
        ekf.nees([0.0, 0.0])
    with pytest.raises(ValueError, match="start_cov must be symmetric"):
        EkfSlam(odometry=ODOMETRY, sensor=SENSOR, start_cov=-np.eye(3))
    with pytest.raises(ValueError, match="new_landmark_gate"):
        EkfSlamConfig(gate=10.0, new_landmark_gate=5.0)
    assert ekf.n_landmarks == 3  # nothing changed


def test_empty_frame_leaves_the_state_alone_and_bearings_are_wrapped() -> None:
    ekf = filter_with(LANDMARKS)
    x, P = ekf.state, ekf.covariance
    res = ekf.update(SlamReadings(np.zeros((0, 2))))
    assert res.dof == 0 and np.isnan(res.nis)
    assert np.array_equal(ekf.state, x) and np.array_equal(ekf.covariance, P)
    assert SlamReadings([[1.0, 3 * np.pi]]).z[0, 1] == pytest.approx(np.pi)


# --------------------------------------------------------------------------- robust updates


def _d2(ekf: EkfSlam, z: np.ndarray, lid: int) -> float:
    """d² of one reading (2,) against landmark ``lid``: νᵀ (H P Hᵀ + R)⁻¹ ν."""
    h, H = ekf.measurement_jacobian([lid])
    S = H @ ekf.P @ H.T + ekf.R
    nu = z - h
    nu[1] = wrap_angle(nu[1])
    return float(nu @ np.linalg.solve(S, nu))


def test_robust_update_equals_the_gaussian_one_inside_the_threshold() -> None:
    cfg = EkfSlamConfig(robust_d2=chi2_quantile(0.95, 2))
    plain, robust = filter_with(LANDMARKS), filter_with(LANDMARKS, config=replace_cfg(cfg))
    z = measure(np.zeros(3), LANDMARKS[:1]) + np.array([[0.004, 0.005]])
    assert _d2(plain, z[0], 0) < cfg.robust_d2  # type: ignore[operator]
    plain.update(SlamReadings(z, [0]))
    robust.update(SlamReadings(z, [0]))
    assert np.allclose(robust.state, plain.state, atol=1e-12)
    assert np.allclose(robust.covariance, plain.covariance, atol=1e-15)


def replace_cfg(cfg: EkfSlamConfig) -> EkfSlamConfig:
    """``cfg`` on the textbook filter of these tests (one pass, no FEJ)."""
    return EkfSlamConfig(
        iterations=1, first_estimates=False, robust_d2=cfg.robust_d2, id_gate=cfg.id_gate
    )


def test_robust_update_caps_the_pull_of_an_outlier() -> None:
    """A reading 0.3 m long (d² in the hundreds) moves the Gaussian filter by most of that;
    the robust one treats it as if its noise were d² / robust_d2 times larger, so it moves
    the state a fraction as far, and its covariance still shrinks (the reading is used, not
    rejected)."""
    robust_d2 = chi2_quantile(0.95, 2)
    plain = filter_with(LANDMARKS)
    robust = filter_with(LANDMARKS, config=replace_cfg(EkfSlamConfig(robust_d2=robust_d2)))
    z = measure(np.zeros(3), LANDMARKS[:1]) + np.array([[0.3, 0.0]])
    d2 = _d2(plain, z[0], 0)
    assert d2 > 100
    x0, P0 = robust.state, robust.covariance
    assert np.allclose(plain.state, x0)
    plain.update(SlamReadings(z, [0]))
    res = robust.update(SlamReadings(z, [0]))
    assert res.kind.tolist() == [BY_ID]
    moved_plain = np.linalg.norm(plain.state - x0)
    moved_robust = np.linalg.norm(robust.state - x0)
    assert moved_robust < 0.2 * moved_plain
    assert np.all(np.diag(robust.covariance) <= np.diag(P0) + 1e-15)


def test_robust_update_keeps_a_landmark_estimate_under_wrong_id_outliers() -> None:
    """One landmark read 200 times from a fixed, well-known pose, 10% of the readings
    replaced by another landmark's (the wrong id): the Gaussian estimate is dragged toward
    the impostor, the robust one stays within a few centimetres."""
    rng = np.random.default_rng(4)
    truth, impostor = np.array([[3.0, 0.4]]), np.array([[2.2, -0.6]])
    errs = {}
    for name, cfg in (("plain", TEXTBOOK), ("robust", replace_cfg(EkfSlamConfig(robust_d2=5.99)))):
        ekf = EkfSlam(odometry=ODOMETRY, sensor=SENSOR, start_cov=np.eye(3) * 1e-12, config=cfg)
        ekf.update(SlamReadings(measure(np.zeros(3), truth), [0]))
        draws = np.random.default_rng(rng.integers(1 << 31))
        for _ in range(200):
            src = impostor if draws.random() < 0.1 else truth
            z = measure(np.zeros(3), src) + draws.normal(0, [0.008, 0.017], (1, 2))
            ekf.update(SlamReadings(z, [0]))
        errs[name] = float(np.linalg.norm(ekf.landmarks().xy[0] - truth[0]))
    assert errs["plain"] > 0.05
    assert errs["robust"] < 0.02 and errs["robust"] < errs["plain"] / 3


# --------------------------------------------------------------------------- clustered landmarks


def test_exclusive_birth_starts_the_unmapped_neighbour_of_a_mapped_landmark() -> None:
    """Well localized, with only A mapped: the readings of A and of its unmapped neighbour B
    0.3 m away both fall near A. A frame reads a landmark once, so once A is taken the
    other reading is B's: it starts a landmark (plain JCBB rejects it and never maps B)."""
    z = measure(np.zeros(3), CLOSE)
    plain = filter_with(CLOSE[:1], config=EkfSlamConfig())
    assert plain.update(SlamReadings(z, [-1, -1])).kind.tolist() == [BY_GATE, REJECTED]
    ekf = filter_with(CLOSE[:1], config=EkfSlamConfig(exclusive_birth=True))
    res = ekf.update(SlamReadings(z, [-1, -1]))
    assert res.kind.tolist() == [BY_GATE, NEW] and res.landmark_id.tolist() == [0, 1]
    assert np.linalg.norm(ekf.landmarks().xy[1] - CLOSE[1]) < 0.05
    # A lone reading near A (nothing else in its frame) is still only rejected.
    lone = filter_with(CLOSE[:1], config=EkfSlamConfig(exclusive_birth=True))
    assert lone.update(SlamReadings(z[1:], [-1])).kind.tolist() == [REJECTED]
    assert lone.n_landmarks == 1
    # Uncertain, neither reading is matched (either could be A), so neither is born.
    unsure = filter_with(CLOSE[:1], config=EkfSlamConfig(exclusive_birth=True))
    _uncertain(unsure, 16)
    assert unsure.update(SlamReadings(z, [-1, -1])).kind.tolist() == [REJECTED, REJECTED]
    assert unsure.n_landmarks == 1


def test_ambiguity_margin_decides_between_hypotheses_by_joint_nis() -> None:
    """One reading exactly at A, with B 0.3 m away also inside the gate: plain JCBB calls
    it ambiguous; with a margin, B's NIS is more than the margin above A's, so it is A's.
    With a margin larger than that difference it stays ambiguous."""
    z = measure(np.zeros(3), CLOSE[:1])

    def unsure(margin: float | None) -> EkfSlam:
        ekf = filter_with(CLOSE, config=EkfSlamConfig(ambiguity_margin=margin))
        _uncertain(ekf, 1)
        return ekf

    probe = unsure(None)
    d2_a, d2_b = _d2(probe, z[0], 0), _d2(probe, z[0], 1)
    assert d2_a < 0.5 and 4.0 < d2_b < CHI2_GATE  # both gated, B clearly worse
    assert probe.update(SlamReadings(z, [-1])).kind.tolist() == [REJECTED]
    decided = unsure(4.0).update(SlamReadings(z, [-1]))
    assert decided.kind.tolist() == [BY_GATE] and decided.landmark_id.tolist() == [0]
    wide = unsure(d2_b + 1.0).update(SlamReadings(z, [-1]))
    assert wide.kind.tolist() == [REJECTED]


CHI2_GATE = EkfSlamConfig().gate


def test_robust_and_clustered_options_are_validated() -> None:
    with pytest.raises(ValueError, match="robust_d2"):
        EkfSlamConfig(robust_d2=0.0)
    with pytest.raises(ValueError, match="ambiguity_margin"):
        EkfSlamConfig(ambiguity_margin=-1.0)
