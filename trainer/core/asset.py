"""The asset folder NAME.nbtf: the one reader/writer (see docs/asset-format.md).

    ASSET_VERSION: int
    @dataclass Asset: name, method ("neural" | "pca"), height, width, sampling,
        cosine_included, texel_size_mm, whitening, latents, decoder, pca_coeffs,
        pca_basis, pca_mean, manifest, path
    write_asset(asset, path, overwrite=False, half="auto") -> pathlib.Path   # atomic
    read_asset(path) -> Asset                                              # validates, AssetError
    PCA_GRID_N, pca_grid_directions(n), compute_pca_grid(asset, n)          # the PCA grid atlas (the fit's)

Layout: ``manifest.json``; ``stats_mean.exr`` and ``stats_std.exr`` (RGB, the
per-texel whitening); ``latents_<i>.exr`` (neural) or ``pca_coeffs_<i>.exr``
(PCA) holding maps 4i..4i+3 as R, G, B, A (zero padded); ``decoder.npz``
(neural: W0, b0, W1, ...) or ``pca_basis.npz`` (PCA: basis, mean and, optional,
``grid``: the basis resampled onto the regular grid of light and view
directions the Blender PCA fallback reads, so Blender needs no scipy). Each EXR
is half float when its round trip stays within the tolerance recorded next to
it in the manifest, float otherwise.

Writing goes to a temporary folder beside the destination, then ``os.replace``
(``trainer.core.atomic.atomic_dir``): a kill leaves either the old asset, the new one,
or (in the short moment between moving the old one aside and the new one in, with
``overwrite``) none, never a half-written one. The writer writes what it is given:
the PCA grid atlas is computed by the fit (``trainer.commands.cli_fit.fit_asset``) and
stored when the asset has one. numpy only (used inside Blender).

This module re-exports the public names of its parts:

    trainer.core.asset_model     the Asset dataclass, validation, the PCA grid atlas, coefficient counts
    trainer.core.asset_manifest  manifest building, jsonable, source_fingerprint, the summary
    trainer.core.asset_files     the EXR and .npz files, the half-float decision, bytes_on_disk
    trainer.core.asset_io        write_asset, read_asset, recover_leftovers
"""

from __future__ import annotations

from .asset_files import (  # noqa: F401
    HALF_LOG_ABS_TOL,
    HALF_REL_RANGE_TOL,
    HALF_STD_REL_TOL,
    MAX_FILE_NAME,
    asset_files,
    bytes_on_disk,
)
from .asset_io import STALE_TMP_SECONDS, glob_escape, read_asset, recover_leftovers, write_asset  # noqa: F401
from .asset_manifest import (  # noqa: F401
    SUMMARY_KEY,
    build_manifest,
    build_summary,
    jsonable,
    read_summary,
    source_fingerprint,
    summary_line,
    summary_of,
)
from .asset_model import (  # noqa: F401
    ASSET_VERSION,
    CHANNELS,
    FORMAT_NAME,
    MANIFEST,
    METHODS,
    PCA_GRID_N,
    SUPPORTED_VERSIONS,
    Asset,
    coefficient_counts,
    compute_pca_grid,
    pca_grid_directions,
    pca_grid_size,
)
from .errors import AssetError  # noqa: F401
