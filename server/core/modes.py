"""The mode-seeking estimate of a multi-modal particle cloud (the ``full`` strategy's
``mode_estimate``): the mean of the densest cluster, kept unless another is much heavier."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from .particles import PoseEstimate
from .resampling import normalize_log_weights
from .types import FloatArray

MODE_SWITCH_RATIO = 2.0
"""The mode estimate leaves the cluster it reported last only for one this many times
heavier."""
UNIMODAL_M = 0.5
"""A mode within this distance of the cloud's mean is the mean's own cluster: the mean
(the minimum-mean-square estimate) is reported."""
DIFFUSE_RATIO = 0.5
"""A cloud whose mean has at least this share of the mode's weight around it (within the
same 1.5 cells) is diffuse rather than multi-modal: the mean is reported. (Issue 12: a
cloud spread over a beacon's disc has a "densest cell" that wanders from step to step,
and the estimate jumped metres with it.) Only for clouds up to :data:`DIFFUSE_MAX_STD_M`
of spread: the mean of a cloud spread over the room (a lost filter) is the room's centre,
where its densest cell is at least sometimes right."""
DIFFUSE_MAX_STD_M = 1.5
"""The largest spread the :data:`DIFFUSE_RATIO` rule applies to: a beacon disc of radius 3 m
(the largest the generator draws) has a spread of 1.5 m."""


def mode_estimate(
    poses: FloatArray,
    log_w: FloatArray,
    *,
    full: PoseEstimate,
    cell: float = 0.5,
    anchor: FloatArray | None = None,
) -> PoseEstimate:
    """Estimate from the densest mode: the weighted mean of the particles within 1.5 cells
    of the heaviest cell of a ``cell``-metre grid, refined twice around that mean. The
    spread, covariance and ESS stay those of the whole set (they describe the belief).

    ``anchor`` (3,) is the pose reported last, moved by the odometry since: its cluster
    is kept unless the heaviest one weighs :data:`MODE_SWITCH_RATIO` times more (no
    flipping between two clusters of about equal weight). A mode within
    :data:`UNIMODAL_M` of the cloud's mean gives the mean (``full``) itself, and so does a
    diffuse cloud: one whose mean has at least :data:`DIFFUSE_RATIO` of the mode's weight
    around it.
    """
    w = np.exp(normalize_log_weights(log_w))
    ij = np.floor(poses[:, :2] / cell).astype(np.int64)
    ij -= ij.min(axis=0)
    ncols = int(ij[:, 1].max()) + 1
    flat = ij[:, 0] * ncols + ij[:, 1]
    best = int(np.argmax(np.bincount(flat, weights=w)))
    centre = (np.array([best // ncols, best % ncols]) + 0.5) * cell
    centre = centre + np.floor(poses[:, :2].min(axis=0) / cell) * cell
    mode = _refine(poses, w, centre, cell)
    if mode is None:
        return full
    if anchor is not None and np.hypot(*(mode[0][:2] - anchor[:2])) > 3.0 * cell:
        kept = _refine(poses, w, np.asarray(anchor[:2], dtype=np.float64), cell)
        if kept is not None and MODE_SWITCH_RATIO * kept[1] >= mode[1]:
            mode = kept
    if np.hypot(*(mode[0][:2] - full.mean[:2])) <= UNIMODAL_M:
        return full
    if full.position_std <= DIFFUSE_MAX_STD_M:
        near_mean = np.hypot(*(poses[:, :2] - full.mean[:2]).T) <= 1.5 * cell
        if float(w[near_mean].sum()) >= DIFFUSE_RATIO * mode[1]:
            return full  # a diffuse cloud, not several modes: its mean is in the thick of it
    return replace(full, mean=mode[0])


def _refine(
    poses: FloatArray, w: FloatArray, centre: FloatArray, cell: float
) -> tuple[FloatArray, float] | None:
    """The weighted mean pose (3,) of the particles within 1.5 cells of ``centre``,
    re-centred twice, and their total weight; None if they weigh nothing."""
    for _ in range(2):
        near = np.hypot(*(poses[:, :2] - centre).T) <= 1.5 * cell
        wn = w[near]
        total = float(wn.sum())
        if total <= 0.0:
            return None
        centre = (wn[:, None] * poses[near, :2]).sum(axis=0) / total
    heading = float(np.arctan2(wn @ np.sin(poses[near, 2]), wn @ np.cos(poses[near, 2])))
    return np.array([centre[0], centre[1], heading]), total
