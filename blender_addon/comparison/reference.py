# SPDX-License-Identifier: GPL-3.0-or-later
"""The reference image: the BTF itself (its closed form, or the interpolated measurement) at each pixel's shading
point, lit by the key light and the environment through the project's one light model (``osl.lights``).

Pure numpy, no bpy: the AOV pass (:func:`render.read_aov`) gives each pixel's UV, shading normal, tangent, view
vector and world position; a light is ``(kind, params)`` as ``osl.lights.light_entries`` takes it, so a point or
spot light has its own direction, distance falloff and cone at every pixel, as in the key-light shader.
"""

from __future__ import annotations

import numpy as np

from ...osl import lights as light_model
from ...osl import world
from ...trainer.core.decoder import normalize


def tangent_frames(aov: dict[str, np.ndarray]):
    n = aov["normal"][..., :3].astype(np.float64)
    t = aov["tangent"][..., :3].astype(np.float64)
    n /= np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
    t -= n * np.sum(t * n, axis=-1, keepdims=True)
    t /= np.maximum(np.linalg.norm(t, axis=-1, keepdims=True), 1e-12)
    b = np.cross(n, t)
    return t, b, n


def to_tangent(v, t, b, n):
    return np.stack([np.sum(v * t, -1), np.sum(v * b, -1), np.sum(v * n, -1)], axis=-1)


def _btf_values(truth, dataset, interp, u, v, tx, ty, wi, wo, up) -> np.ndarray:
    """The BTF (cosine included) at the selected pixels for light ``wi`` and view ``wo`` (tangent frame)."""
    vals = np.zeros((len(u), 3))
    if truth is not None:
        vals[up] = truth.evaluate_uv(u[up], v[up], wi[up], wo[up])
        return vals
    cfg, wts = interp.weights(wi, wo)
    flat = ty * dataset.width + tx
    for j in range(cfg.shape[1]):
        vals += wts[:, j:j + 1] * dataset.values(flat, cfg[:, j])
    vals *= up[:, None]
    if not dataset.cosine_included:
        vals *= np.maximum(wi[:, 2:3], 0.0)
    return vals


def reference_image(aov, lights: list[tuple[str, dict]], truth, dataset) -> np.ndarray:
    """Radiance (H, W, 4: RGB and coverage) at each pixel from the closed-form BTF (or interpolated measurement).

    ``aov``: pass name -> (H, W, 4) accumulated AOV colour and alpha (``uv``, ``normal``, ``tangent``,
    ``incoming``, ``position``); ``lights``: ``(kind, params)`` pairs for ``osl.lights.light_entries`` (the key
    light, plus, with an environment, the suns of :func:`environment_lights`).
    """
    # Cycles accumulates AOV colour and alpha per contribution (alpha reached 9 at 1 sample on folds):
    # the per-pixel mean is colour / alpha; pixels mixing several surfaces are left out.
    alpha = aov["uv"][..., 3]
    aov = {k: v / np.maximum(alpha, 1e-12)[..., None] for k, v in aov.items()}
    t, b, n = tangent_frames(aov)
    sel = (alpha > 0.5) & (np.linalg.norm(aov["normal"][..., :3], axis=-1) > 0.99) & (
        np.linalg.norm(aov["tangent"][..., :3], axis=-1) > 0.99)
    wo = to_tangent(aov["incoming"][..., :3].astype(np.float64), t, b, n)[sel]
    tsel, bsel, nsel = t[sel], b[sel], n[sel]
    points = aov["position"][..., :3].astype(np.float64)[sel]
    uv = aov["uv"][..., :2].astype(np.float64)
    u = np.mod(uv[..., 0], 1.0)[sel]
    v = np.mod(uv[..., 1], 1.0)[sel]
    # texel (0, 0) is the top-left of the map; UV v = 1 is the top of an image in Blender
    tx = np.clip((u * dataset.width).astype(int), 0, dataset.width - 1)
    ty = np.clip(((1.0 - v) * dataset.height).astype(int), 0, dataset.height - 1)
    interp = None
    if truth is None:   # a measured source: scipy's triangulation, imported only then
        from ...trainer.core.interpolate import Interpolator  # noqa: PLC0415
        interp = Interpolator(dataset.sampling)
    total = np.zeros((int(sel.sum()), 3))
    for kind, params in lights:
        for direction, irradiance in light_model.light_entries(kind, params, points, nsel):
            wi = to_tangent(normalize(np.asarray(direction, np.float64)), tsel, bsel, nsel)
            up = (wi[:, 2] > 0) & (wo[:, 2] > 0) & np.any(irradiance > 0, axis=-1)
            if up.any():
                total += _btf_values(truth, dataset, interp, u, v, tx, ty, wi, wo, up) * irradiance
    img = np.zeros(sel.shape + (3,), dtype=np.float64)
    img[sel] = total
    return np.concatenate([img, sel[..., None].astype(np.float64)], axis=-1).astype(np.float32)


def environment_lights(strength: float, count: int) -> list[tuple[str, dict]]:
    """A constant white world of radiance ``strength`` as ``2 * count`` suns over the whole sphere
    (``osl.world.world_directions_constant``, the set the BTF materials use with fewer directions)."""
    dirs, weights = world.world_directions_constant(2 * count)
    return [("sun", {"direction": d, "color": np.full(3, strength * w)}) for d, w in zip(dirs, weights)]
