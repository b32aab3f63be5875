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

from .landmark_model import RangeBearingSensor
from .modes import Mode
from .particles import as_particles, estimate_weighted
from .resampling import systematic_resample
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
    evidence_sigma_m: float = 0.1
    evidence_sigma_rad: float = float(np.deg2rad(2.0))
    """The resolution (m of range, rad of bearing) at which hypotheses are compared
    (:func:`reweigh_clusters`): two clusters that both explain the readings within it
    are equally good; the finer detail of how well their particles happen to sit on a
    sensor of millimetres is noise of the particle approximation, not evidence."""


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
    # (a set less than a cell wide along x and y and less than a bin of headings wide
    # occupies cells that all touch: one cluster; the usual tracking cloud ends here)
    if (
        float(np.ptp(x)) < cell
        and float(np.ptp(y)) < cell
        and (
            float(np.ptp(theta)) < bin_rad
            or float(np.ptp(np.mod(theta, _TWO_PI))) < bin_rad  # (across ±π)
        )
    ):
        return np.zeros(n, dtype=np.int64), 1
    it = np.floor((theta + np.pi) / bin_rad).astype(np.int64) % bins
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


def resample_with_injection(
    w: FloatArray,
    labels: IntArray,
    n: int,
    poses: FloatArray,
    new: FloatArray,
    n_target: int,
    rng: np.random.Generator,
    config: ClusterConfig,
) -> tuple[FloatArray, FloatArray, IntArray]:
    """Resample inside clusters to ``n_target`` particles, ``new`` (M, 3), M > 0, of them
    injected: the injected particles share the injected fraction M / n_target of the
    weight, as a cluster of their own (label n), the clusters the rest.

    Args:
        w: (N,) normalized weights of ``poses`` (N, 3); labels: (N,) their clusters, n of
            them (:func:`cluster_labels`).

    Returns:
        ``(poses (n_target, 3), log_w (n_target,), labels (n_target,))``.
    """
    m = new.shape[0]
    idx, log_w, kept_labels = clustered_resample(w, labels, n, n_target - m, rng, config)
    f = m / n_target
    return (
        as_particles(np.concatenate([poses[idx], new])),
        np.concatenate([log_w + np.log1p(-f), np.full(m, np.log(f / m))]),
        np.concatenate([kept_labels, np.full(m, n, dtype=np.int64)]),
    )


def resampling_due(
    w: FloatArray, labels: IntArray, n: int, *, n_target: int, ess_fraction: float,
    config: ClusterConfig,
) -> bool:  # fmt: skip
    """Whether a clustered belief (``w`` (N,) normalized weights, ``labels`` (N,) of n
    clusters) is resampled: a cluster lighter than ``prune_weight`` to drop, a count other
    than ``n_target``, or the clusters' summed ESS (:func:`within_cluster_ess`) below
    ``ess_fraction`` of N."""
    total = cluster_weights(w, labels, n)
    prunable = bool((total < config.prune_weight).any())
    return (
        prunable
        or w.shape[0] != n_target
        or within_cluster_ess(w, labels, n) < ess_fraction * w.shape[0]
    )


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
    weight = min(float(wm.sum()), 1.0)  # (a sum of normalized weights may round past 1)
    if weight <= 0.0:
        sub = poses[mask]
        est = estimate_weighted(sub, np.full(sub.shape[0], 1.0 / sub.shape[0]))
    else:
        est = estimate_weighted(poses[mask], wm / weight)
    return Mode(mean=est.mean, cov=est.cov, weight=weight)


def comparison_sensor(sensor: RangeBearingSensor, config: ClusterConfig) -> RangeBearingSensor:
    """``sensor`` blurred to the resolution at which hypotheses are compared: range sigma
    ``hypot(sigma_range, evidence_sigma_m)``, bearing sigma ``hypot(sigma_bearing,
    evidence_sigma_rad)``, the same floor."""
    return sensor.blurred(config.evidence_sigma_m, config.evidence_sigma_rad)


def reweigh_clusters(
    prior_w: FloatArray,
    post_w: FloatArray,
    labels: IntArray,
    n: int,
    score_ll: FloatArray,
) -> FloatArray:
    """The step's normalized weights (N,), each cluster's total set by how well its best
    particle explains the readings at the comparison resolution.

    Cluster c's total becomes W_c · max_{i∈c} exp(score_ll_i) (normalized over the
    clusters); inside a cluster the weights stay the particles' own (``post_w``). The
    particles' own evidence (the mean of their likelihoods) would compare the clusters'
    representations, not their hypotheses: with a sensor of millimetres, the cluster whose
    few centimetres of cloud happen to sit closer on the readings, or that is tighter,
    gains, is given more particles, gains again — two exactly symmetric modes drifted from
    0.56 : 0.44 to 0.97 : 0.03 in 50 steps (5 s), and a mode spread over 0.6 m lost 3 nats a
    step to one of 0.2 m. The best particle's fit under a blurred sensor
    (:func:`comparison_sensor`) is a profile likelihood of the hypothesis: equal for
    hypotheses that both explain the readings within the resolution, decisive for one that
    does not (a cue reading is a few centimetres from one mode's prediction and metres
    from the other's: the floor).

    Args:
        prior_w: (N,) normalized weights before this step's readings; post_w: (N,) after.
        labels: (N,) the particles' clusters, n of them.
        score_ll: (N,) each particle's log-likelihood of the step's readings under the
            comparison sensor (and the step's other terms, the beacons).
    """
    prior_total = cluster_weights(prior_w, labels, n)
    post_total = cluster_weights(post_w, labels, n)
    held = (prior_total > 0.0) & (post_total > 0.0)
    if int(held.sum()) < 2:
        return post_w
    best = np.full(n, -np.inf)
    np.maximum.at(best, labels, score_ll)
    with np.errstate(divide="ignore"):
        log_total = np.where(held, np.log(prior_total) + best, -np.inf)
    log_total -= log_total[held].max()
    total = np.exp(log_total)
    total /= total.sum()
    scale = np.zeros(n)
    scale[held] = total[held] / post_total[held]
    out = post_w * scale[labels]
    return out / out.sum()
