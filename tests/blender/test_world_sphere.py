"""Exact Key Lights: the world over the whole sphere, and any world node tree (issue 12, item 4).

A diffuse-like BTF (f = albedo / pi) with world directions against Cycles' own Diffuse BSDF under the
same world. Before this, the directions covered the upper hemisphere of world +Z only, so a sphere seen
from the side got 0.54-0.62 of Cycles at its equator, and any world but a constant colour or a plain
Environment Texture was refused; now a Fibonacci sphere serves a constant world, and any other world is
rendered once by Cycles to an equirectangular image (``world_capture``) and importance-sampled.
"""

from __future__ import annotations

import math

import bpy_scene as bs
import numpy as np
import pytest
from test_material_lights import _diffuse_like_asset, _diffuse_material

pytestmark = [pytest.mark.bpy, pytest.mark.skipif(not bs.have_bpy_osl(), reason="needs bpy with Cycles OSL")]
ALBEDO = 0.5


def sphere_scene(resolution=32):
    """The reset scene with the plane swapped for a UV sphere (radius 1), seen from the side (+X)."""
    import bpy

    scene, plane, cam = bs.reset_scene(resolution)
    bpy.data.objects.remove(plane)
    bpy.ops.mesh.primitive_uv_sphere_add(radius=1.0, segments=48, ring_count=24)
    sphere = bpy.context.active_object
    bpy.ops.object.shade_smooth()
    cam.location = (5.0, 0.0, 0.0)
    cam.rotation_euler = (math.pi / 2, 0.0, math.pi / 2)
    cam.data.ortho_scale = 2.2
    return scene, sphere


def facing_mask(resolution, max_angle_deg=60.0):
    """Pixels whose sphere normal is within ``max_angle_deg`` of the camera (away from the grazing rim)."""
    c = (np.arange(resolution) + 0.5) / resolution * 2.2 - 1.1
    r2 = c[None, :] ** 2 + c[:, None] ** 2
    return r2 < math.sin(math.radians(max_angle_deg)) ** 2


def render_pair(tmp_path, scene_fn, world_fn, k, samples=256):
    scene, obj = scene_fn()
    world_fn(scene)
    scene.cycles.shading_system = False
    scene.cycles.samples = samples
    _diffuse_material(obj, ALBEDO)
    truth = bs.render_rgb(scene, tmp_path, "cycles").astype(np.float64)
    scene.cycles.shading_system = True
    scene.cycles.samples = 1
    mat = bs.load("blender_addon.material").build_material(_diffuse_like_asset(ALBEDO), obj, world_directions=k,
                                                           mode="key_lights")
    model = bs.render_rgb(scene, tmp_path, "model").astype(np.float64)
    return scene, mat, truth, model


def constant_world(scene, color=(0.4, 0.6, 0.8), strength=1.0):
    bg = scene.world.node_tree.nodes["Background"]
    bg.inputs["Color"].default_value = (*color, 1.0)
    bg.inputs["Strength"].default_value = strength


def test_side_viewed_sphere_gets_the_whole_sphere_of_a_constant_world(tmp_path):
    res = 32
    _scene, _mat, truth, model = render_pair(tmp_path, lambda: sphere_scene(res), constant_world, k=32)
    mask = facing_mask(res)
    equator = mask & (np.abs((np.arange(res) + 0.5) / res * 2.2 - 1.1) < 0.25)[:, None]
    ratio = model[equator].mean(axis=0) / truth[equator].mean(axis=0)
    ratio_all = model[mask].mean(axis=0) / truth[mask].mean(axis=0)
    print(f"\n[world sphere] equator model / Cycles {ratio}, facing pixels {ratio_all}")
    assert np.all(np.abs(ratio - 1) < 0.04), ratio        # was 0.54-0.62
    assert np.all(np.abs(ratio_all - 1) < 0.04), ratio_all


def gradient_sky(scene):
    """A world no direct reading supports: a horizon-to-zenith gradient (Generated Z through a Map Range into
    a Mix), rotated by a Mapping node, with a second Background added on top."""
    nt = scene.world.node_tree
    bg = nt.nodes["Background"]
    coord = nt.nodes.new("ShaderNodeTexCoord")
    mapping = nt.nodes.new("ShaderNodeMapping")
    mapping.inputs["Rotation"].default_value = (0.5, 0.3, 0.0)
    sep = nt.nodes.new("ShaderNodeSeparateXYZ")
    ramp = nt.nodes.new("ShaderNodeMapRange")
    ramp.inputs["From Min"].default_value = -0.2
    ramp.inputs["From Max"].default_value = 1.0
    mix = nt.nodes.new("ShaderNodeMix")
    mix.data_type = "RGBA"
    mix.inputs["A"].default_value = (1.2, 0.9, 0.5, 1.0)     # warm horizon
    mix.inputs["B"].default_value = (0.1, 0.3, 1.6, 1.0)     # blue zenith
    nt.links.new(coord.outputs["Generated"], mapping.inputs["Vector"])
    nt.links.new(mapping.outputs["Vector"], sep.inputs[0])
    nt.links.new(sep.outputs["Z"], ramp.inputs["Value"])
    nt.links.new(ramp.outputs["Result"], mix.inputs["Factor"])
    nt.links.new(mix.outputs["Result"], bg.inputs["Color"])
    bg.inputs["Strength"].default_value = 1.0


def test_any_world_node_tree_is_captured_and_sampled(tmp_path):
    import bpy

    scene, mat, truth, model = render_pair(tmp_path, lambda: sphere_scene(32), gradient_sky, k=64)
    mask = facing_mask(32)
    ratio = model[mask].mean(axis=0) / truth[mask].mean(axis=0)
    err = np.sqrt(np.mean((model[mask] - truth[mask]) ** 2)) / np.sqrt(np.mean(truth[mask] ** 2))
    print(f"\n[world capture] model / Cycles {ratio}, relative RMSE {err:.3g}")
    assert np.all(np.abs(ratio - 1) < 0.05), ratio
    assert err < 0.08, err
    assert mat["nbtf_world_directions"] > 8
    # the capture leaves nothing behind
    assert (len(bpy.data.scenes), len(bpy.data.objects)) == (1, 2) and not any(
        im.name.startswith("nbtf_world_") for im in bpy.data.images)


def test_a_sky_texture_world_builds_and_lights(tmp_path):
    def sky(scene):
        nt = scene.world.node_tree
        node = nt.nodes.new("ShaderNodeTexSky")
        node.sky_type = "PREETHAM"
        nt.links.new(node.outputs["Color"], nt.nodes["Background"].inputs["Color"])
        nt.nodes["Background"].inputs["Strength"].default_value = 0.3

    def plane_scene():
        scene, plane, _ = bs.reset_scene(8)
        return scene, plane

    _scene, _mat, truth, model = render_pair(tmp_path, plane_scene, sky, k=64, samples=512)
    ratio = model.mean(axis=(0, 1)) / truth.mean(axis=(0, 1))
    print(f"\n[sky texture] plane model / Cycles {ratio}")
    assert truth.mean() > 0.01 and np.all(np.abs(ratio - 1) < 0.05), ratio


def test_a_changed_world_is_flagged_until_the_lights_are_updated():
    material = bs.load("blender_addon.material")
    scene, plane, _ = bs.reset_scene(8)
    constant_world(scene)
    mat = material.build_material(_diffuse_like_asset(ALBEDO), plane, world_directions=8, mode="key_lights")
    assert not material.world_changed(mat, scene)
    scene.world.node_tree.nodes["Background"].inputs["Strength"].default_value = 2.0
    assert material.world_changed(mat, scene)
    mat = material.build_material(_diffuse_like_asset(ALBEDO), plane, world_directions=8, mode="key_lights")
    assert not material.world_changed(mat, scene)
    gradient_sky(scene)
    assert material.world_changed(mat, scene)
    mat = material.build_material(_diffuse_like_asset(ALBEDO), plane, world_directions=8, mode="key_lights")
    scene.world.node_tree.nodes["Mapping"].inputs["Rotation"].default_value = (0.5, 0.3, 1.0)
    assert material.world_changed(mat, scene)
