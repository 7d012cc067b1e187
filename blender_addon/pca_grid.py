# SPDX-License-Identifier: GPL-3.0-or-later
"""The PCA node group's numpy side (no bpy): the regular grid in the stereographic disc, the bilinear
lookup and its SVM budget, the atlas layout, and :func:`grid_reference`, the numpy twin of the node group
(``blender_addon.pca_nodes``, whose docstring describes the representation)."""

from __future__ import annotations

import numpy as np

from ..trainer.core.asset import PCA_GRID_N, pca_grid_directions
from ..trainer.core.decoder import fade_limits, horizon_fade, horizon_mask, stereographic
from ..trainer.core.preprocess import Whitening

DEFAULT_GRID = PCA_GRID_N  # 9, odd: the grid holds the normal direction exactly
# Cycles' SVM stack (255 floats) bounds the group. Cycles compiles a shader's nodes in sweeps, each as soon
# as its inputs are compiled, and frees a value's slots when its last user is compiled. An atlas read's
# coordinates (a Combine XYZ: 3 slots) are ready long before the read, so the earlier group, whose reads were
# independent, held about 3 slots a read for the whole shader (measured in Blender 5.0.1: 3 T + 4 E + 25 <=
# 255 for T texture nodes and E light directions; black from k = 1 with 8 light directions, k = 8 with 2,
# k = 17 with 1). Each read's row offset now passes through the previous read's alpha (1 in every atlas
# pixel; pca_nodes.light_value), so its coordinates wait for that read, and the stack no longer grows with
# the reads: with the bilinear view, measured to render k = 16 with 8 light directions (550 texture nodes),
# k = 32 with 2, k = 20 with 1, and k = 1 with 8, 16 and 24. The builder keeps to that measured envelope:
# past it the nearest view grid point (a quarter of the reads; the light lookup stays bilinear), past that
# too it refuses the group, rather than risk a material Cycles drops ("out of SVM stack space": black).
MEASURED_TEXTURES = 550   # texture nodes of the largest group measured to render
MEASURED_ENTRIES = 24     # light directions of the group with the most measured to render


def grid_stereo(n: int) -> np.ndarray:
    return np.linspace(-1.0, 1.0, int(n))


def grid_directions(n: int) -> np.ndarray:
    """(n * n, 3) unit directions of the grid points, index ``iy * n + ix`` (x fastest)."""
    return pca_grid_directions(n)


def grid_coords(dirs: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Continuous grid index (ix, iy) in ``[0, n - 1]`` of tangent-space directions (..., 3), float64."""
    s = stereographic(dirs)
    i = np.clip((s + 1.0) * (n - 1) / 2.0, 0.0, n - 1)
    return i[..., 0], i[..., 1]


def grid_index(dirs: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Nearest grid point (ix, iy) of tangent-space directions (..., 3)."""
    ix, iy = grid_coords(dirs, n)
    return (np.clip(np.floor(ix + 0.5), 0, n - 1).astype(np.int64),
            np.clip(np.floor(iy + 0.5), 0, n - 1).astype(np.int64))


def bilinear_corners(dirs: np.ndarray, n: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """The four grid points around each direction (..., 3): [(flat index iy * n + ix, weight)], weights sum to 1.

    ``floor`` and ``floor + 1`` (clamped to ``n - 1``) of :func:`grid_coords` per axis, bilinear weights.
    """
    corners = []
    axes = []
    for c in grid_coords(dirs, n):
        i0 = np.floor(c)
        f = c - i0
        i0 = i0.astype(np.int64)
        axes.append(((i0, 1.0 - f), (np.minimum(i0 + 1, n - 1), f)))
    for iy, wy in axes[1]:
        for ix, wx in axes[0]:
            corners.append((iy * n + ix, wx * wy))
    return corners


def texture_count(k: int, n_entries: int, view_bilinear: bool = True) -> int:
    """Image texture nodes of the node group: the atlas reads (4, or 1 with the nearest view, per component
    and light direction), the ``ceil(k / 4)`` coefficient maps and the two whitening statistics."""
    return (4 if view_bilinear else 1) * (k + 1) * n_entries + (k + 3) // 4 + 2


def svm_stack_fits(k: int, n_entries: int, view_bilinear: bool) -> bool:
    """Whether the node group lies inside the measured envelope of groups that fit Cycles' SVM stack
    (:data:`MEASURED_TEXTURES` texture nodes, :data:`MEASURED_ENTRIES` light directions); ``n_entries``: the
    light directions (an area light counts its sample points, a world direction counts 1)."""
    return texture_count(k, n_entries, view_bilinear) <= MEASURED_TEXTURES and n_entries <= MEASURED_ENTRIES


def view_bilinear_fits(k: int, n_entries: int) -> bool:
    """Whether the node group affords the bilinear view lookup (:func:`svm_stack_fits`)."""
    return svm_stack_fits(k, n_entries, True)


def atlas_pixels(grid: np.ndarray, n: int) -> np.ndarray:
    """The atlas as (H, W, 4) float32 in Blender pixel order (row 0 = bottom)."""
    comps = grid.shape[0]
    t = n * n
    g = grid.reshape(comps, n, n, n, n, 3)  # (j, ly, lx, vy, vx, c)
    # row y = ly + n * vy, column x = lx + n * vx
    tile = g.transpose(0, 3, 1, 4, 2, 5).reshape(comps, t, t, 3)  # (j, vy, ly, vx, lx, c)
    out = np.ones((comps * t, t, 4), np.float32)
    out[..., :3] = tile.reshape(comps * t, t, 3)
    return out


def grid_reference(asset, grid: np.ndarray, n: int, wi: np.ndarray, wo: np.ndarray,
                   view_bilinear: bool = True) -> np.ndarray:
    """Linear RGB (H, W, 3) the node group computes (before E and the cosine), directions (3,) or (H, W, 3):
    the grid bilinear over light and view (:func:`bilinear_corners`) in whitened log space, then inverted;
    ``view_bilinear=False``: the nearest view grid point (a group past the measured envelope,
    :func:`svm_stack_fits`)."""
    H, W, k = asset.pca_coeffs.shape
    wi = np.broadcast_to(np.asarray(wi, np.float64), (H, W, 3)).reshape(-1, 3)
    wo = np.broadcast_to(np.asarray(wo, np.float64), (H, W, 3)).reshape(-1, 3)
    if view_bilinear:
        view_corners = bilinear_corners(wo, n)
    else:
        vx, vy = grid_index(wo, n)
        view_corners = [(vy * n + vx, np.ones(vx.shape))]
    comps = 0.0
    for li, wl in bilinear_corners(wi, n):  # the atlas' Linear interpolation in the node group
        for vi, wv in view_corners:  # the manual four view reads (or the nearest one)
            comps = comps + grid[:, li, vi].astype(np.float64) * (wl * wv)[None, :, None]  # (k+1, N, 3)
    c = asset.pca_coeffs.reshape(-1, k).astype(np.float64)
    y = comps[0] + np.einsum("nk,knc->nc", c, comps[1:])
    wh = Whitening(asset.whitening.mean.reshape(-1, 3), asset.whitening.std.reshape(-1, 3))
    lin = wh.inverse(y[:, None, :])[:, 0, :].astype(np.float64)
    fade = horizon_mask(wi, wo) * horizon_fade(wi, wo, fade_limits(asset.sampling))
    return (lin * fade[:, None]).reshape(H, W, 3)
