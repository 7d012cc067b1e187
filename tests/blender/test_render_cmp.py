"""render_cmp.py end to end (bpy module), its bad-input errors, interruption, the bare command (every mode,
first-use fits cached), and the demo command."""

from __future__ import annotations

import json
import pathlib
import shutil
import signal
import subprocess
import sys
import time

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[2]
PY = sys.executable

pytest.importorskip("bpy")


def run(cmd, **kw):
    return subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=kw.pop("timeout", 300), **kw)


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    """A tiny synthetic fabric with a PCA and a neural asset. The neural fit has a step budget (500 steps, then
    100 steps of a 1 x 8 lobe decoder: about 10 s on 2 idle cores, minutes under a load average of 6-9), not
    a time budget, so its error, and the ordering ``test_render_cmp_writes_images_errors_sheet_and_report``
    asserts, is the same on every machine. Fewer steps are not enough: with 300 neural steps neural and PCA
    differ by 0.1 %; with 10 lobe steps (inside the lobe fit's 100-step warm-up) closure mode renders at an
    eighth of the reference's brightness."""
    d = tmp_path_factory.mktemp("cmp")
    src = d / "src"
    assert run([PY, "-m", "trainer", "synth", str(src), "--size", "8", "--sampling", "ubo2014:every=8"]).returncode == 0
    for name, extra in (("pca4", ["--method", "pca", "--latent", "4"]),
                        ("n4", ["--method", "neural", "--latent", "4", "--layers", "2", "--width", "16",
                                "--max-steps", "500", "--lobe-steps", "100", "--lobe-layers", "1", "--lobe-width", "8",
                                "--max-minutes", "10"])):
        r = run([PY, "-m", "trainer", "fit", str(src), str(d / f"{name}.nbtf"), *extra, "--holdout", "0.2"])
        assert r.returncode == 0, r.stderr
    return d


def cmp_cmd(small, out, *extra):
    return [PY, "render_cmp.py", "--", "--src", str(small / "src"), "--asset", str(small / "pca4.nbtf"),
            "--asset", str(small / "n4.nbtf"), "--samples", "2", "--resolution", "48x36", "--out", str(out), *extra]


def _mean_luminance(path: pathlib.Path, mask) -> float:
    rgb = comparison("render").read_rgba(path)[..., :3]
    return float((rgb @ [0.2126, 0.7152, 0.0722])[mask].mean())


def test_render_cmp_writes_images_errors_sheet_and_report(small, tmp_path):
    """The README's ordering (neural below PCA below Lambert in RMSE, at equal latents) on the tiny fabric, with
    no render black: measured RMSE neural 0.177, PCA 0.180, Lambert 0.202 (closure 0.189); mean luminance of
    each render within a factor 2 of the reference's (measured 0.066-0.074 against 0.088)."""
    out = tmp_path / "out"
    r = run(cmp_cmd(small, out))
    assert r.returncode == 0, r.stderr[-2000:]
    assert f"Report: {out / 'report.md'}" in r.stdout
    rep = json.loads((out / "report.json").read_text())
    methods = [x["method"] for x in rep["renders"]]
    # fit's asset carries the lobes and the closure node group's tables
    assert methods == ["reference", "closure", "closure_nodes", "neural", "pca", "lambert"]
    by = {x["method"]: x for x in rep["renders"]}
    assert by["closure_nodes"]["rmse"] < 1.5 * by["lambert"]["rmse"]   # the node group shows the BTF, not black
    assert all(x["status"] == "done" for x in rep["renders"])
    for x in rep["renders"]:
        assert (out / x["exr"]).is_file() and (out / x["png"]).is_file()
        if x["method"] != "reference":
            assert (out / x["error_exr"]).is_file() and (out / x["error_png"]).is_file()
            assert x["finite"] is True
            assert 0.0 <= x["rmse"] < 10.0
            assert x["seconds"] > 0 and x["seconds_per_sample"] > 0
    assert rep["reference_pixels"] > 0.3 * 48 * 36
    assert by["neural"]["rmse"] < by["pca"]["rmse"] < by["lambert"]["rmse"], {m: by[m]["rmse"] for m in by
                                                                              if m != "reference"}
    mask = comparison("render").read_rgba(out / by["reference"]["exr"])[..., 3] > 0.5   # render_cmp's mask
    ref = _mean_luminance(out / by["reference"]["exr"], mask)
    assert ref > 0.05
    for x in rep["renders"]:
        lum = _mean_luminance(out / x["exr"], mask)
        assert 0.5 * ref < lum < 2.0 * ref, f"{x['method']}: mean luminance {lum:.4f}, reference {ref:.4f}"
    for f in ("contact_sheet.png", "pareto.png", "report.md"):
        assert (out / f).stat().st_size > 0
    md = (out / "report.md").read_text()
    assert "All renders done." in md and "contact_sheet.png" in md


def test_reference_is_the_closed_form_ground_truth(small, tmp_path):
    """A Lambert source rendered with the Lambert method must match the reference closely."""
    src = tmp_path / "lam"
    assert run([PY, "-m", "trainer", "synth", str(src), "--material", "lambert", "--size", "8",
                "--sampling", "ubo2014:every=8"]).returncode == 0
    out = tmp_path / "out"
    r = run([PY, "render_cmp.py", "--", "--src", str(src), "--methods", "reference,lambert", "--samples", "1",
             "--resolution", "40x30", "--out", str(out)])
    assert r.returncode == 0, r.stderr[-2000:]
    rep = json.loads((out / "report.json").read_text())
    lam = next(x for x in rep["renders"] if x["method"] == "lambert")
    # same albedo, same light, same pixels: Cycles' diffuse BSDF equals the closed-form Lambert
    assert lam["rmse"] < 0.02


def test_environment_light_reference_matches_cycles_on_lambert(tmp_path):
    """--env: the reference integrates a constant world with 256 directions; Cycles integrates it itself."""
    src = tmp_path / "lam"
    assert run([PY, "-m", "trainer", "synth", str(src), "--material", "lambert", "--size", "8",
                "--sampling", "ubo2014:every=8"]).returncode == 0
    out = tmp_path / "out"
    r = run([PY, "render_cmp.py", "--", "--src", str(src), "--methods", "reference,lambert", "--samples", "64",
             "--resolution", "40x30", "--env", "0.8", "--out", str(out)])
    assert r.returncode == 0, r.stderr[-2000:]
    rep = json.loads((out / "report.json").read_text())
    assert rep["env"] == {"strength": 0.8, "directions": 16}
    lam = next(x for x in rep["renders"] if x["method"] == "lambert")
    assert lam["rmse"] < 0.025  # measured 0.017: what is left is Cycles' world sampling noise at 64 samples


@pytest.mark.parametrize("extra,needle", [
    (["--methods", "reference,voxels"], "unknown method"),
    (["--asset", "/nonexistent/x.nbtf"], "x.nbtf"),
    (["--resolution", "big"], "--resolution"),
])
def test_bad_input_fails_before_rendering(small, tmp_path, extra, needle):
    out = tmp_path / "out"
    r = run(cmp_cmd(small, out, *extra), timeout=120)
    assert r.returncode == 2
    assert needle in r.stderr and "Traceback" not in r.stderr
    assert not any(out.glob("*.exr"))


def test_unwritable_output_folder(small, tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    r = run(cmp_cmd(small, blocker / "out"), timeout=120)
    assert r.returncode == 2 and "cannot be written" in r.stderr


def test_interrupted_run_keeps_images_and_reports_missing(small, tmp_path):
    out = tmp_path / "out"
    proc = subprocess.Popen(cmp_cmd(small, out, "--samples", "64", "--resolution", "96x72"), cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 240
    try:
        while time.time() < deadline:
            rep = out / "report.json"
            if rep.is_file():
                done = [x for x in json.loads(rep.read_text())["renders"] if x["status"] == "done"]
                if len(done) >= 2:
                    break
            if proc.poll() is not None:
                break
            time.sleep(0.05)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait(timeout=30)
    rep = json.loads((out / "report.json").read_text())
    done = [x for x in rep["renders"] if x["status"] == "done"]
    missing = [x for x in rep["renders"] if x["status"] != "done"]
    assert done, "nothing was rendered before the kill"
    for x in done:
        assert (out / x["exr"]).is_file()
    if missing:  # the kill landed before the end: the report says what is missing
        assert "Missing: " in (out / "report.md").read_text()


def test_demo_command_end_to_end(tmp_path):
    out = tmp_path / "demo"
    r = run([PY, "-m", "trainer", "demo", "--out", str(out), "--size", "6", "--sampling", "ubo2014:every=15",
             "--minutes", "0.05", "--samples", "1", "--resolution", "40x30"], timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    assert f"Report: {out / 'render' / 'report.md'}" in r.stdout
    doc = json.loads((out / "demo.json").read_text())
    assert set(doc["assets"]) == {"pca8", "pca16", "neural8"}
    table = (out / "table.md").read_text()
    assert table.count("|") > 20
    for mode in ("closure", "nodes"):   # the neural asset in each mode it renders in, as eval would give it
        assert doc["eval"]["neural8"][mode]["rmse"] > 0 and mode not in doc["eval"]["pca8"]
    assert "| Neural(8) closure mode |" in table and "| Neural(8) node group |" in table
    assert (out / "render" / "contact_sheet.png").is_file()


# -- the bare command: every mode, assets fitted on first use and cached ---------------------------------
ALL_MODES = ["reference", "closure mode (OSL)", "closure node group", "exact key lights", "raw-BTF PCA", "Lambertian"]


def comparison(name: str):
    """A module of render_cmp.py's package, ``blender_addon/comparison`` (its helpers compute the cache layout
    the tests pre-fill), imported as render_cmp imports it."""
    import bpy_scene as bs
    return bs.load(f"blender_addon.comparison.{name}")


def prefill_default_cache(cache: pathlib.Path, argv: list[str]) -> list[pathlib.Path]:
    """Tiny random assets where the bare run looks for its first-use fits of the embedded fabric."""
    import bpy_scene as bs
    from lobe_assets import with_lobes
    assets, config = comparison("assets"), comparison("config")
    args = comparison("cli").build_parser().parse_args(argv)
    folder = cache / assets.source_identity(comparison("validation").load_source(None))["folder"]
    size = config.DEFAULT_SOURCE["size"]
    made = {"neural": with_lobes(bs.random_asset(size, latent_dim=args.fit_latent, hidden=(16, 16), seed=5),
                                 bs.load("trainer.core.lobes"), seed=5),
            "pca": bs.random_pca_asset(size, k=args.fit_latent, seed=5)}
    paths = []
    for spec in assets.fit_specs(args, list(config.METHODS)):
        path = folder / spec["folder"] / f"{spec['label']}.nbtf"
        path.parent.mkdir(parents=True)
        bs.load("trainer.core.asset").write_asset(made[spec["kind"]], path)
        paths.append(path)
    return paths


def test_bare_run_lists_every_mode(tmp_path):
    """``python render_cmp.py`` alone (tiny render): the embedded fabric with every mode, from its cache folder in
    the current directory (pre-filled here with tiny assets, so nothing is fitted)."""
    tiny = ["--samples", "1", "--resolution", "48x36"]
    cached = prefill_default_cache(tmp_path / "render_cmp_cache", tiny)
    assert len(cached) == 2
    r = subprocess.run([PY, str(ROOT / "render_cmp.py"), *tiny], cwd=tmp_path, capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    out = tmp_path / "render_out"
    assert f"Report: {out / 'report.md'}" in r.stdout
    assert "| exact key lights |" in r.stdout   # the table is printed
    assert "[fit " not in r.stderr and r.stderr.count("using the cached") == 2
    rep = json.loads((out / "report.json").read_text())
    assert rep["modes"] == ALL_MODES
    assert [x["mode"] for x in rep["renders"]] == ALL_MODES
    assert [x["method"] for x in rep["renders"]] == ["reference", "closure", "closure_nodes", "neural", "pca",
                                                      "lambert"]
    assert all(x["status"] == "done" for x in rep["renders"]), rep["renders"]
    assert all(x["finite"] and x["rmse"] >= 0 for x in rep["renders"][1:])
    assert [f["cached"] for f in rep["fits"]] == [True, True]
    assert sorted(f["path"] for f in rep["fits"]) == sorted(map(str, cached))
    assert "All renders done." in (out / "report.md").read_text()


def test_first_use_fits_are_cached_and_a_changed_source_refits(small, tmp_path):
    """No --asset: the first run fits (streaming the trainer's progress) into the cache, the second reuses it,
    a changed source fits again; nothing half-written is left in the cache."""
    src = tmp_path / "src"
    shutil.copytree(small / "src", src)   # with its synthetic.json: the reference is the closed form
    cache = tmp_path / "cache"

    def cmp(*extra):
        return run([PY, "render_cmp.py", "--", "--src", str(src), "--cache", str(cache), "--fit-steps", "2",
                    "--fit-lobe-steps", "2", "--samples", "1", "--resolution", "40x30", "--out",
                    str(tmp_path / "out"), *extra])

    r = cmp()
    assert r.returncode == 0, r.stderr[-3000:]
    assert "[fit 1/2] fitting pca8" in r.stderr and "[fit 2/2] fitting neural8" in r.stderr
    # the trainer's own lines and its progress events (trainer.commands.demo.format_progress) stream through
    assert "trainer fit" in r.stderr and "step 2/2, PSNR" in r.stderr, r.stderr[-3000:]
    rep = json.loads((tmp_path / "out" / "report.json").read_text())
    assert rep["modes"] == ALL_MODES and all(x["status"] == "done" for x in rep["renders"]), rep["renders"]
    assert [(f["label"], f["cached"]) for f in rep["fits"]] == [("pca8", False), ("neural8", False)]
    folders = list(cache.iterdir())
    assert len(folders) == 1 and not list(cache.rglob("*.tmp-*"))
    assert (folders[0] / "source.json").is_file()

    r = cmp()
    assert r.returncode == 0, r.stderr[-3000:]
    assert "[fit " not in r.stderr
    rep = json.loads((tmp_path / "out" / "report.json").read_text())
    assert [f["cached"] for f in rep["fits"]] == [True, True]

    # another fabric in the same place: a new fingerprint, fitted again (PCA only: the modes it needs)
    shutil.rmtree(src)
    assert run([PY, "-m", "trainer", "synth", str(src), "--size", "8", "--sampling", "ubo2014:every=8", "--seed",
                "7", "--overwrite"]).returncode == 0
    r = cmp("--methods", "reference,pca")
    assert r.returncode == 0, r.stderr[-3000:]
    assert "[fit 1/1] fitting pca8" in r.stderr
    assert len(list(cache.iterdir())) == 2 and not list(cache.rglob("*.tmp-*"))


def test_default_source_is_written_for_the_trainer_and_fitted(tmp_path, monkeypatch):
    """The bare run's first use, in process with a tiny embedded default: the source is written to the cache
    once, both assets are fitted (the neural one with lobes and closure tables) and reused."""
    assets, validation = comparison("assets"), comparison("validation")
    monkeypatch.setattr(comparison("config"), "DEFAULT_SOURCE", {"material": "fabric", "size": 6,
                                                                 "sampling": "ubo2014:every=15", "seed": 0})
    args = comparison("cli").build_parser().parse_args(["--cache", str(tmp_path / "cache"), "--fit-steps", "2",
                                                        "--fit-lobe-steps", "2", "--out", str(tmp_path / "out")])
    cfg = validation.validate(args)
    records = assets.ensure_assets(cfg, args)
    assert [(r["label"], r["cached"]) for r in records] == [("pca8", False), ("neural8", False)]
    folder = cfg["cache_folder"]
    assert (folder / "source" / "fabric_btf").is_dir()
    assert (folder / "source" / "fabric_btf" / "synthetic.json").is_file()   # the reference's closed form
    pca, neural = cfg["assets"]
    assert (pca.method, neural.method) == ("pca", "neural") and (neural.height, neural.width) == (6, 6)
    assert neural.lobe_decoder is not None and neural.closure_tables is not None
    cfg = validation.validate(args)
    assert [r["cached"] for r in assets.ensure_assets(cfg, args)] == [True, True]
    assert not list(folder.rglob("*.tmp-*"))
    # a cached asset whose closure tables an older version wrote: recomputed from its lobe decoder, not refitted
    manifest = next(folder.rglob("neural8.nbtf")) / "manifest.json"
    doc = json.loads(manifest.read_text())
    del doc["files"]["closure_tables"]["flat_size"]
    manifest.write_text(json.dumps(doc))
    cfg = validation.validate(args)
    assert [r["cached"] for r in assets.ensure_assets(cfg, args)] == [True, True]
    assert cfg["assets"][1].closure_tables is not None
    assert "flat_size" in json.loads(manifest.read_text())["files"]["closure_tables"]


def test_no_fit_lists_the_asset_modes_as_skipped(small, tmp_path):
    out = tmp_path / "out"
    r = run([PY, "render_cmp.py", "--", "--src", str(small / "src"), "--no-fit", "--samples", "1", "--resolution",
             "40x30", "--out", str(out), "--cache", str(tmp_path / "cache")])
    assert r.returncode == 0, r.stderr[-2000:]
    rep = json.loads((out / "report.json").read_text())
    assert rep["modes"] == ALL_MODES
    status = {x["method"]: x["status"] for x in rep["renders"]}
    assert status == {"reference": "done", "closure": "skipped", "closure_nodes": "skipped", "neural": "skipped",
                      "pca": "skipped", "lambert": "done"}
    assert "Skipped: " in (out / "report.md").read_text() and not (tmp_path / "cache").exists()


@pytest.mark.parametrize("case", ["unwritable cache", "unreadable source", "failing trainer"])
def test_first_use_bad_input(small, tmp_path, case):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    cache = tmp_path / "cache"
    extra = {"unwritable cache": ["--src", str(small / "src"), "--cache", str(blocker / "cache")],
             "unreadable source": ["--src", str(tmp_path / "missing_btf"), "--cache", str(cache)],
             "failing trainer": ["--src", str(small / "src"), "--cache", str(cache), "--trainer-python",
                                 shutil.which("false") or "/bin/false"]}[case]
    r = run([PY, "render_cmp.py", "--", *extra, "--samples", "1", "--resolution", "40x30", "--out",
             str(tmp_path / "out")], timeout=120)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr[-2000:]
    needle = {"unwritable cache": f"{blocker / 'cache'}: cache folder cannot be written",
              "unreadable source": "missing_btf", "failing trainer": "fitting pca8 failed (exit 1)"}[case]
    assert needle in r.stderr
    assert not any((tmp_path / "out").glob("*.exr"))
    if case == "failing trainer":   # its log is kept and named; no asset, nothing half-written
        log = next(cache.rglob("pca8-*.failed.log"))
        assert str(log) in r.stderr
        assert not list(cache.rglob("*.nbtf")) and not list(cache.rglob("*.tmp-*"))
