"""The (wi, wo) weighting of a requirements file (``trainer.core.focus`` re-exports it): the view and light
histograms, the shot's (light, view) pairs and the loss weights of a sampling's configurations. Pure numpy.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from .decoder import stereographic
from .errors import FocusError
from .focus_geometry import disc_histogram

if TYPE_CHECKING:  # pragma: no cover
    from .focus import Requirements


# -- (wi, wo) weighting -----------------------------------------------------------------------------
def view_histogram(req: Requirements, bins: int | None = None) -> np.ndarray:
    """(bins, bins) [iy, ix] share of the seen points per view-disc bin (sum 1)."""
    req._need_arrays("the view histogram")
    return disc_histogram(req.view_dirs, None, bins or req.bins)


def light_histogram(req: Requirements, bins: int | None = None) -> np.ndarray:
    """(bins, bins) [iy, ix] irradiance share per light-disc bin over every seen point and light (sum 1;
    points whose view is below the horizon do not count)."""
    req._need_arrays("the light histogram")
    n, n_l = req.light_weights.shape
    w = req.light_weights * (req.view_dirs[:, 2:3] > 0)
    return disc_histogram(req.light_dirs.reshape(-1, 3), w.reshape(-1), bins or req.bins)


def pair_samples(req: Requirements) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(wi (M, 3), wo (M, 3), weight (M,)): every (light, view) pair of the shot, the weight its light's share
    (0 below either horizon), summing to 1 (all zero when no light reaches a seen point)."""
    req._need_arrays("the (wi, wo) pairs")
    n, n_l = req.light_weights.shape
    wo = np.repeat(req.view_dirs.astype(np.float64), n_l, axis=0)
    wi = req.light_dirs.astype(np.float64).reshape(-1, 3)
    w = req.light_weights.astype(np.float64).reshape(-1) * (wo[:, 2] > 0) * (wi[:, 2] > 0)
    total = w.sum()
    return wi, wo, (w / total if total > 0 else w)


def config_weights(req: Requirements, light_dirs: np.ndarray, view_dirs: np.ndarray, floor: float = 0.1,
                   chunk: int = 256) -> np.ndarray:
    """Loss weights (n_configs,) of a sampling's configurations (tangent-space ``light_dirs``, ``view_dirs``,
    (n, 3) each), mean 1: each (wi, wo) pair of the shot goes to its nearest configuration (squared distance
    on the stereographic discs, summed over light and view), then ``floor + (1 - floor) * scene`` with both
    parts of mean 1, so every configuration keeps at least ``floor``. A shot without any lit pair (closure
    mode's unlit scene, or no light) weights by the view alone: each seen wo goes to the configurations of its
    nearest view direction, light ignored."""
    if not 0.0 <= floor <= 1.0:
        raise FocusError(req.path, f"the weight floor must be in 0..1, got {floor}")
    li = stereographic(np.asarray(light_dirs, dtype=np.float64).reshape(-1, 3))
    vo = stereographic(np.asarray(view_dirs, dtype=np.float64).reshape(-1, 3))
    n_cfg = len(li)
    if n_cfg == 0 or len(vo) != n_cfg:
        raise FocusError(req.path, f"light_dirs and view_dirs must be (n, 3) of the same n, got {len(li)}, {len(vo)}")
    wi, wo, w = pair_samples(req)
    scene = np.zeros(n_cfg)
    if w.sum() > 0:
        keys = np.concatenate([stereographic(wi), stereographic(wo)], axis=1)[w > 0]
        table = np.concatenate([li, vo], axis=1)
        w = w[w > 0]
    else:   # view only
        above = req.view_dirs[:, 2] > 0
        keys = stereographic(req.view_dirs[above].astype(np.float64))
        table = vo
        w = np.ones(len(keys))
    if len(keys):
        keys_r = np.round(keys, 4)
        uniq, inverse = np.unique(keys_r, axis=0, return_inverse=True)
        mass = np.bincount(inverse.ravel(), weights=w, minlength=len(uniq))
        for s in range(0, len(uniq), chunk):
            k = uniq[s:s + chunk]
            d = ((k[:, None, :] - table[None, :, :]) ** 2).sum(axis=2)
            best = d.min(axis=1, keepdims=True)
            ties = d <= best + 1e-12          # a view-only key hits every light of its view: spread evenly
            share = ties / ties.sum(axis=1, keepdims=True)
            scene += (share * mass[s:s + chunk, None]).sum(axis=0)
    if scene.sum() <= 0:
        return np.ones(n_cfg)
    scene = scene * (n_cfg / scene.sum())
    return floor + (1.0 - floor) * scene
