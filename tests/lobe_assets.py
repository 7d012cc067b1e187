"""Random lobe decoders and closure-mode assets for tests (numpy only)."""

from __future__ import annotations

import importlib

import numpy as np


def random_lobe_decoder(lobes_mod, latent_dim: int = 6, hidden=(16, 16), ramps: int = 3, specular: bool = True,
                        activation: str = "relu", seed: int = 0, scale: float = 0.6):
    """A LobeDecoderWeights of ``lobes_mod`` (``trainer.core.lobes`` of the package the caller uses)."""
    rng = np.random.default_rng(seed)
    layout = lobes_mod.LobeLayout(ramps, specular)
    widths = [latent_dim + 2, *hidden, layout.n_outputs]
    ws = [(rng.normal(size=(b, a)) * scale / np.sqrt(a)).astype(np.float32) for a, b in zip(widths[:-1], widths[1:])]
    bs = [(rng.normal(size=b) * 0.3).astype(np.float32) for b in widths[1:]]
    return lobes_mod.LobeDecoderWeights(latent_dim, layout, ws, bs, activation)


def with_lobes(asset, lobes_mod, seed: int = 0, tables: bool = True, views: int | None = None,
               rank: int | None = None, clusters: int | None = None, **kw):
    """``asset`` (neural) with a random lobe decoder of its latent size and (``tables``) the closure node
    group's tables computed from it (``closure_tables`` of the same package as ``lobes_mod``)."""
    asset.lobe_decoder = random_lobe_decoder(lobes_mod, latent_dim=asset.latents.shape[2], seed=seed, **kw)
    asset.closure_tables = None
    return attach_tables(asset, lobes_mod, views, rank, clusters) if tables else asset


def attach_tables(asset, lobes_mod, views: int | None = None, rank: int | None = None,
                  clusters: int | None = None):
    """``asset`` with the closure node group's tables of its lobe decoder (``closure_tables`` of the same
    package as ``lobes_mod``), as ``fit`` computes them."""
    ct = importlib.import_module(lobes_mod.__name__.rsplit(".", 1)[0] + ".closure_tables")
    asset.closure_tables = ct.compute_tables(asset.lobe_decoder, asset.latents, asset.whitening.mean,
                                             views=views or ct.DEFAULT_VIEWS, rank=rank or ct.DEFAULT_RANK,
                                             clusters=clusters or ct.DEFAULT_CLUSTERS)
    return asset
