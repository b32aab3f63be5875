"""The stacks of the batched step (:mod:`server.core.batch`), and its motion update
:func:`predict_batch`.

The batched kernels run over *stacks*: robots of one particle count whose particle arrays
are stacked into one (R, 3, N) block (see :mod:`.batch_kernels`). :func:`stacks` cuts a
batch into them.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from typing import TYPE_CHECKING, TypeVar

import numpy as np

from .batch_kernels import stack_poses, stack_rows
from .motion import sample_motion_batch
from .se2 import compose
from .types import FloatArray

if TYPE_CHECKING:
    from .localizer import Localizer

_T = TypeVar("_T")


def predict_batch(localizers: Sequence[Localizer], odometry: Sequence[FloatArray]) -> list[bool]:
    """The motion update alone for R filters (:meth:`Localizer.predict
    <server.core.localizer.Localizer.predict>` is this on a batch of one).

    Args:
        localizers: R filters, each at most once.
        odometry: R increments (dx, dy, dθ), (3,) each, robot frame of the previous pose.

    Returns:
        R flags: whether each increment was applied (not before the particles exist, nor
        a non-finite increment).
    """
    applied = [
        loc.poses is not None and bool(np.isfinite(u).all())
        for loc, u in zip(localizers, odometry, strict=True)
    ]
    todo = [
        (loc, np.asarray(u, dtype=np.float64))
        for loc, u, a in zip(localizers, odometry, applied, strict=True)
        if a
    ]
    for group in stacks(todo, lambda t: (t[0].poses.shape[0],)):  # type: ignore[union-attr]
        locs = [loc for loc, _ in group]
        poses = stack_poses([loc.poses for loc in locs])  # type: ignore[misc]
        if len(locs) == 1:
            noise = locs[0].rng.standard_normal(poses.shape[1:])[None]
        else:
            noise = np.empty_like(poses)
            for r, loc in enumerate(locs):
                loc.rng.standard_normal(out=noise[r])
        sigmas = np.array(
            [[c.sigma_xy, c.sigma_xy, c.sigma_theta] for c in (loc.config.odometry for loc in locs)]
        )
        cached = [loc._cos_sin for loc in locs]
        if all(c is not None for c in cached):  # (they are exactly those of the headings)
            cos = stack_rows([c[0] for c in cached])  # type: ignore[index]
            sin = stack_rows([c[1] for c in cached])  # type: ignore[index]
        else:
            cos, sin = np.cos(poses[:, 2]), np.sin(poses[:, 2])
        moved = sample_motion_batch(
            poses, stack_rows([u for _, u in group]), sigmas, noise, cos, sin
        )
        for r, loc in enumerate(locs):
            loc.poses = moved[r].T
            loc._cos_sin = None
    anchored = [(loc, u) for loc, u in todo if loc._anchor is not None]
    if anchored:  # the mode estimate's prior moves with the odometry
        moved_anchors = compose(
            stack_rows([loc._anchor for loc, _ in anchored]),  # type: ignore[misc]
            stack_rows([u for _, u in anchored]),
        )
        for (loc, _), anchor in zip(anchored, moved_anchors, strict=True):
            loc._anchor = anchor
    return applied


STACK_PARTICLES = 4096
"""The batched kernels run over stacks of at most this many particles in all (and at least
one robot): a stack's temporaries stay in the core's cache, where a stack of every robot
of a large batch would make each kernel wait on memory (measured: the landmark likelihood
of 64 robots × 1000 particles × 7 readings in one stack, 185 µs per robot; of one robot,
88 µs; ``beaconloc bench batch`` at 16 and 64 robots is fastest with stacks of 1-4k)."""


def stacks(items: Iterable[_T], key: Callable[[_T], tuple[int, ...]]) -> list[list[_T]]:
    """``items`` grouped by ``key`` (its first entry the particle count) and cut into
    stacks of at most :data:`STACK_PARTICLES` particles: the stacks of the batched phases."""
    items = list(items)
    if len(items) <= 1:
        return [items] if items else []
    groups: dict[tuple[int, ...], list[_T]] = {}
    for item in items:
        groups.setdefault(key(item), []).append(item)
    return [
        group[i : i + size]
        for k, group in groups.items()
        for size in [max(1, STACK_PARTICLES // max(k[0], 1))]
        for i in range(0, len(group), size)
    ]
