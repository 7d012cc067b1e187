"""The extension registers, unregisters and registers again cleanly; the panel draws; the zip builds."""

from __future__ import annotations

import os
import pathlib
import subprocess
import sys
import zipfile

import pytest

bpy = pytest.importorskip("bpy")

import addon_env  # noqa: E402

ROOT = addon_env.ROOT

IDNAMES = ("import_btf", "train", "cancel_training", "load_asset", "build_material", "update_lights",
           "remove_material", "save_to_library", "apply_from_library")


def handler_snapshot() -> dict:
    h = bpy.app.handlers
    return {name: list(getattr(h, name)) for name in dir(h)
            if not name.startswith("_") and isinstance(getattr(h, name), list)}


def types_snapshot() -> set[str]:
    return {name for name in dir(bpy.types) if name.startswith(("NBTF", "nbtf"))}


def ops_snapshot() -> set[str]:
    return set(dir(bpy.ops.nbtf))


def test_register_unregister_register_leaks_nothing():
    pkg = addon_env.package()
    registration = addon_env.submodule("blender_addon.registration")
    timers = addon_env.submodule("blender_addon.timers")
    if hasattr(bpy.types.Material, "nbtf"):
        pkg.unregister()
    handlers0, types0, ops0 = handler_snapshot(), types_snapshot(), ops_snapshot()
    assert not hasattr(bpy.types.Material, "nbtf")

    pkg.register()
    assert hasattr(bpy.types.Material, "nbtf")
    for name in IDNAMES:
        assert hasattr(bpy.ops.nbtf, name), name
        assert getattr(bpy.ops.nbtf, name).idname() == f"NBTF_OT_{name}"
    assert {"NBTF_PT_material", "NBTF_PT_view3d"} <= types_snapshot()
    assert addon_env.submodule("blender_addon.properties").NBTF_MaterialSettings.is_registered
    assert bpy.types.NBTF_PT_material.bl_label == bpy.types.NBTF_PT_view3d.bl_label == "Neural BTF"
    assert bpy.types.NBTF_PT_material.bl_context == "material"
    assert bpy.types.NBTF_PT_view3d.bl_category == "Neural BTF"

    # a timer that is running at unregister time is removed too
    timers.track(bpy.data.materials.new("tmp"), _FakeRunner())
    assert bpy.app.timers.is_registered(timers.tick)
    pkg.unregister()
    assert not bpy.app.timers.is_registered(timers.tick)
    assert not hasattr(bpy.types.Material, "nbtf")
    assert types_snapshot() == types0
    assert all(not cls.is_registered for cls in registration.CLASSES)
    assert handler_snapshot() == handlers0
    assert ops_snapshot() == ops0

    pkg.register()  # again, same process
    assert hasattr(bpy.types.Material, "nbtf") and all(cls.is_registered for cls in registration.CLASSES)
    # exactly one handler, once: the light-linking sync (handlers.py)
    assert handler_snapshot() == {**handlers0, "depsgraph_update_post": [
        *handlers0["depsgraph_update_post"], addon_env.submodule("blender_addon.handlers").sync_light_linking]}
    pkg.unregister()
    assert types_snapshot() == types0 and handler_snapshot() == handlers0
    pkg.register()  # leave it registered for the other tests in this process


class _FakeRunner:
    def __init__(self):
        self.cancelled = False

    def cancel(self):
        self.cancelled = True

    def poll(self):
        raise AssertionError("not polled in this test")


def test_buttons_are_disabled_where_an_action_cannot_run():
    addon_env.register()
    addon_env.fresh_scene(with_plane=False)
    for name in IDNAMES:
        if name == "apply_from_library":
            continue
        assert not getattr(bpy.ops.nbtf, name).poll(), name  # nothing selected: nothing can run
    addon_env.fresh_scene()
    assert bpy.ops.nbtf.import_btf.poll() and bpy.ops.nbtf.load_asset.poll()
    assert not bpy.ops.nbtf.train.poll()  # no source yet
    assert not bpy.ops.nbtf.build_material.poll()  # no asset yet
    assert not bpy.ops.nbtf.cancel_training.poll()  # nothing running


def _icons() -> set[str]:
    return {e.identifier for e in bpy.types.UILayout.bl_rna.functions["label"].parameters["icon"].enum_items}


class RecordingLayout:
    """Stands in for bpy.types.UILayout: records every call, checks prop() names and icons exist."""

    def __init__(self, log):
        self.log = log
        self.enabled = True
        self.alignment = "EXPAND"
        self.scale_y = 1.0
        self.use_property_split = False

    def _child(self, *a, **k):
        return RecordingLayout(self.log)

    row = column = box = grid_flow = split = _child

    @staticmethod
    def _check_icon(k):
        assert k.get("icon", "NONE") in _icons(), k["icon"]

    def prop(self, data, name, **k):
        assert name in data.bl_rna.properties, name
        self._check_icon(k)
        self.log.append(("prop", name, self.enabled))

    def label(self, text="", **k):
        self._check_icon(k)
        self.log.append(("label", text))

    def operator(self, idname, **k):
        self._check_icon(k)
        module, _, name = idname.partition(".")
        assert hasattr(getattr(bpy.ops, module), name), idname
        self.log.append(("operator", idname, self.enabled))

    def operator_menu_enum(self, idname, prop, **k):
        self._check_icon(k)
        module, _, name = idname.partition(".")
        rna = getattr(getattr(bpy.ops, module), name).get_rna_type()
        assert prop in rna.properties, prop
        self.log.append(("operator_menu_enum", idname, prop))

    def progress(self, factor=0.0, type="BAR", text=""):
        assert 0.0 <= factor <= 1.0 and type in ("BAR", "RING")
        self.log.append(("progress", factor, text))


def test_panel_draws_every_state():
    addon_env.register()
    panels = addon_env.submodule("blender_addon.panels")
    assert "progress" in bpy.types.UILayout.bl_rna.functions  # the API the progress bar uses (4.0+)
    params = bpy.types.UILayout.bl_rna.functions["progress"].parameters
    assert {"factor", "type", "text"} <= set(params.keys())

    obj = addon_env.fresh_scene()
    log: list = []
    panels.draw_settings(RecordingLayout(log), bpy.context)
    assert ("operator", "nbtf.import_btf", True) in log

    mat = bpy.data.materials.new("m")
    obj.data.materials.append(mat)
    s = mat.nbtf
    s.source_path, s.source_width, s.source_height, s.texel_size_mm = "/x/src.btf", 64, 32, 0.1
    s.use_crop, s.training_state, s.training_progress = True, "RUNNING", 0.4
    s.training_eta_s, s.training_loss, s.training_psnr_db = 75, 0.01, 27.14
    s.status, s.status_level = "Training failed: boom", "ERROR"
    log = []
    panels.draw_settings(RecordingLayout(log), bpy.context)
    progress = [e for e in log if e[0] == "progress"]
    assert progress and progress[0][1] == pytest.approx(0.4)
    # dB, the unit of the held-out error shown after training; the trainer's internal loss is not shown
    assert "ETA 1:15" in progress[0][2] and "PSNR 27.1 dB" in progress[0][2] and "loss" not in progress[0][2]
    assert ("label", "Tile size: from the asset at Build") in log   # tile_size 0: set by Load Asset / Build
    assert ("label", "Training failed: boom") in log
    for name in ("preset", "representation", "lighting_mode", "tile_size", "crop_width", "train_fallback"):
        assert any(e[0] == "prop" and e[1] == name for e in log), name
    # closure mode (the default) models no light: no key light to pick, and a line saying Cycles lights it
    assert s.lighting_mode == "CLOSURE" and not any(e[0] == "prop" and e[1] == "key_light" for e in log)
    assert any(e[0] == "label" and "Lit by the renderer" in e[1] for e in log)
    # and which back end renders it: the OSL closures, or the node group without OSL / in EEVEE
    scene = bpy.context.scene
    scene.render.engine, scene.cycles.device, scene.cycles.shading_system = "CYCLES", "CPU", True
    assert panels.backend_line(scene).startswith("Cycles OSL")
    scene.cycles.shading_system = False
    assert "node group" in panels.backend_line(scene)
    scene.render.engine = "BLENDER_EEVEE"
    assert panels.backend_line(scene).startswith("EEVEE: the closure node group")
    scene.render.engine = "CYCLES"
    s.lighting_mode = "KEY_LIGHTS"
    log = []
    panels.draw_settings(RecordingLayout(log), bpy.context)
    assert any(e[0] == "prop" and e[1] == "key_light" for e in log)
    assert not any(e[0] == "prop" and e[1] == "exclude_whole_object" for e in log)   # one material: no choice
    other = bpy.data.materials.new("Other")
    obj.data.materials.append(other)     # a second slot: light linking would darken it, the panel says so
    log = []
    panels.draw_settings(RecordingLayout(log), bpy.context)
    assert any(e[0] == "label" and "Other would lose the modeled lights" in e[1] for e in log)
    assert any(e[0] == "prop" and e[1] == "exclude_whole_object" for e in log)
    obj.data.materials.pop()
    s.lighting_mode = "CLOSURE"

    s.training_state, s.training_log = "FAILED", "Traceback (most recent call last):\nMemoryError: boom"
    log = []
    panels.draw_settings(RecordingLayout(log), bpy.context)
    assert ("label", "MemoryError: boom") in log and not any(e[0] == "progress" for e in log)


def test_preset_tooltips_show_the_numbers():
    addon_env.register()
    presets = addon_env.submodule("blender_addon.presets")
    prop = bpy.types.Material.bl_rna.properties["nbtf"].fixed_type.bl_rna.properties["preset"]
    items = {e.identifier: e for e in prop.enum_items}
    assert set(items) == {"FAST", "BALANCED", "ACCURATE"}
    assert prop.default == presets.DEFAULT_PRESET
    for key, p in presets.PRESETS.items():
        desc = items[key].description
        assert f"decoder {p['layers']} x {p['width']}" in desc
        assert f"{p['max_steps']:,} + {p['lobe_steps']:,} lobe steps (at most {p['max_minutes']:g} min)" in desc
        # a figure is quoted only where bench_presets.py measured it with this budget; else the tooltip says so
        if p["psnr_db"] is not None:
            assert f"held-out PSNR {p['psnr_db']:.1f} dB" in desc
        else:
            assert "held-out PSNR with this budget not measured" in desc
        if p["closure_x_principled"] is not None:
            assert f"~{p['closure_x_principled']:.1f} x a Principled BSDF's render cost" in desc
        else:
            assert "render cost not measured" in desc
        if p.get("nodes_x_principled") is not None:
            assert f"GPU/EEVEE node group ~{p['nodes_x_principled']:.1f} x Principled (SVM)" in desc
        if p.get("nodes_psnr_db") is not None:
            assert f"{p['nodes_psnr_db']:.1f} dB as the node group" in desc


def test_interpreter_detection(tmp_path):
    prefs = addon_env.submodule("blender_addon.preferences")
    venv_py = tmp_path / ".venv" / "bin" / "python"
    venv_py.parent.mkdir(parents=True)
    venv_py.write_text("#!/bin/sh\n")
    venv_py.chmod(0o755)
    assert prefs.detect_trainer_python(tmp_path)[0] == str(venv_py)
    other = tmp_path / "other"
    other.mkdir()
    py, why = prefs.detect_trainer_python(other, which=lambda n: "/usr/bin/python3" if n == "python3" else None)
    assert py == "/usr/bin/python3" and "PATH" in why
    py, why = prefs.detect_trainer_python(other, which=lambda n: None, blender_python="/blender/python")
    assert py == "/blender/python" and "torch" in why
    # the preference wins when set
    addon_env.register()
    p = addon_env.enable_preferences(trainer_python="/opt/trainer/bin/python")
    assert prefs.trainer_python()[0] == "/opt/trainer/bin/python"
    p.trainer_python = ""
    assert prefs.trainer_python()[0] == prefs.detect_trainer_python()[0]


def _blender_ext() -> pathlib.Path:
    return (pathlib.Path(bpy.utils.resource_path("LOCAL")) / "scripts" / "addons_core" / "bl_pkg" / "cli"
            / "blender_ext.py")


def _build_extension(tmp_path) -> pathlib.Path:
    """The extension built by Blender's own tool into ``tmp_path/dist`` (which it returns); the build must succeed."""
    out = tmp_path / "dist"
    out.mkdir()
    r = subprocess.run([sys.executable, str(_blender_ext()), "build", "--source-dir", str(ROOT),
                        "--output-dir", str(out)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    return out


def test_extension_zip_builds_with_blenders_tool(tmp_path):
    out = _build_extension(tmp_path)
    zips = list(out.glob("*.zip"))
    assert len(zips) == 1, zips
    names = zipfile.ZipFile(zips[0]).namelist()
    for required in ("__init__.py", "blender_manifest.toml", "blender_addon/registration.py",
                     "blender_addon/runner.py", "trainer/__init__.py", "trainer/formats/__init__.py",
                     "trainer/identity.py", "trainer/core/asset.py", "trainer/fitting/pca.py",
                     "trainer/training/neural.py", "trainer/commands/cli.py", "trainer/synth/ground_truth.py",
                     "blender_addon/trainer_setup.py", "trainer/requirements.txt"):
        assert required in names, required
    assert any(n.startswith("osl/") for n in names)
    for forbidden in ("tests/", ".venv/", ".git/", "benchmarks/", "__pycache__/", ".pytest_cache/"):
        assert not any(n.startswith(forbidden) or f"/{forbidden}" in n for n in names), forbidden
    _assert_no_comparison(names)


def _assert_no_comparison(names: list[str]) -> None:
    """render_cmp.py and its package are a development tool, not the add-on (blender_manifest.toml)."""
    assert (ROOT / "blender_addon" / "comparison" / "cli.py").is_file()   # there to leave out
    assert "render_cmp.py" not in names
    assert not any(n.startswith("blender_addon/comparison") for n in names), \
        [n for n in names if "comparison" in n]
    assert "trainer/identity.py" in names and "blender_addon/material.py" in names


def test_make_extension_builds_on_a_fresh_copy(tmp_path):
    """``make extension`` (the README's command) on a copy of the tracked files, which has no dist/ (Blender's
    tool does not create it); the venv's setup step is skipped (``-o``), the interpreter is this one."""
    import shutil
    if shutil.which("make") is None or shutil.which("git") is None:
        pytest.skip("needs make and git")
    files = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True).stdout
    copy = tmp_path / "clone"
    for rel in filter(None, files.decode().split("\0")):
        if (ROOT / rel).is_file():
            (copy / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ROOT / rel, copy / rel)
    (copy / "render_cmp_cache" / "x").mkdir(parents=True)      # a comparison run's cache: not packaged
    (copy / "render_cmp_cache" / "x" / "big.exr").write_bytes(b"0" * 1000)
    assert not (copy / "dist").exists()
    r = subprocess.run(["make", "-o", ".venv/.installed", "extension", f"PY={sys.executable}"], cwd=copy,
                       capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, r.stdout + r.stderr
    zips = list((copy / "dist").glob("neural_btf-*.zip"))
    assert len(zips) == 1, zips
    names = zipfile.ZipFile(zips[0]).namelist()
    assert "blender_manifest.toml" in names and not any(n.startswith("render_cmp_cache/") for n in names)
    _assert_no_comparison(names)


INSTALL_SCRIPT = r'''
import importlib, sys, bpy, addon_utils
r = bpy.ops.extensions.package_install_files(filepath=sys.argv[1], repo="user_default", enable_on_install=True)
assert r == {"FINISHED"}, r
mod = "bl_ext.user_default.neural_btf"
assert mod in bpy.context.preferences.addons, [a.module for a in bpy.context.preferences.addons]
assert hasattr(bpy.ops.nbtf, "train") and hasattr(bpy.types.Material, "nbtf")
prefs = bpy.context.preferences.addons[mod].preferences
assert type(prefs).__name__ == "NBTF_AddonPreferences"
assert sys.modules[mod + ".blender_addon.preferences"].trainer_python()[0]
assert importlib.import_module(mod + ".trainer.formats").open_btf  # the bundled trainer imports relatively
addon_utils.disable(mod)
assert not hasattr(bpy.types.Material, "nbtf")
print("INSTALLED-OK")
'''


def test_built_zip_installs_and_enables_as_an_extension(tmp_path):
    """Blender's own installer takes the zip, enables it (registers) and disables it (unregisters)."""
    out = _build_extension(tmp_path)
    script = tmp_path / "install.py"
    script.write_text(INSTALL_SCRIPT)
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(tmp_path / "user"))  # never the real user config
    r = subprocess.run([sys.executable, str(script), str(next(out.glob("*.zip")))], capture_output=True,
                       text=True, timeout=120, env=env, cwd=tmp_path)
    assert r.returncode == 0 and "INSTALLED-OK" in r.stdout, r.stdout + r.stderr


def test_preferences_draw_shows_the_detected_interpreter():
    addon_env.register()
    addon_env.fresh_scene(with_plane=False)
    prefs = addon_env.enable_preferences(trainer_python="")
    log: list = []

    class Proxy:  # the real preferences, with a recording layout (UILayout cannot be made headless)
        layout = RecordingLayout(log)

        def __getattr__(self, name):
            return getattr(prefs, name)

    Proxy.bl_rna = prefs.bl_rna
    type(prefs).draw(Proxy(), bpy.context)
    props = [e[1] for e in log if e[0] == "prop"]
    assert props[:2] == ["trainer_python", "setup_folder"]   # the interpreter, then its check and Set Up Trainer
    assert props[-2:] == ["hang_timeout_s", "library_path"]
    detected = addon_env.submodule("blender_addon.preferences").detect_trainer_python()
    assert any(e[0] == "label" and detected[0] in e[1] for e in log)
