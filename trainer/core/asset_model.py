"""The asset's model: the ``Asset`` dataclass, its validation, the PCA grid atlas and coefficient counts.

Part of the asset reader/writer (``trainer.core.asset`` re-exports every public name); numpy only, but
``compute_pca_grid`` (the fit's) needs scipy, imported when it is called (``trainer.core.interpolate``).
"""

from __future__ import annotations

import dataclasses
import math
import pathlib

import numpy as np

from .closure_tables import ClosureTables
from .decoder import DecoderWeights
from .errors import AssetError
from .lobes import LobeDecoderWeights
from .preprocess import Whitening
from .sampling import AngularSampling

ASSET_VERSION = 1
SUPPORTED_VERSIONS = (1,)
FORMAT_NAME = "nbtf"
METHODS = ("neural", "pca")
MANIFEST = "manifest.json"
CHANNELS = "RGBA"


@dataclasses.dataclass
class Asset:
    name: str
    method: str                         # "neural" | "pca"
    height: int
    width: int
    sampling: AngularSampling           # the configurations the fit saw
    cosine_included: bool
    texel_size_mm: float | None
    whitening: Whitening                # mean/std (H, W, 3)
    latents: np.ndarray | None = None   # (H, W, k) float32, method == "neural"
    decoder: DecoderWeights | None = None
    pca_coeffs: np.ndarray | None = None  # (H, W, k) float32, method == "pca"
    pca_basis: np.ndarray | None = None   # (k, n_configs, 3) float32
    pca_mean: np.ndarray | None = None    # (n_configs, 3) float32
    manifest: dict = dataclasses.field(default_factory=dict)
    path: pathlib.Path | None = None
    # PCA only, optional: mean and basis on the regular direction grid (see compute_pca_grid),
    # (k + 1, n*n, n*n, 3) float32; written by write_asset, read if present.
    pca_grid: np.ndarray | None = None
    # Neural only, optional: the lobe decoder of closure mode (shares ``latents``); see trainer.core.lobes.
    lobe_decoder: LobeDecoderWeights | None = None
    # Neural with a lobe decoder, optional: the closure node group's tables (trainer.core.closure_tables),
    # computed by the fit (or `python -m trainer tables`), written and read as they are.
    closure_tables: ClosureTables | None = None
    # Optional: each texel's arithmetic directional albedo (H, W, 3) float32 (trainer.core.albedo), the ambient term
    # of the exact key-light modes; computed by the fit, written and read as it is.
    albedo: np.ndarray | None = None

    @property
    def k(self) -> int:
        maps = self.latents if self.method == "neural" else self.pca_coeffs
        return int(maps.shape[2])

    @property
    def maps(self) -> np.ndarray:
        """The per-texel coefficient maps (H, W, k): latents or PCA coefficients."""
        return self.latents if self.method == "neural" else self.pca_coeffs

    def validate(self, where=None) -> None:
        """Shapes, types and finiteness; raises AssetError."""
        where = where if where is not None else (self.path or self.name)
        if self.method not in METHODS:
            raise AssetError(where, f"unknown method {self.method!r}; expected one of {', '.join(METHODS)}")
        H, W = int(self.height), int(self.width)
        if H < 1 or W < 1:
            raise AssetError(where, f"texel grid must be at least 1 x 1, got {H} x {W}")
        for nm, a in (("stats mean", self.whitening.mean), ("stats std", self.whitening.std)):
            if np.shape(a) != (H, W, 3):
                raise AssetError(where, f"{nm} has shape {np.shape(a)}, expected ({H}, {W}, 3)")
            if not np.all(np.isfinite(a)):
                raise AssetError(where, f"{nm} holds NaN or Inf")
        if np.any(self.whitening.std <= 0):
            raise AssetError(where, "stats std has values <= 0")
        maps = self.maps
        if maps is None or np.ndim(maps) != 3 or maps.shape[:2] != (H, W) or maps.shape[2] < 1:
            raise AssetError(where, f"{self.method} maps have shape {np.shape(maps)}, expected ({H}, {W}, k)")
        if not np.all(np.isfinite(maps)):
            raise AssetError(where, f"{self.method} maps hold NaN or Inf")
        k = maps.shape[2]
        if self.method == "neural":
            if self.decoder is None:
                raise AssetError(where, "neural asset without decoder weights")
            if self.decoder.latent_dim != k:
                raise AssetError(where, f"decoder expects {self.decoder.latent_dim} latents, maps hold {k}")
            if self.lobe_decoder is not None and self.lobe_decoder.latent_dim != k:
                raise AssetError(where, f"lobe decoder expects {self.lobe_decoder.latent_dim} latents, maps hold {k}")
        else:
            C = self.sampling.n_configs
            if self.pca_basis is None or np.shape(self.pca_basis) != (k, C, 3):
                raise AssetError(where, f"PCA basis has shape {np.shape(self.pca_basis)}, expected ({k}, {C}, 3)")
            if self.pca_mean is None or np.shape(self.pca_mean) != (C, 3):
                raise AssetError(where, f"PCA mean has shape {np.shape(self.pca_mean)}, expected ({C}, 3)")
            if not (np.all(np.isfinite(self.pca_basis)) and np.all(np.isfinite(self.pca_mean))):
                raise AssetError(where, "PCA basis or mean holds NaN or Inf")
        if self.lobe_decoder is not None and self.method != "neural":
            raise AssetError(where, "a lobe decoder belongs to a neural asset only (it reads the latent maps)")
        if self.closure_tables is not None:
            _check_closure_tables(self.closure_tables, self.lobe_decoder, H, W, where)
        if self.albedo is not None:
            if np.shape(self.albedo) != (H, W, 3):
                raise AssetError(where, f"albedo map has shape {np.shape(self.albedo)}, expected ({H}, {W}, 3)")
            if not np.all(np.isfinite(self.albedo)) or np.any(np.asarray(self.albedo) < 0):
                raise AssetError(where, "albedo map holds NaN, Inf or negative values")
        if self.pca_grid is not None:
            if self.method != "pca":
                raise AssetError(where, "a PCA grid atlas belongs to a PCA asset only")
            _check_pca_grid(self.pca_grid, k, where)



def _check_closure_tables(tables: ClosureTables, lobe: LobeDecoderWeights | None, H: int, W: int, where) -> None:
    if lobe is None:
        raise AssetError(where, "closure tables belong to an asset with a lobe decoder")
    if (tables.layout.ramps, tables.layout.specular) != (lobe.layout.ramps, lobe.layout.specular):
        raise AssetError(where, f"closure tables are laid out for {tables.layout}, the lobe decoder has {lobe.layout}")
    if tables.mean.shape[:2] != (H, W):
        raise AssetError(where, f"closure tables cover {tables.mean.shape[:2]} texels, the maps ({H}, {W})")



# -- the PCA grid atlas (what the Blender PCA fallback reads) -------------------------------------
PCA_GRID_N = 9  # odd: the grid holds the normal direction exactly


def pca_grid_directions(n: int = PCA_GRID_N) -> np.ndarray:
    """(n * n, 3) unit tangent-space directions of the grid points, index ``iy * n + ix`` (x fastest).

    Grid point (ix, iy) is the stereographic point ``s = (-1 + 2 ix / (n - 1), -1 + 2 iy / (n - 1))``
    (``s = (x, y) / (1 + z)``); points outside the unit disc are first pulled onto its rim
    (the horizon), then projected back to the hemisphere.
    """
    n = int(n)
    s = np.linspace(-1.0, 1.0, n)
    sx, sy = np.meshgrid(s, s, indexing="xy")
    sx, sy = sx.reshape(-1), sy.reshape(-1)
    r = np.sqrt(sx ** 2 + sy ** 2)
    scale = np.where(r > 1.0, 1.0 / np.maximum(r, 1e-12), 1.0)
    sx, sy = sx * scale, sy * scale
    r2 = sx ** 2 + sy ** 2
    return np.stack([2 * sx, 2 * sy, 1.0 - r2], axis=1) / (1.0 + r2)[:, None]


def compute_pca_grid(asset: Asset, n: int = PCA_GRID_N) -> np.ndarray:
    """(k + 1, n*n lights, n*n views, 3) float32: [0] the PCA mean, [1:] the basis, at the grid directions.

    Interpolated exactly as ``trainer.core.reconstruct`` does (``trainer.core.interpolate``: needs scipy,
    imported here only); light index major: ``grid[j, li, vi]`` with ``li``, ``vi`` grid indices of
    :func:`pca_grid_directions`.
    """
    from .reconstruct import pca_at_directions  # noqa: PLC0415 (scipy)

    dirs = pca_grid_directions(n)
    m = dirs.shape[0]
    wi = np.repeat(dirs, m, axis=0)
    wo = np.tile(dirs, (m, 1))
    mean, basis = pca_at_directions(asset, wi, wo)
    return np.concatenate([mean[None], basis], axis=0).reshape(-1, m, m, 3).astype(np.float32)


def pca_grid_size(grid: np.ndarray) -> int:
    """n of a grid array (k + 1, n*n, n*n, 3); 0 if its shape is not one."""
    shape = np.shape(grid)
    if len(shape) != 4 or shape[3] != 3 or shape[1] != shape[2]:
        return 0
    n = int(round(math.sqrt(shape[1])))
    return n if n >= 2 and n * n == shape[1] else 0


def _check_pca_grid(grid, k: int, where) -> None:
    n = pca_grid_size(grid)
    if not n or np.shape(grid)[0] != k + 1:
        raise AssetError(where, f"PCA grid atlas has shape {np.shape(grid)}, expected ({k + 1}, n*n, n*n, 3)")
    if not np.all(np.isfinite(grid)):
        raise AssetError(where, "PCA grid atlas holds NaN or Inf")


# -- counting and fingerprints ------------------------------------------------------------------
def coefficient_counts(asset: Asset) -> dict:
    """Stored coefficients, counted as the seed paper's Table 1 (plus the whitening statistics).

    decoder: the shared part (neural: decoder weights and biases; PCA: basis
    k * n_configs * 3 plus the mean n_configs * 3); maps: per texel k map
    values plus 6 whitening statistics (mean and std of RGB); total = both.
    """
    H, W, k = asset.height, asset.width, asset.k
    if asset.method == "neural":
        shared = asset.decoder.n_parameters
        if asset.lobe_decoder is not None:
            shared += asset.lobe_decoder.n_parameters
    else:
        shared = int(asset.pca_basis.size + asset.pca_mean.size)
    maps = H * W * (k + 6)
    return {"decoder": int(shared), "maps": int(maps), "total": int(shared + maps),
            "per_texel": int(k + 6), "statistics_per_texel": 6}
