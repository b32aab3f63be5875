"""Beacon detections that the whole cloud contradicts: evidence that the belief is wrong.

The beacon likelihood reweighs particles against each other. A detection made while no
particle is anywhere near the beacon's scope gives every particle the same (low)
likelihood, so it changes no weight at all, and a cloud that is tight, explains its
landmark readings and sits at the wrong place -- the mirror pose of a symmetric room, the
old pose of a kidnapped robot whose new surroundings look alike -- stays there for as long
as the landmarks allow, whatever the beacons say. The paper's re-spread (strategy
control (b)) does not help either: it fires only once the cloud has spread past half the
beacon's radius, and a wrong cloud that is tracking does not spread.

What such a detection does say is how much better *some* pose would explain it than the
belief does. For a detected beacon k this module counts, per detection,

    c_k = log max_x L_k(x) - log Σ_i w_i L_k(x_i),

the log-likelihood ratio between the best pose for the detection (inside the scope of an
IR beacon: 1 - miss rate; at the distance its RSSI says, for a radio beacon) and the
belief's own prediction of it (the prior weights ``w_i`` of the particles ``x_i``). A
cloud that holds even 10 % of its weight in the scope scores about log 9; a cloud wholly
outside an IR scope about log((1 - miss) / false_rate) ≈ 4.5. A step that does not detect
an IR beacon scores the same ratio for the non-detection, log(miss) - log Σ_i w_i (1 -
p_i): about log(0.05 / 0.99) ≈ -3 against a cloud outside the scope. The ratios are summed
as a one-sided CUSUM (Page 1954) per beacon,

    S_k ← max(0, S_k + c_k - drift),

(a radio beacon's non-detection, whose ratio the RSSI threshold blurs, subtracts
``decay`` instead), and when ``S_k`` reaches ``threshold`` the belief is contradicted:
``inject_fraction`` of the particles are replaced by a competing hypothesis drawn where
the readings and the beacons agree (:func:`~.injection.injection_poses`: from the frame's
landmark readings, weighed by the beacons; uniform in the scope when the frame has none),
and ``S_k`` starts again. The old cloud keeps the rest of the weight, and the readings
that follow choose: the beacon's next detections favour the hypothesis inside its scope
by the same ratio.

Why it is safe: a false detection (at most 1 % of steps per beacon in the generated
worlds) scores ``c`` once, and the non-detections around it take it back at once;
reaching the threshold takes about three detections close together, which only a beacon
truly in range gives (under false detections the sum drifts down, under a robot in the
scope it climbs: the CUSUM's design). A cloud within ``near_m`` (2 m)
of what a reading asks for scores nothing: a beacon registered a metre or two off is
evidence about the map, which the agreement tallies weigh (:mod:`.agreement` flags such a
beacon and masks it before this module sees its detections), not about the pose. (The
first version, without this margin, fired on a beacon registered 1 m off and pulled a
well-tracked cloud toward the wrong disc.) A step without any detection costs nothing here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .beacon_model import IrBeaconModel, RadioBeaconModel, beacon_term, ir_detection_probability
from .maps import BeaconMap
from .particles import BOX_MARGIN, Box, bounding_box, box_distances
from .resampling import normalize_log_weights
from .types import BoolArray, FloatArray

_PROBE_DISTANCES = np.geomspace(0.02, 100.0, 96)
"""Distances (m) at which a detection's best likelihood is looked for (the term depends on
the distance alone; inside an IR scope it is flat, for a radio beacon it peaks where the
mean RSSI equals the reading)."""


@dataclass(frozen=True, kw_only=True)
class BeaconEvidenceConfig:
    """The CUSUM of :mod:`.beacon_evidence` (see the module docstring); nats."""

    drift: float = 0.5
    """Subtracted per step: a belief that predicts a detection within e^drift of the best
    pose adds nothing."""
    decay: float = 0.1
    """Lost per step without a detection of a radio beacon (1 nat a second at 10 Hz)."""
    threshold: float = 10.0
    """The sum at which the belief counts as contradicted (about three detections that
    no particle explains)."""
    inject_fraction: float = 0.25
    """The share of the particles replaced by the competing hypothesis."""
    near_m: float = 2.0
    """A cloud within this distance of what a reading asks for is no evidence here: each
    particle is judged as if the beacon were up to this much nearer or farther, whichever
    fits the reading best. A detection that
    a cloud next to the scope does not explain says the beacon may be registered a metre
    or two off, which is for the agreement tallies to weigh (:mod:`.agreement`, whose
    ``beacon_near_m`` is the same 2 m); one far from every particle says the pose is wrong."""

    def __post_init__(self) -> None:
        for name in ("drift", "decay", "threshold", "near_m"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0.0):
                raise ValueError(f"{name} must be finite and >= 0, got {v}")
        if self.threshold <= 0.0:
            raise ValueError(f"threshold must be > 0, got {self.threshold}")
        if not 0.0 < self.inject_fraction <= 1.0:
            raise ValueError(f"inject_fraction must be in (0, 1], got {self.inject_fraction}")


def _weights(log_w: FloatArray) -> FloatArray:
    return np.exp(normalize_log_weights(np.asarray(log_w, dtype=float)))


_PROBE_MEMO: dict[tuple[object, ...], tuple[bool, float, float]] = {}
"""The memo of :func:`probe_best` (cleared when it reaches :data:`_PROBE_MEMO_MAX` entries)."""
_PROBE_MEMO_MAX = 1024


def probe_best(
    beacons: BeaconMap,
    k: int,
    rssi: float,
    *,
    ir: IrBeaconModel,
    radio: RadioBeaconModel,
) -> tuple[bool, float, float]:
    """The best pose's side of a detection of beacon ``k`` (``rssi`` dBm, NaN if none):
    whether its log-likelihood is finite at every probe distance, the largest of them and
    the probe distance where it peaks (the nearest, among equal ones).

    They depend on the beacon's row (kind, radius, RSSI model), the models and ``rssi``,
    never on the cloud, and an IR beacon is detected step after step: they are memoized
    (the same floats as computed afresh; the memo is a pure function's, keyed by every
    input it reads). A radio detection with an RSSI value, which changes every step, is
    computed each time."""
    key: tuple[object, ...] | None
    if not beacons.is_radio[k]:
        key = (False, float(beacons.radius[k]), ir)
    elif math.isnan(rssi):
        params = beacons.radio_params
        row = b"" if params is None else params[k].tobytes()
        key = (True, float(beacons.radius[k]), row, radio)
    else:
        key = None
    got = None if key is None else _PROBE_MEMO.get(key)
    if got is None:
        best = beacon_term(_PROBE_DISTANCES, beacons, k, True, rssi, ir=ir, radio=radio)
        finite = bool(np.isfinite(best).all())
        got = (finite, float(best.max()), float(_PROBE_DISTANCES[int(np.argmax(best))]))
        if key is not None:
            if len(_PROBE_MEMO) >= _PROBE_MEMO_MAX:
                _PROBE_MEMO.clear()
            _PROBE_MEMO[key] = got
    return got


def detection_surprise(
    positions: FloatArray,
    log_w: FloatArray,
    beacons: BeaconMap,
    k: int,
    rssi: float,
    *,
    ir: IrBeaconModel,
    radio: RadioBeaconModel,
    near_m: float = 0.0,
    weights: FloatArray | None = None,
) -> float:
    """``c_k`` of the module docstring for a detection of beacon ``k`` (with ``rssi`` dBm,
    NaN if none): the best pose's log-likelihood of it minus the belief's (the particles'
    ``positions`` (N, 2) with log-weights ``log_w`` (N,), normalized or not), each particle
    judged at the distance within ``near_m`` of its own that fits the reading best (nearer
    for an IR detection; for a radio one, toward the distance its RSSI says); 0.0 when
    the beacon's terms are not finite (a beacon whose parameters say nothing usable).
    ``weights``: the normalized weights of ``log_w`` where the caller has them already."""
    if positions.shape[0] == 0:
        return 0.0
    finite, best, peak = probe_best(beacons, k, rssi, ir=ir, radio=radio)
    if not finite:
        return 0.0
    d = np.hypot(*(positions - beacons.xy[k]).T)
    if near_m > 0.0:  # the distance within near_m of its own that fits the reading best
        d = np.clip(peak, np.maximum(d - near_m, 0.0), d + near_m)
    term = beacon_term(d, beacons, k, True, rssi, ir=ir, radio=radio)
    if not np.isfinite(term).all():
        return 0.0
    w = _weights(log_w) if weights is None else weights
    top = float(max(best, term.max()))
    predicted = float(w @ np.exp(term - top))
    if predicted <= 0.0:
        return float(top - term.max())  # (every particle underflows: the nearest one's gap)
    return max(0.0, -float(np.log(predicted)))


def non_detection_ratio(
    positions: FloatArray,
    log_w: FloatArray,
    beacons: BeaconMap,
    k: int,
    *,
    ir: IrBeaconModel,
    near_m: float = 0.0,
    weights: FloatArray | None = None,
) -> float:
    """The log-likelihood ratio of IR beacon ``k`` *not* detected, for a robot inside its
    scope against the belief (``positions`` (N, 2), ``log_w`` (N,), each particle taken
    ``near_m`` farther from the beacon, where a miss fits it best): log(miss rate) - log
    of the belief's probability of the miss (negative unless the belief is in the scope).
    ``weights``: the normalized weights of ``log_w`` where the caller has them already."""
    if positions.shape[0] == 0:
        return 0.0
    d = np.hypot(*(positions - beacons.xy[k]).T) + near_m  # (a miss fits best far away)
    radius = beacons.radius[k]
    with np.errstate(all="ignore"):  # (a disc whose parameters overflow: left out below)
        term = np.log(1.0 - ir_detection_probability(d, radius, ir))
        inside = np.log(1.0 - ir_detection_probability(np.zeros(1), radius, ir))
    if not (np.isfinite(term).all() and np.isfinite(inside).all()):
        return 0.0
    w = _weights(log_w) if weights is None else weights
    return float(inside[0] - np.log(max(float(w @ np.exp(term)), 1e-300)))


_NEGLIGIBLE_NATS = 1e-9
"""A bound on ``c`` when every particle is judged at the detection's peak distance: the
exact value is 0 up to rounding (each term is the peak's, the normalized weights sum to 1
within 1e-12), so a sum that starts this far below ``drift`` ends below zero whatever it is."""


def _surprise_is_nil(
    positions: FloatArray,
    beacons: BeaconMap,
    k: int,
    rssi: float,
    *,
    ir: IrBeaconModel,
    radio: RadioBeaconModel,
    near_m: float,
    box: Box | None = None,
) -> bool:
    """Whether :func:`detection_surprise` of this detection is 0 up to rounding
    (:data:`_NEGLIGIBLE_NATS`), known without computing it: the beacon's terms are not
    finite (it returns 0.0), or every particle is within ``near_m`` of the distance where
    the detection's likelihood peaks, so each is judged at the peak itself (checked on
    the cloud's bounding box, with a margin past rounding). That is the usual step of a
    cloud that tracks near a detected IR beacon: it sits in the scope, within ``near_m``
    of the nearest probe distance. ``box``: the positions' bounding box, if known."""
    if positions.shape[0] == 0:
        return True
    finite, _, peak = probe_best(beacons, k, rssi, ir=ir, radio=radio)
    if not finite:
        return True
    near, far = box_distances(bounding_box(positions) if box is None else box, beacons.xy[k])
    margin = BOX_MARGIN * (1.0 + far)
    return far + margin <= peak + near_m and near - margin >= peak - near_m  # (NaN: False)


def update(
    sums: dict[str, float],
    positions: FloatArray,
    log_w: FloatArray,
    beacons: BeaconMap,
    detected: BoolArray,
    rssi: FloatArray,
    *,
    ir: IrBeaconModel,
    radio: RadioBeaconModel,
    config: BeaconEvidenceConfig,
    box: Box | None = None,
) -> int:
    """Advance the per-beacon sums ``sums`` (beacon id -> nats; updated in place, zeros
    dropped) by one step's ``detected`` (B,) and ``rssi`` (B,), judged against the cloud
    before the step's readings (``positions`` (N, 2), ``log_w`` (N,); ``box``: their
    bounding box, where the caller has it). Returns the row of a beacon whose sum reached
    the threshold (its sum restarts; the smallest scope among several), or -1."""
    fired: list[int] = []
    near = config.near_m
    w: FloatArray | None = None  # (normalized once, for every beacon judged this step)
    seen = detected.tolist()
    watched = {k for bid in sums if (k := beacons.index(bid)) >= 0}
    for k in sorted(watched.union(k for k, d in enumerate(seen) if d)):
        bid = beacons.ids[k]
        before = sums.get(bid, 0.0)
        if not seen[k] and beacons.is_radio[k]:
            c = config.drift - config.decay
        elif (
            seen[k]
            and before + _NEGLIGIBLE_NATS < config.drift
            and _surprise_is_nil(
                positions, beacons, k, float(rssi[k]), ir=ir, radio=radio, near_m=near, box=box
            )
        ):  # (the usual step near a detected beacon: no weights, no c to compute)
            c = 0.0  # (the sum ends below zero, and is dropped, whatever c this small is)
        else:
            w = _weights(log_w) if w is None else w
            if seen[k]:
                c = detection_surprise(
                    positions, log_w, beacons, k, float(rssi[k]), ir=ir, radio=radio,
                    near_m=near, weights=w,
                )  # fmt: skip
            else:
                c = non_detection_ratio(positions, log_w, beacons, k, ir=ir, near_m=near, weights=w)
        s = before + c - config.drift
        sums[bid] = s
        if s >= config.threshold:
            fired.append(k)
    for key in [key for key, v in sums.items() if v <= 0.0 or beacons.index(key) < 0]:
        del sums[key]
    if not fired:
        return -1
    k = min(fired, key=lambda r: float(beacons.radius[r]))
    for r in fired:
        sums.pop(beacons.ids[r], None)
    return k
