"""The hypotheses of a particle belief: clusters, their weights and their resampling.

A multi-modal belief is kept as one particle set whose log-weights are *not* made uniform
by resampling: each cluster of particles keeps its own total weight W_c (the probability
of that hypothesis), and resampling draws inside each cluster, so that a hypothesis that
still explains the readings keeps its particles however much lighter it is than another
(clustered particle filtering, Milstein, Sánchez and Williamson, AAAI 2002). The weight
update is the ordinary one over the whole set; only resampling and the report know of
clusters, and clusters are found anew from the particles' positions at every step, so
hypotheses split and merge as the particles do.

Clusters are the connected groups of occupied cells of a grid over (x, y, θ), cells that
touch in the 26-neighbourhood (the heading wraps) being connected: nav2_amcl's
``pf_cluster_stats`` groups its kd-tree's leaves the same way, for reporting only.

Budgets: cluster c (or the pool of the small ones, see :func:`clustered_resample`) is
given n_c ∝ W_c^α particles (α = 0 by default: equal shares; α = 1/2 would give a
hypothesis of weight 0.1 beside one of 0.9 a quarter of the particles, not a tenth), and
each particle of it the weight W_c / n_c.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .landmark_model import RangeBearingSensor, group_rows
from .modes import Mode
from .particles import estimate_weighted
from .resampling import systematic_resample
from .se2 import wrap_angle
from .types import FloatArray, IntArray

_TWO_PI = 2.0 * np.pi
# The 13 "forward" offsets of the 26-neighbourhood: (dx, dy, dt) > (0, 0, 0) in lexical order.
_OFFSETS = [
    (dx, dy, dt)
    for dx in (-1, 0, 1)
    for dy in (-1, 0, 1)
    for dt in (-1, 0, 1)
    if (dx, dy, dt) > (0, 0, 0)
]


@dataclass(frozen=True, kw_only=True)
class ClusterConfig:
    """How a clustered belief groups, budgets and prunes its particles."""

    cell_m: float = 0.5
    """Grid cell (m) along x and y."""
    heading_bins: int = 8
    """Cells around the heading circle (8: 45° each)."""
    budget_exponent: float = 0.0
    """α of the budgets n_c ∝ W_c^α (1 is ordinary resampling's share; 0 equal shares, the
    default: a budget that follows the weight feeds back into the particle evidence, the
    lighter cluster represented worse, weighed lower, given fewer particles)."""
    max_clusters: int = 8
    """The heaviest clusters that keep budgets of their own; the others share one pool,
    resampled as one (an ordinary particle filter over what is left)."""
    prune_weight: float = 1e-3
    """A cluster (or the pool) lighter than this share of the belief is dropped when the
    set is resampled: the evidence has separated it out."""
    report_weight: float = 0.02
    """A cluster is reported as a mode of its own from this weight on; the lighter ones
    are reported together as one (wide) mode, so the modes cover every particle."""
    min_evidence_particles: int = 20
    """A cluster of at least this many particles whose spread is under
    ``max_evidence_std_m`` is weighed by its Gaussian's evidence (:func:`reweigh_clusters`)."""
    max_evidence_std_m: float = 1.0


def cluster_labels(poses: FloatArray, config: ClusterConfig) -> tuple[IntArray, int]:
    """The cluster of each particle.

    Args:
        poses: (N, 3) particles (x, y, θ), world frame, N > 0, finite.
        config: The grid's cell size and heading bins.

    Returns:
        ``(labels (N,) int64 in [0, n), n)``: particles with equal labels are in one
        connected group of occupied grid cells.
    """
    n = poses.shape[0]
    cell, bins = config.cell_m, config.heading_bins
    x, y, theta = poses[:, 0], poses[:, 1], poses[:, 2]
    bin_rad = _TWO_PI / bins
    it = np.floor((theta + np.pi) / bin_rad).astype(np.int64) % bins
    # (a set within one cell along x and y and one heading bin is one cluster: every pair of
    # its occupied cells touches; the usual tracking cloud ends here)
    if float(np.ptp(x)) < cell and float(np.ptp(y)) < cell and _heading_span(it, bins) <= 1:
        return np.zeros(n, dtype=np.int64), 1
    ix = np.floor(x / cell).astype(np.int64)
    iy = np.floor(y / cell).astype(np.int64)
    ix -= ix.min() - 1  # (>= 1: a neighbour at -1 still has a non-negative key)
    iy -= iy.min() - 1
    ny = int(iy.max()) + 2
    key = (ix * ny + iy) * bins + it
    cells, inverse = np.unique(key, return_inverse=True)
    m = cells.shape[0]
    if m == 1:
        return np.zeros(n, dtype=np.int64), 1
    cx, rem = np.divmod(cells, ny * bins)
    cy, ct = np.divmod(rem, bins)
    a_parts, b_parts = [], []
    for dx, dy, dt in _OFFSETS:
        nkey = ((cx + dx) * ny + (cy + dy)) * bins + (ct + dt) % bins
        pos = np.minimum(np.searchsorted(cells, nkey), m - 1)
        hit = cells[pos] == nkey
        a_parts.append(np.flatnonzero(hit))
        b_parts.append(pos[hit])
    a, b = np.concatenate(a_parts), np.concatenate(b_parts)
    root = _components(m, a, b)
    _, comp = np.unique(root, return_inverse=True)
    labels = comp[inverse.reshape(-1)]
    return labels.astype(np.int64, copy=False), int(comp.max()) + 1


def _heading_span(it: IntArray, bins: int) -> int:
    """How many heading bins beyond the first the occupied ones span, on the circle (0: one
    bin); ``bins`` if they are spread around it."""
    occupied = np.zeros(bins, dtype=bool)
    occupied[it] = True
    k = int(occupied.sum())
    if k == bins:
        return bins
    # the span is the circle less its largest gap of empty bins
    empty = np.flatnonzero(~occupied)
    idx = np.concatenate([empty, empty + bins])
    runs = np.split(idx, np.flatnonzero(np.diff(idx) != 1) + 1)
    gap = min(max(r.shape[0] for r in runs), bins - 1)
    return bins - gap - 1


def _components(m: int, a: IntArray, b: IntArray) -> IntArray:
    """Connected components of the graph of m nodes and edges (a, b): each node's root,
    the smallest node of its component (hooking each root onto the smaller one, then
    compressing the paths, until no edge joins two roots)."""
    parent = np.arange(m)
    while True:
        pa, pb = parent[a], parent[b]
        lo, hi = np.minimum(pa, pb), np.maximum(pa, pb)
        join = lo != hi
        if not join.any():
            return parent
        np.minimum.at(parent, hi[join], lo[join])
        while True:
            nxt = parent[parent]
            if np.array_equal(nxt, parent):
                break
            parent = nxt


def cluster_weights(w: FloatArray, labels: IntArray, n: int) -> FloatArray:
    """Each cluster's total weight W (n,): the sum of its particles' weights ``w`` (N,)."""
    return np.bincount(labels, weights=w, minlength=n).astype(np.float64, copy=False)


def within_cluster_ess(w: FloatArray, labels: IntArray, n: int) -> float:
    """Σ_c ESS_c, the effective sample size of each cluster of its own weights
    (W_c² / Σ_{i∈c} w_i²): what ordinary resampling's ESS test means for a belief whose
    clusters keep unequal weights by design."""
    total = cluster_weights(w, labels, n)
    sq = np.bincount(labels, weights=w * w, minlength=n)
    ok = sq > 0.0
    return float((total[ok] ** 2 / sq[ok]).sum())


def groups(w: FloatArray, labels: IntArray, n: int, config: ClusterConfig) -> IntArray:
    """The resampling group of each cluster (n,): the ``max_clusters`` heaviest keep their
    own (0 .. k-1, heaviest first); the others share the pool (group k)."""
    total = cluster_weights(w, labels, n)
    order = np.argsort(-total, kind="stable")
    group = np.full(n, min(config.max_clusters, n), dtype=np.int64)
    top = order[: config.max_clusters]
    group[top] = np.arange(top.shape[0])
    return group


def clustered_resample(
    w: FloatArray,
    labels: IntArray,
    n: int,
    n_target: int,
    rng: np.random.Generator,
    config: ClusterConfig,
) -> tuple[IntArray, FloatArray, IntArray]:
    """Resample inside clusters, keeping each one's weight.

    Args:
        w: (N,) normalized weights (sum 1).
        labels: (N,) the cluster of each particle (:func:`cluster_labels`), n clusters.
        n_target: How many particles to draw.
        rng: One uniform draw per resampled group (systematic resampling).
        config: Budgets, the number of clusters of their own and the pruning weight.

    Returns:
        ``(idx (n_target,), log_w (n_target,), labels (n_target,))``: the particles drawn
        (indices into the old set), their log-weights (each group's weight, renormalized
        over the groups kept, shared equally by its particles) and their clusters.
    """
    group_of_cluster = groups(w, labels, n, config)
    g = group_of_cluster[labels]
    n_groups = int(g.max()) + 1
    weight = np.bincount(g, weights=w, minlength=n_groups)
    kept = weight >= config.prune_weight * weight.sum()
    if not kept.any():
        kept = weight == weight.max()
    share = np.where(kept, weight, 0.0) ** config.budget_exponent
    share = np.where(kept, share, 0.0)
    budget = _largest_remainder(share / share.sum(), n_target)
    total_kept = float(weight[kept].sum())
    idx_parts, logw_parts = [], []
    for k in np.flatnonzero(budget > 0):
        members = np.flatnonzero(g == k)
        inner = w[members] / weight[k]
        drawn = members[systematic_resample(inner, int(budget[k]), rng)]
        idx_parts.append(drawn)
        logw_parts.append(np.full(drawn.shape[0], np.log(weight[k] / total_kept / budget[k])))
    idx = np.concatenate(idx_parts)
    return idx, np.concatenate(logw_parts), labels[idx]


def _largest_remainder(share: FloatArray, total: int) -> IntArray:
    """Integer budgets (K,) summing to ``total`` in proportion to ``share`` (K,), sum 1; a
    group with a positive share gets at least one particle while there are enough."""
    raw = share * total
    budget = np.floor(raw).astype(np.int64)
    positive = share > 0.0
    lift = positive & (budget == 0)
    budget[lift] = 1
    left = total - int(budget.sum())
    if left > 0:
        order = np.argsort(-(raw - np.floor(raw)), kind="stable")
        budget[order[:left]] += 1
    while left < 0:  # (lifted too many: take back from the largest)
        budget[int(np.argmax(budget))] -= 1
        left += 1
    return budget


def modes_of(
    poses: FloatArray, w: FloatArray, labels: IntArray, n: int, config: ClusterConfig
) -> list[Mode]:
    """The belief's modes, heaviest first: each cluster of at least ``report_weight`` (up
    to ``max_clusters`` - 1 of them) as a mode of its own, and the rest, if they weigh at
    least ``report_weight`` together, as one mode of their particles (a wide one when they
    are spread). The modes partition the particles, so their weights sum to 1.

    Args:
        poses: (N, 3) particles, world frame; w: (N,) normalized weights; labels: (N,)
            their clusters, n of them.
    """
    total = cluster_weights(w, labels, n)
    order = np.argsort(-total, kind="stable")
    own = [int(c) for c in order[: config.max_clusters - 1] if total[c] >= config.report_weight]
    rest_mask = None if len(own) == n else ~np.isin(labels, own)
    modes = [_mode(poses, w, labels == c) for c in own]
    if rest_mask is not None and rest_mask.any():  # (pruned clusters hold no particles)
        rest = _mode(poses, w, rest_mask)
        if rest.weight >= config.report_weight or not modes:
            modes.append(rest)
    modes.sort(key=lambda m: -m.weight)
    return modes


def _mode(poses: FloatArray, w: FloatArray, mask: np.ndarray) -> Mode:
    """The mode of the particles ``mask`` selects: their weighted mean, covariance and
    total weight."""
    wm = w[mask]
    weight = float(wm.sum())
    if weight <= 0.0:
        sub = poses[mask]
        est = estimate_weighted(sub, np.full(sub.shape[0], 1.0 / sub.shape[0]))
    else:
        est = estimate_weighted(poses[mask], wm / weight)
    return Mode(mean=est.mean, cov=est.cov, weight=weight)


def gaussian_evidence(
    mean: FloatArray,
    cov: FloatArray,
    lm_xy: FloatArray,
    z: FloatArray,
    sensor: RangeBearingSensor,
    reading: IntArray | None = None,
) -> float:
    """log p(z | hypothesis) of a hypothesis N(mean, cov): each reading's innovation
    likelihood N(z - h(mean); 0, H cov Hᵀ + R) in the sensor's mixture with its uniform
    floor, summed over the readings (taken as independent given the pose).

    A cluster's evidence estimated from its particles, the mean of their likelihoods, is
    noisy when the sensor is much sharper than the particles' spacing, and biased towards
    the cluster that has more particles near the peak: a lighter hypothesis that is given
    fewer particles then explains the same readings less well, loses more weight, and is
    starved (measured: 0.56 → 0.97 in 50 steps between two exactly symmetric modes). The
    Gaussian's evidence depends on the cluster's moments, not on where its particles
    happen to lie.

    Args:
        mean: (3,) the hypothesis' pose, world frame; cov: (3, 3) its covariance.
        lm_xy: (K, 2) the landmarks read, world frame; z: (K, 2) the readings (range m,
            bearing rad, robot frame).
        sensor: The noise of the readings and the weight of the floor.
        reading: (K,) or None: rows with equal values are the candidates of one
            ambiguous reading (see :class:`~.localizer_io.LandmarkReadings`).
    """
    dx = lm_xy[:, 0] - mean[0]
    dy = lm_xy[:, 1] - mean[1]
    q = np.maximum(dx * dx + dy * dy, 1e-12)
    r = np.sqrt(q)
    # H (K, 2, 3) of h = (range, bearing) at the hypothesis' mean
    H = np.zeros((z.shape[0], 2, 3))
    H[:, 0, 0], H[:, 0, 1] = -dx / r, -dy / r
    H[:, 1, 0], H[:, 1, 1], H[:, 1, 2] = dy / q, -dx / q, -1.0
    S = H @ cov @ H.transpose(0, 2, 1) + sensor.reading_covariances(z[:, 0])
    nu = np.column_stack([z[:, 0] - r, wrap_angle(z[:, 1] - (np.arctan2(dy, dx) - mean[2]))])
    det = S[:, 0, 0] * S[:, 1, 1] - S[:, 0, 1] * S[:, 1, 0]
    inv00, inv11, inv01 = S[:, 1, 1] / det, S[:, 0, 0] / det, -S[:, 0, 1] / det
    d2 = inv00 * nu[:, 0] ** 2 + 2.0 * inv01 * nu[:, 0] * nu[:, 1] + inv11 * nu[:, 1] ** 2
    log_gauss = np.log1p(-sensor.outlier_prob) - 0.5 * d2 - np.log(_TWO_PI * np.sqrt(det))
    if sensor.outlier_prob > 0.0:
        log_floor = np.log(sensor.outlier_prob) + sensor.uniform_log_density()
        log_gauss = np.logaddexp(log_gauss, log_floor)
    if reading is None:
        return float(log_gauss.sum())
    # an ambiguous reading's likelihood is the equal-weight mixture over its rows
    order, starts, counts = group_rows(reading)
    ll = log_gauss[order]
    top = np.maximum.reduceat(ll, starts)
    sums = np.add.reduceat(np.exp(ll - np.repeat(top, counts)), starts)
    return float((top + np.log(sums / counts)).sum())


def reweigh_clusters(
    poses: FloatArray,
    prior_w: FloatArray,
    post_w: FloatArray,
    labels: IntArray,
    n: int,
    *,
    lm_xy: FloatArray,
    z: FloatArray,
    sensor: RangeBearingSensor,
    reading: IntArray | None,
    other_ll: FloatArray | None,
    config: ClusterConfig,
) -> FloatArray:
    """The step's normalized weights (N,) with each compact cluster's total set by its
    Gaussian evidence (:func:`gaussian_evidence` of the landmark readings, times the mean
    of ``other_ll``'s likelihood over its prior particles) and the rest by its particles'.

    Inside a cluster the weights stay the particles' own (``post_w``). A cluster is
    compact when it holds at least ``min_evidence_particles`` and its position spread is
    under ``max_evidence_std_m``; a diffuse cluster or the pool of fragments has no useful
    Gaussian and keeps its particle evidence.

    Args:
        poses: (N, 3) the predicted particles; prior_w: (N,) their normalized weights
            before this step's readings; post_w: (N,) after (the particle evidence).
        labels: (N,) their clusters, n of them.
        lm_xy, z: (K, 2) the landmarks read and the readings; sensor: their noise;
            reading: their grouping into ambiguous readings, or None.
        other_ll: (N,) the step's other log-likelihood terms (the beacons), or None.
    """
    prior_total = cluster_weights(prior_w, labels, n)
    post_total = cluster_weights(post_w, labels, n)
    counts = np.bincount(labels, minlength=n)
    # log of each cluster's new total: the particle evidence, replaced where compact
    log_total = np.log(np.maximum(post_total, 1e-300))
    compact = np.flatnonzero(
        (counts >= config.min_evidence_particles) & (prior_total > 0.0) & (post_total > 0.0)
    )
    if compact.shape[0] < 2:  # (one hypothesis: its total is the whole belief)
        return post_w
    replaced = []
    log_new = []
    for c in compact:
        mask = labels == c
        inner = prior_w[mask] / prior_total[c]
        est = estimate_weighted(poses[mask], inner)
        if est.position_std > config.max_evidence_std_m:
            continue
        ev = gaussian_evidence(est.mean, est.cov, lm_xy, z, sensor, reading)
        if other_ll is not None:
            o = other_ll[mask]
            top = float(o.max())
            ev += top + float(np.log(np.dot(inner, np.exp(o - top))))
        replaced.append(int(c))
        log_new.append(np.log(prior_total[c]) + ev)
    if len(replaced) < 2:
        return post_w
    # The replaced clusters share the total weight the particles gave them, split by their
    # Gaussian evidence (the others keep theirs): the hypotheses are compared with each
    # other by their moments, while the belief's fit to the readings stays the particles'.
    rep = np.asarray(replaced)
    share = np.asarray(log_new) - max(log_new)
    share = np.exp(share) / np.exp(share).sum()
    log_total[rep] = np.log(np.maximum(post_total[rep].sum() * share, 1e-300))
    scale = np.exp(log_total - np.log(np.maximum(post_total, 1e-300)))
    out = post_w * scale[labels]
    return out / out.sum()
