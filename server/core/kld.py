"""KLD-sampling: adapt the particle count to the posterior's complexity (Fox 2003).

The number of particles that keeps the K-L divergence between the sample-based
approximation and the true posterior below ε with probability 1-δ, when the particles
occupy k histogram bins, is (Wilson-Hilferty approximation of the χ² quantile)

    n(k) = (k-1)/(2ε) · (1 - 2/(9(k-1)) + sqrt(2/(9(k-1))) z_{1-δ})³
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .resampling import systematic_resample
from .types import FloatArray, IndexArray, IntArray


@dataclass(frozen=True, kw_only=True)
class KldConfig:
    """Bin size (m, m, rad), error bound ε, the normal quantile z_{1-δ}, count limits."""

    bin_xy: float = 0.2
    bin_theta: float = float(np.deg2rad(10.0))
    epsilon: float = 0.05
    z_quantile: float = 2.326  # δ = 0.01
    n_min: int = 200


def kld_sample_count(k: IntArray | int, epsilon: float, z_quantile: float) -> FloatArray:
    """n(k) above for each bin count k (k ≤ 1 gives 1)."""
    kk = np.maximum(np.asarray(k, dtype=np.float64) - 1.0, 1e-12)
    a = 2.0 / (9.0 * kk)
    n = kk / (2.0 * epsilon) * (1.0 - a + np.sqrt(a) * z_quantile) ** 3
    return np.where(np.asarray(k) <= 1, 1.0, n)


def kld_resample(
    poses: FloatArray, w: FloatArray, n_max: int, config: KldConfig, rng: np.random.Generator
) -> IndexArray:
    """Resample with an adaptive count in [config.n_min, n_max]; returns the indices.

    Draws n_max systematic indices in random order and keeps the shortest prefix whose
    length reaches the KLD bound for the number of distinct bins that prefix occupies
    (the sequential rule of Fox 2003, evaluated for all prefixes at once).
    """
    idx = systematic_resample(w, n_max, rng)
    idx = idx[rng.permutation(n_max)]
    p = poses[idx]
    bx = np.floor(p[:, 0] / config.bin_xy).astype(np.int64)
    by = np.floor(p[:, 1] / config.bin_xy).astype(np.int64)
    bt = np.floor(p[:, 2] / config.bin_theta).astype(np.int64)
    # One int64 key per bin (21 bits per axis, offset to be non-negative: ample for rooms
    # of up to 2^20 bins a side), so that np.unique sorts a flat array.
    key = ((bx + (1 << 20)) << 42) | ((by + (1 << 20)) << 21) | (bt + (1 << 20))
    _, first = np.unique(key, return_index=True)
    is_first = np.zeros(n_max, dtype=np.int64)
    is_first[first] = 1
    k_prefix = np.cumsum(is_first)
    bound = kld_sample_count(k_prefix, config.epsilon, config.z_quantile)
    length = np.arange(1, n_max + 1)
    enough = np.flatnonzero((length >= bound) & (length >= min(config.n_min, n_max)))
    n = int(enough[0]) + 1 if enough.size else n_max
    return idx[:n]
