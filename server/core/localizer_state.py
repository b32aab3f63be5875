"""The particle set of a :class:`~server.core.localizer.Localizer`, its maps, and where it
is seeded: the constructor, :meth:`LocalizerState.reset`, the seed regions and the checks of
the maps and of the cloud.

:class:`LocalizerState` is the base class of the Localizer (its constructor is the
Localizer's), not used alone.
"""

from __future__ import annotations

import numpy as np

from .agreement import AgreementState
from .localizer_config import LocalizerConfig
from .localizer_io import BeaconReadings
from .maps import BeaconMap, LandmarkMap
from .particles import as_particles, uniform_headings, uniform_in_disc, uniform_in_room
from .recovery import AugmentedMcl
from .types import BoolArray, FloatArray, Room

SEED_MARGIN_M = 1.0
"""Margin (m) about the landmarks' bounding box when it stands in for the room."""


class LocalizerState:
    """The particles, maps and seeding of :class:`~server.core.localizer.Localizer`."""

    def __init__(
        self,
        config: LocalizerConfig,
        *,
        landmarks: LandmarkMap,
        beacons: BeaconMap,
        room: Room,
        rng: np.random.Generator,
    ) -> None:
        self.config = config
        self.landmarks = landmarks
        self.beacons = beacons
        self.room = room
        self.rng = rng
        self.poses: FloatArray | None = None
        self.log_w: FloatArray = np.zeros(0)
        self._mcl = AugmentedMcl(alpha_slow=config.alpha_slow, alpha_fast=config.alpha_fast)
        self._fit_ema: float | None = None
        self._cos_sin: tuple[FloatArray, FloatArray] | None = None
        """cos and sin of the current particles' headings, when known."""
        self._last_beacon: str | None = None
        """Id of the beacon detected most recently (a seed region of last resort)."""
        self._region: tuple[Room, str] | None = None
        self._beacon_ok: BoolArray = np.zeros(0, dtype=bool)
        self._surprise_streak = 0
        """Consecutive frames with readings that the cloud did not explain."""
        self._unexplained: dict[int, int] = {}
        """Map row -> consecutive frames in which its reading went unexplained."""
        self._trusted = False
        """Whether a particle of the cloud has explained a frame's readings since it was
        seeded (until then, a low fit injects at once: there is no track to keep)."""
        self._anchor: FloatArray | None = None
        """The last reported pose moved by the odometry since (the mode estimate's prior)."""
        self._respread_streak = 0
        self._floor_counts: FloatArray | None = None
        """Per landmark row, the recent readings the covariance floor counts
        (:mod:`.info_floor`); None until the first step after a seed."""
        self._floor_seed: FloatArray = np.zeros((3, 3))
        """The information (3, 3) the cloud was seeded with (its covariance, inverted)."""
        self.agreement = None if config.agreement is None else AgreementState(config.agreement)
        """The tallies of the readings' agreement with the belief (:mod:`.agreement`): they
        are about the data, so a reset keeps them; a map edit drops those of what moved."""
        self._check_maps()

    # ------------------------------------------------------------------ seeding
    def reset(self, poses: FloatArray | None = None) -> None:
        """Start over: seed with ``poses`` (N, 3), world frame (a region or an initial pose,
        drawn by the caller), or with None forget the particles, which the next
        :meth:`step` seeds from scratch (uniform over the room, or in a detected beacon's
        disc, as the strategy says). The recovery streaks, the trust and the mode
        estimate's anchor start over too.

        Headings outside (-π, π] are wrapped; poses that are unusable anyway (non-finite,
        too far) are kept as given and re-seeded by the next :meth:`step`."""
        self.poses = None if poses is None else as_particles(poses)
        if self.poses is not None and self.poses.shape[0] > 0:
            theta = self.poses[:, 2]
            out = np.abs(theta) > np.pi
            if out.any():
                theta[out] = np.mod(theta[out] + np.pi, 2.0 * np.pi) - np.pi
        n = 0 if poses is None else len(poses)
        self.log_w = np.full(n, -np.log(max(n, 1)))
        self._mcl = AugmentedMcl(
            alpha_slow=self.config.alpha_slow, alpha_fast=self.config.alpha_fast
        )
        self._fit_ema = None
        self._cos_sin = None
        self._surprise_streak = 0
        self._respread_streak = 0
        self._trusted = False
        self._anchor = None
        self._floor_counts = None
        self._unexplained = {}

    def relocalize(self, poses: FloatArray | None) -> None:
        """:meth:`reset`, under the name the service calls it by."""
        self.reset(poses)

    def _initialize(self, detections: BeaconReadings) -> str:
        poses, label = self._seed(detections, self.config.n_particles)
        self.reset(poses)
        return label

    def _seed(self, detections: BeaconReadings, n: int) -> tuple[FloatArray, str]:
        """n poses (n, 3) where the strategy starts, with where that was: uniform in the
        detected beacon's disc (``'beacon:<id>'``) with ``beacon_init``, else uniform over
        :meth:`seed_region`."""
        k = self._detected_beacon(detections, near=None) if self.config.beacon_init else -1
        if k >= 0:
            return self._in_beacon_disc(k, n), f"beacon:{self.beacons.ids[k]}"
        return self.seed_region(n)

    def _in_beacon_disc(self, k: int, n: int, headings: FloatArray | None = None) -> FloatArray:
        """n poses (n, 3) uniform in beacon k's scope, with ``headings`` (n,) or, if None,
        uniform headings (drawn after the positions)."""
        xy = uniform_in_disc(self.beacons.xy[k], float(self.beacons.radius[k]), n, self.rng)
        if headings is None:
            headings = uniform_headings(n, self.rng)
        return np.column_stack([xy, headings])

    def seed_region(self, n: int) -> tuple[FloatArray, str]:
        """n poses (n, 3) uniform over where the robot can be, with where that was: the
        map's room (``'room'``); if the room is unusable (not finite, no area, or past
        ``max_coordinate``), the landmarks' bounding box plus 1 m (``'landmarks'``); if no
        landmark is usable either, the disc of the beacon detected last
        (``'beacon:<id>'``); failing all of these, the 2 m square about the origin (the
        room of an empty map, ``'origin'``)."""
        if self._region is not None:
            box, label = self._region
            return uniform_in_room(box, n, self.rng), label
        k = -1 if self._last_beacon is None else self.beacons.index(self._last_beacon)
        if k >= 0 and self._beacon_ok[k]:
            return self._in_beacon_disc(k, n), f"beacon:{self.beacons.ids[k]}"
        return uniform_in_room((-1.0, -1.0, 1.0, 1.0), n, self.rng), "origin"

    def _check_maps(self) -> None:
        """Where the filter may seed (see :meth:`seed_region`) and which beacons' discs it
        may seed in (finite, within ``max_coordinate``); recomputed when the maps change."""
        lim = self.config.max_coordinate
        room = np.asarray(self.room, dtype=np.float64)
        if (
            room.shape == (4,)
            and bool(np.all(np.abs(room) <= lim))
            and room[0] < room[2]
            and room[1] < room[3]
        ):
            self._region = (self.room, "room")
        else:
            xy = self.landmarks.xy
            xy = xy[np.all(np.abs(xy) <= lim - SEED_MARGIN_M, axis=1)]
            if xy.shape[0]:
                lo, hi = xy.min(axis=0) - SEED_MARGIN_M, xy.max(axis=0) + SEED_MARGIN_M
                self._region = (
                    (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])),
                    "landmarks",
                )
            else:
                self._region = None
        b = self.beacons
        self._min_radius = float(b.radius.min()) if len(b) else np.inf
        """The smallest scope radius on the map (m; NaN if one is NaN)."""
        self._beacon_ok = np.asarray(
            np.all(np.abs(b.xy) <= lim, axis=1) & (b.radius > 0.0) & (b.radius <= lim)
        ).reshape(len(b))

    def unusable(self) -> str | None:
        """Why the current particle set cannot be used, or None if it can (see the module
        docstring). O(N): two reductions over the poses, one over the weights."""
        poses = self.poses
        if poses is None:
            return None  # not seeded yet: the next step seeds it
        if poses.shape[0] == 0 or self.log_w.shape[0] != poses.shape[0]:
            return "empty particle set"
        lim = self.config.max_coordinate
        if not (float(poses.max()) <= lim and float(poses.min()) >= -lim):  # NaN fails too
            return "non-finite or out-of-range particles"
        return None if np.isfinite(self.log_w.max()) else "non-finite or all-zero weights"

    def _detected_beacon(self, detections: BeaconReadings, near: FloatArray | None) -> int:
        """Row of the detected beacon to use: the one nearest ``near``, else the smallest
        (among those whose disc is usable)."""
        rows = np.flatnonzero(detections.detected & self._beacon_ok)
        if rows.size <= 1:
            return int(rows[0]) if rows.size else -1
        if near is None:
            return int(rows[np.argmin(self.beacons.radius[rows])])
        d = np.hypot(*(self.beacons.xy[rows] - near[:2]).T)
        return int(rows[np.argmin(d)])

    @property
    def initialized(self) -> bool:
        """Whether the particles exist (they are seeded on the first :meth:`step`)."""
        return self.poses is not None

    def set_maps(
        self,
        *,
        landmarks: LandmarkMap | None = None,
        beacons: BeaconMap | None = None,
        room: Room | None = None,
    ) -> None:
        """Swap the map under a running filter (a beacon registered, a map edited)."""
        if self.agreement is not None:
            self.agreement.forget(
                self.landmarks if landmarks is None else landmarks,
                None if landmarks is None else self.landmarks,
                self.beacons if beacons is None else beacons,
                None if beacons is None else self.beacons,
            )
        if landmarks is not None:
            self.landmarks = landmarks
        if beacons is not None:
            self.beacons = beacons
        if room is not None:
            self.room = room
        self._check_maps()
