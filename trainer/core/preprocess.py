"""Reversible preprocessing of ABRDF values (the seed paper's log + per-texel whitening).

    y = (log(max(x, 0) + LOG_EPS) - mean[t, c]) / std[t, c]
    x = exp(clip(y * std + mean, LOG_MIN, LOG_MAX)) - LOG_EPS, then max(., 0)

``LOG_EPS``: measured BTFs hold zero and negative values (noise after dark
frame subtraction, truncated SVDs), and log needs a positive argument. 1e-3 is
0.3 % of a white Lambertian's 1/pi, so the transform keeps relative precision
where values are visible and flattens only what is below the noise of real
captures. Non-positive values map to log(LOG_EPS) (they reconstruct as 0).

``STD_FLOOR``: a constant texel (or a single configuration) has zero deviation;
dividing by the floor keeps y finite (y = 0 there) and the inverse exact.

The clip before ``exp`` keeps every decoder output finite: a value can never
exceed exp(LOG_MAX) - LOG_EPS (about 1e6), so NaN or Inf cannot come out.
The same constants are embedded into the generated OSL shader.
"""

from __future__ import annotations

import dataclasses

import numpy as np

LOG_EPS = 1e-3
STD_FLOOR = 1e-6
LOG_MIN = float(np.log(LOG_EPS))
LOG_MAX = float(np.log(1e6))


def log_transform(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    return np.log(np.maximum(np.nan_to_num(x, nan=0.0, posinf=1e6, neginf=0.0), 0.0) + LOG_EPS)


def inverse_log(z: np.ndarray) -> np.ndarray:
    z = np.nan_to_num(np.asarray(z, dtype=np.float64), nan=LOG_MIN, posinf=LOG_MAX, neginf=LOG_MIN)
    return np.maximum(np.exp(np.clip(z, LOG_MIN, LOG_MAX)) - LOG_EPS, 0.0)


@dataclasses.dataclass
class Whitening:
    """Per-texel, per-channel statistics of the log ABRDF: ``mean``, ``std`` of shape (H, W, 3)."""

    mean: np.ndarray
    std: np.ndarray

    @classmethod
    def fit(cls, log_abrdf: np.ndarray) -> Whitening:
        """From log values of shape (H, W, n_configs, 3) (or (T, n_configs, 3))."""
        mean = log_abrdf.mean(axis=-2)
        std = np.maximum(log_abrdf.std(axis=-2), STD_FLOOR)
        return cls(mean.astype(np.float32), std.astype(np.float32))

    def forward(self, x: np.ndarray) -> np.ndarray:
        """Linear values (..., n_configs, 3) aligned with the texel axes -> whitened log values."""
        return ((log_transform(x) - self.mean[..., None, :]) / self.std[..., None, :]).astype(np.float32)

    def inverse(self, y: np.ndarray) -> np.ndarray:
        """Whitened log values (..., n_configs, 3) -> linear values, finite and >= 0."""
        z = np.asarray(y, dtype=np.float64) * self.std[..., None, :] + self.mean[..., None, :]
        return inverse_log(z).astype(np.float32)
