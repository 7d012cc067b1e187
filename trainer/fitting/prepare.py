"""Turn a Dataset into training data: configuration split, log transform, per-texel whitening.

``prepare`` streams the source over bands of texel rows and writes whitened log
values (``trainer.core.preprocess``, the one definition of the preprocessing) into
ONE float32 array (H, W, n, 3). Besides that array it holds one band of the
source (and its float64 log), so the peak stays below twice the prepared size.
numpy only.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ..core.dataset import Dataset
from ..core.errors import BTFFormatError, UsageError
from ..core.preprocess import Whitening, log_transform
from ..core.sampling import AngularSampling

# A band holds at most this fraction of the prepared array (float64 log included), at least one row.
BAND_FRACTION = 1.0 / 8.0


@dataclasses.dataclass
class Prepared:
    """Whitened log values of a dataset at a configuration subset."""

    values: np.ndarray          # (H, W, n, 3) float32, whitened log
    whitening: Whitening        # mean/std (H, W, 3)
    configs: np.ndarray         # (n,) indices into the source's configurations
    sampling: AngularSampling   # the source sampling restricted to ``configs``
    n_sanitized: int = 0        # non-finite source values replaced by 0
    source: str = ""

    @property
    def height(self) -> int:
        return int(self.values.shape[0])

    @property
    def width(self) -> int:
        return int(self.values.shape[1])

    @property
    def n_configs(self) -> int:
        return int(self.values.shape[2])

    @property
    def light_dirs(self) -> np.ndarray:
        return self.sampling.light_dirs

    @property
    def view_dirs(self) -> np.ndarray:
        return self.sampling.view_dirs


def split_configs(n_configs: int, holdout: float, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Deterministic random split of configuration indices into (train, holdout), both sorted.

    ``round(holdout * n)`` configurations are held out; ``holdout`` must lie in
    [0, 1), and a split that would leave no configuration to train on is refused.
    """
    n = int(n_configs)
    if n < 1:
        raise UsageError("split: need at least one configuration")
    holdout = float(holdout)
    if not (0.0 <= holdout < 1.0) or not np.isfinite(holdout):
        raise UsageError(f"--holdout must be a fraction in [0, 1), got {holdout}")
    n_hold = int(round(holdout * n))
    if n_hold >= n:
        raise UsageError(f"--holdout {holdout:g} holds out all {n} configurations and leaves none to train on; "
                         f"choose a smaller fraction (below {(n - 0.5) / n:.3g})")
    perm = np.random.default_rng(seed).permutation(n)
    return np.sort(perm[n_hold:]).astype(np.int64), np.sort(perm[:n_hold]).astype(np.int64)


def _band_rows(dataset: Dataset, n_configs: int) -> int:
    row_bytes = dataset.width * n_configs * 3 * 4
    total = row_bytes * dataset.height
    # a band costs float32 source + float64 log + float32 result ~ 4x its float32 size
    return max(1, int(total * BAND_FRACTION / (4 * row_bytes)))


def prepare(dataset: Dataset, configs=None, whitening: Whitening | None = None, sanitize: bool = False,
            rows: int | None = None, progress=None) -> Prepared:
    """Whitened log values of ``dataset`` at ``configs`` (default all).

    The whitening is fitted on these configurations unless ``whitening`` is
    given (e.g. the training whitening applied to held-out configurations).
    Non-finite source values raise ``BTFFormatError`` with their count, or with
    ``sanitize`` are replaced by 0 and counted in ``n_sanitized``.
    """
    cfg = dataset._configs(configs)
    if cfg.size < 1:
        raise UsageError("prepare: no configurations selected")
    H, W, n = dataset.height, dataset.width, int(cfg.size)
    if whitening is not None and (whitening.mean.shape != (H, W, 3) or whitening.std.shape != (H, W, 3)):
        raise UsageError(f"prepare: whitening of shape {whitening.mean.shape} does not match the "
                         f"{H} x {W} texel grid of {dataset.source or 'the dataset'}")
    out = np.empty((H, W, n, 3), dtype=np.float32)
    mean = np.empty((H, W, 3), dtype=np.float32)
    std = np.empty((H, W, 3), dtype=np.float32)
    rows = rows or _band_rows(dataset, n)
    bad = 0
    for y in range(0, H, rows):
        h = min(rows, H - y)
        band = dataset.block(y, 0, h, W, cfg)
        finite = np.isfinite(band)
        n_bad = int(band.size - np.count_nonzero(finite))
        if n_bad:
            bad += n_bad
            if not sanitize:
                continue  # keep counting; raise after the scan with the total
            band = np.where(finite, band, np.float32(0.0))
        if bad and not sanitize:
            continue
        if whitening is None:
            logv = log_transform(band)
            wb = Whitening.fit(logv)
            del logv
        else:
            wb = Whitening(whitening.mean[y:y + h], whitening.std[y:y + h])
        mean[y:y + h] = wb.mean
        std[y:y + h] = wb.std
        out[y:y + h] = wb.forward(band)
        if progress is not None:
            progress(y + h, H)
    if bad and not sanitize:
        raise BTFFormatError(dataset.source or None,
                             f"{bad:,} non-finite values (NaN or Inf) in the source; "
                             "pass --sanitize to replace them by 0")
    wh = whitening if whitening is not None else Whitening(mean, std)
    return Prepared(out, wh, cfg, dataset.sampling.subset(cfg) if cfg.size != dataset.n_configs
                    or not np.array_equal(cfg, np.arange(dataset.n_configs)) else dataset.sampling,
                    n_sanitized=bad, source=dataset.source)
