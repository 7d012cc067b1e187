"""Area lights through sample points, the world through K directions, and the Neural/PCA switch.

Same scene and tolerances as tests/blender/test_cycles_parity.py (8 x 8 texels on a 2 m plane, orthographic
camera, 1 sample, 0.01 px filter). The references use the same sample-point model as the shader
(``osl.lights.light_entries``, ``osl.world.world_directions_constant``); the sanity checks
against Cycles' own area light and world use a diffuse-like asset (zero decoder, cosine not
included, so ``f = albedo / pi``) and a Diffuse BSDF, and state the approximation error measured.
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


@pytest.fixture
def world():
    return bs.load("osl.world")


_render = bs.render_rgb


_assert_close = functools.partial(bs.assert_close, rel=REL, abs_=ABS)


def _add_area(scene, location, shape="SQUARE", size=0.6, size_y=0.3, power=50.0, rotation=(0.0, 0.0, 0.0),
              name="Area", color=(1.0, 1.0, 1.0)):
    import bpy

    obj = bs.add_light(scene, "AREA", name, location, rotation, shape=shape, size=size, size_y=size_y, energy=power,
                       color=color)
    bpy.context.view_layer.update()
    return obj


def _area_irradiance(light, samples, texels):
    """[(to_light (H, W, 3), E (H, W, 3))] per sample point: the light model of the shader (osl.lights)."""
    kind, params = bs.light_params(light)
    return bs.load("osl.lights").light_entries(kind, params, texels, bs.WO_TOP, shape=light.data.shape.lower(),
                                               samples=samples)


def _diffuse_like_asset(albedo=0.6):
    """A neural asset whose BTF is Lambertian: zero decoder, cosine not included, value = albedo / pi."""
    pre = bs.load("trainer.core.preprocess")
    dec_mod = bs.load("trainer.core.decoder")
    asset = bs.random_asset(8, latent_dim=4, hidden=(16,), seed=40, cosine_included=False, uniform=True)
    dec = asset.decoder
    asset.decoder = dec_mod.DecoderWeights(dec.latent_dim, [np.zeros_like(w) for w in dec.weights],
                                           [np.zeros_like(b) for b in dec.biases], dec.activation)
    asset.whitening.mean[...] = math.log(albedo / math.pi + pre.LOG_EPS)
    return asset


def _diffuse_material(plane, albedo):
    return bs.diffuse_material(plane, (albedo, albedo, albedo), name="cycles diffuse")


# -- area lights ------------------------------------------------------------------------------------

@pytest.mark.parametrize("shape,samples", [("SQUARE", 2), ("RECTANGLE", 3), ("DISK", 2), ("ELLIPSE", 1)])
def test_area_light_sample_points_match_numpy(material, tmp_path, shape, samples):
    asset = bs.random_asset(8, latent_dim=4, hidden=(32, 32), seed=41)
    scene, plane, _ = bs.reset_scene(8)
    light = _add_area(scene, (0.3, -0.2, 0.9), shape=shape, size=0.8, size_y=0.4, power=60.0,
                      rotation=(0.3, -0.2, 0.5), color=(1.0, 0.8, 0.6))
    mat = material.build_material(asset, plane, area_samples=samples, mode="key_lights")
    node = mat.node_tree.nodes["NBTF Decoder"]
    assert "Light0AxisU" in node.inputs and "Light0AreaNormal" in node.inputs
    img = _render(scene, tmp_path)
    texels = bs.texel_centres(8, 8)
    ref = sum(bs.reference(asset, tl, bs.WO_TOP, e) for tl, e in _area_irradiance(light, samples, texels))
    assert np.all(ref[..., 0] > 0)
    _assert_close(img, ref, rel=2e-3, abs_=1e-4)
    # light linking: Cycles does not add the area light a second time
    coll = light.light_linking.receiver_collection
    assert coll is not None and plane.name in coll.objects


def test_area_light_drivers_follow_size_and_transform(material, tmp_path):
    import bpy

    asset = bs.random_asset(8, latent_dim=4, hidden=(16,), seed=42)
    scene, plane, _ = bs.reset_scene(8)
    light = _add_area(scene, (0.0, 0.0, 1.0), shape="RECTANGLE", size=0.5, size_y=0.2)
    mat = material.build_material(asset, plane, mode="key_lights")
    node = mat.node_tree.nodes["NBTF Decoder"]
    light.location = (0.2, 0.1, 1.5)
    light.rotation_euler = (0.0, 0.0, math.radians(90.0))
    light.scale = (2.0, 1.0, 1.0)
    light.data.size_y = 0.4
    bpy.context.view_layer.update()
    _, params = bs.light_params(light)
    pos, u, v, normal = (params[r] for r in ("position", "axis_u", "axis_v", "area_normal"))
    np.testing.assert_allclose(tuple(node.inputs["Light0Position"].default_value), pos, atol=1e-6)
    np.testing.assert_allclose(tuple(node.inputs["Light0AxisU"].default_value), u, atol=1e-6)
    np.testing.assert_allclose(tuple(node.inputs["Light0AxisV"].default_value), v, atol=1e-6)
    np.testing.assert_allclose(tuple(node.inputs["Light0AreaNormal"].default_value), normal, atol=1e-6)
    np.testing.assert_allclose(np.abs(u), [0.0, 1.0, 0.0], atol=1e-6)  # local X (scaled x2) now along world Y


def test_area_light_pca_fallback_matches_numpy(material, tmp_path):
    pca_nodes = bs.load("blender_addon.pca_nodes")
    asset = bs.random_pca_asset(8, k=4, seed=43)
    scene, plane, _ = bs.reset_scene(8)
    scene.cycles.shading_system = False
    light = _add_area(scene, (-0.2, 0.3, 1.1), shape="DISK", size=0.7, power=40.0, rotation=(0.2, 0.1, 0.0))
    material.build_material(asset, plane, representation="pca", area_samples=2, mode="key_lights")
    img = _render(scene, tmp_path)
    grid, n = pca_nodes.basis_grid(asset)
    texels = bs.texel_centres(8, 8)
    ref = sum(pca_nodes.grid_reference(asset, grid, n, tl, bs.WO_TOP) * e
              for tl, e in _area_irradiance(light, 2, texels))
    _assert_close(img, ref, rel=2e-3, abs_=1e-4)


def test_area_sample_model_against_cycles_area_light(material, tmp_path):
    """Sanity: a large square light close to the plane, diffuse-like BTF vs Cycles' Diffuse BSDF.

    A 1.2 m square light 0.7 m above the 2 m plane. Measured (256 spp Cycles reference, relative
    error of the image mean / of the worst pixel): 1 x 1: 9.9 % / 84 %; 2 x 2: 2.8 % / 9.8 %;
    3 x 3: 1.3 % / 3.4 %.
    """
    albedo = 0.6
    scene, plane, _ = bs.reset_scene(8)
    scene.cycles.shading_system = False
    _add_area(scene, (0.2, 0.0, 0.7), shape="SQUARE", size=1.2, power=80.0)
    _diffuse_material(plane, albedo)
    scene.cycles.samples = 256
    truth = _render(scene, tmp_path, "cycles")[..., 0]
    asset = _diffuse_like_asset(albedo)
    scene.cycles.samples = 1
    errors = {}
    for samples in (1, 2, 3):
        material.build_material(asset, plane, area_samples=samples, mode="key_lights")
        img = _render(scene, tmp_path, f"model{samples}")[..., 0]
        errors[samples] = (abs(img.mean() - truth.mean()) / truth.mean(), float(np.max(np.abs(img - truth) / truth)))
    if os.environ.get("NBTF_PRINT_ERRORS"):
        print("\n[area] relative error (mean, worst pixel) per samples per side:", errors)
    assert errors[3][0] < 0.02 and errors[3][1] < 0.05
    assert errors[2][0] < 0.04
    assert errors[3][0] < errors[1][0]


# -- the world through K directions ---------------------------------------------------------------

def _constant_world(scene, color, strength):
    bg = scene.world.node_tree.nodes["Background"]
    bg.inputs["Color"].default_value = tuple(color) + (1.0,)
    bg.inputs["Strength"].default_value = strength


def test_world_directions_constant_world_parity(material, world, tmp_path):
    asset = bs.random_asset(8, latent_dim=4, hidden=(32, 32), seed=44)
    scene, plane, _ = bs.reset_scene(8)
    _constant_world(scene, (0.2, 0.3, 0.5), 1.5)
    k = 12
    material.build_material(asset, plane, world_directions=k, mode="key_lights")  # no lights: the world alone
    img = _render(scene, tmp_path)
    dirs, weights = world.world_directions_constant(k)
    radiance = 1.5 * np.array([0.2, 0.3, 0.5])
    ref = sum(bs.reference(asset, d, bs.WO_TOP, radiance * w) for d, w in zip(dirs, weights))
    assert np.all(ref > 0)
    _assert_close(img, ref)


def test_world_directions_with_a_sun_and_the_pca_fallback(material, world, tmp_path):
    pca_nodes = bs.load("blender_addon.pca_nodes")
    asset = bs.random_pca_asset(8, k=4, seed=45)
    scene, plane, _ = bs.reset_scene(8)
    scene.cycles.shading_system = False
    _constant_world(scene, (1.0, 1.0, 1.0), 0.5)
    wi = bs.inverse_stereographic(0.25, 0.5)
    bs.add_sun(scene, wi, strength=2.0)
    material.build_material(asset, plane, representation="pca", world_directions=4, mode="key_lights")
    img = _render(scene, tmp_path)
    grid, n = pca_nodes.basis_grid(asset)
    dirs, weights = world.world_directions_constant(4)
    ref = pca_nodes.grid_reference(asset, grid, n, wi, bs.WO_TOP) * 2.0 + sum(
        pca_nodes.grid_reference(asset, grid, n, d, bs.WO_TOP) * 0.5 * w for d, w in zip(dirs, weights))
    _assert_close(img, ref, rel=2e-3)


def test_world_directions_diffuse_like_equals_cycles_world(material, tmp_path):
    """The cosine-weighted set integrates a constant world exactly for a Lambertian facing +Z."""
    albedo = 0.5
    scene, plane, _ = bs.reset_scene(8)
    _constant_world(scene, (0.4, 0.6, 0.8), 1.0)
    scene.cycles.shading_system = False
    _diffuse_material(plane, albedo)
    scene.cycles.samples = 64
    truth = _render(scene, tmp_path, "cycles")
    np.testing.assert_allclose(truth.mean(axis=(0, 1)), albedo * np.array([0.4, 0.6, 0.8]), rtol=1e-2)
    scene.cycles.samples = 1
    material.build_material(_diffuse_like_asset(albedo), plane, world_directions=8, mode="key_lights")
    img = _render(scene, tmp_path, "model")
    np.testing.assert_allclose(img, np.broadcast_to(albedo * np.array([0.4, 0.6, 0.8]), img.shape), rtol=1e-3)


def _env_world(scene, rgb):
    """An equirectangular Environment Texture world from (H, W, 3) float pixels (row 0 = bottom)."""
    import bpy

    h, w = rgb.shape[:2]
    img = bpy.data.images.new("env", w, h, alpha=True, float_buffer=True)
    px = np.ones((h, w, 4), np.float32)
    px[..., :3] = rgb
    img.pixels.foreach_set(px.ravel())
    img.update()
    img.pack()
    nt = scene.world.node_tree
    env = nt.nodes.new("ShaderNodeTexEnvironment")
    env.image = img
    env.interpolation = "Closest"
    nt.links.new(env.outputs["Color"], nt.nodes["Background"].inputs["Color"])
    nt.nodes["Background"].inputs["Strength"].default_value = 1.0
    return img


def _env_pixels(seed=0, h=8, w=16):
    rng = np.random.default_rng(seed)
    rgb = rng.uniform(0.02, 0.2, (h, w, 3))
    rgb[6, 3] = (30.0, 25.0, 20.0)   # a bright "sun" pixel high in the sky
    rgb[5, 11] = (4.0, 6.0, 8.0)
    return rgb


def test_world_directions_environment_texture_parity(material, world, tmp_path):
    asset = bs.random_asset(8, latent_dim=4, hidden=(32, 32), seed=50)
    scene, plane, _ = bs.reset_scene(8)
    rgb = _env_pixels()
    _env_world(scene, rgb)
    material.build_material(asset, plane, world_directions=8, mode="key_lights")
    img = _render(scene, tmp_path)
    dirs, weights, radiance = world.world_directions_image(rgb, 8)
    assert 1 <= len(dirs) <= 8
    ref = sum(bs.reference(asset, d, bs.WO_TOP, r * w) for d, w, r in zip(dirs, weights, radiance))
    assert np.all(ref > 0)
    _assert_close(img, ref, rel=2e-3)


def test_world_directions_environment_texture_against_cycles(material, tmp_path):
    """Sanity of the equirectangular mapping and the weights: a diffuse-like BTF vs a Diffuse BSDF lit by
    the same environment in Cycles (1024 spp). Three bright pixels on black (16 x 32): the 64 directions
    land on them in proportion to their power, so what is left is the pixel-centre quadrature (cosine and
    solid angle taken at the pixel centre) and the Cycles noise. Measured: < 1 % error of the image mean.
    (With a noisy background every pixel counts and K = 32..64 directions leave an estimator error of
    1-8 % per channel at 16 x 32; the pixel-centre quadrature of all pixels is within 0.7 % of Cycles.)"""
    albedo = 0.5
    scene, plane, _ = bs.reset_scene(8)
    scene.cycles.shading_system = False
    rgb = np.zeros((16, 32, 3))
    rgb[13, 6] = (30.0, 25.0, 20.0)
    rgb[10, 22] = (4.0, 6.0, 8.0)
    rgb[9, 1] = (2.0, 1.0, 0.5)
    _env_world(scene, rgb)
    _diffuse_material(plane, albedo)
    scene.cycles.samples = 1024
    truth = _render(scene, tmp_path, "cycles")
    scene.cycles.samples = 1
    material.build_material(_diffuse_like_asset(albedo), plane, world_directions=64, mode="key_lights")
    img = _render(scene, tmp_path, "model")
    err = np.abs(img.mean(axis=(0, 1)) - truth.mean(axis=(0, 1))) / truth.mean(axis=(0, 1))
    if os.environ.get("NBTF_PRINT_ERRORS"):
        print("\n[env] relative error of the mean per channel:", err)
    assert np.all(err < 0.02)


def test_world_directions_refusals(material):
    import bpy

    asset = bs.random_asset(8, latent_dim=4, hidden=(16,), seed=46)
    scene, plane, _ = bs.reset_scene(8)
    bs.add_sun(scene, bs.WO_TOP)
    with pytest.raises(material.MaterialError, match="key_lights"):
        material.build_material(asset, plane, mode="key_closure", world_directions=4)
    scene.world.node_tree.links.clear()     # a world whose output is not connected: black, refused
    n_mat = len(bpy.data.materials)
    with pytest.raises(material.MaterialError, match="output is not connected"):
        material.build_material(asset, plane, world_directions=4, mode="key_lights")
    scene.world = None
    with pytest.raises(material.MaterialError, match="the scene has no world"):
        material.build_material(asset, plane, world_directions=4, mode="key_lights")
    assert len(bpy.data.materials) == n_mat   # any other world is captured: tests/blender/test_world_sphere.py


# -- one switch: Neural OSL or PCA fallback -------------------------------------------------------

def test_both_representations_switch(material, tmp_path):
    import bpy

    pca_nodes = bs.load("blender_addon.pca_nodes")
    neural = bs.random_asset(8, latent_dim=4, hidden=(32, 32), seed=47, name="switch neural")
    pca = bs.random_pca_asset(8, k=4, seed=47, name="switch pca")
    scene, plane, _ = bs.reset_scene(8)
    wi = bs.inverse_stereographic(-0.25, 0.5)
    bs.add_sun(scene, wi, strength=1.5)
    area = _add_area(scene, (0.1, 0.2, 1.2), size=0.5, power=30.0)

    single_neural = _render_with(material, scene, plane, tmp_path, "neural", neural)
    single_pca = _render_with(material, scene, plane, tmp_path, "pca", pca, representation="pca")

    mat = material.build_material(neural, plane, fallback_asset=pca, mode="key_lights")
    nodes = mat.node_tree.nodes
    assert {nd.bl_idname for nd in nodes} >= {"ShaderNodeScript", "ShaderNodeGroup", "ShaderNodeMixShader",
                                             "ShaderNodeValue"}
    assert mat["nbtf_representation"] == "both" and mat[material.SWITCH_PROP] == 0.0
    both0 = _render(scene, tmp_path, "both0")
    np.testing.assert_allclose(both0, single_neural, rtol=1e-5, atol=1e-7)
    ref = bs.reference(neural, wi, bs.WO_TOP, 1.5)
    assert np.all(both0 > ref - 1e-4)  # the area light adds on top of the sun

    # the switch is the material's custom property, driving the Value node
    mat[material.SWITCH_PROP] = 1.0
    mat.update_tag()
    bpy.context.view_layer.update()
    assert nodes[material.SWITCH_NODE].outputs[0].default_value == pytest.approx(1.0)
    both1 = _render(scene, tmp_path, "both1")
    np.testing.assert_allclose(both1, single_pca, rtol=1e-5, atol=1e-7)
    grid, n = pca_nodes.basis_grid(pca)
    assert not np.allclose(both1, both0, rtol=1e-2)
    assert np.all(both1 >= pca_nodes.grid_reference(pca, grid, n, wi, bs.WO_TOP) * 1.5 * (1 - 1e-3) - 1e-5)
    material.set_representation(mat, 0.0)
    np.testing.assert_allclose(_render(scene, tmp_path, "both0b"), single_neural, rtol=1e-5, atol=1e-7)

    # rebuilding is idempotent; the light linking covers both representations
    before = {name: len(getattr(bpy.data, name)) for name in ("materials", "images", "texts", "node_groups")}
    drivers = len(mat.node_tree.animation_data.drivers)
    material.build_material(neural, plane, fallback_asset=pca, mode="key_lights")
    assert {name: len(getattr(bpy.data, name)) for name in before} == before
    assert len(mat.node_tree.animation_data.drivers) == drivers
    assert plane.name in area.light_linking.receiver_collection.objects
    # back to one representation: the switch goes away
    mat = material.build_material(neural, plane, mode="key_lights")
    assert material.SWITCH_PROP not in mat.keys() and mat["nbtf_representation"] == "neural"
    assert not any(nd.bl_idname == "ShaderNodeGroup" for nd in mat.node_tree.nodes)
    with pytest.raises(material.MaterialError):
        material.set_representation(mat, 1.0)


def _render_with(material, scene, plane, tmp_path, name, asset, **kwargs):
    kwargs.setdefault("mode", "key_lights")
    material.build_material(asset, plane, **kwargs)
    return _render(scene, tmp_path, name)


@pytest.mark.parametrize("case", ["grid_mismatch", "not_pca", "both_without_fallback"])
def test_both_refusals_leave_the_scene_unchanged(material, case):
    import bpy

    neural = bs.random_asset(8, latent_dim=4, hidden=(16,), seed=48)
    pca = bs.random_pca_asset(4 if case == "grid_mismatch" else 8, k=4, seed=48)
    scene, plane, _ = bs.reset_scene(8)
    bs.add_sun(scene, bs.WO_TOP)
    kwargs = {"fallback_asset": pca}
    if case == "not_pca":
        kwargs["fallback_asset"] = bs.random_asset(8, latent_dim=4, hidden=(16,), seed=49)
    elif case == "both_without_fallback":
        kwargs = {"representation": "both"}
    before = {name: len(getattr(bpy.data, name)) for name in ("materials", "images", "texts", "node_groups",
                                                               "collections")}
    with pytest.raises(material.MaterialError):
        material.build_material(neural, plane, **kwargs)
    assert {name: len(getattr(bpy.data, name)) for name in before} == before
    assert len(plane.data.materials) == 0


def test_both_with_assets_of_the_same_name_keep_their_own_maps(material, tmp_path):
    pca_nodes = bs.load("blender_addon.pca_nodes")
    neural = bs.random_asset(8, latent_dim=4, hidden=(16,), seed=51, name="fabric")
    pca = bs.random_pca_asset(8, k=4, seed=51, name="fabric")  # other whitening statistics
    assert not np.allclose(neural.whitening.mean, pca.whitening.mean)
    scene, plane, _ = bs.reset_scene(8)
    wi = bs.inverse_stereographic(0.25, 0.25)
    bs.add_sun(scene, wi, strength=1.0)
    mat = material.build_material(neural, plane, fallback_asset=pca, mode="key_lights")
    _assert_close(_render(scene, tmp_path, "n"), bs.reference(neural, wi, bs.WO_TOP, 1.0))
    material.set_representation(mat, 1.0)
    grid, n = pca_nodes.basis_grid(pca)
    _assert_close(_render(scene, tmp_path, "p"), pca_nodes.grid_reference(pca, grid, n, wi, bs.WO_TOP), rel=2e-3)
