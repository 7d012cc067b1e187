"""Evaluation of an asset against a dataset (trainer.fitting.evaluate) and the comparison table
(trainer.commands.compare)."""

from __future__ import annotations

import math

import bpy_scene as bs
import numpy as np
import pytest
from lobe_assets import with_lobes
from test_asset import neural_asset, pca_asset

from trainer.commands.compare import compare_assets, markdown_table, plot_tradeoff
from trainer.core import closure_tables, lobes
from trainer.core.asset import read_asset, write_asset
from trainer.core.dataset import DatasetInfo, DenseDataset
from trainer.core.decoder import fade_limits, horizon_mask
from trainer.core.errors import UsageError
from trainer.core.reconstruct import reconstruct
from trainer.core.sampling import parse_spec
from trainer.fitting.evaluate import evaluate_asset


def brute_force(asset, ds):
    H, W, C = ds.height, ds.width, ds.n_configs
    ty, tx, c = np.meshgrid(np.arange(H), np.arange(W), np.arange(C), indexing="ij")
    pred = reconstruct(asset, ty.ravel(), tx.ravel(), ds.sampling.light_dirs[c.ravel()],
                       ds.sampling.view_dirs[c.ravel()]).reshape(H, W, C, 3)
    ref = ds.to_array()
    return float(np.sqrt(np.mean((pred.astype(np.float64) - ref) ** 2))), float(ref.max())


def unseen_dataset(rng, asset, spec="grid:7,6"):
    s = parse_spec(spec)
    v = np.exp(rng.normal(-2, 0.5, (asset.height, asset.width, s.n_configs, 3))).astype(np.float32)
    return DenseDataset(v, s, DatasetInfo(source="unseen"))


@pytest.mark.parametrize("kind", ["neural", "pca"])
def test_matches_brute_force_reconstruction_at_unseen_directions(rng, kind):
    a = neural_asset(rng) if kind == "neural" else pca_asset(rng)[0]
    ds = unseen_dataset(rng, a)
    res = evaluate_asset(a, ds, rows=2)
    rmse, peak = brute_force(a, ds)
    assert res["rmse"] == pytest.approx(rmse, rel=1e-4)
    assert res["psnr"] == pytest.approx(20 * math.log10(peak / rmse), rel=1e-4)
    assert res["n_samples"] == ds.n_texels * ds.n_configs
    assert res["input_coefficients"] == ds.n_texels * ds.n_configs * 3
    assert res["compression_ratio"] == pytest.approx(res["input_coefficients"] / res["coefficients"]["total"])
    assert res["bytes_on_disk"] is None
    assert res["rmse_preprocessed"] > 0


def test_node_group_mode_is_the_node_groups_twin_at_every_sample(rng):
    """``mode="nodes"``: the closure node group's tables and SVM closures at each (texel, light, view), with the
    view fade the material gives it, as GPU Cycles and EEVEE render the asset."""
    a = with_lobes(bs.random_asset(6, width=5, latent_dim=4, hidden=(8,), seed=3), lobes, seed=3, hidden=(12,))
    a.sampling = parse_spec("grid:3,3")               # fitted on views down to cos 0.31:
    ds = unseen_dataset(rng, a)                       # then the dataset's grazing views are faded
    res = evaluate_asset(a, ds, rows=2, mode="nodes")
    light, view = ds.sampling.light_dirs, ds.sampling.view_dirs
    fade = fade_limits(a.sampling)[1]
    assert fade < 1.0 and np.min(view[:, 2]) < fade
    pred = np.stack([closure_tables.reflectance(a.closure_tables, light[c], view[c], view_fade=fade)
                     for c in range(ds.n_configs)], axis=1)            # (texels, C, 3), texels row-major
    pred = pred * horizon_mask(light, view)[None, :, None]
    ref = ds.to_array().reshape(pred.shape)
    assert res["mode"] == "nodes"
    assert res["rmse"] == pytest.approx(float(np.sqrt(np.mean((pred - ref) ** 2))), rel=1e-5)
    closure = evaluate_asset(a, ds, mode="closure")
    assert closure["mode"] == "closure" and closure["rmse"] != res["rmse"]   # tables approximate the decoder


def test_compare_has_a_row_for_each_mode_an_asset_renders_in(tmp_path, rng):
    a = with_lobes(bs.random_asset(4, width=5, latent_dim=4, hidden=(8,), seed=2), lobes, seed=2, hidden=(12,))
    path = write_asset(a, tmp_path / "n.nbtf")
    b = read_asset(path)
    ds = unseen_dataset(rng, a)
    rows = compare_assets([path], ds)
    assert [r["label"] for r in rows] == ["Neural(4)", "Neural(4) closure mode", "Neural(4) node group"]
    for r, mode in zip(rows, ("asset", "closure", "nodes")):
        assert r["mode"] == mode and r["rmse"] == pytest.approx(evaluate_asset(b, ds, mode=mode)["rmse"], rel=1e-6)
        assert r["compression_ratio"] == pytest.approx(r["input_coefficients"] / r["total"])
    t = b.closure_tables
    assert rows[1]["decoder"] == b.lobe_decoder.n_parameters and rows[1]["maps"] == rows[0]["maps"]
    assert rows[2]["total"] == t.basis.size + t.mean.size + t.coeffs.size + 4 * 5   # + a cluster per texel
    md = markdown_table(rows)
    assert "| Neural(4) node group | `n.nbtf` |" in md


def test_modes_the_asset_lacks_are_usage_errors(rng):
    a = with_lobes(bs.random_asset(4, latent_dim=4, hidden=(8,), seed=1), lobes, seed=1, tables=False)
    ds = unseen_dataset(rng, a)
    with pytest.raises(UsageError, match="no closure node group tables.*trainer tables"):
        evaluate_asset(a, ds, mode="nodes")
    a.lobe_decoder = None
    with pytest.raises(UsageError, match="no lobe decoder"):
        evaluate_asset(a, ds, mode="closure")
    with pytest.raises(ValueError, match="mode must be one of"):
        evaluate_asset(a, ds, mode="lobes")


def test_pca_full_rank_on_training_configs_is_nearly_exact(rng):
    a, ds, p, m = pca_asset(rng, k=30, h=6, w=5)
    res = evaluate_asset(a, ds)
    assert res["rmse"] < 1e-5 and res["rmse_preprocessed"] < 1e-4
    assert res["psnr"] > 80


def test_preprocessed_rmse_uses_the_asset_whitening(rng):
    a, ds, p, m = pca_asset(rng, k=3)
    res = evaluate_asset(a, ds)
    want = np.sqrt(np.mean((m.reconstruct().astype(np.float64) - p.values) ** 2))
    assert res["rmse_preprocessed"] == pytest.approx(want, rel=1e-4)


def test_coefficient_counts_and_bytes(tmp_path, rng):
    a = neural_asset(rng, h=5, w=7, k=6)
    write_asset(a, tmp_path / "n.nbtf")
    res = evaluate_asset(a, unseen_dataset(rng, a))
    dec = a.decoder.n_parameters
    assert res["coefficients"] == {"decoder": dec, "maps": 5 * 7 * (6 + 6), "total": dec + 5 * 7 * 12}
    assert res["bytes_on_disk"] == sum(f.stat().st_size for f in (tmp_path / "n.nbtf").iterdir())


def test_texel_grid_mismatch_is_a_usage_error(rng):
    a = neural_asset(rng, h=5, w=7)
    s = parse_spec("grid:3,3")
    ds = DenseDataset(np.ones((7, 5, 9, 3), np.float32), s)
    with pytest.raises(UsageError, match="texel grid"):
        evaluate_asset(a, ds)


def test_nonfinite_reference_skipped_and_counted(rng):
    a = neural_asset(rng)
    ds = unseen_dataset(rng, a)
    ds.array[0, 0, 0, 0] = np.nan
    res = evaluate_asset(a, ds)
    assert res["skipped_nonfinite"] == 1 and math.isfinite(res["rmse"])


def test_compare_markdown_and_plot(tmp_path, rng):
    a1, ds, _, _ = pca_asset(rng, k=2)
    a2 = pca_asset(rng, k=6)[0]
    a2.whitening = a1.whitening
    p1 = write_asset(a1, tmp_path / "pca2.nbtf")
    p2 = write_asset(a2, tmp_path / "pca6.nbtf")
    rows = compare_assets([p1, p2], ds)
    assert [r["label"] for r in rows] == ["PCA(2)", "PCA(6)"]
    md = markdown_table(rows)
    assert md.count("\n| PCA(") == 2 and "compression ratio" in md and "`pca2.nbtf`" in md
    out = plot_tradeoff(rows, tmp_path / "plot.png")
    assert out.stat().st_size > 1000
    with pytest.raises(UsageError):
        compare_assets([], ds)
