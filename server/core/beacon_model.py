"""Beacon measurement models: detections (and non-detections) as likelihoods.

IR beacon: a disc of radius r. Inside it the robot detects the beacon with probability
``1 - miss_rate``; outside with ``false_rate``. The disc edge is softened with a logistic
of width ``edge_width`` so that a particle 1 cm outside is not treated as impossible.

Radio beacon: RSSI log-distance model ``rssi = tx_power - 10 n log10(d) + N(0, sigma²)``
(d in metres, tx_power at 1 m). A detection is reported when ``rssi ≥ threshold``; the
threshold follows from the scope radius: ``threshold = tx_power - 10 n log10(r)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from .maps import BeaconMap
from .particles import Box
from .types import BoolArray, FloatArray


@dataclass(frozen=True, kw_only=True)
class IrBeaconModel:
    """Detection probabilities of an IR beacon disc."""

    miss_rate: float = 0.05
    false_rate: float = 0.01
    edge_width: float = 0.05


@dataclass(frozen=True, kw_only=True)
class RadioBeaconModel:
    """Log-distance path-loss model of a radio beacon (dBm)."""

    tx_power_dbm: float = -40.0
    path_loss_exponent: float = 2.0
    sigma_db: float = 3.0
    floor: float = 0.01
    """Mixture weight of a flat component, against interference and reflections."""

    def mean_rssi(self, distance: FloatArray) -> FloatArray:
        d = np.maximum(distance, 0.1)
        return self.tx_power_dbm - 10.0 * self.path_loss_exponent * np.log10(d)

    def threshold_dbm(self, radius: FloatArray) -> FloatArray:
        """Detection threshold that makes ``radius`` the scope (mean RSSI = threshold)."""
        return self.tx_power_dbm - 10.0 * self.path_loss_exponent * np.log10(radius)


def _normal_cdf(x: FloatArray) -> FloatArray:
    """Φ(x) via the complementary error function (Abramowitz & Stegun 7.1.26, |ε| < 1.5e-7)."""
    z = np.abs(x) / np.sqrt(2.0)
    t = 1.0 / (1.0 + 0.3275911 * z)
    poly = t * (
        0.254829592 + t * (-0.284496736 + t * (1.421413741 + t * (-1.453152027 + t * 1.061405429)))
    )
    erfc = poly * np.exp(-z * z)
    return np.where(x >= 0.0, 1.0 - 0.5 * erfc, 0.5 * erfc)


def ir_detection_probability(
    distance: FloatArray, radius: FloatArray, model: IrBeaconModel
) -> FloatArray:
    """P(detect | distance) for IR discs; broadcasts distance (N, B) with radius (B,)."""
    arg = np.clip((radius - distance) / model.edge_width, -50.0, 50.0)
    inside = 1.0 / (1.0 + np.exp(-arg))
    return inside * (1.0 - model.miss_rate) + (1.0 - inside) * model.false_rate


def beacon_log_likelihood(
    positions: FloatArray,
    beacons: BeaconMap,
    detected: BoolArray,
    rssi: FloatArray,
    *,
    ir: IrBeaconModel,
    radio: RadioBeaconModel,
    box: Box | None = None,
) -> FloatArray:
    """Log-likelihood of one step's beacon readings for each particle, up to a constant:
    shape (N,).

    positions: (N, 2) particle positions; detected: (B,) which beacons were detected;
    rssi: (B,) dBm for detected radio beacons (NaN when not reported). Every beacon on
    the map counts: a detection pulls particles into its scope, a non-detection pushes
    them out of it. An IR beacon whose disc (plus its soft edge) is clear of every
    particle adds the same constant to all of them, so it is skipped: the result is
    exact up to an additive constant, which normalized weights ignore. ``box``: the
    positions' bounding box (x min, x max, y min, y max), where the caller has it.
    """
    n = positions.shape[0]
    if len(beacons) == 0 or n == 0:
        return np.zeros(n)
    out: FloatArray | None = None
    x, y = positions[:, 0], positions[:, 1]
    lo_x, hi_x, lo_y, hi_y = (x.min(), x.max(), y.min(), y.max()) if box is None else box
    relevant = _relevant_rows(beacons, float(lo_x), float(hi_x), float(lo_y), float(hi_y), ir)
    for k in relevant:
        bx, by = beacons.xy[k]
        d = np.hypot(x - bx, y - by)
        term = beacon_term(
            d, beacons, int(k), bool(detected[k]), float(rssi[k]), ir=ir, radio=radio
        )
        # A beacon whose parameters make its likelihood overflow (or NaN) says nothing
        # usable: it is left out rather than allowed to poison every weight.
        if np.isfinite(term).all():
            out = term if out is None else out + term  # (the first: 0 + term is term)
    return np.zeros(n) if out is None else out


_FEW_BEACONS = 8
"""Up to this many beacons, which of them are relevant is found in Python floats first
(:func:`_relevant_rows`): a few rows cost more in NumPy calls than in arithmetic."""


def _relevant_rows(
    beacons: BeaconMap, lo_x: float, hi_x: float, lo_y: float, hi_y: float, ir: IrBeaconModel
) -> list[int]:
    """The rows of the beacons that :func:`beacon_log_likelihood` weighs: every radio
    beacon and each IR beacon whose disc plus soft edge reaches the particles' bounding
    box (x from ``lo_x`` to ``hi_x``, y from ``lo_y`` to ``hi_y``). For a few beacons in
    Python floats, unless a box or beacon is not finite or a distance is within rounding
    of its reach: then by NumPy (the same verdicts either way)."""
    edge = 20.0 * ir.edge_width
    if len(beacons) <= _FEW_BEACONS and math.isfinite(lo_x + hi_x + lo_y + hi_y):
        rows: list[int] = []
        for k, ((bx, by), radius, radio) in enumerate(
            zip(
                beacons.xy.tolist(), beacons.radius.tolist(), beacons.is_radio.tolist(), strict=True
            )
        ):
            if radio:
                rows.append(k)
                continue
            near = math.hypot(max(lo_x - bx, bx - hi_x, 0.0), max(lo_y - by, by - hi_y, 0.0))
            reach = radius + edge
            if not abs(near - reach) > 1e-9 * (1.0 + reach):  # (or not finite)
                break
            if near <= reach:
                rows.append(k)
        else:
            return rows
    # Distance from each beacon to the particles' bounding box.
    gap = np.hypot(
        np.maximum(np.maximum(lo_x - beacons.xy[:, 0], beacons.xy[:, 0] - hi_x), 0.0),
        np.maximum(np.maximum(lo_y - beacons.xy[:, 1], beacons.xy[:, 1] - hi_y), 0.0),
    )
    return np.flatnonzero(beacons.is_radio | (gap <= beacons.radius + edge)).tolist()


def beacon_term(
    d: FloatArray,
    beacons: BeaconMap,
    k: int,
    detected: bool,
    rssi: float,
    *,
    ir: IrBeaconModel,
    radio: RadioBeaconModel,
) -> FloatArray:
    """Log-likelihood of beacon k's reading (detected or not, with ``rssi`` dBm or NaN) at
    distances ``d`` from it (any shape); may hold non-finite values for a beacon whose
    parameters overflow (:func:`beacon_log_likelihood` leaves such a beacon out)."""
    with np.errstate(all="ignore"):  # overflow is the caller's to handle, not warned about
        if not beacons.is_radio[k]:
            p = ir_detection_probability(d, beacons.radius[k], ir)
            return np.log(p if detected else 1.0 - p)
        return _radio_term(d, beacons, k, detected, rssi, radio)


def _radio_term(
    d: FloatArray,
    beacons: BeaconMap,
    k: int,
    detected: bool,
    rssi: float,
    radio: RadioBeaconModel,
) -> FloatArray:
    """Log-likelihood of radio beacon k's reading (or its absence) at distances ``d``."""
    model = _radio_model_of(radio, beacons, k)
    sigma = max(float(model.sigma_db), _MIN_SIGMA_DB)
    slope = 10.0 * model.path_loss_exponent  # dB per decade of distance
    if not (np.isfinite(slope) and slope > 0.0 and np.isfinite(model.tx_power_dbm)):
        return np.zeros_like(d)  # no usable propagation law: the beacon says nothing
    if detected and np.isfinite(rssi):
        z = (rssi - model.mean_rssi(d)) / sigma
        like = np.exp(-0.5 * z * z) / (np.sqrt(2.0 * np.pi) * sigma)
    else:
        # mean RSSI minus threshold, with the transmit power cancelled out exactly (the
        # difference of two huge powers would lose it, or be inf - inf)
        margin = -slope * (np.log10(np.maximum(d, 0.1)) - np.log10(beacons.radius[k]))
        p_det = _normal_cdf(margin / sigma)
        like = p_det if detected else 1.0 - p_det
    # The floor keeps one reflected or jammed reading from ruling out the true pose.
    return np.log((1.0 - radio.floor) * like + radio.floor * 0.1)


_MIN_SIGMA_DB = 1e-3
"""RSSI noise below this (dB) is taken as this: no receiver resolves finer, and a σ near
zero would overflow the Gaussian."""


def _radio_model_of(default: RadioBeaconModel, beacons: BeaconMap, k: int) -> RadioBeaconModel:
    """Beacon k's own RSSI model where its map entry gives one, else the default."""
    params = beacons.radio_params
    if params is None or not np.isfinite(params[k]).any():
        return default
    tx, n, sigma = (float(v) for v in params[k])
    return replace(
        default,
        tx_power_dbm=tx if np.isfinite(tx) else default.tx_power_dbm,
        path_loss_exponent=n if np.isfinite(n) else default.path_loss_exponent,
        sigma_db=sigma if np.isfinite(sigma) else default.sigma_db,
    )
