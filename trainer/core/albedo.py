"""Each texel's arithmetic directional albedo: what a uniform ambient sees of the BTF.

A uniform ambient radiance ``A`` leaves a texel towards ``wo`` as ``A * alpha(wo)``, with
``alpha(wo) = integral of f_cos(wi, wo) over the light hemisphere`` (``f_cos`` the BTF value with the
light cosine included, faded at the horizon as the exact key-light shaders fade it). The ambient term of
those shaders is one colour per texel, so the map stores the view average, cosine-weighted:

    rho(x) = (1 / pi) * integral over wo of alpha(x, wo) cos(theta_o) dwo.

A Lambertian of albedo ``a`` gives ``rho = a``. Quadrature: ``n_wi`` light directions of a Fibonacci
hemisphere (equal solid angle ``2 pi / n_wi``; the midpoint rule in ``z`` integrates the cosine exactly)
and ``n_wo`` cosine-weighted view directions (Malley's method on a golden-angle disc), so
``rho = mean over wo of (2 pi / n_wi) * sum over wi of f_cos``.

The earlier ambient took ``pi * exp(mean of the log values)``: a geometric mean, far below the
arithmetic one for a peaky BTF (on the synthetic satin (0.44, 0.047, 0.082) against a true albedo of
(0.56, 0.27, 0.29)). Computed by ``fit`` and stored in the asset (``albedo.exr``); the material builder
computes it for an asset that has none. numpy only for a neural asset; a PCA asset needs scipy, imported
when it is evaluated (``trainer.core.reconstruct``).
"""

from __future__ import annotations

import math

import numpy as np

from .decoder import fade_limits, horizon_fade
from .reconstruct import reconstruct

N_WI = 64
N_WO = 16


EVAL_BUDGET = 1 << 22   # texel x direction-pair evaluations at export: seconds in numpy for a 3 x 64 decoder


def quadrature_for(height: int, width: int) -> tuple[int, int]:
    """(n_wi, n_wo) for a texel grid: the full 64 x 16 up to 64 x 64 texels, fewer pairs beyond (at least 16 x 4)
    so that the export stays within ``EVAL_BUDGET`` evaluations."""
    pairs = int(min(N_WI * N_WO, max(64, EVAL_BUDGET // max(1, height * width))))
    n_wo = max(4, min(N_WO, int(math.sqrt(pairs / 4))))
    return max(16, pairs // n_wo), n_wo


def hemisphere_uniform(n: int) -> np.ndarray:
    """``n`` directions of equal solid angle ``2 pi / n`` over the upper hemisphere (Fibonacci)."""
    j = np.arange(n)
    z = 1.0 - (j + 0.5) / n
    r = np.sqrt(np.maximum(1.0 - z * z, 0.0))
    phi = j * math.pi * (3.0 - math.sqrt(5.0))
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def hemisphere_cosine(n: int) -> np.ndarray:
    """``n`` cosine-weighted directions over the upper hemisphere (equal-area disc points, lifted)."""
    j = np.arange(n)
    r = np.sqrt((j + 0.5) / n)
    phi = j * math.pi * (3.0 - math.sqrt(5.0)) + 0.5   # offset: not aligned with the light set
    return np.stack([r * np.cos(phi), r * np.sin(phi), np.sqrt(np.maximum(1.0 - r * r, 0.0))], axis=1)


def directional_albedo(asset, n_wi: int = N_WI, n_wo: int = N_WO, evaluate=None) -> np.ndarray:
    """(H, W, 3) float32 ``rho`` of ``asset`` (neural or PCA), finite and >= 0 (module docstring).

    ``evaluate(ty, tx, wi, wo)``: another model of the same texels to integrate instead (a synthetic BTF's
    closed-form truth); default ``trainer.core.reconstruct.reconstruct`` of the asset."""
    evaluate = evaluate or (lambda ty, tx, wi, wo: reconstruct(asset, ty, tx, wi, wo))
    if n_wi < 1 or n_wo < 1:
        raise ValueError("n_wi and n_wo must be >= 1")
    h, w = asset.height, asset.width
    ty, tx = (a.reshape(-1) for a in np.meshgrid(np.arange(h), np.arange(w), indexing="ij"))
    limits = fade_limits(asset.sampling)
    wis = hemisphere_uniform(n_wi)
    acc = np.zeros((h * w, 3), np.float64)
    for wo in hemisphere_cosine(n_wo):
        weight = horizon_fade(wis, wo[None], limits) * (wis[:, 2] if not asset.cosine_included else 1.0)
        for wi, wgt in zip(wis, weight):   # one direction pair for every texel per call
            if wgt > 0:
                acc += np.asarray(evaluate(ty, tx, wi[None], wo[None]), np.float64).reshape(-1, 3) * wgt
    rho = acc * (2.0 * math.pi / n_wi) / n_wo
    return np.nan_to_num(np.maximum(rho, 0.0), nan=0.0, posinf=0.0).reshape(h, w, 3).astype(np.float32)
