"""Build Material says in one line what it changed, what renders the material in the scene's engine, or what
the artist must change so that it does not render black (issue 15, item 2)."""

from __future__ import annotations

import pytest
from bpy_scene import load


@pytest.fixture(scope="module")
def notes():
    return load("blender_addon.build_notes")


def state(notes, engine="CYCLES", osl=True, device_ok=True):
    return notes.SceneState(engine, osl, device_ok)


def test_closure_mode_names_the_back_end_and_what_changed(notes):
    text, level = notes.build_note("closure", "both", state(notes, osl=False), state(notes))
    assert level == "INFO" and text.startswith("turned on Open Shading Language; Cycles OSL renders the lobe")
    text, level = notes.build_note("closure", "both", state(notes), state(notes))
    assert level == "INFO" and "turned on" not in text
    text, level = notes.build_note("closure", "both", state(notes, "BLENDER_EEVEE", False),
                                   state(notes, "BLENDER_EEVEE", True))
    assert level == "INFO" and text.startswith("EEVEE renders the closure node group") and "turned on" not in text
    text, _ = notes.build_note("closure", "both", state(notes, device_ok=False), state(notes, device_ok=False))
    assert "closure node group (OSL does not run on this GPU" in text


@pytest.mark.parametrize("after, expect", [
    (("BLENDER_EEVEE", True, True), "EEVEE cannot run the Exact Key Lights OSL shader (it renders black)"),
    (("CYCLES", False, True), "renders black with OSL off: turn on Open Shading Language"),
    (("CYCLES", True, False), "renders black on this GPU device: set Device to CPU"),
    (("WORKBENCH", True, True), "the WORKBENCH engine cannot render the BTF material"),
])
def test_key_lights_where_the_osl_shader_renders_black_warn(notes, after, expect):
    text, level = notes.build_note("key_lights", "neural", state(notes), state(notes, *after))
    assert level == "WARNING" and expect in text, text
    assert "Lighting: Closures" in text or "WORKBENCH" in text
    text, _ = notes.build_note("key_lights", "both", state(notes), state(notes, *after))
    assert "PCA Fallback" in text or "WORKBENCH" in text


def test_key_lights_that_render(notes):
    assert notes.build_note("key_lights", "neural", state(notes), state(notes)) == (
        "Cycles OSL renders the neural decoder", "INFO")
    for rep, pca in (("pca", False), ("both", True)):
        text, level = notes.build_note("key_lights", rep, state(notes), state(notes, "BLENDER_EEVEE", True),
                                       shows_pca=pca)
        assert level == "INFO" and "PCA node group" in text


@pytest.mark.bpy
def test_build_in_the_factory_scene_reports_the_engine(tmp_path):
    bpy = pytest.importorskip("bpy")
    import addon_env
    import bpy_scene as bs
    from lobe_assets import with_lobes

    asset = with_lobes(bs.random_asset(8, latent_dim=4, hidden=(8,), seed=3, name="notes"),
                       bs.load("trainer.core.lobes"),
                       seed=3)
    path = bs.load("trainer.core.asset").write_asset(asset, tmp_path / "notes.nbtf")
    bpy.ops.wm.read_factory_settings(use_empty=False)
    addon_env.register()
    addon_env.enable_preferences()
    cube = bpy.data.objects["Cube"]
    bpy.context.view_layer.objects.active = cube
    assert bpy.context.scene.render.engine.startswith("BLENDER_EEVEE")
    assert bpy.ops.nbtf.load_asset(filepath=str(path / "manifest.json")) == {"FINISHED"}
    assert bpy.ops.nbtf.build_material() == {"FINISHED"}
    s = cube.active_material.nbtf
    assert s.status_level == "INFO" and "EEVEE renders the closure node group" in s.status, s.status
    s.lighting_mode = "KEY_LIGHTS"
    assert bpy.ops.nbtf.build_material() == {"FINISHED"}
    s = cube.active_material.nbtf
    assert s.status_level == "WARNING" and "EEVEE cannot run the Exact Key Lights OSL shader" in s.status, s.status
