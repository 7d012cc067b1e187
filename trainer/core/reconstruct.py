"""numpy reference evaluation of an asset at arbitrary (texel, wi, wo): linear RGB.

- neural: ``trainer.core.decoder.evaluate`` on ``latents[ty, tx]`` and the
  stereographically projected directions gives whitened log RGB; the texel's
  whitening is inverted (``Whitening.inverse``: clip before exp, so finite and
  >= 0); the horizon mask zeroes below-horizon light or view.
- pca: the basis and mean are interpolated per configuration at (wi, wo)
  (``trainer.core.interpolate``, barycentric; interpolation is linear so it commutes
  with the projection), combined with the texel's coefficients, then inverted
  and masked the same way.

Directions are unit vectors in the texel's tangent frame. Used by the add-on
and the tests; numpy only for neural assets, numpy + scipy for PCA
(scipy is imported only when a PCA asset is evaluated).
"""

from __future__ import annotations

import numpy as np

from .decoder import evaluate, horizon_mask
from .errors import UsageError
from .preprocess import Whitening

CHUNK = 16384


def interpolator_for(asset):
    """The (cached) ``trainer.core.interpolate.Interpolator`` over the asset's fitted configurations.

    Imported here: interpolation needs scipy, which Blender does not ship; the
    neural path does not.
    """
    from .interpolate import Interpolator  # noqa: PLC0415
    interp = asset.__dict__.get("_interpolator")
    if interp is None or interp.sampling is not asset.sampling:
        interp = Interpolator(asset.sampling)
        asset.__dict__["_interpolator"] = interp
    return interp


def pca_at_directions(asset, wi: np.ndarray, wo: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Interpolated PCA mean (N, 3) and basis (k, N, 3) at (wi, wo), float64."""
    idx, w = interpolator_for(asset).weights(wi, wo)
    mean = np.einsum("nm,nmc->nc", w, asset.pca_mean.astype(np.float64)[idx])
    basis = np.einsum("nm,knmc->knc", w, asset.pca_basis.astype(np.float64)[:, idx])
    return mean, basis


def whitened(asset, ty: np.ndarray, tx: np.ndarray, wi: np.ndarray, wo: np.ndarray) -> np.ndarray:
    """Prediction in whitened log space (N, 3), float64 (no horizon mask)."""
    if asset.method == "neural":
        return evaluate(asset.decoder, asset.latents[ty, tx], wi, wo)
    mean, basis = pca_at_directions(asset, wi, wo)
    return mean + np.einsum("nk,knc->nc", asset.pca_coeffs[ty, tx].astype(np.float64), basis)


def reconstruct(asset, ty, tx, wi, wo) -> np.ndarray:
    """Linear RGB (N, 3) float32 of ``asset`` at texels (ty, tx) for directions wi, wo (N, 3).

    Texel indices and directions broadcast against each other; the result is
    finite, >= 0, and 0 where light or view is below the horizon.
    """
    ty = np.asarray(ty, dtype=np.int64).reshape(-1)
    tx = np.asarray(tx, dtype=np.int64).reshape(-1)
    wi = np.asarray(wi, dtype=np.float64).reshape(-1, 3)
    wo = np.asarray(wo, dtype=np.float64).reshape(-1, 3)
    n = max(ty.size, tx.size, wi.shape[0], wo.shape[0])
    try:
        ty = np.broadcast_to(ty, (n,))
        tx = np.broadcast_to(tx, (n,))
        wi = np.broadcast_to(wi, (n, 3))
        wo = np.broadcast_to(wo, (n, 3))
    except ValueError:
        raise UsageError("reconstruct: texel and direction arrays differ in length") from None
    if n and (ty.min() < 0 or ty.max() >= asset.height or tx.min() < 0 or tx.max() >= asset.width):
        raise UsageError(f"reconstruct: texel outside the {asset.width} x {asset.height} grid")
    out = np.empty((n, 3), dtype=np.float32)
    for s in range(0, n, CHUNK):
        e = min(n, s + CHUNK)
        y = whitened(asset, ty[s:e], tx[s:e], wi[s:e], wo[s:e])
        wh = Whitening(asset.whitening.mean[ty[s:e], tx[s:e]], asset.whitening.std[ty[s:e], tx[s:e]])
        lin = wh.inverse(y[:, None, :])[:, 0, :]
        out[s:e] = lin * horizon_mask(wi[s:e], wo[s:e])[:, None]
    return out
