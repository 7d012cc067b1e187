"""fit / eval / asset-info / compare (trainer.commands.cli_fit), bad input and interrupted fits."""

from __future__ import annotations

import argparse
import importlib.util
import json
import pathlib

import numpy as np
import pytest

from trainer.commands.cli_fit import FitOptions, add_subcommands, fit_asset
from trainer.core import asset_files
from trainer.core.asset import read_asset, summary_line, write_asset
from trainer.core.dataset import DatasetInfo, DenseDataset
from trainer.core.errors import BTFFormatError, UsageError
from trainer.core.sampling import AngularSampling, parse_spec

HAS_NEURAL = (importlib.util.find_spec("trainer.training.neural") is not None
              and importlib.util.find_spec("torch") is not None)
FAST_NEURAL = {"max_steps": 30, "batch_size": 512, "progress": False, "val_every": 10}


def btf(rng, h=6, w=8, spec="grid:6,5", source="cli test"):
    s = parse_spec(spec)
    albedo = rng.uniform(0.05, 0.8, (h, w, 1, 3))
    cos_l = np.clip(s.light_dirs[:, 2], 0, 1)[None, None, :, None]
    half = s.light_dirs + s.view_dirs
    half /= np.linalg.norm(half, axis=1, keepdims=True)
    spec_lobe = (half[:, 2] ** 20)[None, None, :, None] * rng.uniform(0.1, 1.0, (h, w, 1, 1))
    v = ((albedo / np.pi + spec_lobe) * cos_l).astype(np.float32)
    return DenseDataset(v, s, DatasetInfo(source=source, cosine_included=True, texel_size_mm=0.2))


def parser():
    p = argparse.ArgumentParser()
    sub = p.add_subparsers(dest="command", required=True)
    add_subcommands(sub)
    return p


def run(argv):
    args = parser().parse_args([str(a) for a in argv])
    return args.func(args)


# -- fit_asset ---------------------------------------------------------------------------------------
def test_pca_fit_with_holdout(rng):
    ds = btf(rng)
    a = fit_asset(ds, "pca", FitOptions(latent=4, holdout=0.2, quiet=True))
    tr = a.manifest["training"]
    assert tr["train_configs"] == 24 and tr["holdout_configs"] == 6
    assert a.sampling.n_configs == 24 and a.pca_basis.shape == (4, 24, 3)
    hold = tr["holdout"]
    assert np.isfinite(hold["rmse"]) and hold["rmse"] >= 0 and hold["n_samples"] == 6 * ds.n_texels
    assert a.manifest["source"]["sha256"] and a.cosine_included and a.texel_size_mm == 0.2
    # deterministic
    b = fit_asset(ds, "pca", FitOptions(latent=4, holdout=0.2, quiet=True))
    np.testing.assert_array_equal(a.pca_coeffs, b.pca_coeffs)


def test_crop(rng):
    ds = btf(rng, h=6, w=8)
    a = fit_asset(ds, "pca", FitOptions(latent=2, crop=(2, 1, 4, 3), quiet=True))
    assert (a.height, a.width) == (3, 4)
    assert a.manifest["source"]["crop"] == [2, 1, 4, 3]
    with pytest.raises(UsageError, match="outside"):
        fit_asset(ds, "pca", FitOptions(latent=2, crop=(6, 0, 4, 3), quiet=True))
    with pytest.raises(UsageError, match="outside"):
        fit_asset(ds, "pca", FitOptions(latent=2, crop=(0, 0, 0, 3), quiet=True))


@pytest.mark.parametrize("method, opts, match", [
    ("pca", dict(latent=1000), "exceeds the rank"),
    ("svd", dict(), "unknown"),
    ("pca", dict(latent=0), "at least 1"),
    ("pca", dict(holdout=1.5), "holdout"),
    ("neural", dict(activation="gelu"), "activation"),
    ("neural", dict(width=0), "width"),
])
def test_bad_options(rng, method, opts, match):
    with pytest.raises(UsageError, match=match):
        fit_asset(btf(rng), method, FitOptions(quiet=True, **opts))


def test_nan_in_source_needs_sanitize(rng, tmp_path):
    ds = btf(rng)
    ds.array[2, 3, 4, 1] = np.nan
    ds.array[0, 0, 0, 0] = -np.inf
    with pytest.raises(BTFFormatError, match="2 non-finite"):
        fit_asset(ds, "pca", FitOptions(latent=3, quiet=True))
    a = fit_asset(ds, "pca", FitOptions(latent=3, sanitize=True, quiet=True))
    write_asset(a, tmp_path / "s.nbtf")
    assert read_asset(tmp_path / "s.nbtf").manifest["training"]["sanitized_values"] == 2


def test_single_texel_and_single_configuration_pca(rng):
    one = btf(rng, h=1, w=1)
    a = fit_asset(one, "pca", FitOptions(latent=1, holdout=0.0, quiet=True))   # fitted on every configuration
    from trainer.fitting.evaluate import evaluate_asset
    assert evaluate_asset(a, one)["rmse"] < 1e-5            # the mean reconstructs one texel exactly
    with pytest.raises(UsageError, match="rank"):
        fit_asset(one, "pca", FitOptions(latent=2, quiet=True))
    s = AngularSampling.explicit_degrees([[20, 0, 30, 180]])
    single = DenseDataset(rng.uniform(0.1, 1, (4, 4, 1, 3)).astype(np.float32), s)
    a = fit_asset(single, "pca", FitOptions(latent=2, holdout=0.2, quiet=True))
    assert a.manifest["training"]["holdout_configs"] == 0
    assert evaluate_asset(a, single)["rmse"] < 1e-5


@pytest.mark.skipif(not HAS_NEURAL, reason="trainer.training.neural (torch) not available")
def test_neural_fit_write_read_eval(rng, tmp_path):
    ds = btf(rng, h=4, w=4)
    opts = FitOptions(latent=4, layers=2, width=16, holdout=0.2, max_minutes=1.0, quiet=True, neural=FAST_NEURAL)
    a = fit_asset(ds, "neural", opts)
    assert a.latents.shape == (4, 4, 4) and a.decoder.hidden_widths == [16, 16]
    assert np.isfinite(a.manifest["training"]["holdout"]["rmse"])
    b = read_asset(write_asset(a, tmp_path / "n.nbtf"))
    assert b.manifest["architecture"]["hidden"] == [16, 16]
    from trainer.fitting.evaluate import evaluate_asset
    assert np.isfinite(evaluate_asset(b, ds)["rmse"])


@pytest.mark.skipif(not HAS_NEURAL, reason="trainer.training.neural (torch) not available")
def test_neural_degenerate_single_texel_and_configuration(rng):
    one = btf(rng, h=1, w=1)
    a = fit_asset(one, "neural", FitOptions(latent=2, layers=1, width=8, quiet=True, neural=FAST_NEURAL))
    assert a.latents.shape == (1, 1, 2)
    s = AngularSampling.explicit_degrees([[20, 0, 30, 180]])
    single = DenseDataset(rng.uniform(0.1, 1, (2, 2, 1, 3)).astype(np.float32), s)
    a = fit_asset(single, "neural", FitOptions(latent=2, layers=1, width=8, quiet=True, neural=FAST_NEURAL))
    assert np.all(np.isfinite(a.latents))


# -- commands ---------------------------------------------------------------------------------------
@pytest.fixture
def src(tmp_path, rng):
    pytest.importorskip("trainer.formats.images")
    from trainer.formats import write_btf
    return write_btf(btf(rng), tmp_path / "src", "images")


def test_fit_eval_info_compare_commands(src, tmp_path, capsys):
    out4, out8 = tmp_path / "p4.nbtf", tmp_path / "p8.nbtf"
    assert run(["fit", src, out4, "--method", "pca", "--latent", 4, "--holdout", 0.2, "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["method"] == "pca" and doc["k"] == 4 and doc["holdout"]["rmse"] >= 0
    assert run(["fit", src, out8, "--method", "pca", "--latent", 8]) == 0
    capsys.readouterr()
    with pytest.raises(UsageError, match="already exists"):
        run(["fit", src, out8, "--method", "pca"])
    assert run(["fit", src, out8, "--method", "pca", "--latent", 8, "--overwrite"]) == 0
    capsys.readouterr()
    assert run(["eval", out4, src, "--json"]) == 0
    ev = json.loads(capsys.readouterr().out)
    for key in ("rmse", "rmse_preprocessed", "psnr", "coefficients", "input_coefficients",
                "compression_ratio", "bytes_on_disk"):
        assert key in ev
    assert set(ev["coefficients"]) == {"decoder", "maps", "total"}
    assert ev["n_configs"] == 30                      # every sample, held-out configurations included
    assert run(["asset-info", out4, "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["k"] == 4 and info["coefficients"]["total"] == ev["coefficients"]["total"]
    md, png = tmp_path / "t.md", tmp_path / "t.png"
    assert run(["compare", out4, out8, "--src", src, "--markdown", md, "--plot", png, "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)["rows"]
    assert [r["label"] for r in rows] == ["PCA(4)", "PCA(8)"]
    assert rows[1]["rmse"] <= rows[0]["rmse"] + 1e-9
    assert "PCA(8)" in md.read_text() and png.stat().st_size > 1000


def test_interrupted_fit_leaves_no_half_asset(src, tmp_path, monkeypatch):
    calls = []

    def boom(path, arrays):
        calls.append(sorted(p.name for p in pathlib.Path(path).parent.iterdir()))
        raise RuntimeError("simulated kill during the write")

    monkeypatch.setattr(asset_files, "_write_npz", boom)
    out = tmp_path / "half.nbtf"
    with pytest.raises(RuntimeError, match="simulated"):
        run(["fit", src, out, "--method", "pca", "--latent", 3])
    assert calls and any(n.endswith(".exr") for n in calls[0])
    assert not out.exists()
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".half.nbtf")] == []


def test_eval_grid_mismatch(src, tmp_path, rng):
    a = fit_asset(btf(rng, h=3, w=3), "pca", FitOptions(latent=2, quiet=True))
    write_asset(a, tmp_path / "small.nbtf")
    with pytest.raises(UsageError, match="texel"):
        run(["eval", tmp_path / "small.nbtf", src])


def test_nan_in_held_out_configurations_also_detected(rng):
    ds = btf(rng)
    from trainer.fitting.prepare import split_configs
    _, hold = split_configs(ds.n_configs, 0.2, 0)
    ds.array[1, 1, hold[0], 0] = np.nan
    with pytest.raises(BTFFormatError, match="1 non-finite"):
        fit_asset(ds, "pca", FitOptions(latent=3, holdout=0.2, quiet=True))
    a = fit_asset(ds, "pca", FitOptions(latent=3, holdout=0.2, sanitize=True, quiet=True))
    assert a.manifest["training"]["sanitized_values"] == 1


# -- closure mode: fit's default lobe decoder, eval's closure keys, the lobes command ----------------
@pytest.mark.skipif(not HAS_NEURAL, reason="trainer.training.neural (torch) not available")
def test_default_fit_carries_closure_mode_and_eval_reports_it(src, tmp_path, capsys):
    out = tmp_path / "a.nbtf"
    assert run(["fit", src, out, "--latent", "3", "--layers", "1", "--width", "8", "--max-minutes", "0.02",
                "--holdout", "0.2"]) == 0
    a = read_asset(out)
    assert a.lobe_decoder is not None and a.lobe_decoder.latent_dim == 3
    training, summ = a.manifest["training"], a.manifest["summary"]
    closure, nodes = training["holdout_closure"], training["holdout_nodes"]
    assert set(closure) == set(nodes) == set(training["holdout"]) and closure["rmse"] > 0
    assert nodes["rmse"] != closure["rmse"]        # the node group's tables approximate the lobe decoder
    assert summ["nodes_holdout_psnr_db"] == pytest.approx(nodes["psnr"])
    assert f"node group {nodes['psnr']:.1f} dB" in summary_line(a)
    capsys.readouterr()
    assert run(["eval", out, src, "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert {"rmse", "rmse_preprocessed", "psnr", "relative_rmse"} <= set(doc["closure"]) & set(doc["nodes"])
    assert doc["closure"]["rmse"] != doc["rmse"]   # two decoders, two answers
    assert doc["closure"]["rmse"] != doc["nodes"]["rmse"]
    assert run(["asset-info", out, "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["holdout_closure"] == closure and info["holdout_nodes"] == nodes
    # new tables, no source to measure them on: the old tables' figures go, with a word
    assert run(["tables", out, "--views", "5"]) == 0
    assert "held-out figures were of the old tables" in capsys.readouterr().err
    b = read_asset(out)
    assert "holdout_nodes" not in b.manifest["training"] and b.manifest["summary"]["nodes_holdout_psnr_db"] is None
    assert b.manifest["training"]["holdout_closure"] == closure


@pytest.mark.skipif(not HAS_NEURAL, reason="trainer.training.neural (torch) not available")
def test_lobes_command_adds_closure_mode_in_place(src, tmp_path):
    out = tmp_path / "old.nbtf"
    assert run(["fit", src, out, "--latent", "3", "--layers", "1", "--width", "8", "--max-minutes", "0.02",
                "--holdout", "0.2", "--no-lobes"]) == 0
    before = read_asset(out)
    assert before.lobe_decoder is None and "holdout_closure" not in before.manifest["training"]
    assert run(["lobes", out, src, "--max-minutes", "0.02", "--lobe-layers", "1", "--lobe-width", "16"]) == 0
    after = read_asset(out)
    assert after.lobe_decoder is not None and after.lobe_decoder.hidden_widths == [16]
    np.testing.assert_array_equal(after.latents, before.latents)   # one set of maps for both modes
    np.testing.assert_array_equal(after.whitening.mean, before.whitening.mean)
    assert {"holdout_closure", "holdout_nodes"} <= set(after.manifest["training"])


def test_lobes_command_refuses_pca_and_a_foreign_source(src, tmp_path, rng):
    pca = tmp_path / "p.nbtf"
    assert run(["fit", src, pca, "--method", "pca", "--latent", "2"]) == 0
    with pytest.raises(UsageError, match="pca asset has no latents"):
        run(["lobes", pca, src])
    if not HAS_NEURAL:
        return
    n = tmp_path / "n.nbtf"
    assert run(["fit", src, n, "--latent", "2", "--layers", "1", "--width", "8", "--max-minutes", "0.02",
                "--no-lobes"]) == 0
    from trainer.formats import write_btf
    other = write_btf(btf(rng, h=3, w=3), tmp_path / "other", "images")
    with pytest.raises(UsageError, match="texels"):
        run(["lobes", n, other])
