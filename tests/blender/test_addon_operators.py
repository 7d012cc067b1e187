"""Every nbtf.* operator on a fresh scene, with the failure paths: each failure is reported and
leaves the scene unchanged (same objects, materials, images, ... counts)."""

from __future__ import annotations

import json
import os
import pathlib
import shutil
import subprocess
import sys
import textwrap

import pytest

bpy = pytest.importorskip("bpy")

import addon_env  # noqa: E402
from addon_env import expect_failure  # noqa: E402

ROOT = addon_env.ROOT


def trainer_cli(*args, timeout=240):
    r = subprocess.run([sys.executable, "-m", "trainer", *args], cwd=ROOT, capture_output=True, text=True,
                       timeout=timeout, env=dict(os.environ, OMP_NUM_THREADS="2"))
    assert r.returncode == 0, r.stdout + r.stderr
    return r


@pytest.fixture(scope="session")
def btf_source(tmp_path_factory):
    """An 8 x 8 synthetic fabric, every 8th UBO2014 configuration, as an image folder."""
    out = tmp_path_factory.mktemp("btf") / "fabric"
    trainer_cli("synth", str(out), "--size", "8", "--sampling", "ubo2014:every=8")
    return out


@pytest.fixture(scope="session")
def neural_asset(btf_source, tmp_path_factory):
    """A tiny neural asset trained by the real trainer (about 10 s)."""
    out = tmp_path_factory.mktemp("asset") / "fabric.nbtf"
    trainer_cli("fit", str(btf_source), str(out), "--method", "neural", "--latent", "4", "--layers", "1",
                "--width", "8", "--max-minutes", "0.03", "--seed", "0")
    return out


@pytest.fixture
def scene():
    addon_env.register()
    obj = addon_env.fresh_scene()
    addon_env.enable_preferences()  # factory settings dropped the add-on entry
    return obj


def add_sun(name="Sun", energy=3.0):
    data = bpy.data.lights.new(name, "SUN")
    data.energy = energy
    obj = bpy.data.objects.new(name, data)
    bpy.context.scene.collection.objects.link(obj)
    obj.location = (0, 0, 3)
    return obj


def fake_interpreter(tmp_path, body: str) -> str:
    """An executable that stands in for `python` and runs ``body`` with argv = [-m, trainer, fit, SRC, OUT, ...]."""
    path = tmp_path / "fake-python"
    path.write_text(f"#!{sys.executable}\n" + textwrap.dedent(body))
    path.chmod(0o755)
    return str(path)


def run_timers(material, timeout_s=30.0):
    """Tick the timer (bpy.app.timers do not fire without an event loop) until the training finished."""
    import time
    timers = addon_env.submodule("blender_addon.timers")
    deadline = time.monotonic() + timeout_s
    while timers.is_training(material) and time.monotonic() < deadline:
        timers.tick()
        time.sleep(0.05)
    assert not timers.is_training(material)
    return material.nbtf


# -- import_btf ---------------------------------------------------------------------------------
def test_import_btf_reads_metadata(scene, btf_source, monkeypatch):
    """Import reads the header only (the UI never waits on the texels): no texel value is read."""
    dataset = addon_env.submodule("trainer.core.dataset")
    formats = addon_env.submodule("trainer.formats")
    formats.open_btf(btf_source)          # every reader's Dataset class is defined (imported) by now

    def no_values(*_a, **_k):
        raise AssertionError("import read texel values")

    def every(cls):
        yield cls
        for sub in cls.__subclasses__():
            yield from every(sub)

    for cls in every(dataset.Dataset):
        for name in ("_gather", "_block"):
            if name in vars(cls):
                monkeypatch.setattr(cls, name, no_values)
    assert bpy.ops.nbtf.import_btf(filepath=str(btf_source / "btf.json")) == {"FINISHED"}
    monkeypatch.undo()
    mat = scene.active_material
    assert mat is not None
    s = mat.nbtf
    assert s.source_width == 8 and s.source_height == 8
    assert "8 x 8 texels" in s.source_summary and "configurations" in s.source_summary
    assert "as float32" in s.source_summary  # memory
    assert s.status_level == "INFO"
    # a second import reuses the material
    n = len(bpy.data.materials)
    assert bpy.ops.nbtf.import_btf(filepath=str(btf_source)) == {"FINISHED"}
    assert len(bpy.data.materials) == n


def test_import_the_synthetic_default(scene, tmp_path):
    addon_env.enable_preferences(work_folder=str(tmp_path / "work"))
    assert bpy.ops.nbtf.import_btf(synthetic="fabric") == {"FINISHED"}
    s = scene.active_material.nbtf
    assert s.source_path == str(tmp_path / "work" / "synthetic" / "synthetic_fabric_32.btf")   # the visible folder
    assert os.path.isfile(s.source_path)
    assert s.source_width == 32 and "2,601 configurations" in s.source_summary
    written = os.stat(s.source_path).st_mtime_ns
    assert bpy.ops.nbtf.import_btf(synthetic="fabric") == {"FINISHED"}  # written once, then reused
    assert os.stat(s.source_path).st_mtime_ns == written
    assert not [p for p in os.listdir(os.path.dirname(s.source_path)) if ".tmp" in p]   # atomic: no temp left


@pytest.mark.parametrize("content, match", [
    (b"!DFMF08FCgarbage" + bytes(40), ".btf"),
    (b"", "empty"),
    (b"\x00\x01not a btf at all", "signature"),
])
def test_import_corrupt_btf_reports_and_changes_nothing(scene, tmp_path, content, match):
    bad = tmp_path / "bad.btf"
    bad.write_bytes(content)
    expect_failure(bpy.ops.nbtf.import_btf, match, filepath=str(bad))
    assert scene.active_material is None


def test_import_missing_file(scene, tmp_path):
    expect_failure(bpy.ops.nbtf.import_btf, "no such file", filepath=str(tmp_path / "nothing.btf"))


# -- train and cancel_training ------------------------------------------------------------------
def _imported(scene, btf_source):
    assert bpy.ops.nbtf.import_btf(filepath=str(btf_source)) == {"FINISHED"}
    return scene.active_material


def test_train_with_missing_interpreter(scene, btf_source, tmp_path):
    mat = _imported(scene, btf_source)
    addon_env.enable_preferences(trainer_python=str(tmp_path / "nowhere" / "python"))
    expect_failure(bpy.ops.nbtf.train, "interpreter not found")
    assert mat.nbtf.status_level == "ERROR" and "interpreter not found" in mat.nbtf.status
    assert mat.nbtf.training_state == "IDLE"
    assert bpy.ops.nbtf.train.poll()  # can retry after fixing the preference


def test_train_crash_mid_run_is_reported(scene, btf_source, tmp_path):
    mat = _imported(scene, btf_source)
    addon_env.enable_preferences(trainer_python=fake_interpreter(tmp_path, """
        import json, sys, time
        print(json.dumps({"event": "progress", "fraction": 0.3, "loss": 0.5, "eta_s": 9, "message": "training"}),
              file=sys.stderr, flush=True)
        time.sleep(0.2)
        raise MemoryError("out of memory in the decoder")
    """))
    before = addon_env.scene_counts()
    assert bpy.ops.nbtf.train() == {"FINISHED"}  # started: non-blocking
    assert mat.nbtf.training_state == "RUNNING"
    assert not bpy.ops.nbtf.train.poll() and bpy.ops.nbtf.cancel_training.poll()
    s = run_timers(mat)
    assert s.training_state == "FAILED" and s.status_level == "ERROR"
    assert "crashed" in s.status and "out of memory in the decoder" in s.status
    assert "Traceback" in s.training_log or "MemoryError" in s.training_log
    assert addon_env.scene_counts() == before
    assert s.asset_path == ""


def test_train_user_error_message_reaches_the_ui(scene, btf_source, tmp_path):
    mat = _imported(scene, btf_source)
    addon_env.enable_preferences(trainer_python=fake_interpreter(tmp_path, """
        import sys
        print("error: crop 0,0,99,99 lies outside the 8 x 8 texture", file=sys.stderr)
        sys.exit(2)
    """))
    assert bpy.ops.nbtf.train() == {"FINISHED"}
    s = run_timers(mat)
    assert s.training_state == "FAILED"
    assert s.status == "Training failed: crop 0,0,99,99 lies outside the 8 x 8 texture"


def test_train_success_updates_progress_and_asset(scene, btf_source, neural_asset, tmp_path):
    mat = _imported(scene, btf_source)
    mat.nbtf.train_fallback = False   # the neural run alone (the chain: the next test)
    mat.nbtf.use_crop = True
    mat.nbtf.crop_width = mat.nbtf.crop_height = 4
    log = tmp_path / "argv.txt"
    addon_env.enable_preferences(trainer_python=fake_interpreter(tmp_path, f"""
        import json, shutil, sys, time
        open({str(log)!r}, "w").write("\\n".join(sys.argv[1:]))
        out = sys.argv[5]
        for i in range(4):
            print(json.dumps({{"event": "progress", "fraction": (i + 1) / 4, "loss": 0.1 / (i + 1), "eta_s": 3 - i,
                              "psnr_db": 20.0 + i, "message": "training neural"}}), file=sys.stderr, flush=True)
            time.sleep(0.1)
        shutil.copytree({str(neural_asset)!r}, out, dirs_exist_ok=True)
        print(json.dumps({{"event": "done", "asset": out}}), file=sys.stderr, flush=True)
    """))
    assert bpy.ops.nbtf.train() == {"FINISHED"}
    s = run_timers(mat)
    assert s.training_state == "DONE", s.status
    assert s.training_progress == 1.0 and s.training_loss == pytest.approx(0.025)
    assert s.training_psnr_db == pytest.approx(23.0)   # what the panel shows instead of the loss
    assert s.asset_path.endswith("fabric_neural_balanced.nbtf") and os.path.isdir(s.asset_path)
    # the PCA fallback of the same source and preset goes to its own folder: it never overwrites this one
    s.representation = "PCA"
    operators = addon_env.submodule("blender_addon.operators")
    assert operators.training_output(s, bpy.context).endswith("fabric_pca_balanced.nbtf")
    s.representation = "NEURAL"
    assert "neural, k = 4" in s.asset_summary
    # stored size, compression and the held-out error of the default validation split, from the manifest
    summ = json.loads((pathlib.Path(s.asset_path) / "manifest.json").read_text())["summary"]
    assert s.asset_numbers.startswith(f"{summ['stored_bytes'] / 1024:.1f} KiB stored, ")
    assert f"held-out {summ['holdout_psnr_db']:.1f} dB" in s.asset_numbers
    argv = log.read_text().split("\n")
    assert argv[:3] == ["-m", "trainer", "fit"] and argv[3] == str(btf_source)
    assert argv[argv.index("--crop") + 1] == "0,0,4,4" and "--progress-jsonl" in argv
    # the Balanced preset, by name: the trainer holds its architecture and budgets (trainer/core/architecture.py)
    assert argv[argv.index("--preset") + 1] == "balanced"


def test_cancel_training(scene, btf_source, tmp_path):
    mat = _imported(scene, btf_source)
    addon_env.enable_preferences(trainer_python=fake_interpreter(tmp_path, """
        import json, sys, time
        while True:
            print(json.dumps({"event": "progress", "fraction": 0.1}), file=sys.stderr, flush=True)
            time.sleep(0.1)
    """))
    assert bpy.ops.nbtf.train() == {"FINISHED"}
    timers = addon_env.submodule("blender_addon.timers")
    proc = timers.runner_for(mat)._proc
    assert bpy.ops.nbtf.cancel_training() == {"FINISHED"}
    s = run_timers(mat, 15)
    assert s.training_state == "CANCELLED" and s.status_level == "WARNING"
    assert proc.poll() is not None
    assert not bpy.ops.nbtf.cancel_training.poll()


@pytest.mark.skipif("--progress-jsonl" not in (ROOT / "trainer" / "commands" / "cli_fit.py").read_text(errors="replace")
                    if (ROOT / "trainer" / "commands" / "cli_fit.py").exists() else True,
                    reason="needs `python -m trainer fit --progress-jsonl` "
                           "(the lead adds it to trainer/commands/cli_fit.py)")
def test_train_with_the_real_trainer(scene, btf_source):
    mat = _imported(scene, btf_source)
    mat.nbtf.preset = "FAST"
    mat.nbtf.representation = "PCA"
    addon_env.enable_preferences(trainer_python=sys.executable)
    assert bpy.ops.nbtf.train() == {"FINISHED"}
    s = run_timers(mat, 120)
    assert s.training_state == "DONE", s.status
    assert "pca" in s.asset_summary


# the Fast preset with a budget of seconds: the command, the flags and the events are the real ones
TINY_PRESET = {"label": "Fast", "latent": 4, "layers": 1, "width": 8, "max_minutes": 2.0, "max_steps": 12,
               "lobe_steps": 2, "holdout": 0.05, "lobe_layers": 1, "lobe_width": 8, "lobe_ramps": 1}


def test_neural_training_with_the_real_trainer(scene, btf_source, monkeypatch):
    """Train (neural, then its PCA fallback) through the operator with the real trainer (this interpreter,
    ``python -m trainer fit ... --progress-jsonl``) and a preset of 12 + 2 lobe steps, the timer pumped by
    hand: the add-on parses the real progress events, reads the real asset and the fallback (about 15 s)."""
    import time
    presets = addon_env.submodule("blender_addon.presets")
    monkeypatch.setitem(presets.PRESETS, "FAST", TINY_PRESET)
    mat = _imported(scene, btf_source)
    mat.nbtf.preset = "FAST"
    mat.nbtf.representation = "NEURAL"
    mat.nbtf.train_fallback = True
    addon_env.enable_preferences(trainer_python=sys.executable)
    timers = addon_env.submodule("blender_addon.timers")
    t0 = time.monotonic()
    assert bpy.ops.nbtf.train() == {"FINISHED"}
    assert mat.nbtf.training_state == "RUNNING"
    seen = {"progress": [], "psnr": [], "roles": set()}
    deadline = time.monotonic() + 90.0
    while timers.is_training(mat) and time.monotonic() < deadline:
        trainer = timers.runner_for(mat)
        seen["roles"].add(getattr(trainer, "role", None))
        timers.tick()
        if mat.nbtf.training_state == "RUNNING" and getattr(trainer, "role", None) == "main":
            seen["progress"].append(mat.nbtf.training_progress)
            seen["psnr"].append(mat.nbtf.training_psnr_db)
        time.sleep(0.05)
    s = mat.nbtf
    assert not timers.is_training(mat), f"still training after 90 s: {s.status}"
    assert s.training_state == "DONE", s.status + "\n" + s.training_log
    assert seen["roles"] == {"main", "fallback"}             # the neural run, then the PCA fallback
    # the real progress events reached the panel: fractions (per stage: decoder, then lobes) and, from the
    # validation checks, dB
    assert any(0.0 < f < 1.0 for f in seen["progress"]), seen["progress"]
    assert s.training_progress == 1.0
    assert any(v > 0 for v in seen["psnr"]), seen["psnr"]
    # the neural asset, with the preset's budget, and its fallback beside it
    assert s.asset_path.endswith("fabric_neural_fast.nbtf") and os.path.isdir(s.asset_path), s.asset_path
    man = json.loads((pathlib.Path(s.asset_path) / "manifest.json").read_text())
    assert man["method"] == "neural" and man["k"] == 4
    fit = man["training"]["fit"]
    assert fit["steps"] == 12 and fit["config"]["hidden"] == [8], fit
    assert fit["lobes"]["steps"] == 2 and {"lobe_decoder", "closure_tables"} <= set(man["files"])
    assert man["training"]["options"]["seed"] == s.seed and man["training"]["options"]["holdout"] == 0.05
    assert "neural, k = 4" in s.asset_summary and "held-out" in s.asset_numbers
    assert s.fallback_asset_path.endswith("fabric_pca_fast.nbtf") and os.path.isdir(s.fallback_asset_path)
    assert json.loads((pathlib.Path(s.fallback_asset_path) / "manifest.json").read_text())["method"] == "pca"
    print(f"real neural training through the operator: {time.monotonic() - t0:.1f} s")


# -- load_asset, build_material, update_lights --------------------------------------------------
def test_load_asset(scene, neural_asset):
    assert bpy.ops.nbtf.load_asset(filepath=str(neural_asset / "manifest.json")) == {"FINISHED"}
    s = scene.active_material.nbtf
    assert s.asset_path == str(neural_asset) and s.representation == "NEURAL"
    assert "neural, k = 4, 8 x 8 texels, closures" == s.asset_summary   # fit adds the lobe decoder


@pytest.fixture
def broken_asset(neural_asset, tmp_path):
    broken = tmp_path / "broken.nbtf"
    shutil.copytree(neural_asset, broken)
    for exr in broken.glob("latents_*.exr"):
        exr.unlink()
    return broken


def test_load_asset_with_missing_latents(scene, broken_asset):
    expect_failure(bpy.ops.nbtf.load_asset, "latents", filepath=str(broken_asset))
    assert scene.active_material is None


def test_build_material_with_missing_latents(scene, neural_asset, broken_asset):
    add_sun()
    assert bpy.ops.nbtf.load_asset(filepath=str(neural_asset)) == {"FINISHED"}
    mat = scene.active_material
    mat.nbtf.asset_path = str(broken_asset)  # the files went missing after loading
    expect_failure(bpy.ops.nbtf.build_material, "latents")
    assert mat.nbtf.status_level == "ERROR"


def test_build_material_without_lights_is_reported(scene, neural_asset):
    assert bpy.ops.nbtf.load_asset(filepath=str(neural_asset)) == {"FINISHED"}
    scene.active_material.nbtf.lighting_mode = "KEY_LIGHTS"   # the mode that models lights
    expect_failure(bpy.ops.nbtf.build_material, "light")


def test_trained_asset_builds_closures_by_default_without_lights(scene, neural_asset):
    """fit's default asset carries the lobe decoder: Build Material gives closure mode, no light needed."""
    assert bpy.ops.nbtf.load_asset(filepath=str(neural_asset)) == {"FINISHED"}
    s = scene.active_material.nbtf
    assert s.lighting_mode == "CLOSURE"
    assert bpy.ops.nbtf.build_material() == {"FINISHED"}
    built = scene.active_material
    assert built["nbtf_mode"] == "closure" and "closures" in built.nbtf.status
    assert "NBTF Closures" in built.node_tree.nodes and "NBTF Decoder" not in built.node_tree.nodes


def test_fit_closures_adds_the_lobe_decoder_then_builds_closures(scene, btf_source, tmp_path):
    """An asset without a lobe decoder: closure mode says how to get one; Fit Closures gets it."""
    old = tmp_path / "nolobes.nbtf"
    trainer_cli("fit", str(btf_source), str(old), "--latent", "4", "--layers", "1", "--width", "8",
                "--max-minutes", "0.02", "--no-lobes")
    mat = _imported(scene, btf_source)
    addon_env.enable_preferences(trainer_python=sys.executable)   # not whatever python3 is on PATH
    assert bpy.ops.nbtf.load_asset(filepath=str(old)) == {"FINISHED"}
    s = mat.nbtf
    assert s.asset_summary.endswith("no closures") and s.lighting_mode == "KEY_LIGHTS"
    s.lighting_mode = "CLOSURE"
    expect_failure(bpy.ops.nbtf.build_material, "Fit Closures")
    assert bpy.ops.nbtf.fit_lobes(max_minutes=0.02) == {"FINISHED"}
    s = run_timers(mat, timeout_s=120.0)
    assert s.training_state == "DONE", s.status + s.training_log
    assert s.asset_summary.endswith(", closures") and s.asset_path == str(old)
    assert bpy.ops.nbtf.build_material() == {"FINISHED"}
    assert scene.active_material["nbtf_mode"] == "closure"


def test_build_update_lights_rerun(scene, neural_asset):
    sun = add_sun()
    assert bpy.ops.nbtf.load_asset(filepath=str(neural_asset)) == {"FINISHED"}
    scene.active_material.nbtf.preset = "FAST"
    scene.active_material.nbtf.lighting_mode = "KEY_LIGHTS"
    assert bpy.ops.nbtf.build_material() == {"FINISHED"}
    built = scene.active_material
    assert built.name == "NBTF fabric"
    assert built.nbtf.asset_path == str(neural_asset) and built.nbtf.preset == "FAST"  # settings carried over
    assert any(n.type == "SCRIPT" for n in built.node_tree.nodes)
    counts = addon_env.scene_counts()
    assert bpy.ops.nbtf.build_material() == {"FINISHED"}  # re-runnable, nothing accumulates
    assert addon_env.scene_counts() == counts
    point = bpy.data.objects.new("Point", bpy.data.lights.new("Point", "POINT"))
    point.data.energy = 1.0
    bpy.context.scene.collection.objects.link(point)
    assert bpy.ops.nbtf.update_lights() == {"FINISHED"}
    assert "Point" in built.nbtf.status and sun.name in built.nbtf.status
    built.nbtf.lighting_mode = "KEY_CLOSURE"
    assert bpy.ops.nbtf.update_lights() == {"FINISHED"}
    assert built.nbtf.status == f"Lights updated: {sun.name}"  # brightest light is the key


def test_update_lights_failure_keeps_the_material(scene, neural_asset):
    sun = add_sun()
    assert bpy.ops.nbtf.load_asset(filepath=str(neural_asset)) == {"FINISHED"}
    scene.active_material.nbtf.lighting_mode = "KEY_LIGHTS"
    assert bpy.ops.nbtf.build_material() == {"FINISHED"}
    bpy.data.objects.remove(sun)
    expect_failure(bpy.ops.nbtf.update_lights, "light")


@pytest.fixture(scope="session")
def pca_asset(btf_source, tmp_path_factory):
    out = tmp_path_factory.mktemp("pca") / "fabric_pca.nbtf"
    trainer_cli("fit", str(btf_source), str(out), "--method", "pca", "--latent", "4")
    return out


def test_one_train_gives_the_neural_asset_and_its_pca_fallback(scene, btf_source, neural_asset, pca_asset,
                                                                tmp_path):
    """With PCA Fallback (the default): Train fits the neural asset, then the PCA fallback of the same preset
    and source into its own folder; the material then holds both (issue 15, item 5)."""
    mat = _imported(scene, btf_source)
    assert mat.nbtf.train_fallback
    log = tmp_path / "runs.txt"
    addon_env.enable_preferences(trainer_python=fake_interpreter(tmp_path, f"""
        import json, shutil, sys
        argv = sys.argv[1:]
        open({str(log)!r}, "a").write(" ".join(argv) + "\\n")
        out = argv[4]
        method = argv[argv.index("--method") + 1]
        shutil.copytree({str(neural_asset)!r} if method == "neural" else {str(pca_asset)!r}, out,
                        dirs_exist_ok=True)
        print(json.dumps({{"event": "done", "asset": out}}), file=sys.stderr, flush=True)
    """))
    assert bpy.ops.nbtf.train() == {"FINISHED"}
    s = run_timers(mat)
    runs = log.read_text().splitlines()
    assert len(runs) == 2 and "--method neural" in runs[0] and "--method pca" in runs[1]
    assert s.training_state == "DONE" and s.status_level == "INFO", s.status
    assert s.asset_path.endswith("fabric_neural_balanced.nbtf") and "neural" in s.asset_summary
    assert s.fallback_asset_path.endswith("fabric_pca_balanced.nbtf") and s.fallback_asset_summary.startswith("pca")
    assert "and its PCA fallback" in s.status
    # a failed neural run starts no fallback
    log.unlink()
    addon_env.enable_preferences(trainer_python=fake_interpreter(tmp_path, f"""
        import sys
        open({str(log)!r}, "a").write(" ".join(sys.argv[1:]) + "\\n")
        sys.exit(3)
    """))
    assert bpy.ops.nbtf.train() == {"FINISHED"}
    s = run_timers(mat)
    assert s.training_state == "FAILED" and len(log.read_text().splitlines()) == 1


def test_build_pca_fallback(scene, pca_asset):
    add_sun()
    assert bpy.ops.nbtf.load_asset(filepath=str(pca_asset)) == {"FINISHED"}
    s = scene.active_material.nbtf
    assert s.representation == "PCA" and s.asset_summary.startswith("pca, k = 4")
    assert bpy.ops.nbtf.build_material() == {"FINISHED"}
    built = scene.active_material
    assert built.nbtf.representation == "PCA" and "pca" in built.nbtf.status
    assert not any(n.type == "SCRIPT" for n in built.node_tree.nodes)  # SVM nodes only
    # a neural representation of a PCA asset is refused, nothing changes
    built.nbtf.representation = "NEURAL"
    expect_failure(bpy.ops.nbtf.build_material, "is a pca asset")


def test_training_of_a_deleted_material_is_cancelled(scene, btf_source, tmp_path):
    mat = _imported(scene, btf_source)
    addon_env.enable_preferences(trainer_python=fake_interpreter(tmp_path, """
        import time
        time.sleep(60)
    """))
    assert bpy.ops.nbtf.train() == {"FINISHED"}
    timers = addon_env.submodule("blender_addon.timers")
    trainer = timers.runner_for(mat)
    scene.data.materials.clear()
    bpy.data.materials.remove(mat)
    assert timers.tick() is None  # nothing left to follow: the timer removes itself
    assert trainer.wait(10).state == "cancelled"


def test_training_survives_a_new_session_uid(scene, btf_source, tmp_path):
    """Undo re-creates data-blocks (new session_uid): the training is found again by material name."""
    mat = _imported(scene, btf_source)
    addon_env.enable_preferences(trainer_python=fake_interpreter(tmp_path, """
        import json, sys, time
        time.sleep(0.3)
        print(json.dumps({"event": "progress", "fraction": 0.5}), file=sys.stderr, flush=True)
        sys.exit(3)
    """))
    assert bpy.ops.nbtf.train() == {"FINISHED"}
    timers = addon_env.submodule("blender_addon.timers")
    uid = mat.session_uid
    timers._runners[-uid] = timers._runners.pop(uid)  # what an undo step looks like to the timer
    timers._owners[-uid] = timers._owners.pop(uid)
    assert timers.is_training(mat)
    assert not bpy.ops.nbtf.train.poll()
    s = run_timers(mat)
    assert s.training_state == "FAILED" and "exit status 3" in s.status


def test_train_refuses_a_bad_crop_or_a_vanished_source(scene, btf_source, tmp_path):
    mat = _imported(scene, btf_source)
    addon_env.enable_preferences(trainer_python=sys.executable)
    mat.nbtf.use_crop = True
    mat.nbtf.crop_x, mat.nbtf.crop_width = 4, 8
    expect_failure(bpy.ops.nbtf.train, "outside the 8 x 8 source")
    mat.nbtf.use_crop = False
    mat.nbtf.source_path = str(tmp_path / "gone")
    expect_failure(bpy.ops.nbtf.train, "BTF source not found")
    assert mat.nbtf.training_state == "IDLE"


def test_train_command_line_is_accepted_by_the_real_trainer(scene, btf_source, tmp_path):
    """The operator's `fit` arguments run the real `python -m trainer fit` (PCA, Fast preset, a crop).

    A wrapper drops --progress-jsonl while trainer/commands/cli_fit.py does not know it yet; the runner then
    finds the asset at the expected path.
    """
    mat = _imported(scene, btf_source)
    mat.nbtf.preset = "FAST"
    mat.nbtf.representation = "PCA"
    mat.nbtf.use_crop = True
    mat.nbtf.crop_x, mat.nbtf.crop_y, mat.nbtf.crop_width, mat.nbtf.crop_height = 2, 2, 6, 6
    addon_env.enable_preferences(trainer_python=fake_interpreter(tmp_path, f"""
        import os, subprocess, sys
        supported = "--progress-jsonl" in open(os.path.join("trainer", "commands", "cli_fit.py")).read()
        args = [a for a in sys.argv[1:] if supported or a != "--progress-jsonl"]
        sys.exit(subprocess.call([{sys.executable!r}, *args]))
    """))
    assert bpy.ops.nbtf.train() == {"FINISHED"}
    s = run_timers(mat, 120)
    assert s.training_state == "DONE", (s.status, s.training_log)
    assert s.asset_summary == "pca, k = 8, 6 x 6 texels"
    assert bpy.ops.nbtf.load_asset(filepath=s.asset_path) == {"FINISHED"}
