"""The add-on's Neural / PCA switch, area-light samples and world directions, through the operators.

A neural asset and a PCA fallback of the same 8 x 8 texels (random, written with trainer.core.asset, no
training) on one material: Build Material holds both, and the Representation property flips the
material's switch (``nbtf_pca`` and the Value node) without a rebuild; a tiny render follows. Every
refusal is reported and leaves the scene unchanged.
"""

from __future__ import annotations

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

import addon_env  # noqa: E402
import bpy_scene as bs  # noqa: E402
from addon_env import expect_failure  # noqa: E402

pytestmark = [pytest.mark.bpy, pytest.mark.skipif(not bs.have_bpy_osl(), reason="needs bpy with Cycles OSL")]


@pytest.fixture(scope="module")
def assets(tmp_path_factory):
    """(neural, pca, small pca) asset folders: the first two share the 8 x 8 texel grid."""
    asset_mod = addon_env.submodule("trainer.core.asset")
    root = tmp_path_factory.mktemp("switch")
    out = []
    for name, asset in (("switch_neural", bs.random_asset(8, latent_dim=4, hidden=(16,), seed=51,
                                                          name="switch_neural")),
                        ("switch_pca", bs.random_pca_asset(8, k=4, seed=51, name="switch_pca")),
                        ("small_pca", bs.random_pca_asset(4, k=4, seed=52, name="small_pca"))):
        out.append(asset_mod.write_asset(asset, root / f"{name}.nbtf"))
    return tuple(out)


@pytest.fixture
def scene():
    addon_env.register()
    sc, plane, _cam = bs.reset_scene(8)  # 8 x 8 px, orthographic camera on the 2 m plane, 1 sample
    addon_env.enable_preferences()
    return sc, plane


_render = bs.render_rgb


def _add_area(sc, size=0.5, power=20.0):
    data = bpy.data.lights.new("Area", "AREA")
    data.size = size
    data.energy = power
    obj = bpy.data.objects.new("Area", data)
    sc.collection.objects.link(obj)
    obj.location = (0.1, 0.2, 1.2)
    bpy.context.view_layer.update()
    return obj


def _loaded_under_sun(scene, path, as_fallback=False):
    """A sun over the plane and the asset ``path`` loaded (as the PCA fallback): the plane's material."""
    sc, plane = scene
    bs.add_sun(sc, bs.inverse_stereographic(0.1, 0.2))
    assert bpy.ops.nbtf.load_asset(filepath=str(path), as_fallback=as_fallback) == {"FINISHED"}
    return plane.active_material


def _osl_text(mat) -> str:
    return mat.node_tree.nodes["NBTF Decoder"].script.as_string()


def test_representation_flips_the_switch_without_a_rebuild(scene, assets, tmp_path):
    material = addon_env.submodule("blender_addon.material")
    sc, plane = scene
    neural, pca, _small = assets
    bs.add_sun(sc, bs.inverse_stereographic(-0.25, 0.5), strength=1.5)
    assert bpy.ops.nbtf.load_asset(filepath=str(neural)) == {"FINISHED"}
    s = plane.active_material.nbtf
    # a neural asset without a lobe decoder cannot render as closures: the lighting falls back, and says so
    assert s.lighting_mode == "KEY_LIGHTS" and "lighting set to Exact Key Lights" in s.status
    assert bpy.ops.nbtf.load_asset(filepath=str(pca / "manifest.json"), as_fallback=True) == {"FINISHED"}
    assert s.fallback_asset_path == str(pca) and s.fallback_asset_summary == "pca, k = 4, 8 x 8 texels"
    assert s.asset_path == str(neural) and s.representation == "NEURAL"  # the main asset stays
    assert "PCA fallback" in s.status

    assert bpy.ops.nbtf.build_material() == {"FINISHED"}
    mat = plane.active_material
    assert mat.nbtf.fallback_asset_path == str(pca)  # carried to the built material
    assert mat["nbtf_representation"] == "both" and mat[material.SWITCH_PROP] == 0.0
    assert "neural + PCA fallback, showing neural" in mat.nbtf.status
    nodes = mat.node_tree.nodes
    value = nodes[material.SWITCH_NODE].outputs[0]
    assert value.default_value == 0.0
    neural_img = _render(sc, tmp_path, "neural")

    counts = addon_env.scene_counts()
    node_names = sorted(nd.name for nd in nodes)
    mat.nbtf.representation = "PCA"  # what the panel's switch does
    assert mat[material.SWITCH_PROP] == 1.0 and value.default_value == 1.0
    assert addon_env.scene_counts() == counts and sorted(nd.name for nd in nodes) == node_names  # no rebuild
    pca_img = _render(sc, tmp_path, "pca")
    assert np.all(np.isfinite(pca_img)) and np.any(pca_img > 0)
    assert not np.allclose(pca_img, neural_img, rtol=1e-2)

    mat.nbtf.representation = "NEURAL"
    assert mat[material.SWITCH_PROP] == 0.0 and value.default_value == 0.0
    np.testing.assert_allclose(_render(sc, tmp_path, "neural_again"), neural_img, rtol=1e-5, atol=1e-7)

    # a rebuild keeps both and sets the switch from the property
    mat.nbtf.representation = "PCA"
    assert bpy.ops.nbtf.build_material() == {"FINISHED"}
    assert plane.active_material == mat and addon_env.scene_counts() == counts
    assert mat[material.SWITCH_PROP] == 1.0 and nodes[material.SWITCH_NODE].outputs[0].default_value == 1.0
    assert "showing PCA" in mat.nbtf.status
    np.testing.assert_allclose(_render(sc, tmp_path, "pca_again"), pca_img, rtol=1e-5, atol=1e-7)


def test_pca_without_a_pca_asset_is_refused(scene, assets):
    material = addon_env.submodule("blender_addon.material")
    plane = scene[1]
    _loaded_under_sun(scene, assets[0])
    assert bpy.ops.nbtf.build_material() == {"FINISHED"}
    mat = plane.active_material
    assert mat["nbtf_representation"] == "neural" and material.SWITCH_PROP not in mat.keys()
    mat.nbtf.representation = "PCA"  # one representation only: nothing switches, the build decides
    assert mat["nbtf_representation"] == "neural" and material.SWITCH_PROP not in mat.keys()
    expect_failure(bpy.ops.nbtf.build_material, "needs a PCA asset")
    assert mat.nbtf.status_level == "ERROR" and "Load PCA Fallback" in mat.nbtf.status
    assert mat["nbtf_representation"] == "neural" and plane.active_material == mat
    mat.nbtf.representation = "NEURAL"
    assert bpy.ops.nbtf.build_material() == {"FINISHED"}


def test_fallback_must_be_a_pca_asset_of_the_same_texels(scene, assets):
    sc, plane = scene
    neural, _pca, small = assets
    assert bpy.ops.nbtf.load_asset(filepath=str(neural)) == {"FINISHED"}
    s = plane.active_material.nbtf
    expect_failure(bpy.ops.nbtf.load_asset, "must be a PCA asset", filepath=str(neural), as_fallback=True)
    expect_failure(bpy.ops.nbtf.load_asset, "differs", filepath=str(small), as_fallback=True)
    assert s.fallback_asset_path == "" and s.status_level == "INFO"


def test_only_a_fallback_loaded_builds_the_pca_material(scene, assets):
    plane = scene[1]
    s = _loaded_under_sun(scene, assets[1], as_fallback=True).nbtf
    assert bpy.ops.nbtf.build_material.poll()
    expect_failure(bpy.ops.nbtf.build_material, "needs a neural asset")  # Representation is Neural OSL
    s.representation = "PCA"
    assert bpy.ops.nbtf.build_material() == {"FINISHED"}
    mat = plane.active_material
    assert mat["nbtf_representation"] == "pca"
    assert not any(nd.type == "SCRIPT" for nd in mat.node_tree.nodes)


def test_area_samples_and_world_directions_reach_the_material(scene, assets):
    sc, plane = scene
    neural, pca, _small = assets
    _add_area(sc)
    assert bpy.ops.nbtf.load_asset(filepath=str(neural)) == {"FINISHED"}
    s = plane.active_material.nbtf
    assert s.area_samples == 2 and s.world_directions == 0  # defaults
    s.area_samples = 3
    assert bpy.ops.nbtf.build_material() == {"FINISHED"}
    mat = plane.active_material
    assert "square 9 points" in _osl_text(mat)
    mat.nbtf.area_samples = 1
    assert bpy.ops.nbtf.update_lights() == {"FINISHED"}
    assert "square 1 points" in _osl_text(mat)

    bg = sc.world.node_tree.nodes["Background"]
    bg.inputs["Color"].default_value = (0.2, 0.3, 0.5, 1.0)
    bg.inputs["Strength"].default_value = 0.5
    mat.nbtf.world_directions = 6
    assert bpy.ops.nbtf.build_material() == {"FINISHED"}
    assert mat["nbtf_world_directions"] == 6
    assert "World 5" in _osl_text(mat) or _osl_text(mat).count("sun") >= 6
    # with the PCA fallback too
    assert bpy.ops.nbtf.load_asset(filepath=str(pca), as_fallback=True) == {"FINISHED"}
    assert bpy.ops.nbtf.build_material() == {"FINISHED"}
    assert mat["nbtf_representation"] == "both" and mat["nbtf_world_directions"] == 6
    # the closure mode models one key light: world directions do not apply (the panel disables them)
    mat.nbtf.lighting_mode = "KEY_CLOSURE"
    assert bpy.ops.nbtf.build_material() == {"FINISHED"}
    assert mat["nbtf_world_directions"] == 0


def test_panel_shows_fallback_switch_area_samples_and_world(scene, assets):
    from test_addon_register import RecordingLayout

    panels = addon_env.submodule("blender_addon.panels")
    sc, plane = scene
    neural, pca, _small = assets
    mat = _loaded_under_sun(scene, neural)
    mat.nbtf.representation = "PCA"

    def draw():
        log: list = []
        panels.draw_settings(RecordingLayout(log), bpy.context)
        return log

    log = draw()
    props = {e[1]: e[2] for e in log if e[0] == "prop"}
    assert "representation" in props and "area_samples" not in props  # no area light
    assert props["world_directions"] is True
    assert ("label", "PCA needs a PCA asset: Load PCA Fallback") in log
    assert sum(e[:2] == ("operator", "nbtf.load_asset") for e in log) == 2  # Load Asset, Load PCA Fallback

    assert bpy.ops.nbtf.load_asset(filepath=str(pca), as_fallback=True) == {"FINISHED"}
    _add_area(sc)
    log = draw()
    assert ("label", "switch_pca.nbtf (PCA fallback)") in log
    assert "area_samples" in {e[1] for e in log if e[0] == "prop"}
    assert bpy.ops.nbtf.build_material() == {"FINISHED"}
    log = draw()
    assert any(e[0] == "label" and e[1].startswith("Switches live") for e in log)
    plane.active_material.nbtf.lighting_mode = "KEY_CLOSURE"
    log = draw()
    assert ("prop", "world_directions", False) in log
