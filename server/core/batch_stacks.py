"""The stacks of the batched step (:mod:`server.core.batch`), and its motion update
:func:`predict_batch`.

The batched kernels run over *stacks*: robots of one particle count whose particle arrays
are stacked into one (R, 3, N) block (see :mod:`.batch_kernels`). :func:`stacks` cuts a
batch into them.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from typing import TypeVar

import numpy as np

from .batch_kernels import stack_poses, stack_rows
from .filter_state import Cloud, FilterState, HasFilterState
from .motion import sample_motion_batch
from .se2 import compose
from .types import FloatArray

_T = TypeVar("_T")


def predict_batch(
    localizers: Sequence[HasFilterState], odometry: Sequence[FloatArray]
) -> list[bool]:
    """The motion update alone for R filters (:meth:`Localizer.predict
    <server.core.localizer.Localizer.predict>` is this on a batch of one).

    Args:
        localizers: R filters, each at most once.
        odometry: R increments (dx, dy, dθ), (3,) each, robot frame of the previous pose.

    Returns:
        R flags: whether each increment was applied (not before the particles exist, nor
        a non-finite increment).
    """
    return predict_states([loc.state for loc in localizers], odometry)


def predict_states(states: Sequence[FilterState], odometry: Sequence[FloatArray]) -> list[bool]:
    """:func:`predict_batch` over the filters' states."""
    applied = [
        st.cloud is not None and bool(np.isfinite(u).all())
        for st, u in zip(states, odometry, strict=True)
    ]
    todo: list[tuple[FilterState, Cloud, FloatArray]] = [
        (st, st.cloud, np.asarray(u, dtype=np.float64))
        for st, u, a in zip(states, odometry, applied, strict=True)
        if a and st.cloud is not None
    ]
    for group in stacks(todo, lambda t: (t[1].poses.shape[0],)):
        clouds = [c for _, c, _ in group]
        poses = stack_poses([c.poses for c in clouds])
        if len(group) == 1:
            noise = group[0][0].rng.standard_normal(poses.shape[1:])[None]
        else:
            noise = np.empty_like(poses)
            for r, (st, _, _) in enumerate(group):
                st.rng.standard_normal(out=noise[r])
        sigmas = np.array(
            [
                np.array([c.odometry.sigma_xy, c.odometry.sigma_xy, c.odometry.sigma_theta])
                * np.sqrt(c.odometry_inflation)
                for c in (st.config for st, _, _ in group)
            ]
        )
        cached = [c.cos_sin for c in clouds]
        if all(c is not None for c in cached):  # (they are exactly those of the headings)
            cos = stack_rows([c[0] for c in cached if c is not None])
            sin = stack_rows([c[1] for c in cached if c is not None])
        else:
            cos, sin = np.cos(poses[:, 2]), np.sin(poses[:, 2])
        moved = sample_motion_batch(
            poses, stack_rows([u for _, _, u in group]), sigmas, noise, cos, sin
        )
        for r, c in enumerate(clouds):
            c.poses = moved[r].T
            c.cos_sin = None
    anchored = [(st, anchor, u) for st, _, u in todo if (anchor := st.anchor) is not None]
    if anchored:  # the mode estimate's prior moves with the odometry
        moved_anchors = compose(
            stack_rows([anchor for _, anchor, _ in anchored]),
            stack_rows([u for _, _, u in anchored]),
        )
        for (st, _, _), anchor in zip(anchored, moved_anchors, strict=True):
            st.anchor = anchor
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
