"""The Dataset model: texels x configurations x RGB, lazy where the source allows.

A ``Dataset`` is an H x W texel grid, an ``AngularSampling`` of configurations
and float32 RGB values. Subclasses implement two primitives:

- ``_gather(ty, tx, configs)``: values at N (texel, configuration) pairs, (N, 3);
- ``_block(y, x, h, w, configs)``: a texel block for the given configurations,
  (h, w, len(configs), 3).

Everything else (configuration images, random samples, crops, downsampled
levels) is built on them, so a factorized source (UBO2014 DFMF) is served from
its factors and a crop reads only its texels. Nothing here imports torch or bpy.

Texel (0, 0) is the top-left texel; ``y`` is the row, ``x`` the column.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from .errors import UsageError
from .sampling import AngularSampling

FLOAT_BYTES = 4


@dataclasses.dataclass
class DatasetInfo:
    """What describes a BTF besides its values."""

    cosine_included: bool = False   # values already hold f * cos(theta_l)
    texel_size_mm: float | None = None
    source: str = ""                # human description: file, format, material
    extra: dict = dataclasses.field(default_factory=dict)


class Dataset:
    """Abstract BTF: ``height`` x ``width`` texels, ``sampling.n_configs`` configurations, RGB."""

    height: int
    width: int
    sampling: AngularSampling
    info: DatasetInfo

    def __init__(self, height: int, width: int, sampling: AngularSampling, info: DatasetInfo | None = None):
        if height < 1 or width < 1:
            raise UsageError(f"dataset: texel grid must be at least 1 x 1, got {height} x {width}")
        self.height = int(height)
        self.width = int(width)
        self.sampling = sampling
        self.info = info or DatasetInfo()

    # -- to implement -----------------------------------------------------------------------
    def _gather(self, ty: np.ndarray, tx: np.ndarray, configs: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def _block(self, y: int, x: int, h: int, w: int, configs: np.ndarray) -> np.ndarray:
        # Generic fallback through _gather; subclasses override with something faster.
        yy, xx, cc = np.meshgrid(np.arange(y, y + h), np.arange(x, x + w), configs, indexing="ij")
        return self._gather(yy.ravel(), xx.ravel(), cc.ravel()).reshape(h, w, len(configs), 3)

    # -- properties -------------------------------------------------------------------------
    @property
    def n_texels(self) -> int:
        return self.height * self.width

    @property
    def n_configs(self) -> int:
        return self.sampling.n_configs

    @property
    def shape(self) -> tuple[int, int, int, int]:
        return (self.height, self.width, self.n_configs, 3)

    @property
    def cosine_included(self) -> bool:
        return self.info.cosine_included

    @property
    def texel_size_mm(self) -> float | None:
        return self.info.texel_size_mm

    @property
    def source(self) -> str:
        return self.info.source

    @property
    def nbytes_expanded(self) -> int:
        """Bytes of the full float32 tensor (what ``to_array`` would allocate)."""
        return self.n_texels * self.n_configs * 3 * FLOAT_BYTES

    # -- access -----------------------------------------------------------------------------
    def block(self, y: int, x: int, h: int, w: int, configs=None) -> np.ndarray:
        """Texels ``[y:y+h, x:x+w]`` at ``configs`` (default all): float32 (h, w, n, 3)."""
        self._check_rect(x, y, w, h)
        cfg = self._configs(configs)
        return np.ascontiguousarray(self._block(y, x, h, w, cfg), dtype=np.float32)

    def configuration(self, index: int) -> np.ndarray:
        """The whole texel grid at one configuration: float32 (H, W, 3)."""
        return self.block(0, 0, self.height, self.width, [index])[:, :, 0, :]

    def abrdf(self, y: int, x: int) -> np.ndarray:
        """The apparent BRDF of one texel: float32 (n_configs, 3)."""
        return self.block(y, x, 1, 1)[0, 0]

    def values(self, texels, configs) -> np.ndarray:
        """Values at N pairs of flat texel index (``y * W + x``) and configuration: float32 (N, 3)."""
        t = np.asarray(texels, dtype=np.int64).reshape(-1)
        c = np.asarray(configs, dtype=np.int64).reshape(-1)
        if t.shape != c.shape:
            raise UsageError("dataset values: texel and configuration index arrays differ in length")
        if t.size and (t.min() < 0 or t.max() >= self.n_texels):
            raise UsageError(f"dataset values: texel index out of range 0..{self.n_texels - 1}")
        if c.size and (c.min() < 0 or c.max() >= self.n_configs):
            raise UsageError(f"dataset values: configuration index out of range 0..{self.n_configs - 1}")
        return np.asarray(self._gather(t // self.width, t % self.width, c), dtype=np.float32).reshape(-1, 3)

    def sample(self, n: int, rng: np.random.Generator, configs=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``n`` uniform random (texel, configuration) pairs, optionally from a configuration subset.

        Returns (flat texel indices, configuration indices, values (n, 3)).
        """
        texels = rng.integers(0, self.n_texels, size=n)
        if configs is None:
            cfg = rng.integers(0, self.n_configs, size=n)
        else:
            pool = np.asarray(configs, dtype=np.int64)
            cfg = pool[rng.integers(0, pool.size, size=n)]
        return texels, cfg, self.values(texels, cfg)

    def to_array(self) -> np.ndarray:
        """The whole tensor, float32 (H, W, n_configs, 3). Allocates ``nbytes_expanded``."""
        return self.block(0, 0, self.height, self.width)

    def iter_blocks(self, rows: int = 8):
        """Yield (y, block) over horizontal bands of ``rows`` texel rows (bounded memory)."""
        for y in range(0, self.height, rows):
            h = min(rows, self.height - y)
            yield y, self.block(y, 0, h, self.width)

    # -- views ------------------------------------------------------------------------------
    def crop(self, x: int, y: int, w: int, h: int) -> Dataset:
        """A lazy view of texels ``[y:y+h, x:x+w]``; reads only those texels."""
        self._check_rect(x, y, w, h)
        return CropView(self, x, y, w, h)

    def crop_torus(self, x: int, y: int, w: int, h: int) -> Dataset:
        """A lazy view of ``w x h`` texels from (x, y) on the torus: indices wrap past the last column / row
        (a texture repeats, so a shot may see both sides of the seam; trainer.core.focus's crops)."""
        if not (0 <= x < self.width and 0 <= y < self.height and 1 <= w <= self.width and 1 <= h <= self.height):
            raise UsageError(f"torus crop x={x},y={y},w={w},h={h} does not fit the {self.width} x {self.height} "
                             f"texture of {self.source or 'the dataset'}")
        if x + w <= self.width and y + h <= self.height:
            return self.crop(x, y, w, h)
        return TorusCropView(self, x, y, w, h)

    def downsample(self, factor: int) -> Dataset:
        """A lazy box-filtered level: each texel is the mean of ``factor`` x ``factor`` texels."""
        if factor < 1 or factor > min(self.height, self.width):
            raise UsageError(f"downsample factor {factor} must be in 1..{min(self.height, self.width)}")
        return DownsampleView(self, int(factor)) if factor > 1 else self

    def with_sampling_subset(self, configs) -> Dataset:
        """A lazy view holding only the configurations ``configs`` (in that order)."""
        return ConfigSubsetView(self, configs)

    # -- helpers ----------------------------------------------------------------------------
    def _configs(self, configs) -> np.ndarray:
        if configs is None:
            return np.arange(self.n_configs)
        cfg = np.asarray(configs, dtype=np.int64).reshape(-1)
        if cfg.size and (cfg.min() < 0 or cfg.max() >= self.n_configs):
            raise UsageError(f"configuration index out of range 0..{self.n_configs - 1}")
        return cfg

    def _check_rect(self, x: int, y: int, w: int, h: int) -> None:
        if w < 1 or h < 1 or x < 0 or y < 0 or x + w > self.width or y + h > self.height:
            raise UsageError(f"crop x={x},y={y},w={w},h={h} lies outside the {self.width} x {self.height} texture"
                             f" of {self.source or 'the dataset'}")

    def __repr__(self) -> str:
        return (f"<{type(self).__name__} {self.height}x{self.width} texels, {self.n_configs} configs "
                f"({self.sampling.name}), cosine_included={self.cosine_included}, source={self.source!r}>")


class DenseDataset(Dataset):
    """A dataset held as one array (H, W, n_configs, 3); may be a memory map."""

    def __init__(self, values: np.ndarray, sampling: AngularSampling, info: DatasetInfo | None = None):
        values = np.asarray(values)
        if values.ndim != 4 or values.shape[3] != 3 or values.shape[2] != sampling.n_configs:
            raise UsageError(f"dense dataset: values of shape {values.shape} do not match "
                             f"(H, W, {sampling.n_configs}, 3)")
        super().__init__(values.shape[0], values.shape[1], sampling, info)
        self.array = values

    def _gather(self, ty, tx, configs):
        return self.array[ty, tx, configs]

    def _block(self, y, x, h, w, configs):
        sub = self.array[y:y + h, x:x + w]
        if configs.size == self.n_configs and np.array_equal(configs, np.arange(self.n_configs)):
            return sub
        return sub[:, :, configs]


class CropView(Dataset):
    def __init__(self, base: Dataset, x: int, y: int, w: int, h: int):
        info = dataclasses.replace(base.info, source=f"{base.source} [crop {x},{y},{w},{h}]",
                                   extra=dict(base.info.extra))
        super().__init__(h, w, base.sampling, info)
        self.base, self.x0, self.y0 = base, x, y

    def _gather(self, ty, tx, configs):
        return self.base._gather(ty + self.y0, tx + self.x0, configs)

    def _block(self, y, x, h, w, configs):
        return self.base._block(y + self.y0, x + self.x0, h, w, configs)


class TorusCropView(Dataset):
    """A crop that continues across the seam (column 0 after the last, row 0 after the last)."""

    def __init__(self, base: Dataset, x: int, y: int, w: int, h: int):
        info = dataclasses.replace(base.info, source=f"{base.source} [torus crop {x},{y},{w},{h}]",
                                   extra=dict(base.info.extra))
        super().__init__(h, w, base.sampling, info)
        self.base, self.x0, self.y0 = base, x, y

    def _gather(self, ty, tx, configs):
        return self.base._gather((ty + self.y0) % self.base.height, (tx + self.x0) % self.base.width, configs)

    @staticmethod
    def _runs(start: int, length: int, n: int) -> list[tuple[int, int]]:
        """(base start, length) runs of ``start .. start + length - 1`` modulo ``n``: one, or two at the seam."""
        first = min(length, n - start)
        return [(start, first)] + ([(0, length - first)] if length > first else [])

    def _block(self, y, x, h, w, configs):
        rows = [np.concatenate([self.base._block(by, bx, bh, bw, configs)
                                for bx, bw in self._runs((self.x0 + x) % self.base.width, w, self.base.width)], axis=1)
                for by, bh in self._runs((self.y0 + y) % self.base.height, h, self.base.height)]
        return np.concatenate(rows, axis=0)


class DownsampleView(Dataset):
    def __init__(self, base: Dataset, factor: int):
        info = dataclasses.replace(base.info, source=f"{base.source} [downsample {factor}]",
                                   extra=dict(base.info.extra))
        if info.texel_size_mm is not None:
            info.texel_size_mm *= factor
        super().__init__(base.height // factor, base.width // factor, base.sampling, info)
        self.base, self.factor = base, factor

    def _gather(self, ty, tx, configs):
        f = self.factor
        acc = np.zeros((ty.size, 3), dtype=np.float64)
        for dy in range(f):
            for dx in range(f):
                acc += self.base._gather(ty * f + dy, tx * f + dx, configs)
        return (acc / (f * f)).astype(np.float32)

    def _block(self, y, x, h, w, configs):
        f = self.factor
        raw = np.asarray(self.base._block(y * f, x * f, h * f, w * f, configs), dtype=np.float64)
        return raw.reshape(h, f, w, f, len(configs), 3).mean(axis=(1, 3)).astype(np.float32)


class ConfigSubsetView(Dataset):
    def __init__(self, base: Dataset, configs):
        idx = base._configs(configs)
        super().__init__(base.height, base.width, base.sampling.subset(idx), base.info)
        self.base, self.index = base, idx

    def _gather(self, ty, tx, configs):
        return self.base._gather(ty, tx, self.index[configs])

    def _block(self, y, x, h, w, configs):
        return self.base._block(y, x, h, w, self.index[configs])
