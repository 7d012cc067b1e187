"""Cycles renders of the generated material equal the numpy reference decoder (bpy module, CPU, OSL).

Scene (tests/bpy_scene.py): 8 x 8 texels on a 2 m plane, an orthographic
camera whose frame is the plane, so pixel (r, c) shows texel (r, c) at its
centre; 1 sample, 0.01 px filter, Standard view transform, black world.

Tolerance: |render - reference| <= REL * |reference| + ABS with REL = 1e-3 and
ABS = 1e-5 for sun lights (measured: ~2e-5 relative; float32 OSL against float64
numpy); point lights add the 0.01 px sample jitter of the shading position
(REL 5e-3).

Also tested here (the material builder): idempotency, errors leave the scene
unchanged, drivers follow the light, light linking, Simplify refusal, shadows.
"""

from __future__ import annotations

import functools
import math
import os

import bpy_scene as bs
import numpy as np
import pytest

pytestmark = [pytest.mark.bpy, pytest.mark.skipif(not bs.have_bpy_osl(), reason="needs bpy with Cycles OSL")]

REL = 1e-3
ABS = 1e-5


_render = bs.render_rgb


_assert_close = functools.partial(bs.assert_close, rel=REL, abs_=ABS)


@pytest.mark.parametrize("theta,phi", [(0.0, 0.0), (45.0, 30.0), (80.0, -120.0), (89.9, 200.0)])
def test_sun_parity_across_light_directions(material, tmp_path, theta, phi):
    asset = bs.random_asset(8, latent_dim=6, hidden=(32, 32), activation="relu", seed=3)
    scene, plane, _ = bs.reset_scene(8)
    wi = bs.direction(theta, phi)
    bs.add_sun(scene, wi, strength=3.0, color=(1.0, 0.5, 0.25))
    material.build_material(asset, plane, mode="key_lights")
    img = _render(scene, tmp_path)
    ref = bs.reference(asset, wi, bs.WO_TOP, 3.0 * np.array([1.0, 0.5, 0.25]))
    assert np.all(ref[..., 0] > 0)  # the comparison is not vacuous
    _assert_close(img, ref)


@pytest.mark.parametrize("hidden,activation,cosine,k", [((64, 64, 64), "tanh", False, 8),
                                                         ((32, 32), "leaky_relu", True, 5),
                                                         ((7, 6), "relu", True, 3)])   # widths past whole blocks
def test_sun_parity_architectures_and_cosine(material, tmp_path, hidden, activation, cosine, k):
    asset = bs.random_asset(8, latent_dim=k, hidden=hidden, activation=activation, seed=4, cosine_included=cosine)
    _assert_sun_parity(material, asset, tmp_path, 60.0, 75.0, 2.0)


def _assert_sun_parity(material, asset, tmp_path, theta_deg, phi_deg, strength):
    """``asset``'s key-light material under one white sun renders as the numpy reference decoder."""
    scene, plane, _ = bs.reset_scene(8)
    _mat, wi = bs.build_under_sun(material, asset, scene, plane, theta_deg, phi_deg, strength, mode="key_lights")
    _assert_close(_render(scene, tmp_path), bs.reference(asset, wi, bs.WO_TOP, strength))


def test_two_lights_sun_and_point(material, tmp_path):
    asset = bs.random_asset(8, latent_dim=4, hidden=(32, 32), seed=5)
    scene, plane, _ = bs.reset_scene(8)
    wi_sun = bs.direction(30.0, 10.0)
    bs.add_sun(scene, wi_sun, strength=1.5)
    light_pos = np.array([0.4, -0.3, 1.2])
    bs.add_point(scene, tuple(light_pos), power=40.0)
    material.build_material(asset, plane, mode="key_lights")
    img = _render(scene, tmp_path)
    p = bs.texel_centres(8, 8)
    to_light = light_pos - p
    d2 = np.sum(to_light ** 2, axis=-1)
    e_point = 40.0 / (4 * math.pi * d2)
    ref = bs.reference(asset, wi_sun, bs.WO_TOP, 1.5) + bs.reference(asset, to_light, bs.WO_TOP, e_point[..., None])
    _assert_close(img, ref, rel=5e-3)


@pytest.mark.parametrize("theta_o,phi_o", [(60.0, 120.0), (85.0, -30.0)])
def test_view_dependence_tilted_camera(material, tmp_path, theta_o, phi_o):
    # Uniform texels: every pixel that sees the plane shows the same value, whatever texel it hits.
    asset = bs.random_asset(8, latent_dim=6, hidden=(32, 32), seed=6, uniform=True)
    scene, plane, cam = bs.reset_scene(8)
    wo = bs.tilt_camera(cam, theta_o, phi_o)
    cam.data.ortho_scale = 0.5
    plane.scale = (20.0, 20.0, 1.0)  # at 85 degrees the 0.5 m frame spans ~6 m of the plane
    wi = bs.direction(40.0, 200.0)
    bs.add_sun(scene, wi, strength=1.0)
    material.build_material(asset, plane, mode="key_lights")
    img = _render(scene, tmp_path)
    ref = bs.reference(asset, wi, wo, 1.0)
    _assert_close(img, ref)
    # and the view matters: the top view gives a different value
    assert not np.allclose(ref, bs.reference(asset, wi, bs.WO_TOP, 1.0), rtol=1e-2)


def test_closure_mode_matches_for_the_key_light(material, tmp_path):
    asset = bs.random_asset(8, latent_dim=6, hidden=(32, 32), seed=7)
    scene, plane, _ = bs.reset_scene(8)
    wi = bs.direction(50.0, -40.0)
    bs.add_sun(scene, wi, strength=2.0)
    material.build_material(asset, plane, mode="key_closure")
    _assert_close(_render(scene, tmp_path), bs.reference(asset, wi, bs.WO_TOP, 2.0), rel=2e-3)


def test_extreme_lights_give_finite_non_negative_pixels(material, tmp_path):
    # Large weights drive the decoder far outside [LOG_MIN, LOG_MAX]: the clamps must hold.
    asset = bs.random_asset(8, latent_dim=4, hidden=(32, 32), seed=8, weight_scale=40.0)
    scene, plane, _ = bs.reset_scene(8)
    bs.add_sun(scene, bs.direction(0.0, 0.0), strength=1.0, name="Overhead")
    bs.add_sun(scene, bs.direction(89.9, 45.0), strength=1.0, name="Grazing")
    bs.add_sun(scene, bs.direction(90.0, 0.0), strength=1.0, name="Horizon")
    bs.add_sun(scene, bs.direction(120.0, 10.0), strength=1.0, name="Below")
    bs.add_point(scene, (0.0, 0.0, 0.0), power=10.0, name="InPlane")  # d = 0 at the centre
    bs.add_point(scene, (0.2, 0.1, -1.0), power=10.0, name="Under")
    material.build_material(asset, plane, mode="key_lights")
    img = _render(scene, tmp_path)
    assert np.all(np.isfinite(img)) and np.all(img >= 0.0)
    assert np.max(img) <= 1e6 * 4  # exp(LOG_MAX) per light at most


def test_lights_below_the_horizon_give_zero(material, tmp_path):
    asset = bs.random_asset(8, latent_dim=4, hidden=(32, 32), seed=9)
    scene, plane, _ = bs.reset_scene(8)
    bs.add_sun(scene, bs.direction(100.0, 30.0), strength=5.0)
    bs.add_point(scene, (0.0, 0.0, -0.5), power=50.0)
    material.build_material(asset, plane, mode="key_lights")
    img = _render(scene, tmp_path)
    assert np.all(img == 0.0)


def test_shadows_trace_blocks_the_light(material, tmp_path):
    import bpy

    asset = bs.random_asset(8, latent_dim=4, hidden=(32, 32), seed=10)
    scene, plane, _ = bs.reset_scene(8)
    bs.add_sun(scene, bs.WO_TOP, strength=1.0)
    # A small blocker above the left half of the plane (x < 0), invisible to the camera.
    bpy.ops.mesh.primitive_plane_add(size=1.0, location=(-0.5, 0.0, 1.0))
    blocker = bpy.context.active_object
    blocker.scale = (1.0, 2.5, 1.0)
    blocker.visible_camera = False
    material.build_material(asset, plane, shadows=True, mode="key_lights")
    img = _render(scene, tmp_path)
    ref = bs.reference(asset, bs.WO_TOP, bs.WO_TOP, 1.0)
    assert np.all(img[:, :4] == 0.0)
    _assert_close(img[:, 4:], ref[:, 4:])


# -- material builder ---------------------------------------------------------------------------

def _counts():
    import bpy

    return {name: len(getattr(bpy.data, name)) for name in
            ("materials", "images", "texts", "node_groups", "collections", "objects", "lights")}


def test_build_twice_is_idempotent(material, tmp_path):
    import bpy

    asset = bs.random_asset(8, latent_dim=6, hidden=(32, 32), seed=11)
    scene, plane, _ = bs.reset_scene(8)
    bs.add_sun(scene, bs.direction(30.0, 0.0))
    m1 = material.build_material(asset, plane, mode="key_lights")
    before = _counts()
    nodes_before = len(m1.node_tree.nodes)
    drivers_before = len(m1.node_tree.animation_data.drivers)
    m2 = material.build_material(asset, plane, mode="key_lights")
    assert m2 == m1
    assert _counts() == before
    assert len(m2.node_tree.nodes) == nodes_before
    assert len(m2.node_tree.animation_data.drivers) == drivers_before
    assert list(plane.data.materials) == [m1]
    assert len(bpy.data.texts[material.text_name(asset)].as_string()) > 1000


def test_rebuild_after_adding_a_light_models_it(material, tmp_path):
    asset = bs.random_asset(8, latent_dim=4, hidden=(32, 32), seed=12)
    scene, plane, _ = bs.reset_scene(8)
    wi1, wi2 = bs.direction(20.0, 0.0), bs.direction(60.0, 90.0)
    bs.add_sun(scene, wi1, strength=1.0, name="SunA")
    material.build_material(asset, plane, mode="key_lights")
    bs.add_sun(scene, wi2, strength=0.5, name="SunB")
    mat = material.build_material(asset, plane, mode="key_lights")
    assert "Light1Direction" in mat.node_tree.nodes["NBTF Decoder"].inputs
    ref = bs.reference(asset, wi1, bs.WO_TOP, 1.0) + bs.reference(asset, wi2, bs.WO_TOP, 0.5)
    _assert_close(_render(scene, tmp_path), ref)


def test_drivers_follow_the_light(material, tmp_path):
    import bpy

    asset = bs.random_asset(8, latent_dim=4, hidden=(32, 32), seed=13)
    scene, plane, _ = bs.reset_scene(8)
    sun = bs.add_sun(scene, bs.direction(10.0, 0.0), strength=1.0)
    mat = material.build_material(asset, plane, mode="key_lights")
    node = mat.node_tree.nodes["NBTF Decoder"]
    paths = {fc.data_path for fc in mat.node_tree.animation_data.drivers}
    assert any("Light0Direction" in p or "inputs[" in p for p in paths)
    wi = bs.direction(70.0, 135.0)
    bs.point_sun(sun, wi)
    sun.data.energy = 4.0
    bpy.context.view_layer.update()
    np.testing.assert_allclose(tuple(node.inputs["Light0Direction"].default_value), wi, atol=1e-5)
    np.testing.assert_allclose(tuple(node.inputs["Light0Color"].default_value)[:3], (4.0, 4.0, 4.0), atol=1e-6)
    _assert_close(_render(scene, tmp_path), bs.reference(asset, wi, bs.WO_TOP, 4.0))


def test_light_linking_excludes_modeled_lights(material):
    asset = bs.random_asset(8, latent_dim=4, hidden=(32, 32), seed=14)
    scene, plane, _ = bs.reset_scene(8)
    sun = bs.add_sun(scene, bs.WO_TOP)
    material.build_material(asset, plane, mode="key_lights")
    coll = sun.light_linking.receiver_collection
    assert coll is not None and plane.name in coll.objects
    i = list(coll.objects).index(plane)
    assert coll.collection_objects[i].light_linking.link_state == "EXCLUDE"
    # the closure mode lets Cycles light the object with the key light: no exclusion left
    material.build_material(asset, plane, mode="key_closure")
    coll = sun.light_linking.receiver_collection
    assert coll is None or plane.name not in coll.objects


def _snapshot(plane):
    return (_counts(), [m.name if m else None for m in plane.data.materials])


@pytest.mark.parametrize("case", ["no_lights", "simplify", "bad_asset", "closure_two_lights", "area_portal",
                                  "no_uv", "bad_mode"])
def test_errors_leave_the_scene_unchanged(material, case):
    import bpy

    asset = bs.random_asset(8, latent_dim=4, hidden=(32, 32), seed=15)
    scene, plane, _ = bs.reset_scene(8)
    kwargs = {"mode": "key_lights"}
    if case != "no_lights":
        bs.add_sun(scene, bs.WO_TOP, name="SunA")
    if case == "simplify":
        scene.render.use_simplify = True
        scene.cycles.texture_limit_render = "512"
    elif case == "bad_asset":
        asset.latents = asset.latents[..., :3]  # the decoder expects 4
    elif case == "closure_two_lights":
        bs.add_sun(scene, bs.WO_TOP, name="SunB")
        kwargs["mode"] = "key_closure"
    elif case == "area_portal":
        data = bpy.data.lights.new("Area", "AREA")
        data.cycles.is_portal = True
        obj = bpy.data.objects.new("Area", data)
        scene.collection.objects.link(obj)
    elif case == "no_uv":
        plane.data.uv_layers.remove(plane.data.uv_layers[0])
    elif case == "bad_mode":
        kwargs["mode"] = "lobes"
    before = _snapshot(plane)
    with pytest.raises(material.MaterialError) as info:
        material.build_material(asset, plane, **kwargs)
    assert str(info.value)
    assert _snapshot(plane) == before
    if case == "simplify":
        assert "Texture Limit" in str(info.value)
    if case == "no_lights":
        assert "light" in str(info.value)


def test_rotation_turns_texture_and_tangent_frame_together(material, tmp_path):
    asset = bs.random_asset(8, latent_dim=4, hidden=(32, 32), seed=16)
    scene, plane, _ = bs.reset_scene(8)
    wi = bs.direction(50.0, 20.0)
    bs.add_sun(scene, wi, strength=1.0)
    r = math.radians(90.0)
    mat = material.build_material(asset, plane, rotation=r, mode="key_lights")
    img = _render(scene, tmp_path)
    # Pixel (row, col) centre -> uv -> texture coordinate R(r) uv (Mapping node, Repeat) -> texel.
    n = 8
    rows, cols = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    u, v = (cols + 0.5) / n, 1.0 - (rows + 0.5) / n
    tu, tv = math.cos(r) * u - math.sin(r) * v, math.sin(r) * u + math.cos(r) * v
    tc = np.floor(np.mod(tu, 1.0) * n).astype(int)
    tr = (n - 1) - np.floor(np.mod(tv, 1.0) * n).astype(int)
    t_axis = np.array([math.cos(r), -math.sin(r), 0.0])
    b_axis = np.array([math.sin(r), math.cos(r), 0.0])
    wi_local = np.array([wi @ t_axis, wi @ b_axis, wi[2]])
    ref_texels = bs.reference(asset, wi_local, bs.WO_TOP, 1.0)
    _assert_close(img, ref_texels[tr, tc])
    assert mat.node_tree.nodes["NBTF Decoder"].inputs["Rotation"].default_value == pytest.approx(r)


def test_real_world_scale_from_texel_size(material):
    asset = bs.random_asset(8, latent_dim=4, hidden=(32, 32), seed=17, texel_size_mm=0.5)
    scene, plane, _ = bs.reset_scene(8)  # a 2 m plane with UVs 0..1: 2 m per UV unit
    bs.add_sun(scene, bs.WO_TOP)
    mat = material.build_material(asset, plane, mode="key_lights")
    mapping = next(n for n in mat.node_tree.nodes if n.bl_idname == "ShaderNodeMapping")
    # one repeat of the map is 8 texels x 0.5 mm = 4 mm: 500 repeats per UV unit
    np.testing.assert_allclose(tuple(mapping.inputs["Scale"].default_value)[:2], (500.0, 500.0), rtol=1e-6)


# -- PCA fallback node group (SVM, no OSL) ------------------------------------------------------


@pytest.mark.parametrize("k,mode", [(8, "key_lights"), (5, "key_closure")])
def test_pca_node_group_matches_numpy(material, pca_nodes, tmp_path, k, mode):
    import bpy

    recon = bs.load("trainer.core.reconstruct")
    asset = bs.random_pca_asset(8, k=k, seed=k)
    scene, plane, _ = bs.reset_scene(8)
    scene.cycles.shading_system = False  # SVM: the fallback must not need OSL
    n = pca_nodes.DEFAULT_GRID
    wi = bs.inverse_stereographic(0.5, -0.25)  # a grid direction (spacing 0.25)
    bs.add_sun(scene, wi, strength=2.0)
    mat = material.build_material(asset, plane, mode=mode, representation="pca")
    assert not any(nd.bl_idname == "ShaderNodeScript" for nd in mat.node_tree.nodes)
    img = _render(scene, tmp_path)
    grid = pca_nodes.resample_basis(asset, n)
    ref = pca_nodes.grid_reference(asset, grid, n, wi, bs.WO_TOP) * 2.0
    _assert_close(img, ref, rel=2e-3 if mode == "key_closure" else REL)
    # at grid directions the node group equals the numpy PCA reconstruction
    ty, tx = np.meshgrid(np.arange(8), np.arange(8), indexing="ij")
    numpy_pca = recon.reconstruct(asset, ty.ravel(), tx.ravel(), wi[None], bs.WO_TOP[None]).reshape(8, 8, 3) * 2.0
    _assert_close(img, numpy_pca, rel=2e-3)
    n_images = len(bpy.data.images)
    material.build_material(asset, plane, mode=mode, representation="pca")
    assert len(bpy.data.images) == n_images and len(bpy.data.node_groups) == 1


def test_pca_grid_lookup_between_grid_points(material, pca_nodes, tmp_path):
    asset = bs.random_pca_asset(8, k=4, seed=21)
    scene, plane, _ = bs.reset_scene(8)
    n = pca_nodes.DEFAULT_GRID
    wi = bs.direction(37.0, 71.0)
    bs.add_sun(scene, wi, strength=1.0)
    bs.add_point(scene, (0.3, 0.2, 1.5), power=30.0)
    material.build_material(asset, plane, representation="pca", mode="key_lights")
    img = _render(scene, tmp_path)
    grid = pca_nodes.resample_basis(asset, n)
    p = bs.texel_centres(8, 8)
    to_light = np.array([0.3, 0.2, 1.5]) - p
    e = 30.0 / (4 * math.pi * np.sum(to_light ** 2, axis=-1))
    wi_pt = to_light / np.linalg.norm(to_light, axis=-1, keepdims=True)
    ref = pca_nodes.grid_reference(asset, grid, n, wi, bs.WO_TOP) + pca_nodes.grid_reference(
        asset, grid, n, wi_pt, bs.WO_TOP) * e[..., None]
    _assert_close(img, ref, rel=5e-3)


def test_asset_written_and_read_back_renders_like_numpy(material, tmp_path):
    asset_mod = bs.load("trainer.core.asset")
    written = bs.random_asset(8, latent_dim=6, hidden=(32, 32), seed=22, name="roundtrip_asset")
    path = asset_mod.write_asset(written, tmp_path / "roundtrip_asset.nbtf")
    _assert_sun_parity(material, asset_mod.read_asset(path), tmp_path, 35.0, -60.0, 1.0)


def test_spot_light_cone_and_blend(material, tmp_path):
    asset = bs.random_asset(8, latent_dim=4, hidden=(32, 32), seed=23)
    scene, plane, _ = bs.reset_scene(8)
    bs.add_light(scene, "SPOT", "Spot", (0.2, -0.1, 1.5), energy=60.0, shadow_soft_size=0.0,  # shines along its -Z
                 spot_size=math.radians(50.0), spot_blend=0.5)
    material.build_material(asset, plane, mode="key_lights")
    img = _render(scene, tmp_path)
    to_light = np.array([0.2, -0.1, 1.5]) - bs.texel_centres(8, 8)
    d2 = np.sum(to_light ** 2, axis=-1)
    cos_a = to_light[..., 2] / np.sqrt(d2)  # angle to the spot axis (0, 0, -1)
    cos_half = math.cos(math.radians(25.0))
    t = np.clip((cos_a - cos_half) / ((1 - cos_half) * 0.5), 0.0, 1.0)
    atten = np.where(cos_a > cos_half, t * t * (3 - 2 * t), 0.0)
    assert 0 < np.count_nonzero(atten) < 64 and np.any((atten > 0) & (atten < 1))
    ref = bs.reference(asset, to_light, bs.WO_TOP, (60.0 / (4 * math.pi * d2) * atten)[..., None])
    _assert_close(img, ref, rel=5e-3, abs_=1e-4)


def test_images_saved_to_a_folder(material, tmp_path):
    import bpy

    asset = bs.random_asset(8, latent_dim=5, hidden=(32, 32), seed=24)
    scene, plane, _ = bs.reset_scene(8)
    wi = bs.direction(20.0, 45.0)
    bs.add_sun(scene, wi, strength=1.0)
    folder = tmp_path / "maps"
    folder.mkdir()
    material.build_material(asset, plane, image_dir=folder, mode="key_lights")
    # again: files overwritten, nothing accumulates
    material.build_material(asset, plane, image_dir=folder, mode="key_lights")
    files = sorted(p.name for p in folder.iterdir())
    assert len(files) == 4 and all(f.endswith(".exr") for f in files)
    for name in material.image_names(asset):
        img = bpy.data.images[name]
        assert img.packed_file is None and os.path.isfile(bpy.path.abspath(img.filepath))
    _assert_close(_render(scene, tmp_path), bs.reference(asset, wi, bs.WO_TOP, 1.0))
    with pytest.raises(material.MaterialError):
        material.build_material(asset, plane, image_dir=tmp_path / "missing", mode="key_lights")

