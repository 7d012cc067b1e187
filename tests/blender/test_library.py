"""The material library: save_to_library writes an asset .blend, apply_from_library appends it, it renders."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

import addon_env  # noqa: E402
import bpy_scene  # noqa: E402

ROOT = addon_env.ROOT


@pytest.fixture(scope="module")
def neural_asset(tmp_path_factory):
    base = tmp_path_factory.mktemp("lib_asset")
    env = dict(os.environ, OMP_NUM_THREADS="2")
    for args in (["synth", str(base / "fabric"), "--size", "8", "--sampling", "ubo2014:every=8"],
                 ["fit", str(base / "fabric"), str(base / "velvet.nbtf"), "--method", "neural", "--latent", "4",
                  "--layers", "1", "--width", "8", "--max-minutes", "0.03"]):
        r = subprocess.run([sys.executable, "-m", "trainer", *args], cwd=ROOT, capture_output=True, text=True,
                           timeout=240, env=env)
        assert r.returncode == 0, r.stdout + r.stderr
    return base / "velvet.nbtf"


def scene_with_sun():
    """bpy_scene's 8 x 8 orthographic plane scene with one sun at 30 degrees; returns (scene, plane)."""
    addon_env.register()
    scene, plane, _cam = bpy_scene.reset_scene(resolution=8)
    bpy_scene.add_sun(scene, (0.5, 0.0, 0.866), strength=2.0)
    return scene, plane


def build(neural_asset, library_dir, lighting_mode: str = "CLOSURE"):
    scene, plane = scene_with_sun()
    addon_env.enable_preferences(library_path=str(library_dir))
    assert bpy.ops.nbtf.load_asset(filepath=str(neural_asset)) == {"FINISHED"}
    plane.active_material.nbtf.lighting_mode = lighting_mode
    assert bpy.ops.nbtf.build_material() == {"FINISHED"}
    return scene, plane, plane.active_material


def test_save_requires_a_library_folder(neural_asset):
    scene_with_sun()
    addon_env.enable_preferences(library_path="")
    assert bpy.ops.nbtf.load_asset(filepath=str(neural_asset)) == {"FINISHED"}
    assert not bpy.ops.nbtf.save_to_library.poll()


@pytest.mark.parametrize("lighting_mode", ["KEY_LIGHTS", "CLOSURE"])
def test_save_apply_and_render_the_same(neural_asset, library_dir, tmp_path, lighting_mode):
    key = lighting_mode == "KEY_LIGHTS"
    scene, plane, mat = build(neural_asset, library_dir, lighting_mode)
    reference = bpy_scene.rgb(bpy_scene.render(scene, str(tmp_path / "before.exr")))
    assert np.all(np.isfinite(reference)) and reference.max() > 0

    assert bpy.ops.nbtf.save_to_library() == {"FINISHED"}
    blend = library_dir / "NBTF_velvet.blend"
    assert blend.is_file()
    assert mat.asset_data is None  # the current file's material is not turned into an asset
    libs = bpy.context.preferences.filepaths.asset_libraries
    assert any(os.path.normpath(bpy.path.abspath(lib.path)) == os.path.normpath(str(library_dir)) for lib in libs)
    with bpy.data.libraries.load(str(blend), assets_only=True) as (data_from, _to):
        assert list(data_from.materials) == ["NBTF velvet"]
    with bpy.data.libraries.load(str(blend)) as (data_from, _to):  # no scene data dragged along
        assert not list(data_from.objects) and not list(data_from.lights) and not list(data_from.collections)
        assert list(data_from.materials) == ["NBTF velvet"]
    assert mat.name == "NBTF velvet"
    if key:
        assert mat.node_tree.animation_data.drivers  # the scene's material kept them
    else:   # closures read no light: nothing to bind
        assert mat["nbtf_mode"] == "closure" and mat.node_tree.animation_data is None

    # a fresh file, the same lights: apply from the library renders the same
    scene, plane = scene_with_sun()
    addon_env.enable_preferences(library_path=str(library_dir))
    n_images = len(bpy.data.images)
    assert bpy.ops.nbtf.apply_from_library(filepath=str(blend), material_name="NBTF velvet") == {"FINISHED"}
    applied = plane.active_material
    assert applied.name == "NBTF velvet" and applied.asset_data is None  # appended, a local copy
    assert len(bpy.data.images) > n_images and all(im.packed_file is not None for im in bpy.data.images
                                                   if im.name.startswith("NBTF"))
    assert applied.nbtf.asset_path == str(neural_asset)
    appended = bpy_scene.rgb(bpy_scene.render(scene, str(tmp_path / "appended.exr")))
    np.testing.assert_allclose(appended, reference, rtol=1e-4, atol=1e-5)  # light values saved with it
    if not key:
        return
    assert bpy.ops.nbtf.update_lights() == {"FINISHED"}  # bind to this file's sun
    assert applied.node_tree.animation_data.drivers
    again = bpy_scene.rgb(bpy_scene.render(scene, str(tmp_path / "after.exr")))
    np.testing.assert_allclose(again, reference, rtol=1e-4, atol=1e-5)


def test_library_file_holds_an_asset_with_preview_and_internal_script(neural_asset, library_dir):
    scene, plane, mat = build(neural_asset, library_dir)
    assert bpy.ops.nbtf.save_to_library() == {"FINISHED"}
    blend = library_dir / "NBTF_velvet.blend"
    bpy.ops.wm.open_mainfile(filepath=str(blend), load_ui=False)
    m = bpy.data.materials["NBTF velvet"]
    assert m.asset_data is not None and "Neural BTF" in [t.name for t in m.asset_data.tags]
    assert m.use_fake_user
    assert tuple(m.preview.image_size) == (128, 128)
    px = np.empty(128 * 128 * 4, np.float32)
    m.preview.image_pixels_float.foreach_get(px)
    assert px.reshape(-1, 4)[:, :3].std() > 0  # not a flat placeholder
    scripts = [n for n in m.node_tree.nodes if n.type == "SCRIPT"]
    assert scripts and all(n.mode == "INTERNAL" and n.script is not None for n in scripts)
    assert all(im.packed_file is not None for im in bpy.data.images if im.users)


def test_apply_from_library_by_entry_and_failures(neural_asset, library_dir, tmp_path):
    build(neural_asset, library_dir)
    assert bpy.ops.nbtf.save_to_library() == {"FINISHED"}
    library = addon_env.submodule("blender_addon.library")
    entries = library.list_entries(str(library_dir))
    assert entries == [(str(library_dir / "NBTF_velvet.blend"), "NBTF velvet")]

    scene, plane = scene_with_sun()
    addon_env.enable_preferences(library_path=str(library_dir))
    assert bpy.ops.nbtf.apply_from_library(entry=f"{entries[0][0]}\t{entries[0][1]}") == {"FINISHED"}
    assert plane.active_material.name == "NBTF velvet"

    scene, plane = scene_with_sun()
    addon_env.enable_preferences(library_path=str(library_dir))
    before = addon_env.scene_counts()
    for kwargs, match in (({"filepath": str(tmp_path / "missing.blend")}, "no such library file"),
                          ({"filepath": entries[0][0], "material_name": "Other"}, "no material asset 'Other'")):
        with pytest.raises(RuntimeError, match=match):
            bpy.ops.nbtf.apply_from_library(**kwargs)
        assert addon_env.scene_counts() == before
    corrupt = tmp_path / "corrupt.blend"
    corrupt.write_bytes(b"BLENDER-v500 not really")
    with pytest.raises(RuntimeError, match="Cannot apply"):
        bpy.ops.nbtf.apply_from_library(filepath=str(corrupt))
    assert addon_env.scene_counts() == before


def test_preview_pixels_are_robust():
    library = addon_env.submodule("blender_addon.library")
    a = np.random.default_rng(0).normal(size=(8, 6, 3)).astype(np.float32)
    a[0, 0] = np.nan
    a[1, 1] = np.inf
    px = library.preview_pixels(a, size=16)
    assert px.shape == (16, 16, 4) and np.all(np.isfinite(px)) and px.min() >= 0 and px.max() <= 1
    assert np.all(px[..., 3] == 1)
    assert library.preview_pixels(np.ones((1, 1)), 4).shape == (4, 4, 4)


def test_the_images_and_scripts_of_nested_node_groups_are_found_once():
    """What Save to Library packs and embeds: the images and OSL script nodes of the material's tree and of the
    node groups in it, a group used twice (or nested) walked once."""
    library = addon_env.submodule("blender_addon.library")
    bpy_scene.reset_scene(resolution=8)
    top, inner = bpy.data.images.new("top", 2, 2), bpy.data.images.new("inner", 2, 2)
    group = bpy.data.node_groups.new("NBTF inner", "ShaderNodeTree")
    group.nodes.new("ShaderNodeTexImage").image = inner
    group.nodes.new("ShaderNodeTexImage").image = top          # the same image twice: listed once
    script = group.nodes.new("ShaderNodeScript")
    outer = bpy.data.node_groups.new("NBTF outer", "ShaderNodeTree")
    outer.nodes.new("ShaderNodeGroup").node_tree = group        # nested one level down
    mat = bpy.data.materials.new("walked")
    if mat.node_tree is None:   # Blender < 5: no node tree until use_nodes
        mat.use_nodes = True
    mat.node_tree.nodes.new("ShaderNodeTexImage").image = top
    for tree in (outer, group):                                 # the inner group is also used directly
        mat.node_tree.nodes.new("ShaderNodeGroup").node_tree = tree
    assert library._material_images(mat) == [top, inner]
    assert library._material_script_nodes(mat) == [script]
