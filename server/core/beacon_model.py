"""Beacon measurement models: detections (and non-detections) as likelihoods.

IR beacon: a disc of radius r. Inside it the robot detects the beacon with probability
``1 - miss_rate``; outside with ``false_rate``. The disc edge is softened with a logistic
of width ``edge_width`` so that a particle 1 cm outside is not treated as impossible.

Radio beacon: RSSI log-distance model ``rssi = tx_power - 10 n log10(d) + N(0, sigma²)``
(d in metres, tx_power at 1 m). A detection is reported when ``rssi ≥ threshold``; the
threshold follows from the scope radius: ``threshold = tx_power - 10 n log10(r)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from .maps import BeaconMap

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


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
) -> FloatArray:
    """Log-likelihood of one step's beacon readings for each particle: shape (N,).

    positions: (N, 2) particle positions; detected: (B,) which beacons were detected;
    rssi: (B,) dBm for detected radio beacons (NaN when not reported). Every beacon on
    the map contributes: a detection pulls particles into its scope, a non-detection
    pushes them out of it.
    """
    n = positions.shape[0]
    if len(beacons) == 0:
        return np.zeros(n)
    d = np.hypot(
        positions[:, 0, None] - beacons.xy[None, :, 0],
        positions[:, 1, None] - beacons.xy[None, :, 1],
    )
    ll = np.zeros_like(d)
    is_ir = ~beacons.is_radio
    if is_ir.any():
        p = ir_detection_probability(d[:, is_ir], beacons.radius[is_ir], ir)
        det = detected[is_ir]
        ll[:, is_ir] = np.log(np.where(det, p, 1.0 - p))
    if beacons.is_radio.any():
        cols = np.flatnonzero(beacons.is_radio)
        mu = radio.mean_rssi(d[:, cols])
        thr = radio.threshold_dbm(beacons.radius[cols])
        det = detected[cols]
        values = rssi[cols]
        has_value = det & np.isfinite(values)
        z = (values - mu) / radio.sigma_db
        log_pdf = -0.5 * z * z - np.log(np.sqrt(2.0 * np.pi) * radio.sigma_db)
        p_det = _normal_cdf((mu - thr) / radio.sigma_db)
        like = np.where(
            has_value,
            np.exp(np.clip(log_pdf, -700.0, 700.0)),
            np.where(det, p_det, 1.0 - p_det),
        )
        # The floor keeps one reflected or jammed reading from ruling out the true pose.
        ll[:, cols] = np.log((1.0 - radio.floor) * like + radio.floor * 0.1)
    return np.asarray(ll.sum(axis=1), dtype=np.float64)
