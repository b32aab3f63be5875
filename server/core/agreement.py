"""Agreement of the data with the belief, per landmark and per beacon: evidence about the
map and the sensor, not about the pose.

A reading that the belief does not explain says one of two things: the pose is wrong, or
the reading is (a misread id, a landmark or beacon that is not where the map says). The
readings beside it in the same frame tell which. When other landmarks of the frame agree
with the belief, a reading that disagrees is evidence against *its* landmark; when it is
the frame's only reading, it is evidence of nothing. :class:`AgreementState` keeps, per
landmark id and per beacon id, the *witnessed* readings (those taken while at least
``min_witnesses`` other landmarks of the frame agreed, and the cloud was trusted), how
many of them disagreed, and a decaying share of disagreement (a running mean over the
first ``window`` witnessed readings, then an exponential average with that memory). A
landmark or beacon whose share reaches ``flag_share`` over at least ``min_evidence``
witnessed readings is *disagreeing*: its readings are left out of the likelihood, of the
surprise count and of sensor resetting until its share falls back under ``clear_share``
(its readings are still compared with the belief, so a landmark wrongly flagged, or
fixed, agrees again). A disagreeing reading counts only when it is *corroborated*: placed
from the belief's best pose, it lands within a few sensor sigmas of where one of the
landmark's recent disagreeing readings landed (``corroborate_sigmas``). A landmark that is
not where the map says is read where it really is, again and again; clutter under its id
(a false reading naming a landmark out of view) lands anywhere, and used to name landmarks
that are rarely in view, whose first witnessed readings were mostly clutter.

Two more rules (:func:`judge_frame`, which the batched step calls): a single reading that no
pose of the belief explains while ``gate_witnesses`` other landmarks of the frame do is
left out of that frame's likelihood (a χ² gate, as the EKF has); and a cloud that was
tracking is re-seeded (sensor resetting, injection) only on frames in which at least
``reset_min_landmarks`` distinct landmarks disagree with it, or a detected beacon does:
one landmark's readings alone never re-seed it. Frames with readings of look-alike
landmarks (``LandmarkReadings.reading``) keep no tallies and keep the old rule: those
readings fit every twin and pin no pose down, so beside them the one landmark the cloud
cannot explain is the cue that tells the twins apart.

A detection of an IR beacon agrees when the cloud (before the frame's readings) holds at
least ``beacon_inside`` of its weight inside the beacon's scope, and disagrees when it
does not but holds that much within ``beacon_near_m`` of the scope (a registration a metre
or two off); farther away it is a false detection and counts as neither. It is witnessed
when at least two landmarks of the frame agree with the cloud (they pin the pose down).
Non-detections are not counted (an IR beacon misses up to 15 % of the time), nor are radio
beacons (an RSSI threshold under 3 dB of noise detects far past the nominal scope).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal, NamedTuple

import numpy as np

from .landmark_model import RangeBearingSensor, inverse_measure
from .maps import BeaconMap, LandmarkMap
from .particles import BOX_MARGIN, Box, box_distances
from .types import BoolArray, FloatArray, IntArray

MAX_ENTRIES = 32
"""At most this many tallies in one step's :class:`AgreementSummary`."""


@dataclass(frozen=True, kw_only=True)
class AgreementConfig:
    """The tunables of :class:`AgreementState` (see the module docstring)."""

    window: int = 20
    """Memory of the decaying share, in witnessed readings."""
    min_evidence: int = 10
    """Witnessed readings of a landmark or beacon before it can be called disagreeing."""
    flag_share: float = 0.6
    clear_share: float = 0.3
    min_witnesses: int = 1
    """Other landmarks of the frame that must agree for a reading to be witnessed."""
    gate_witnesses: int = 2
    """A single unexplained reading is gated out of its frame's likelihood when at least
    this many other landmarks of the frame agree (0: no gate)."""
    reset_min_landmarks: int = 2
    """Distinct landmarks that must disagree with a trusted cloud in a frame (unless a
    detected beacon does) for the frame to count toward re-seeding it."""
    beacon_inside: float = 0.05
    """A detection agrees when the cloud holds at least this weight inside the scope."""
    beacon_near_m: float = 2.0
    """A detection disagrees only when the cloud is within this distance (m) of the scope's
    edge (a registration off by a metre or two); a detection farther away is a false
    detection, counted as neither."""
    beacon_min_evidence: int = 10
    """Witnessed detections before a beacon can be called disagreeing."""
    corroborate_sigmas: float = 3.0
    """A disagreeing reading counts against its landmark only where it is corroborated:
    its apparent position (the reading placed from the belief's best pose) within this many
    of the sensor's position sigmas at its range (at least ``corroborate_min_m``) of the
    apparent position of one of the landmark's last ``corroborate_memory`` disagreeing
    readings. A landmark that is not where the map says repeats where it is; clutter, a
    reading under the id of a landmark out of view, scatters (it named right landmarks in 11
    of 40 clean runs: ones rarely seen, whose first ten witnessed readings were mostly
    clutter)."""
    corroborate_min_m: float = 0.3
    corroborate_memory: int = 8


class AgreementEntry(NamedTuple):
    """One landmark's or beacon's tally after a step (a named tuple: one is made per
    reading and step)."""

    kind: Literal["landmark", "beacon"]
    id: int | str
    """The landmark's id (int) or the beacon's (str)."""
    readings: int
    """Witnessed readings so far."""
    disagreed: int
    """Of those, how many the belief did not explain."""
    share: float
    """The decaying share of disagreeing readings, in [0, 1]."""
    disagreeing: bool


@dataclass(frozen=True, kw_only=True)
class AgreementSummary:
    """What one step learnt about the data (bounded: at most :data:`MAX_ENTRIES` each)."""

    entries: tuple[AgreementEntry, ...] = ()
    """The tallies this step changed (landmarks, then beacons)."""
    disagreeing_landmarks: tuple[int, ...] = ()
    """Every landmark id called disagreeing after this step."""
    disagreeing_beacons: tuple[str, ...] = ()
    discounted: int = 0
    """Readings of disagreeing landmarks left out this step."""
    gated: int = 0
    """Single readings gated out of this step's likelihood."""
    held_reset: bool = False
    """The cloud did not explain the frame, but too few landmarks (and no beacon)
    disagreed for it to count toward re-seeding."""


@dataclass
class _Tally:
    readings: int = 0
    disagreed: int = 0
    share: float = 0.0
    disagreeing: bool = False
    seen_at: list[tuple[float, float]] = field(default_factory=list)
    """Apparent positions of the last disagreeing readings (world frame, m)."""

    def corroborated(self, xy: tuple[float, float], radius: float, memory: int) -> bool:
        """Whether a disagreeing reading seen at ``xy`` lands within ``radius`` of an
        earlier one (remembering it, at most ``memory``)."""
        near = any(math.hypot(xy[0] - a, xy[1] - b) <= radius for a, b in self.seen_at)
        self.seen_at.append(xy)
        del self.seen_at[:-memory]
        return near

    def add(self, disagrees: bool, cfg: AgreementConfig, min_evidence: int) -> None:
        self.readings += 1
        self.disagreed += int(disagrees)
        alpha = 1.0 / min(self.readings, cfg.window)
        self.share += alpha * (float(disagrees) - self.share)
        if self.disagreeing:
            self.disagreeing = self.share > cfg.clear_share
        else:
            self.disagreeing = self.readings >= min_evidence and self.share >= cfg.flag_share


@dataclass
class AgreementState:
    """One robot's tallies of its map's landmarks and beacons (mutable; see the module
    docstring). Keyed by id, so a map edit keeps the tallies of unchanged entries."""

    config: AgreementConfig
    landmarks: dict[int, _Tally] = field(default_factory=dict)
    beacons: dict[str, _Tally] = field(default_factory=dict)
    _flagged_ids: frozenset[int] = frozenset()
    _flagged_beacons: frozenset[str] = frozenset()
    _changed: dict[tuple[Literal["landmark"], int] | tuple[Literal["beacon"], str], None] = field(
        default_factory=dict
    )
    _sub_maps: tuple[BeaconMap, BeaconMap, BoolArray] | None = None

    # ------------------------------------------------------------------ queries
    def discounted(self, ids: IntArray) -> BoolArray:
        """(K,) bool: which of the landmark ids (K,) are disagreeing (their readings are
        left out)."""
        if not self._flagged_ids:
            return np.zeros(ids.shape[0], dtype=bool)
        return np.isin(ids, np.fromiter(self._flagged_ids, dtype=np.int64))

    @property
    def any_disagreeing(self) -> bool:
        """Whether some landmark is disagreeing (its readings are left out)."""
        return bool(self._flagged_ids)

    def is_disagreeing_beacon(self, beacon_id: str) -> bool:
        return beacon_id in self._flagged_beacons

    def beacon_keep(self, beacons: BeaconMap) -> tuple[BeaconMap, BoolArray] | None:
        """The beacon map without the disagreeing beacons and the (B,) mask of the rows
        kept, or None when none is disagreeing (cached per map)."""
        if not self._flagged_beacons:
            return None
        cached = self._sub_maps
        if cached is not None and cached[0] is beacons:
            return cached[1], cached[2]
        keep = np.array([b not in self._flagged_beacons for b in beacons.ids], dtype=bool)
        rows = np.flatnonzero(keep)
        assert beacons.radio_params is not None
        sub = BeaconMap(
            tuple(beacons.ids[k] for k in rows),
            beacons.xy[rows],
            beacons.radius[rows],
            beacons.is_radio[rows],
            beacons.radio_params[rows],
        )
        self._sub_maps = (beacons, sub, keep)
        return sub, keep

    # ------------------------------------------------------------------ updates
    def observe_landmarks(
        self,
        ids: IntArray | Sequence[int],
        agrees: BoolArray | Sequence[bool],
        *,
        witnessed_by: IntArray | Sequence[int],
        placed: tuple[FloatArray, FloatArray] | None = None,
    ) -> None:
        """Count one frame's readings: ``ids`` (K,) landmark ids, ``agrees`` (K,) whether
        the belief explains each, ``witnessed_by`` (K,) how many *other* landmarks of the
        frame agree. Only readings with at least ``min_witnesses`` witnesses count; with
        ``placed``, each reading's apparent position (K, 2) (world frame, m) and how far a
        corroborating one may land (K,) (m, :func:`apparent_positions`), a disagreeing
        reading counts only where it is corroborated (``corroborate_sigmas``); without,
        always."""
        cfg = self.config
        flips = False
        for k, (lid, ok, n) in enumerate(
            zip(_ints(ids), _ints(agrees), _ints(witnessed_by), strict=True)
        ):
            if n < cfg.min_witnesses:
                continue
            tally = self.landmarks.get(lid)
            if tally is None:
                tally = self.landmarks[lid] = _Tally()
            if not ok and placed is not None:
                xy = (float(placed[0][k, 0]), float(placed[0][k, 1]))
                if not tally.corroborated(xy, float(placed[1][k]), cfg.corroborate_memory):
                    continue  # (clutter until another reading puts the landmark there too)
            was = tally.disagreeing
            tally.add(not ok, cfg, cfg.min_evidence)
            flips = flips or tally.disagreeing != was
            self._changed[("landmark", lid)] = None
        if flips:
            self._reflag_landmarks()

    def _reflag_landmarks(self) -> None:
        self._flagged_ids = frozenset(k for k, t in self.landmarks.items() if t.disagreeing)

    def _reflag_beacons(self) -> None:
        self._flagged_beacons = frozenset(k for k, t in self.beacons.items() if t.disagreeing)
        self._sub_maps = None

    def observe_beacon(self, beacon_id: str, agrees: bool) -> None:
        """Count one witnessed detection of a beacon."""
        tally = self.beacons.get(beacon_id)
        if tally is None:
            tally = self.beacons[beacon_id] = _Tally()
        was = tally.disagreeing
        tally.add(not agrees, self.config, self.config.beacon_min_evidence)
        self._changed[("beacon", beacon_id)] = None
        if tally.disagreeing != was:
            self._reflag_beacons()

    def forget(
        self,
        landmarks: LandmarkMap,
        old: LandmarkMap | None,
        beacons: BeaconMap,
        old_beacons: BeaconMap | None,
    ) -> None:
        """A map edit: drop the tallies of landmarks and beacons that moved, appeared or
        went (the operator fixed them, or the map is another one)."""
        if old is not None:
            before = {
                int(i): tuple(xy) for i, xy in zip(old.ids.tolist(), old.xy.tolist(), strict=True)
            }
            now = {
                int(i): tuple(xy)
                for i, xy in zip(landmarks.ids.tolist(), landmarks.xy.tolist(), strict=True)
            }
            for lid in list(self.landmarks):
                if before.get(lid) != now.get(lid):
                    del self.landmarks[lid]
            self._reflag_landmarks()
        if old_beacons is not None:

            def where(b: BeaconMap) -> dict[str, tuple[float, ...]]:
                return {bid: (*b.xy[k].tolist(), float(b.radius[k])) for k, bid in enumerate(b.ids)}

            before_b, now_b = where(old_beacons), where(beacons)
            for bid in list(self.beacons):
                if before_b.get(bid) != now_b.get(bid):
                    del self.beacons[bid]
            self._reflag_beacons()

    def summary(self, *, discounted: int, gated: int, held_reset: bool) -> AgreementSummary:
        """The step's :class:`AgreementSummary`; the changed tallies start over."""
        entries = []
        for changed in list(self._changed)[:MAX_ENTRIES]:
            match changed:
                case ("landmark", lid):
                    t = self.landmarks[lid]
                case ("beacon", bid):
                    t = self.beacons[bid]
            kind, key = changed
            entries.append(
                AgreementEntry(kind, key, t.readings, t.disagreed, t.share, t.disagreeing)
            )
        self._changed = {}
        return AgreementSummary(
            entries=tuple(entries),
            disagreeing_landmarks=tuple(sorted(self._flagged_ids))[:MAX_ENTRIES],
            disagreeing_beacons=tuple(sorted(self._flagged_beacons))[:MAX_ENTRIES],
            discounted=discounted,
            gated=gated,
            held_reset=held_reset,
        )


def _ints(a: IntArray | BoolArray | Sequence[int] | Sequence[bool]) -> list[int] | list[bool]:
    return a.tolist() if isinstance(a, np.ndarray) else list(a)


@dataclass(frozen=True, slots=True)
class FrameCounts:
    """One frame's readings counted by landmark (see :func:`frame_counts`)."""

    witnessed_by: list[int]
    """(K,) for each reading, how many *other* distinct landmarks of the frame agree."""
    agreeing: int
    """Distinct landmarks with a reading that agrees."""
    disagreeing: int
    """Distinct landmarks with a reading that disagrees."""


def frame_counts(ids: IntArray, agrees: BoolArray) -> FrameCounts:
    """Count a frame's readings of landmarks ``ids`` (K,) that the belief explains
    (``agrees`` (K,)) by distinct landmark. (Python sets: a frame holds a few readings,
    where NumPy's sorting ``unique`` costs ten times as much.)"""
    lids, oks = ids.tolist(), agrees.tolist()
    good = {i for i, ok in zip(lids, oks, strict=True) if ok}
    bad = {i for i, ok in zip(lids, oks, strict=True) if not ok}
    n = len(good)
    return FrameCounts([n - (i in good) for i in lids], n, len(bad))


def witnesses(ids: IntArray, agrees: BoolArray) -> IntArray:
    """(K,) for each reading, how many *other* distinct landmarks among ``ids`` (K,) have
    a reading that agrees (``agrees`` (K,))."""
    return np.array(frame_counts(ids, agrees).witnessed_by, dtype=np.int64)


def beacon_agrees(
    positions: FloatArray,
    weights: FloatArray,
    center: FloatArray,
    radius: float,
    config: AgreementConfig,
    box: Box | None = None,
) -> bool | None:
    """Whether a cloud (``positions`` (N, 2), normalized ``weights`` (N,)) agrees with a
    detection of the IR beacon at ``center`` (2,) of scope ``radius`` (m): True when it
    holds at least ``beacon_inside`` of its weight in the scope, False when it does not
    but holds that much within ``beacon_near_m`` of it, None (no evidence: a false
    detection) when it is farther. ``box``: the positions' bounding box, where the caller
    has it: a cloud wholly in the scope (the usual step at a detected beacon) then holds
    all of its weight there, the very sum of the weights that the test below takes."""
    if box is not None:
        _, far = box_distances(box, center)
        if far * (1.0 + BOX_MARGIN) + BOX_MARGIN <= radius:  # (NaN: False)
            return True if float(weights.sum()) >= config.beacon_inside else None
    d2 = ((positions - center) ** 2).sum(axis=1)
    if float(weights[d2 <= radius * radius].sum()) >= config.beacon_inside:
        return True
    near = radius + config.beacon_near_m
    return False if float(weights[d2 <= near * near].sum()) >= config.beacon_inside else None


def apparent_positions(
    pose: FloatArray, z: FloatArray, sensor: RangeBearingSensor, config: AgreementConfig
) -> tuple[FloatArray, FloatArray]:
    """Where readings ``z`` (K, 2) (range m, bearing rad) place their landmarks from
    ``pose`` (3,): (K, 2) world positions, and (K,) how far another reading of the same
    landmark may land and still corroborate it (m: ``corroborate_sigmas`` times the
    sensor's position sigma at that range, at least ``corroborate_min_m``)."""
    r = z[:, 0]
    xy = inverse_measure(pose, z)
    sigma = np.hypot(sensor.range_sigmas(r), r * sensor.sigma_bearing)
    radius = np.maximum(config.corroborate_sigmas * np.sqrt(2.0) * sigma, config.corroborate_min_m)
    return xy, radius


def judge_frame(
    state: AgreementState,
    ids: IntArray,
    agrees: BoolArray,
    *,
    held: tuple[IntArray, BoolArray, FloatArray] | None,
    trusted: bool,
    beacons: BeaconMap,
    detected: BoolArray,
    poses: FloatArray,
    log_w: FloatArray,
    z: FloatArray,
    best: FloatArray,
    sensor: RangeBearingSensor,
    box: Box | None = None,
) -> tuple[BoolArray | None, bool]:
    """Count a frame into the tallies and judge it (the module docstring's two rules).

    Args:
        ids: (K,) the landmark ids of the frame's readings; agrees: (K,) whether the
            belief explains each.
        held: The readings of disagreeing landmarks left out of the frame, ``(ids (D,),
            agrees (D,), z (D, 2))``, still compared with the belief (so a landmark fixed
            agrees again), or None.
        trusted: Whether the cloud was trusted before the frame (only then are readings
            counted).
        beacons: The map's beacons; detected: (B,) this step's raw detections.
        poses: (N, 3) the cloud before the frame's readings; log_w: (N,) its normalized
            log-weights.
        z: (K, 2) the readings, ``best`` (3,) the pose that explains the frame best and
            ``sensor``: a disagreeing reading counts only where corroborated
            (:func:`apparent_positions`, ``corroborate_sigmas``).
        box: The bounding box of ``poses``' positions, where the caller has it.

    Returns:
        ``(gate, held_reset)``: the rows (K,) to gate out of the frame's likelihood (single
        readings the frame's other landmarks contradict), or None; and whether the frame
        falls short of re-seeding a trusted cloud (fewer than ``reset_min_landmarks``
        distinct landmarks and no detected beacon disagree).
    """
    acfg = state.config
    counts = frame_counts(ids, agrees)
    if trusted:
        placed = apparent_positions(best, z, sensor, acfg) if counts.disagreeing else None
        state.observe_landmarks(ids, agrees, witnessed_by=counts.witnessed_by, placed=placed)
        if held is not None:
            n_ok = [counts.agreeing] * held[1].shape[0]
            placed = None if held[1].all() else apparent_positions(best, held[2], sensor, acfg)
            state.observe_landmarks(held[0], held[1], witnessed_by=n_ok, placed=placed)
    beacon_disagrees = False
    pinned = trusted and counts.agreeing >= 2
    # (a beacon's verdict counts when the landmarks pin the cloud, or may hold a reset)
    wanted = pinned or (trusted and counts.disagreeing < acfg.reset_min_landmarks)
    if wanted and detected.any() and len(beacons):
        wts = np.exp(log_w)
        for k in np.flatnonzero(detected & ~beacons.is_radio).tolist():
            ok = beacon_agrees(
                poses[:, :2], wts, beacons.xy[k], float(beacons.radius[k]), acfg, box=box
            )
            flagged = state.is_disagreeing_beacon(beacons.ids[k])
            beacon_disagrees = beacon_disagrees or (ok is not True and not flagged)
            if pinned and ok is not None:
                state.observe_beacon(beacons.ids[k], ok)
    held_reset = trusted and counts.disagreeing < acfg.reset_min_landmarks and not beacon_disagrees
    if acfg.gate_witnesses <= 0 or counts.disagreeing == 0:
        return None, held_reset
    gate = ~agrees & (np.array(counts.witnessed_by) >= acfg.gate_witnesses)
    return (gate if gate.any() else None), held_reset
