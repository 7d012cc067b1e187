# SPDX-License-Identifier: GPL-3.0-or-later
"""The world as fixed directions (pure numpy, no bpy): the suns through which the key-light modes (the OSL
shader, the PCA node group) and render_cmp's reference see a world.

* :func:`world_directions_constant`: a constant world colour, a Fibonacci sphere of equal solid angles.
* :func:`world_directions_image`: an equirectangular environment (:func:`equirect_directions`, Cycles'
  mapping), importance-sampled by luminance (:data:`LUMINANCE`).

Each direction ``d_j`` of solid-angle weight ``w_j`` is a sun of irradiance ``L(d_j) w_j``
(``osl.lights`` models the sun).
"""

from __future__ import annotations

import math

import numpy as np


def world_directions_constant(count: int) -> tuple[np.ndarray, np.ndarray]:
    """Fixed world directions over the whole sphere for a constant world: (directions (n, 3), solid angles (n,)).

    A Fibonacci (golden-angle) sphere of ``n = count`` rounded up to even points, ``z_j = 1 - (2 j + 1) / n``,
    each standing for solid angle ``4 pi / n``. The midpoint rule in z integrates ``max(z, 0)`` exactly, so
    as suns of irradiance ``L w_j`` they light a Lambertian facing +Z or -Z exactly (``sum_{z>0} w_j z_j =
    pi``), and any other normal within 8.2 % (n = 16; RMS 2.8 %), 3.4 % (n = 32) or 1.6 % (n = 64), worst
    case over 20,000 random normals: a sphere's side and underside see
    the world too (a set over the upper hemisphere gave 0.54-0.62 of Cycles at a side-viewed equator).
    """
    k = int(count)
    if k < 1:
        raise ValueError("world direction count must be >= 1")
    n = k + (k % 2)   # even: no point on the equator, the two halves mirror
    j = np.arange(n)
    z = 1.0 - (2.0 * j + 1.0) / n
    r = np.sqrt(np.maximum(1.0 - z * z, 0.0))
    phi = j * math.pi * (3.0 - math.sqrt(5.0))
    dirs = np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)
    return dirs, np.full(n, 4.0 * math.pi / n)


LUMINANCE = (0.2126, 0.7152, 0.0722)  # Rec. 709 / linear sRGB


def equirect_directions(height: int, width: int) -> np.ndarray:
    """(H, W, 3) world directions of the pixel centres of an equirectangular image, row 0 = bottom.

    Cycles' mapping (``direction_to_equirectangular``): ``u = (pi - atan2(y, x)) / (2 pi)``,
    ``v = 1 - acos(z) / pi``; so pixel (row r, column c) looks along theta = pi (1 - v),
    phi = pi - 2 pi u with u = (c + 1/2) / W, v = (r + 1/2) / H.
    """
    u = (np.arange(width) + 0.5) / width
    v = (np.arange(height) + 0.5) / height
    phi = math.pi - 2 * math.pi * u
    theta = math.pi * (1.0 - v)
    st, ct = np.sin(theta)[:, None], np.cos(theta)[:, None]
    return np.stack(np.broadcast_arrays(st * np.cos(phi)[None], st * np.sin(phi)[None], ct), axis=-1)


def world_directions_image(rgb: np.ndarray, count: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """K importance-sampled directions of an equirectangular environment: (dirs (m, 3), weights (m,), radiance (m, 3)).

    ``rgb``: (H, W, 3) linear radiance, row 0 = bottom (Blender pixel order). Pixels are chosen with
    probability ``P_i`` proportional to luminance x pixel solid angle (``lum_i sin(theta_i)``) by
    stratified inversion of the discrete CDF at ``(j + 1/2) / K``; a pixel chosen ``c_i`` times is one
    direction (its centre) with solid-angle weight ``c_i dOmega_i / (K P_i)`` (an unbiased estimate
    of the integral over the sphere; ``m <= K``). A black image gives no directions.
    """
    rgb = np.asarray(rgb, np.float64)
    if rgb.ndim != 3 or rgb.shape[2] < 3:
        raise ValueError(f"expected an (H, W, 3) image, got shape {rgb.shape}")
    k = int(count)
    if k < 1:
        raise ValueError("world direction count must be >= 1")
    rgb = np.nan_to_num(np.maximum(rgb[..., :3], 0.0), nan=0.0, posinf=0.0)
    h, w = rgb.shape[:2]
    theta = math.pi * (1.0 - (np.arange(h) + 0.5) / h)
    d_omega = (2 * math.pi / w) * (math.pi / h) * np.sin(theta)  # per row
    lum = rgb @ np.asarray(LUMINANCE)
    power = (lum * d_omega[:, None]).ravel()
    total = power.sum()
    if not total > 0:
        return np.zeros((0, 3)), np.zeros(0), np.zeros((0, 3))
    cdf = np.cumsum(power) / total
    picks = np.searchsorted(cdf, (np.arange(k) + 0.5) / k, side="right")
    picks = np.minimum(picks, power.size - 1)
    idx, counts = np.unique(picks, return_counts=True)
    prob = power[idx] / total
    rows = idx // w
    weights = counts * d_omega[rows] / (k * prob)
    dirs = equirect_directions(h, w).reshape(-1, 3)[idx]
    return dirs, weights, rgb.reshape(-1, 3)[idx]
