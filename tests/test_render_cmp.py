"""render_cmp.py end to end (bpy module), its bad-input errors, interruption, and the demo command."""

from __future__ import annotations

import json
import pathlib
import signal
import subprocess
import sys
import time

import pytest

ROOT = pathlib.Path(__file__).resolve().parent.parent
PY = sys.executable

pytest.importorskip("bpy")


def run(cmd, **kw):
    return subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=kw.pop("timeout", 300), **kw)


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    """A tiny synthetic fabric with a PCA and a neural asset."""
    d = tmp_path_factory.mktemp("cmp")
    src = d / "src"
    assert run([PY, "-m", "trainer", "synth", str(src), "--size", "8", "--sampling", "ubo2014:every=8"]).returncode == 0
    for name, extra in (("pca4", ["--method", "pca", "--latent", "4"]),
                        ("n4", ["--method", "neural", "--latent", "4", "--layers", "2", "--width", "16",
                                "--max-minutes", "0.05"])):
        r = run([PY, "-m", "trainer", "fit", str(src), str(d / f"{name}.nbtf"), *extra, "--holdout", "0.2"])
        assert r.returncode == 0, r.stderr
    return d


def cmp_cmd(small, out, *extra):
    return [PY, "render_cmp.py", "--", "--src", str(small / "src"), "--asset", str(small / "pca4.nbtf"),
            "--asset", str(small / "n4.nbtf"), "--samples", "2", "--resolution", "48x36", "--out", str(out), *extra]


def test_render_cmp_writes_images_errors_sheet_and_report(small, tmp_path):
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
    assert (out / "table.md").read_text().count("|") > 20
    assert (out / "render" / "contact_sheet.png").is_file()
