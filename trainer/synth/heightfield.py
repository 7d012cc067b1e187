"""Tileable meso-scale geometry: height fields, normals, tangents, horizon maps.

Every field here lives on an H x W texel grid and is periodic in both
directions (the grid is one tile of an infinite surface), so everything that
looks up a neighbour wraps around.

Frame convention (shared with ``trainer.core.sampling``): the tangent frame has
``x`` along increasing texel column, ``y`` along *decreasing* texel row (up in
the image, like a texture's ``v``), ``z`` out of the surface. A frame offset
``(dx, dy)`` therefore moves ``col += dx`` and ``row -= dy``.

Heights are in texel units (a height of 1 is one texel spacing), so slopes and
parallax are independent of the physical texel size.
"""

from __future__ import annotations

import numpy as np


def periodic_noise(shape: tuple[int, int], rng: np.random.Generator, scale: float | tuple[float, float],
                   beta: float = 0.0) -> np.ndarray:
    """Band-limited periodic Gaussian noise, zero mean and unit standard deviation (float64).

    White noise filtered in the Fourier domain (hence exactly periodic): a Gaussian
    low-pass with correlation length ``scale`` texels (or ``(vertical, horizontal)``,
    i.e. along the rows axis and along the columns axis, for an anisotropic field), optionally times a power law
    ``|f|^-beta`` (``beta > 0`` gives an fBm-like multi-scale field).
    """
    h, w = shape
    sy, sx = (scale, scale) if np.isscalar(scale) else scale
    white = rng.standard_normal((h, w))
    fy = np.fft.fftfreq(h)[:, None]
    fx = np.fft.rfftfreq(w)[None, :]
    f2 = fx * fx + fy * fy
    filt = np.exp(-2.0 * np.pi ** 2 * ((sx * fx) ** 2 + (sy * fy) ** 2))
    if beta > 0:
        f = np.sqrt(f2)
        filt = filt * np.where(f > 0, np.maximum(f, 1e-9) ** -beta, 0.0)
    spec = np.fft.rfft2(white) * filt
    spec[0, 0] = 0.0
    field = np.fft.irfft2(spec, s=(h, w))
    std = field.std()
    return field / std if std > 1e-12 else np.zeros((h, w))


def bilinear_periodic(field: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """Bilinear lookup in a periodic (H, W[, C]) field at continuous texel coordinates.

    Texel ``(r, c)`` has its centre at coordinate ``(r, c)``; coordinates wrap modulo
    the grid. ``rows`` and ``cols`` broadcast; the result has their broadcast shape
    (plus ``C``).
    """
    h, w = field.shape[:2]
    rows = np.asarray(rows)
    cols = np.asarray(cols)
    r0 = np.floor(rows)
    c0 = np.floor(cols)
    fr = (rows - r0).astype(field.dtype)
    fc = (cols - c0).astype(field.dtype)
    r0 = r0.astype(np.int64) % h
    c0 = c0.astype(np.int64) % w
    r1 = (r0 + 1) % h
    c1 = (c0 + 1) % w
    if field.ndim == 3:
        fr = fr[..., None]
        fc = fc[..., None]
    top = field[r0, c0] * (1 - fc) + field[r0, c1] * fc
    bottom = field[r1, c0] * (1 - fc) + field[r1, c1] * fc
    return top * (1 - fr) + bottom * fr


def height_gradient(height: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Periodic central-difference slopes (dh/dx, dh/dy) in the tangent frame (texel units)."""
    dhdx = 0.5 * (np.roll(height, -1, axis=1) - np.roll(height, 1, axis=1))
    # frame y runs along decreasing row
    dhdy = 0.5 * (np.roll(height, 1, axis=0) - np.roll(height, -1, axis=0))
    return dhdx, dhdy


def normals_from_height(height: np.ndarray) -> np.ndarray:
    """Unit normals (H, W, 3) of the height field z = height(x, y)."""
    dhdx, dhdy = height_gradient(height)
    n = np.stack([-dhdx, -dhdy, np.ones_like(height)], axis=-1)
    return n / np.linalg.norm(n, axis=-1, keepdims=True)


def project_tangents(normals: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """Unit tangents: ``directions`` (broadcast to (H, W, 3)) projected onto the planes of ``normals``.

    Where a direction is (nearly) parallel to the normal, the frame x axis is
    projected instead.
    """
    d = np.broadcast_to(np.asarray(directions, dtype=np.float64), normals.shape)
    t = d - np.sum(d * normals, axis=-1, keepdims=True) * normals
    norm = np.linalg.norm(t, axis=-1, keepdims=True)
    ex = np.array([1.0, 0.0, 0.0])
    fallback = ex - normals[..., :1] * normals
    t = np.where(norm > 1e-6, t, fallback)
    return t / np.maximum(np.linalg.norm(t, axis=-1, keepdims=True), 1e-12)


HORIZON_STEPS: tuple[float, ...] = (0.75, 1.0, 1.5, 2.0, 3.0, 4.0, 5.5, 7.5, 10.0, 13.0)


def horizon_map(height: np.ndarray, n_azimuths: int = 16,
                steps: tuple[float, ...] = HORIZON_STEPS) -> np.ndarray:
    """Sine of the horizon elevation (H, W, n_azimuths), clamped to [0, 1).

    Azimuth ``k`` is ``2 pi k / n_azimuths`` in the tangent frame. For each texel
    and azimuth the height field is marched at the distances ``steps`` (texels,
    bilinear, periodic); the horizon is the steepest elevation seen. A light (or
    view) direction ``w`` at that azimuth is above the horizon iff ``w.z > value``.
    """
    h, w = height.shape
    rows, cols = np.mgrid[0:h, 0:w].astype(np.float64)
    out = np.zeros((h, w, n_azimuths))
    for k in range(n_azimuths):
        a = 2.0 * np.pi * k / n_azimuths
        ca, sa = np.cos(a), np.sin(a)
        best = np.zeros((h, w))  # tan of elevation, clamped at 0 (the flat horizon)
        for d in steps:
            hq = bilinear_periodic(height, rows - d * sa, cols + d * ca)
            np.maximum(best, (hq - height) / d, out=best)
        out[:, :, k] = best / np.sqrt(1.0 + best * best)
    return out
