"""Stacked-array kernels of the batched filter step (:func:`server.core.batch.step_batch`).

Each kernel advances the particle sets of R robots at once. A batch is *stacked*: every
robot has the same particle count N, and the poses of robot r are ``poses[r]``, a (3, N)
block of coordinate rows (x, y, θ; world frame, metres and radians), which is the layout
the single filter works in: ``poses[r].T`` is a robot's column-major (N, 3) particle array.
Readings are padded to the largest count K in the batch with a mask (R, K).

Every kernel is the single-robot computation written over a leading robot axis: the same
elementwise operations in the same order, reductions along the same axes (numpy sums over
a non-contiguous axis one row after the other, over a contiguous one pairwise per row;
``np.vecdot`` and stacked ``np.matmul`` call the BLAS routine of ``a @ b`` per robot), so
robot r of a batch gets, bit for bit, what it gets stepped alone. Random numbers are not
drawn here: the caller draws each robot's from that robot's own generator, in its order.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from .beacon_model import IrBeaconModel
from .landmark_model import (
    RangeBearingSensor,
    log_terms,
    mahalanobis_sq_batch,
    mixture_log_batch,
)
from .maps import BeaconMap
from .types import BoolArray, FloatArray

_F32 = np.float32


def stack_rows(rows: Sequence[FloatArray]) -> FloatArray:
    """R arrays of one shape S as one (R, *S) array: a copy, or for one array a view."""
    return rows[0][None] if len(rows) == 1 else np.array(rows)


def stack_poses(poses: Sequence[FloatArray]) -> FloatArray:
    """R particle arrays (N, 3) of one count N as one stacked (R, 3, N) block: a copy, or
    for one column-major array a view of it (the kernels do not write their inputs)."""
    if len(poses) == 1 and poses[0].T.flags.c_contiguous:
        return poses[0].T[None]
    out = np.empty((len(poses), 3, poses[0].shape[0]))
    for r, p in enumerate(poses):
        out[r] = p.T
    return out


def landmark_log_likelihood_batch(
    poses: FloatArray,
    cos: FloatArray,
    sin: FloatArray,
    landmarks_xy: FloatArray,
    z: FloatArray,
    mask: BoolArray,
    sensors: Sequence[RangeBearingSensor],
) -> FloatArray:
    """Joint log-likelihood of each robot's landmark readings for each of its particles.

    :func:`~server.core.landmark_model.log_likelihood` for R robots at once: the
    mixture ``log((1-ε) N(z; h(x, l), R) + ε U)`` of every reading, summed over the
    robot's readings (squared residuals in float32, bearing in von Mises form).

    Args:
        poses: (R, 3, N) particles, world frame.
        cos, sin: (R, N) cos and sin of their headings.
        landmarks_xy: (R, K, 2) the map landmark each reading is matched to (gathered from
            each robot's own map), world frame; padded rows are ignored.
        z: (R, K, 2) the readings (range m, bearing rad, robot frame); padded rows must be
            finite (zeros will do).
        mask: (R, K) which rows are readings (False: padding).
        sensors: R sensor models, each with ``outlier_prob`` > 0.

    Returns:
        (R, N) float64; 0 for a robot without readings.
    """
    factor, kap, sh, fl = _sensor_terms(sensors, z[:, :, 0])
    d2 = mahalanobis_sq_batch(poses, cos, sin, landmarks_xy, z, _cell(factor), kap)
    t = mixture_log_batch(d2, _cell(sh), fl)
    if not mask.all():
        t[~mask] = 0.0
    return np.asarray(t.sum(axis=1, dtype=np.float64))


def _sensor_terms(
    sensors: Sequence[RangeBearingSensor], measured_range: FloatArray
) -> tuple[np.float32 | NDArray[np.float32], ...]:
    """The likelihood's per-robot constants, float32: 1/σ_r² (R, K), 2/σ_b² (R, 1, 1), the
    log peak over the log floor (R, K) and the log floor (R, 1, 1), each one scalar where
    every robot has the same (the common case: a scalar operand is several times faster
    than a broadcast column, and exactly the same)."""
    f32 = _F32
    first = sensors[0]
    if first.sigma_range_per_m == 0.0 and all(s is first or s == first for s in sensors):
        log_gauss, log_floor = log_terms(first)
        assert log_floor is not None, "outlier_prob must be > 0 in a batch"
        return (
            f32(1.0 / first.sigma_range**2),
            f32(2.0 / first.sigma_bearing**2),
            f32(log_gauss - log_floor),
            f32(log_floor),
        )
    n_robots, k = measured_range.shape
    inv_sr2 = np.empty((n_robots, k), dtype=f32)
    kappa2 = np.empty((n_robots, 1, 1), dtype=f32)
    shift = np.empty((n_robots, k), dtype=f32)
    floor = np.empty((n_robots, 1, 1), dtype=f32)
    for r, sensor in enumerate(sensors):
        zr_r = measured_range[r]
        if sensor.sigma_range_per_m == 0.0:
            inv_sr2[r] = f32(1.0 / sensor.sigma_range**2)
        else:  # one sigma per reading, at its measured range
            inv_sr2[r] = (1.0 / sensor.range_sigmas(zr_r) ** 2).astype(f32)
        kappa2[r] = f32(2.0 / sensor.sigma_bearing**2)
        log_gauss, log_floor = log_terms(sensor, zr_r)
        assert log_floor is not None, "outlier_prob must be > 0 in a batch"
        shift[r] = np.asarray(log_gauss - log_floor, dtype=f32)
        floor[r] = f32(log_floor)
    return tuple(_scalar_if_uniform(a) for a in (inv_sr2, kappa2, shift, floor))


def _cell(a: np.float32 | NDArray[np.float32]) -> np.float32 | NDArray[np.float32]:
    """A per-reading constant (R, K) as a column (R, K, 1) (a scalar as it is)."""
    if isinstance(a, np.ndarray):
        return a[:, :, None]
    return a


def _scalar_if_uniform(a: NDArray[np.float32]) -> np.float32 | NDArray[np.float32]:
    """``a``'s one value if all its entries are equal, else ``a``."""
    first = a.flat[0]
    return first if bool((a == first).all()) else a


def pad_rows(rows: Sequence[FloatArray], k: int) -> tuple[FloatArray, BoolArray]:
    """R arrays (K_r, 2) as one zero-padded (R, k, 2) array and its mask (R, k)."""
    if len(rows) == 1 and rows[0].shape[0] == k:
        return rows[0][None], np.ones((1, k), dtype=bool)
    out = np.zeros((len(rows), k, 2))
    mask = np.zeros((len(rows), k), dtype=bool)
    for r, a in enumerate(rows):
        out[r, : a.shape[0]] = a
        mask[r, : a.shape[0]] = True
    return out, mask


def ir_beacon_log_likelihood_batch(
    poses: FloatArray,
    beacons: Sequence[BeaconMap],
    detected: Sequence[BoolArray],
    models: Sequence[IrBeaconModel],
) -> FloatArray | None:
    """:func:`~server.core.beacon_model.beacon_log_likelihood` of R robots whose beacons
    near their particles are all IR beacons (discs); None if a robot has a radio beacon
    near its particles (the caller weighs that robot alone).

    Args:
        poses: (R, 3, N) particles, world frame.
        beacons: R beacon maps (B_r beacons each, world frame).
        detected: R detection flags (B_r,), in each map's order.
        models: R IR detection models.

    Returns:
        (R, N) log-likelihoods of each robot's detections and non-detections, up to a
        constant per robot: an IR disc clear of every particle is skipped, and so is a
        beacon whose likelihood is not finite.
    """
    x, y = poses[:, 0], poses[:, 1]
    lo_x, hi_x, lo_y, hi_y = x.min(axis=1), x.max(axis=1), y.min(axis=1), y.max(axis=1)
    # Distance from each beacon to its robot's particles' bounding box, all robots' beacons
    # in one array.
    counts = [len(b) for b in beacons]
    owner = np.repeat(np.arange(len(beacons)), counts)
    bx = np.concatenate([b.xy[:, 0] for b in beacons])
    by = np.concatenate([b.xy[:, 1] for b in beacons])
    gap = np.hypot(
        np.maximum(np.maximum(lo_x[owner] - bx, bx - hi_x[owner]), 0.0),
        np.maximum(np.maximum(lo_y[owner] - by, by - hi_y[owner]), 0.0),
    )
    edges = np.array([m.edge_width for m in models])
    is_radio = np.concatenate([b.is_radio for b in beacons])
    radii = np.concatenate([b.radius for b in beacons])
    relevant = is_radio | (gap <= radii + 20.0 * edges[owner])
    if is_radio[relevant].any():
        return None
    starts = np.cumsum([0, *counts])
    rows = [np.flatnonzero(relevant[starts[r] : starts[r + 1]]) for r in range(len(beacons))]
    out = np.zeros(x.shape)
    n_slots = max((k.shape[0] for k in rows), default=0)
    if n_slots == 0:
        return out
    # slot j of robot r is its j-th relevant beacon (or padding, which adds 0)
    used = np.zeros((len(rows), n_slots), dtype=bool)
    bxy = np.zeros((len(rows), n_slots, 2))
    radius = np.ones((len(rows), n_slots))
    det = np.zeros((len(rows), n_slots), dtype=bool)
    for r, k in enumerate(rows):
        used[r, : k.shape[0]] = True
        bxy[r, : k.shape[0]] = beacons[r].xy[k]
        radius[r, : k.shape[0]] = beacons[r].radius[k]
        det[r, : k.shape[0]] = detected[r][k]
    edge = np.array([m.edge_width for m in models])[:, None]
    hit = np.array([1.0 - m.miss_rate for m in models])[:, None]
    false = np.array([m.false_rate for m in models])[:, None]
    for j in range(n_slots):
        d = np.hypot(x - bxy[:, j, 0, None], y - bxy[:, j, 1, None])
        with np.errstate(all="ignore"):  # overflow is handled below, not warned about
            # beacon_model.ir_detection_probability
            arg = np.clip((radius[:, j, None] - d) / edge, -50.0, 50.0)
            inside = 1.0 / (1.0 + np.exp(-arg))
            p = inside * hit + (1.0 - inside) * false
            term = np.log(np.where(det[:, j, None], p, 1.0 - p))
        # A beacon whose parameters make its likelihood overflow (or NaN) says nothing
        # usable: it is left out rather than allowed to poison every weight.
        ok = used[:, j] & np.isfinite(term).all(axis=1)
        out += np.where(ok[:, None], term, 0.0)
    return out
