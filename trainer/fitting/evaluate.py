"""Evaluate an asset at every sample of a dataset (streamed in texel bands).

The dataset must have the asset's texel grid; its configurations may be ones
the fit never saw (PCA interpolates, the decoder takes any direction).

Metrics (see docs/asset-format.md, "Evaluation"):
- ``rmse``: root mean square error in linear RGB over every sample and channel
  of the dataset (below-horizon predictions are 0 by definition);
- ``rmse_preprocessed``: the same in whitened log space, using the asset's
  whitening for the reference (samples with light and view above the horizon);
- ``psnr`` = 20 log10(peak / rmse), peak = the largest reference value (linear
  RGB) of the dataset; None when rmse is 0 or the peak is not positive;
- ``relative_rmse`` = rmse / rms(reference); ``mae``: mean absolute error;
- ``coefficients`` as ``trainer.core.asset.coefficient_counts`` (decoder or PCA
  basis + mean; maps = H * W * (k + 6), the 6 being the whitening statistics);
- ``input_coefficients`` = H * W * n_configs * 3 of the dataset,
  ``compression_ratio`` = input_coefficients / coefficients.total;
- ``bytes_on_disk``: the asset folder's file sizes (None for an unsaved asset).

Non-finite reference values are skipped and counted (``skipped_nonfinite``).
The neural decoder is evaluated in float32 numpy over (texel x configuration)
grids, its first layer split into a per-texel and a per-configuration part
(same function as ``trainer.core.decoder.evaluate``; agreement is tested). numpy
only (measured faster than torch for this shape on the 2-core machine).
"""

from __future__ import annotations

import math
import time

import numpy as np

from ..core.asset import bytes_on_disk, coefficient_counts
from ..core.decoder import activation, horizon_mask, stereographic
from ..core.errors import UsageError
from ..core.preprocess import Whitening
from ..core.reconstruct import pca_at_directions

BAND_ELEMENTS = 1 << 21   # hidden activations per decoder chunk (floats)
MODES = ("asset", "closure", "nodes")   # what evaluate_asset evaluates (see there)
MODE_NAMES = {"closure": "closure mode", "nodes": "closure node group"}
METRIC_KEYS = ("rmse", "rmse_preprocessed", "psnr", "relative_rmse", "mae", "n_samples", "seconds")   # per mode


def modes_of(asset) -> list[str]:
    """The modes ``asset`` renders in, in ``MODES`` order: its own; closure mode with a lobe decoder; the
    closure node group with its tables."""
    present = {"asset": True, "closure": getattr(asset, "lobe_decoder", None) is not None,
               "nodes": getattr(asset, "closure_tables", None) is not None}
    return [m for m in MODES if present[m]]


def _check_mode(mode: str) -> None:
    if mode not in MODES:
        raise ValueError(f"evaluate: mode must be one of {', '.join(MODES)}, got {mode!r}")


class _NeuralBatch:
    """Decoder over (texels x configurations) grids, the first layer split into latent and direction parts."""

    def __init__(self, dec, light_dirs: np.ndarray, view_dirs: np.ndarray):
        k = dec.latent_dim
        w0 = np.asarray(dec.weights[0], dtype=np.float64)
        feats = np.concatenate([stereographic(light_dirs), stereographic(view_dirs)], axis=1)  # (C, 4)
        self.dir_part = (feats @ w0[:, k:].T + np.asarray(dec.biases[0], np.float64)).astype(np.float32)
        self.w_lat = w0[:, :k].T.astype(np.float32)
        self.rest = [(np.asarray(w, np.float32).T.copy(), np.asarray(b, np.float32))
                     for w, b in zip(dec.weights[1:], dec.biases[1:])]
        self.act = dec.activation
        self.width = w0.shape[0]

    def __call__(self, latents: np.ndarray) -> np.ndarray:
        """latents (n, k) -> whitened log RGB (n, C, 3) float32."""
        n, C = latents.shape[0], self.dir_part.shape[0]
        out = np.empty((n, C, 3), dtype=np.float32)
        step = max(1, BAND_ELEMENTS // max(1, C * self.width))
        for s in range(0, n, step):
            e = min(n, s + step)
            out[s:e] = self._chunk(np.asarray(latents[s:e], np.float32))
        return out

    def _chunk(self, z: np.ndarray) -> np.ndarray:
        last = len(self.rest)
        n, C = z.shape[0], self.dir_part.shape[0]
        h = ((z @ self.w_lat)[:, None, :] + self.dir_part[None, :, :]).reshape(n * C, -1)
        for i in range(last + 1):
            if i > 0:
                w, b = self.rest[i - 1]
                h = h @ w
                h += b
            if i < last:
                h = activation(h, self.act).astype(np.float32, copy=False)
        return h.reshape(n, C, 3)


def view_groups(view_dirs: np.ndarray) -> list[np.ndarray]:
    """The configurations' indices grouped by view (rounded to 1e-6): a group shares one wo, so a per-view
    evaluation (lobe decoder, table lookup) runs once for it."""
    keys = np.round(np.asarray(view_dirs, np.float64), 6)
    _, inverse = np.unique(keys, axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    return [np.flatnonzero(inverse == v) for v in range(int(inverse.max()) + 1)] if inverse.size else []


class _LobeBatch:
    """Closure mode's f_cos over (texels x configurations): the lobe decoder once per (texel, view)."""

    def __init__(self, lobe_decoder, light_dirs: np.ndarray, view_dirs: np.ndarray):
        self.dec = lobe_decoder
        self.light = np.asarray(light_dirs, np.float64)
        self.view = np.asarray(view_dirs, np.float64)
        self.groups = view_groups(self.view)

    def __call__(self, latents: np.ndarray, mean: np.ndarray) -> np.ndarray:
        """latents (n, k), whitening means (n, 3) -> linear f_cos (n, C, 3) float32."""
        from ..core.lobes import evaluate_raw, lobe_params, reflectance  # noqa: PLC0415

        n, C = latents.shape[0], self.light.shape[0]
        out = np.empty((n, C, 3), dtype=np.float32)
        for cfg in self.groups:
            wo = self.view[cfg[0]]
            params = lobe_params(self.dec.layout, evaluate_raw(self.dec, latents, wo), mean)
            for c in cfg:
                out[:, c] = reflectance(params, self.light[c], wo)
        return out


class _TableBatch:
    """The closure node group's f_cos over (texels x configurations): its tables read once per (texel, view),
    its closures (``trainer.core.closure_tables.reflectance``, the numpy twin of the nodes) per light."""

    def __init__(self, tables, light_dirs: np.ndarray, view_dirs: np.ndarray, view_fade: float):
        self.tables = tables
        self.light = np.asarray(light_dirs, np.float64)
        self.view = np.asarray(view_dirs, np.float64)
        self.view_fade = float(view_fade)
        self.groups = view_groups(self.view)

    def __call__(self, texels: np.ndarray) -> np.ndarray:
        """flat texel indices (n,) -> linear f_cos (n, C, 3) float32."""
        from ..core.closure_tables import lookup, reflectance  # noqa: PLC0415

        n, C = texels.shape[0], self.light.shape[0]
        out = np.empty((n, C, 3), dtype=np.float32)
        for cfg in self.groups:
            wo = self.view[cfg[0]]
            ch = lookup(self.tables, wo, texels)
            for c in cfg:
                out[:, c] = reflectance(self.tables, self.light[c], wo, texels, channels=ch,
                                        view_fade=self.view_fade)
        return out


def _table_batch(asset, light: np.ndarray, view: np.ndarray) -> _TableBatch:
    if getattr(asset, "closure_tables", None) is None:
        raise UsageError(f"eval: {asset.path or asset.name} has no closure node group tables; make them with "
                         "`python -m trainer tables ASSET`")
    from ..core.decoder import fade_limits  # noqa: PLC0415

    # the fade the material gives the node group (blender_addon.material)
    return _TableBatch(asset.closure_tables, light, view, fade_limits(asset.sampling)[1])


def predict_texels(asset, rows, cols, light_dirs: np.ndarray, view_dirs: np.ndarray,
                   mode: str = "asset") -> np.ndarray:
    """Linear RGB (n, C, 3) float32 of ``asset`` at texels (rows, cols) (n,) for the C configurations
    (light_dirs, view_dirs) (C, 3) in ``mode`` (see ``MODES``); 0 below the horizon. The same evaluation as
    ``evaluate_asset``."""
    _check_mode(mode)
    rows = np.asarray(rows, np.int64).reshape(-1)
    cols = np.asarray(cols, np.int64).reshape(-1)
    light = np.asarray(light_dirs, np.float64).reshape(-1, 3)
    view = np.asarray(view_dirs, np.float64).reshape(-1, 3)
    mask = horizon_mask(light, view).astype(np.float32)
    wh = Whitening(asset.whitening.mean[rows, cols], asset.whitening.std[rows, cols])
    if mode == "nodes":
        pred = _table_batch(asset, light, view)(rows * asset.width + cols)
    elif mode == "closure":
        if getattr(asset, "lobe_decoder", None) is None:
            raise UsageError(f"{asset.path or asset.name} has no lobe decoder (closure mode)")
        pred = _LobeBatch(asset.lobe_decoder, light, view)(asset.latents[rows, cols],
                                                           asset.whitening.mean[rows, cols])
    elif asset.method == "pca":
        pmean, pbasis = pca_at_directions(asset, light, view)
        pred_w = pmean[None] + np.einsum("nk,kcj->ncj", asset.pca_coeffs[rows, cols].astype(np.float64), pbasis)
        pred = wh.inverse(pred_w.astype(np.float32))
    else:
        pred = wh.inverse(_NeuralBatch(asset.decoder, light, view)(asset.latents[rows, cols]))
    return (pred * mask[None, :, None]).astype(np.float32)


def evaluate_asset(asset, dataset, rows: int | None = None, progress=None, mode: str = "asset") -> dict:
    """Metrics of ``asset`` against every sample of ``dataset`` (see the module docstring).

    ``mode`` (``MODES``): ``"asset"`` the paper's decoder or PCA, ``"closure"`` closure mode (the asset's lobe
    decoder), ``"nodes"`` the closure node group (its tables and SVM closures, as GPU Cycles and EEVEE render
    it); the same keys, ``"mode"`` the one evaluated (the method for ``"asset"``).
    """
    _check_mode(mode)
    if (dataset.height, dataset.width) != (asset.height, asset.width):
        raise UsageError(f"eval: {dataset.source or 'the source'} has {dataset.width} x {dataset.height} texels, "
                         f"the asset {asset.width} x {asset.height}; evaluate on the texel grid the asset was "
                         "fitted on (same --crop)")
    t0 = time.perf_counter()
    H, W, C = dataset.height, dataset.width, dataset.n_configs
    light, view = dataset.sampling.light_dirs, dataset.sampling.view_dirs
    mask = horizon_mask(light, view).astype(np.float32)           # (C,)
    above = mask > 0
    lobes = tables = None
    if mode == "nodes":
        tables = _table_batch(asset, light, view)
        neural = None
    elif mode == "closure":
        if getattr(asset, "lobe_decoder", None) is None:
            raise UsageError(f"eval: {asset.path or asset.name} has no lobe decoder (closure mode); fit one with "
                             "`python -m trainer fit` (lobes are on by default) or evaluate the exact key-light mode")
        lobes = _LobeBatch(asset.lobe_decoder, light, view)
        neural = None
    elif asset.method == "pca":
        pmean, pbasis = pca_at_directions(asset, light, view)     # (C, 3), (k, C, 3)
        pmean, pbasis = pmean.astype(np.float32), pbasis.astype(np.float32)
        neural = None
    else:
        neural = _NeuralBatch(asset.decoder, light, view)
    if rows is None:
        rows = max(1, int((1 << 20) // max(1, W * C * 3)))
    sse = sse_pre = sae = ref_sq = 0.0
    n_lin = n_pre = skipped = 0
    peak = -math.inf
    for y in range(0, H, rows):
        h = min(rows, H - y)
        ref = dataset.block(y, 0, h, W)                            # (h, W, C, 3)
        wh = Whitening(asset.whitening.mean[y:y + h], asset.whitening.std[y:y + h])
        if tables is not None:
            pred_lin = tables(np.arange(y * W, (y + h) * W)).reshape(h, W, C, 3)
            pred_w = wh.forward(pred_lin)
        elif lobes is not None:
            pred_lin = lobes(asset.latents[y:y + h].reshape(h * W, -1),
                             asset.whitening.mean[y:y + h].reshape(h * W, 3)).reshape(h, W, C, 3)
            pred_w = wh.forward(pred_lin)
        elif asset.method == "pca":
            pred_w = pmean + np.einsum("hwk,knc->hwnc", asset.pca_coeffs[y:y + h].astype(np.float32), pbasis)
        else:
            pred_w = neural(asset.latents[y:y + h].reshape(h * W, -1)).reshape(h, W, C, 3)
        linear = tables is not None or lobes is not None   # they predict linear RGB, the others whitened
        pred = (pred_lin if linear else wh.inverse(pred_w)) * mask[None, None, :, None]
        finite = np.isfinite(ref)
        nbad = int(ref.size - np.count_nonzero(finite))
        if nbad:
            skipped += nbad
            ref = np.where(finite, ref, 0.0).astype(np.float32)
        diff = np.where(finite, pred.astype(np.float64) - ref, 0.0)
        sse += float(np.sum(diff * diff))
        sae += float(np.sum(np.abs(diff)))
        ref_sq += float(np.sum(np.where(finite, ref.astype(np.float64) ** 2, 0.0)))
        n_lin += int(ref.size - nbad)
        if ref.size - nbad:
            peak = max(peak, float(np.max(np.where(finite, ref, -np.inf))))
        if np.any(above):
            ref_w = wh.forward(ref[:, :, above])
            dw = np.where(finite[:, :, above], pred_w[:, :, above].astype(np.float64) - ref_w, 0.0)
            sse_pre += float(np.sum(dw * dw))
            n_pre += int(np.count_nonzero(finite[:, :, above]))
        if progress is not None:
            progress(y + h, H)
    rmse = math.sqrt(sse / n_lin) if n_lin else None
    psnr = None
    if rmse is not None and rmse > 0 and peak > 0:
        psnr = 20.0 * math.log10(peak / rmse)
    counts = coefficient_counts(asset)
    input_coeffs = int(H * W * C * 3)
    return {
        "asset": str(asset.path) if asset.path is not None else asset.name,
        "method": asset.method,
        "mode": asset.method if mode == "asset" else mode,
        "k": asset.k,
        "source": dataset.source,
        "texels": [int(H), int(W)],
        "n_configs": int(C),
        "n_samples": int(H * W * C),
        "rmse": rmse,
        "rmse_preprocessed": math.sqrt(sse_pre / n_pre) if n_pre else None,
        "psnr": psnr,
        "psnr_peak": peak if math.isfinite(peak) else None,
        "relative_rmse": (rmse / math.sqrt(ref_sq / n_lin)) if n_lin and ref_sq > 0 and rmse is not None else None,
        "mae": sae / n_lin if n_lin else None,
        "skipped_nonfinite": skipped,
        "coefficients": {"decoder": counts["decoder"], "maps": counts["maps"], "total": counts["total"]},
        "input_coefficients": input_coeffs,
        "compression_ratio": input_coeffs / counts["total"],
        "bytes_on_disk": bytes_on_disk(asset.path) if asset.path is not None else None,
        "seconds": time.perf_counter() - t0,
    }
