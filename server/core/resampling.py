"""Resamplers. Each returns indices into the particle set; the filter gathers.

All take normalized weights ``w`` of shape (N,) (sum 1) and return ``n`` indices, (n,) int.
"""

from __future__ import annotations

import numpy as np

from .types import FloatArray, IndexArray


def normalize_log_weights(log_w: FloatArray) -> FloatArray:
    """Shift log-weights so that ``logsumexp(log_w) == 0``."""
    if not np.isfinite(np.max(log_w)):
        return np.full_like(log_w, -np.log(log_w.shape[0]))
    return normalize_log_weights_batch(log_w[None])[0]


def normalize_log_weights_batch(log_w: FloatArray) -> FloatArray:
    """Shift each row of log-weights (R, N) so that its logsumexp is 0; every row must
    have a finite maximum (:func:`~server.core.resampling.normalize_log_weights`)."""
    m = log_w.max(axis=1)
    return np.asarray(log_w - (m + np.log(np.exp(log_w - m[:, None]).sum(axis=1)))[:, None])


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
    return systematic_resample_batch(w[None], n, np.array([rng.random()]))[0]


def systematic_resample_batch(w: FloatArray, n: int, u: FloatArray) -> IndexArray:
    """Systematic resampling of R weight rows (R, N) (each normalized) to n particles each,
    robot r with the uniform offset ``u[r]`` (drawn from its own generator): (R, n)
    indices, each row sorted (:func:`~server.core.resampling.systematic_resample`)."""
    n_robots, n_in = w.shape
    cumulative = np.cumsum(w, axis=1)
    cumulative *= n
    cumulative -= u[:, None]
    upto = np.ceil(cumulative).astype(np.intp)
    np.minimum(upto, n, out=upto)  # round-off in the total weight
    upto[:, -1] = n
    counts = np.empty_like(upto)
    counts[:, 0] = upto[:, 0]
    np.subtract(upto[:, 1:], upto[:, :-1], out=counts[:, 1:])
    rows = np.arange(n_in, dtype=np.intp)
    if n_robots > 1:
        rows = np.tile(rows, n_robots)
    return np.repeat(rows, counts.ravel()).reshape(n_robots, n)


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
