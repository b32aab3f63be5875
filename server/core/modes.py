"""The mode-seeking estimate of a multi-modal particle cloud (the ``full`` strategy's
``mode_estimate``): the mean of the densest cluster, kept unless another is much heavier."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from .particles import PoseEstimate, position_spread
from .resampling import normalize_log_weights
from .se2 import wrap_angle
from .types import FloatArray

MAX_MODES = 8
"""At most this many hypotheses are reported with a pose (the heaviest ones)."""
AMBIGUOUS_WEIGHT = 0.1
"""A belief with more than one mode of at least this weight is ``ambiguous``."""


@dataclass(frozen=True, kw_only=True)
class Mode:
    """One hypothesis of a robot's belief: a cluster of particles, summarised.

    mean: (3,) x, y (m) and the circular mean heading (rad), world frame; cov: (3, 3) of
    the cluster's particles about ``mean`` (heading residuals wrapped); weight: the
    cluster's share of the belief, in [0, 1] (the modes of one belief sum to at most 1).
    """

    mean: FloatArray
    cov: FloatArray
    weight: float

    @property
    def position_std(self) -> float:
        """Spread along the mode's major axis (m): sqrt of the largest eigenvalue of its
        2×2 position covariance."""
        return position_spread(self.cov)


def is_ambiguous(modes: Sequence[Mode]) -> bool:
    """Whether more than one mode weighs at least :data:`AMBIGUOUS_WEIGHT`."""
    return sum(1 for m in modes if m.weight >= AMBIGUOUS_WEIGHT) > 1


def covering_cov(modes: Sequence[Mode], about: FloatArray) -> FloatArray:
    """The second moment (3, 3) of the mixture of ``modes`` about the pose ``about`` (3,):
    Σ_c w_c (P_c + d_c d_cᵀ), d_c = μ_c − about (heading wrapped), with the weights
    normalized. It covers every mode: a mode far from ``about`` widens it."""
    total = sum(m.weight for m in modes)
    cov = np.zeros((3, 3))
    if total <= 0.0:
        return cov
    for m in modes:
        d = m.mean - about
        d[2] = float(wrap_angle(d[2]))
        cov += (m.weight / total) * (m.cov + np.outer(d, d))
    return 0.5 * (cov + cov.T)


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
    covariance is the whole set's second moment about that mean (:func:`about`: it
    describes the belief as seen from the reported point); the ESS is the set's.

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
    return about(full, mode[0])


def about(full: PoseEstimate, point: FloatArray) -> PoseEstimate:
    """``full`` reported at ``point`` (3,): its second moment about that point, C + d dᵀ
    with d the offset of the mean from it (heading wrapped), is the covariance (a mode
    reported with the covariance about the mean is over-confident by the offset)."""
    d = full.mean - point
    d[2] = float(wrap_angle(d[2]))
    cov = full.cov + np.outer(d, d)
    return replace(
        full,
        mean=point,
        cov=cov,
        position_std=position_spread(cov),
        heading_std=float(np.hypot(full.heading_std, d[2])),
    )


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


REPORT_MODE_MIN_STD_M = 0.3
"""A single cloud narrower than this (m of position spread) reports its mean: the
mode-seeking estimate is for spread clouds."""


def report(
    est: PoseEstimate,
    poses: FloatArray,
    log_w: FloatArray,
    *,
    mode_seeking: bool,
    anchor: FloatArray | None,
) -> PoseEstimate:
    """The pose to report of one cloud (``poses`` (N, 3), ``log_w`` (N,)) whose estimate
    is ``est``: with ``mode_seeking`` and a spread cloud the :func:`mode_estimate` about
    ``anchor`` (the pose reported last, moved by the odometry since), else ``est``. The
    caller keeps the result's mean as the next anchor."""
    if not mode_seeking or est.position_std < REPORT_MODE_MIN_STD_M:
        return est
    return mode_estimate(poses, log_w, full=est, anchor=anchor)


def report_modes(
    modes: Sequence[Mode], anchor: FloatArray | None, *, keep_within_m: float, ess: float
) -> tuple[PoseEstimate, tuple[Mode, ...]]:
    """The estimate of a belief of several ``modes`` (heaviest first): the mean of the
    mode nearest ``anchor`` (the pose reported last, moved by the odometry since; within
    ``keep_within_m``) unless another weighs :data:`MODE_SWITCH_RATIO` times more, else of
    the heaviest, with the covariance that covers every mode and the belief's ``ess``; and
    the modes with the reported one first, then the others heaviest first."""
    best = modes[0]
    if anchor is not None and len(modes) > 1:
        d = [float(np.hypot(*(m.mean[:2] - anchor[:2]))) for m in modes]
        near = int(np.argmin(d))
        if d[near] <= keep_within_m and MODE_SWITCH_RATIO * modes[near].weight >= best.weight:
            best = modes[near]
    cov = covering_cov(modes, best.mean)
    est = PoseEstimate(
        mean=best.mean,
        cov=cov,
        position_std=position_spread(cov),
        heading_std=float(np.sqrt(max(float(cov[2, 2]), 0.0))),
        ess=ess,
    )
    return est, (best, *(m for m in modes if m is not best))
