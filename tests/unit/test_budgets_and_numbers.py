"""Honest numbers (issue 15, items 8 and 9): the default validation split, the manifest's summary
(stored size, compression, held-out error), PSNR in the progress lines, step budgets that reproduce,
and the demo's streamed progress."""

from __future__ import annotations

import importlib.util
import json
import math
import sys
import textwrap

import numpy as np
import pytest
from test_fit_cli import btf, run

from trainer.commands.cli_fit import DEFAULT_HOLDOUT, FitOptions, fit_asset, options_from_args, progress_jsonl_logger
from trainer.core import asset as asset_mod
from trainer.core.asset import bytes_on_disk, read_asset, summary_line
from trainer.core.errors import AssetError, UsageError

HAS_TORCH = importlib.util.find_spec("torch") is not None
needs_torch = pytest.mark.skipif(not HAS_TORCH, reason="torch not available")


@pytest.fixture
def src(tmp_path, rng):
    pytest.importorskip("trainer.formats.images")
    from trainer.formats import write_btf
    return write_btf(btf(rng, h=4, w=4, spec="grid:8,8"), tmp_path / "src", "images")   # 64 configurations


# -- the default split and the summary --------------------------------------------------------------
def test_fit_holds_out_by_default_and_records_the_summary(src, tmp_path, capsys):
    out = tmp_path / "p.nbtf"
    assert run(["fit", src, out, "--method", "pca", "--latent", 2]) == 0
    assert "stored" in capsys.readouterr().err   # fit says what the panel will say
    man = json.loads((out / "manifest.json").read_text())
    training, summ = man["training"], man["summary"]
    assert training["holdout_configs"] == round(DEFAULT_HOLDOUT * 64) == 3 and training["train_configs"] == 61
    assert summ["holdout_configs"] == 3
    assert summ["stored_bytes"] == bytes_on_disk(out)            # the manifest itself included
    assert summ["source_float32_bytes"] == 4 * 4 * 64 * 3 * 4
    assert summ["compression_ratio"] == pytest.approx(summ["source_float32_bytes"] / summ["stored_bytes"], abs=0.01)
    assert summ["holdout_psnr_db"] == pytest.approx(training["holdout"]["psnr"])
    assert summ["holdout_relative_rmse"] == pytest.approx(training["holdout"]["relative_rmse"])
    assert summ["closure_holdout_psnr_db"] is None               # PCA has no closure mode
    a = read_asset(out)
    assert summary_line(a).endswith(f"held-out {summ['holdout_psnr_db']:.1f} dB")


def test_summary_line_format():
    a = asset_mod.Asset.__new__(asset_mod.Asset)
    a.path = None
    a.manifest = {"summary": {"stored_bytes": 1258291, "source_float32_bytes": 47815065, "compression_ratio": 38.0,
                              "holdout_configs": 130, "holdout_psnr_db": 31.24, "holdout_relative_rmse": 0.05,
                              "closure_holdout_psnr_db": 27.04, "closure_holdout_relative_rmse": 0.08}}
    assert summary_line(a) == "1.2 MiB stored, 38 x smaller, held-out 31.2 dB (closures 27.0 dB)"
    a.manifest["summary"]["nodes_holdout_psnr_db"] = 26.55
    assert summary_line(a) == "1.2 MiB stored, 38 x smaller, held-out 31.2 dB (closures 27.0 dB, node group 26.6 dB)"
    a.manifest["summary"]["holdout_psnr_db"] = None
    assert summary_line(a) == "1.2 MiB stored, 38 x smaller, held-out closures 27.0 dB, node group 26.6 dB"
    a.manifest["summary"].update(holdout_psnr_db=None, closure_holdout_psnr_db=None, nodes_holdout_psnr_db=None,
                                 compression_ratio=4.25)
    assert summary_line(a) == "1.2 MiB stored, 4.2 x smaller, no held-out error (nothing held out)"


def test_old_assets_without_a_summary_load_and_bad_summaries_are_refused(src, tmp_path):
    out = tmp_path / "p.nbtf"
    assert run(["fit", src, out, "--method", "pca", "--latent", 2, "--holdout", 0]) == 0
    mpath = out / "manifest.json"
    man = json.loads(mpath.read_text())
    assert man["summary"]["holdout_configs"] == 0 and man["summary"]["holdout_psnr_db"] is None
    del man["summary"]                                            # as written before the summary existed
    mpath.write_text(json.dumps(man))
    a = read_asset(out)
    line = summary_line(a)                                        # computed from the folder and the manifest
    assert line.startswith(f"{bytes_on_disk(out) / 1024:.1f} KiB stored, ") and "nothing held out" in line
    for bad in ({"stored_bytes": -1}, {"stored_bytes": "12"}, {"stored_bytes": 10, "holdout_psnr_db": "x"},
                {"stored_bytes": 10, "compression_ratio": -2.0}, [1, 2]):
        man["summary"] = bad
        mpath.write_text(json.dumps(man))
        with pytest.raises(AssetError, match="summary"):
            read_asset(out)


def test_bad_budgets_and_holdouts_are_refused(src, tmp_path):
    for argv, match in ((["--max-steps", 0], "--max-steps must be a positive integer"),
                        (["--lobe-steps", -3], "--lobe-steps must be a positive integer"),
                        (["--holdout", 0.995], "leaves none to train on"),
                        (["--holdout", 1.0], "--holdout must be a fraction")):
        with pytest.raises(UsageError, match=match):
            run(["fit", src, tmp_path / "x.nbtf", "--method", "neural", "--latent", 2, *argv])
    assert not (tmp_path / "x.nbtf").exists()


# -- PSNR in the progress --------------------------------------------------------------------------
@needs_torch
def test_psnr_probe_is_linear_rgb_psnr(rng):
    import torch

    from trainer.core.preprocess import Whitening
    from trainer.training.neural import PSNRProbe, split_peak
    ref = rng.uniform(0.01, 2.0, (3, 2, 5, 3)).astype(np.float32)           # linear RGB, (H, W, C, 3)
    pred = (ref * rng.uniform(0.7, 1.3, ref.shape)).astype(np.float32)
    wh = Whitening.fit(np.log(ref + 1e-3))
    yr, yp = wh.forward(ref), wh.forward(pred)
    t = torch.arange(6).repeat_interleave(5)
    probe = PSNRProbe(t, torch.from_numpy(yr.reshape(-1, 3)), wh.mean, wh.std, split_peak(yr, wh.mean, wh.std))
    assert probe.peak == pytest.approx(float(ref.max()), rel=1e-5)
    sse = float(((probe.linear(torch.from_numpy(yp.reshape(-1, 3)), slice(None)) - probe.reference) ** 2).sum())
    want = 20 * math.log10(ref.max() / math.sqrt(np.mean((pred.astype(np.float64) - ref) ** 2)))
    assert probe.psnr(sse, ref.size) == pytest.approx(want, abs=1e-3)


def small_neural(**kw) -> FitOptions:
    """A fit of a few seconds: small batches, frequent checks, step budgets."""
    return FitOptions(latent=2, layers=1, width=8, holdout=0.2, quiet=True,
                      neural={"batch_size": 1024, "progress": False, "val_every": 50},
                      lobe={"batch_views": 128, "progress": False, "val_every": 50}, **kw)


@needs_torch
def test_progress_jsonl_reports_psnr_and_step_fraction(rng, capsys):
    ds = btf(rng, h=4, w=4, spec="grid:8,8")
    options = small_neural(max_steps=300, lobe_steps=200)
    jsonl, raw = progress_jsonl_logger(options), []
    a = fit_asset(ds, "neural", options, log=lambda e: (raw.append(e), jsonl(e)))
    events = [json.loads(x) for x in capsys.readouterr().err.splitlines() if x.startswith("{")]
    progress = [e for e in events if e["event"] == "progress"]
    neural = [e for e in progress if e["total"] == 300]
    lobes = [e for e in progress if e["total"] == 200]
    checks = [e for e in progress if e["message"] == "validating"]
    assert len(neural) >= 6 and len(lobes) >= 4   # a check every 50 steps
    assert all(e["psnr_split"] == "validation" and 0 < e["psnr_db"] < 100 for e in checks)
    fractions = [e["fraction"] for e in progress]
    assert fractions == sorted(fractions) and fractions[-1] == 1.0
    assert max(e["fraction"] for e in neural) == pytest.approx(0.7)   # the neural stage's share (lobe share 0.3)
    # the same unit as the asset's held-out PSNR: the lobe fit keeps its best check's state, whose PSNR
    # (on every held-out sample of this small source) is the held-out closure PSNR of the asset
    lobe_checks = [e for e in raw if e["event"] == "val" and e.get("stage") == "lobes"]
    best = min(lobe_checks, key=lambda e: e["val_loss"])
    assert best["psnr_db"] == pytest.approx(a.manifest["training"]["holdout_closure"]["psnr"], abs=0.05)


def test_max_steps_reaches_the_fit_options():
    from test_fit_cli import parser
    args = parser().parse_args(["fit", "s", "o.nbtf", "--max-steps", "40", "--lobe-steps", "30"])
    o = options_from_args(args)
    assert (o.max_steps, o.lobe_steps, o.holdout) == (40, 30, DEFAULT_HOLDOUT)


# -- step budgets reproduce ----------------------------------------------------------------------------
@needs_torch
def test_max_steps_gives_identical_assets_twice(rng):
    ds = btf(rng, h=4, w=4, spec="grid:8,8")
    # a time cap that the step budgets never reach, even on a loaded machine (the lobe fit gets a share of it,
    # and a minute was seen to run out under a load of 5-10 on 2 cores)
    a, b = (fit_asset(ds, "neural", small_neural(max_steps=400, lobe_steps=300, max_minutes=5.0)) for _ in range(2))
    fit = a.manifest["training"]["fit"]
    assert fit["steps"] == 400 and fit["stopped"] == "max_steps"
    assert fit["lobes"]["steps"] == 300 and fit["lobes"]["stopped"] == "max_steps"
    np.testing.assert_array_equal(a.latents, b.latents)
    for wa, wb in zip(a.decoder.weights + a.lobe_decoder.weights, b.decoder.weights + b.lobe_decoder.weights):
        np.testing.assert_array_equal(wa, wb)
    for key in ("holdout", "holdout_closure"):
        assert a.manifest["training"][key]["psnr"] == b.manifest["training"][key]["psnr"]


# -- the demo streams its stages' output ---------------------------------------------------------
CHILD = r'''
import json, os, sys, time
flag = sys.argv[1]
print("preparing the source", file=sys.stderr, flush=True)
print(json.dumps({"event": "progress", "fraction": 0.5, "step": 5, "total": 10, "psnr_db": 21.25,
                  "psnr_split": "validation", "eta_s": 3, "message": "validating"}), file=sys.stderr, flush=True)
deadline = time.monotonic() + 20
while not os.path.exists(flag):      # the parent must show the line while this process still runs
    if time.monotonic() > deadline:
        sys.exit(3)
    time.sleep(0.05)
time.sleep(1.0)                      # silent: the heartbeat speaks
print('{"result": 1}')
'''


def test_demo_streams_progress_while_the_step_runs(tmp_path):
    from trainer.commands.demo import stream
    script = tmp_path / "child.py"
    script.write_text(textwrap.dedent(CHILD))
    flag = tmp_path / "shown"
    shown = []

    def show(text):
        shown.append(text)
        if "PSNR" in text:
            flag.touch()

    log = tmp_path / "demo.log"
    out = stream([sys.executable, str(script), str(flag)], log, show=show, heartbeat_s=0.3)
    assert json.loads(out) == {"result": 1}
    assert "  preparing the source" in shown
    assert "   50 %, validating, step 5/10, PSNR 21.2 dB (validation), ~3 s left" in shown
    assert any("still running" in s for s in shown) and shown[-1].startswith("  done in")
    text = log.read_text()
    assert "preparing the source" in text and '"psnr_db": 21.25' in text     # the log keeps every line


def test_demo_step_failure_names_the_log(tmp_path):
    from trainer.commands.demo import stream
    with pytest.raises(UsageError, match="demo.log"):
        stream([sys.executable, "-c", "import sys; sys.exit(4)"], tmp_path / "demo.log", show=lambda s: None)
