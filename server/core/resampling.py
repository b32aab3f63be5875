"""Resamplers. Each returns indices into the particle set; the filter gathers.

All take normalized weights ``w`` of shape (N,) (sum 1) and return ``n`` indices, (n,) int.
"""

from __future__ import annotations

import numpy as np

from .types import FloatArray, IndexArray


def normalize_log_weights(log_w: FloatArray) -> FloatArray:
    """Shift log-weights so that ``logsumexp(log_w) == 0``."""
    m = float(np.max(log_w))
    if not np.isfinite(m):
        return np.full_like(log_w, -np.log(log_w.shape[0]))
    return log_w - (m + np.log(np.exp(log_w - m).sum()))


def logsumexp(values: FloatArray) -> float:
    """``log Σ exp(values)``, stable; -inf for an empty or all -inf input."""
    if values.size == 0:
        return float("-inf")
    m = float(np.max(values))
    if not np.isfinite(m):
        return m
    return m + float(np.log(np.exp(values - m).sum()))


def effective_sample_size(log_w: FloatArray) -> float:
    """ESS = 1 / Σ w² of the normalized weights, in [1, N]."""
    w = np.exp(normalize_log_weights(log_w))
    return float(1.0 / np.dot(w, w))


def systematic_resample(w: FloatArray, n: int, rng: np.random.Generator) -> IndexArray:
    """Systematic resampling: one uniform offset u, n evenly spaced pointers (u + j)/n.

    Particle i is drawn ``ceil(n C_i - u) - ceil(n C_{i-1} - u)`` times, where C is the
    cumulative weight: an O(N) count-and-repeat instead of a binary search per pointer.
    The output is sorted by particle index.
    """
    u = rng.random()
    cumulative = np.cumsum(w)
    cumulative *= n
    cumulative -= u
    upto = np.ceil(cumulative).astype(np.intp)
    np.minimum(upto, n, out=upto)  # round-off in the total weight
    upto[-1] = n
    counts = np.empty_like(upto)
    counts[0] = upto[0]
    np.subtract(upto[1:], upto[:-1], out=counts[1:])
    return np.repeat(np.arange(w.shape[0], dtype=np.intp), counts)


def stratified_resample(w: FloatArray, n: int, rng: np.random.Generator) -> IndexArray:
    """Stratified resampling: one uniform pointer in each of n equal strata."""
    positions = (rng.random(n) + np.arange(n)) / n
    cumulative = np.cumsum(w)
    cumulative[-1] = 1.0
    return np.searchsorted(cumulative, positions, side="right").astype(np.intp)


def multinomial_resample(w: FloatArray, n: int, rng: np.random.Generator) -> IndexArray:
    """Multinomial resampling: n independent draws (the textbook baseline)."""
    cumulative = np.cumsum(w)
    cumulative[-1] = 1.0
    return np.searchsorted(cumulative, rng.random(n), side="right").astype(np.intp)
