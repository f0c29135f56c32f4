"""Inverse-CDF sampling of one categorical draw per row: the sampler of every tabular rollout."""

from __future__ import annotations

import numpy as np


def sample_categorical(rng: np.random.Generator, cdf_rows: np.ndarray) -> np.ndarray:
    """One index per row of an (N, K) array of cumulative probabilities, from N uniforms of `rng`.

    Index i is drawn when cdf[i-1] <= u < cdf[i]: the number of entries <= u,
    clipped to K - 1 so that a last entry just below 1 cannot give K.
    Consumes exactly `rng.random(N)`.
    """
    return (rng.random(len(cdf_rows))[:, None] >= cdf_rows).sum(axis=1).clip(0, cdf_rows.shape[1] - 1)
