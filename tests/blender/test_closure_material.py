"""Closure mode in Cycles: the generated closure shader equals the numpy lobe model, and Cycles lights it.

Scene (tests/bpy_scene.py): 8 x 8 texels on a 2 m plane, an orthographic
camera, 1 sample, a sun of angle 0, black world, no bounces. A pixel is then
``E * f_cos(texel, wi, wo)`` with ``f_cos`` from ``trainer.core.lobes.evaluate``
(Cycles evaluates the closures; the closure twins are tested on their own in
test_closure_parity.py). Tolerance 2e-3 relative: float32 OSL and Cycles'
own float32 closure code against float64 numpy.
"""

from __future__ import annotations

import functools

import bpy_scene as bs
import numpy as np
import pytest
from lobe_assets import with_lobes

pytestmark = [pytest.mark.bpy, pytest.mark.skipif(not bs.have_bpy_osl(), reason="needs bpy with Cycles OSL")]

REL = 2e-3
ABS = 1e-5
_assert_close = functools.partial(bs.assert_close, rel=REL, abs_=ABS)


def lobe_asset(mods, seed=3, **kw):
    asset = bs.random_asset(8, latent_dim=6, hidden=(16, 16), seed=seed)
    return with_lobes(asset, mods[1], seed=seed, **kw)


def reference(mods, asset, wi, wo, e=1.0, mirror_u=False, mirror_v=False):
    """numpy closure-mode radiance (H, W, 3) for world directions over the plane.

    ``mirror_u``: the texture is seen mirrored in x (texel columns reversed, +u along world -x);
    ``mirror_v``: likewise in y (rows reversed, +v along world -y)."""
    lobes = mods[1]
    H, W, k = asset.latents.shape
    lat, mean = asset.latents, asset.whitening.mean
    wi, wo = np.array(wi, float), np.array(wo, float)
    if mirror_u:   # the texel under pixel column c is column W-1-c, and the tangent points along -x
        lat, mean = lat[:, ::-1], mean[:, ::-1]
        wi[0], wo[0] = -wi[0], -wo[0]
    if mirror_v:
        lat, mean = lat[::-1], mean[::-1]
        wi[1], wo[1] = -wi[1], -wo[1]
    f = lobes.evaluate(asset.lobe_decoder, lat.reshape(-1, k), mean.reshape(-1, 3), wi, wo)
    return (f * e).reshape(H, W, 3)


@pytest.mark.parametrize("theta_i,phi_i", [(0.0, 0.0), (40.0, 30.0), (75.0, -120.0), (88.0, 90.0)])
def test_closure_render_equals_numpy_lobe_model(mods, tmp_path, theta_i, phi_i):
    material, _ = mods
    asset = lobe_asset(mods)
    scene, plane, _ = bs.reset_scene(8)
    mat, wi = bs.build_under_sun(material, asset, scene, plane, theta_i, phi_i, strength=2.0)
    assert mat["nbtf_mode"] == "closure"
    _assert_close(bs.render_rgb(scene, tmp_path), reference(mods, asset, wi, [0.0, 0.0, 1.0], 2.0))


@pytest.mark.parametrize("theta_o,phi_o", [(30.0, 200.0), (60.0, 10.0), (80.0, -70.0)])
def test_closure_render_follows_the_view(mods, tmp_path, theta_o, phi_o):
    """Uniform texels, a tilted orthographic camera: the decoder sees the view direction."""
    material, _ = mods
    asset = with_lobes(bs.random_asset(8, latent_dim=6, hidden=(16, 16), seed=6, uniform=True), mods[1], seed=6)
    scene, plane, wo = bs.tilted_view_scene(theta_o, phi_o)
    wi = bs.direction(40.0, 120.0)
    bs.add_sun(scene, wi, strength=1.0)
    material.build_material(asset, plane, uv_scale=1.0)
    ref = reference(mods, asset, wi, wo)
    _assert_close(bs.render_rgb(scene, tmp_path), ref)
    assert not np.allclose(ref, reference(mods, asset, wi, [0.0, 0.0, 1.0]), rtol=1e-2)


def test_lights_added_after_the_build_are_lit_without_rebuild(mods, tmp_path):
    """Cycles picks one light per sample, so each light is checked alone: the first is hidden, not deleted."""
    material, _ = mods
    asset = lobe_asset(mods, seed=5)
    scene, plane, _ = bs.reset_scene(8)
    w1, w2 = bs.direction(30.0, 0.0), bs.direction(60.0, 135.0)
    first = bs.add_sun(scene, w1, strength=1.0)
    material.build_material(asset, plane)
    _assert_close(bs.render_rgb(scene, tmp_path, "one"), reference(mods, asset, w1, [0, 0, 1]))
    bs.add_sun(scene, w2, strength=3.0, color=(1.0, 0.5, 0.25), name="Second")
    first.hide_render = True
    ref = reference(mods, asset, w2, [0, 0, 1], np.array([3.0, 1.5, 0.75]))
    _assert_close(bs.render_rgb(scene, tmp_path, "two"), ref)


def _assert_mirrored_render(mods, tmp_path, asset, scene, plane, **mirror):
    """Lit by a sun from (55, 20) degrees, the render of ``asset`` on ``plane`` is the reference mirrored as
    ``mirror`` says; the reference with the light's y turned (un-mirrored, or the frame turned by 180 degrees)
    is not."""
    material, _ = mods
    _, wi = bs.build_under_sun(material, asset, scene, plane, 55.0, 20.0, strength=1.0)
    img = bs.render_rgb(scene, tmp_path)
    ref = reference(mods, asset, wi, [0, 0, 1], **mirror)
    _assert_close(img, ref)
    other = reference(mods, asset, [wi[0], -wi[1], wi[2]], [0, 0, 1], **mirror)
    assert np.max(np.abs(other - ref)) > 10 * REL * np.max(np.abs(ref))


def test_mirrored_uv_mirrors_the_btf(mods, tmp_path):
    """A mirrored UV island mirrors the BTF (signed bitangent), it does not turn it by 180 degrees."""
    asset = lobe_asset(mods, seed=7)
    scene, plane, _ = bs.reset_scene(8)
    uv = plane.data.uv_layers.active
    for loop in uv.data:
        loop.uv = (1.0 - loop.uv[0], loop.uv[1])
    # not vacuous: the frame turned by 180 degrees (b = n x t, unsigned) would give local (-x, -y, z)
    _assert_mirrored_render(mods, tmp_path, asset, scene, plane, mirror_u=True)


def test_back_face_shows_the_btf_mirrored_like_its_texels(mods, tmp_path):
    """Turned over (the camera sees the back), the texel layout is mirrored, and so is each texel's BTF."""
    import math

    asset = lobe_asset(mods, seed=7)
    scene, plane, _ = bs.reset_scene(8)
    plane.rotation_euler = (math.pi, 0.0, 0.0)   # the back faces the camera; +v runs along world -y
    _assert_mirrored_render(mods, tmp_path, asset, scene, plane, mirror_v=True)


def test_closure_build_leaves_lights_links_and_other_slots_alone(mods):
    import bpy

    material, _ = mods
    asset = lobe_asset(mods, seed=9)
    scene, plane, _ = bs.reset_scene(8)
    sun = bs.add_sun(scene, bs.direction(30.0, 0.0))
    other = bpy.data.materials.new("Other")
    plane.data.materials.append(other)
    keep = bpy.data.materials.new("Keep")
    plane.data.materials.append(keep)
    plane.active_material_index = 1
    mat = material.build_material(asset, plane)
    assert [m.name for m in plane.data.materials] == ["Other", mat.name]
    assert sun.light_linking.receiver_collection is None
    assert not sun.animation_data and not plane.animation_data
    assert len(mat.node_tree.nodes["NBTF Closures"].inputs) and mat.node_tree.animation_data is None
    mat2 = material.build_material(asset, plane, slot=0)
    assert mat2 == mat and [m.name for m in plane.data.materials] == [mat.name, mat.name]
    with pytest.raises(material.MaterialError, match="slot 5"):
        material.build_material(asset, plane, slot=5)


def test_closure_mode_after_key_lights_removes_our_light_linking(mods):
    material, _ = mods
    asset = lobe_asset(mods, seed=11)
    scene, plane, _ = bs.reset_scene(8)
    sun = bs.add_sun(scene, bs.direction(30.0, 0.0))
    material.build_material(asset, plane, mode="key_lights")
    coll = sun.light_linking.receiver_collection
    assert coll is not None and plane.name in coll.objects
    material.build_material(asset, plane)
    assert sun.light_linking.receiver_collection is None


def test_asset_without_lobe_decoder_is_refused_clearly_and_changes_nothing(mods):
    import bpy

    material, _ = mods
    asset = bs.random_asset(8, latent_dim=6, hidden=(16, 16), seed=1)
    scene, plane, _ = bs.reset_scene(8)
    before = (len(bpy.data.materials), len(bpy.data.images), len(bpy.data.texts))
    with pytest.raises(material.MaterialError, match="no lobe decoder.*Exact Key Lights"):
        material.build_material(asset, plane)
    assert (len(bpy.data.materials), len(bpy.data.images), len(bpy.data.texts)) == before
    assert len(plane.data.materials) == 0


def test_light_reaches_the_diffuse_and_glossy_passes(mods, tmp_path):
    """Cycles splits the closures into its passes: diffuse (ramps) and glossy (GGX), nothing in emission."""
    material, _ = mods
    asset = lobe_asset(mods, seed=13)
    scene, plane, _ = bs.reset_scene(8)
    bs.add_sun(scene, bs.direction(20.0, 0.0), strength=1.0)
    material.build_material(asset, plane)
    vl = scene.view_layers[0]
    vl.use_pass_diffuse_direct = True
    vl.use_pass_glossy_direct = True
    vl.use_pass_emit = True
    import bpy

    from trainer.core import exr

    scene.render.filepath = str(tmp_path / "passes.exr")
    settings = scene.render.image_settings
    if hasattr(settings, "media_type"):   # Blender 5: multilayer is a media type
        settings.media_type = "MULTI_LAYER_IMAGE"
    else:
        settings.file_format = "OPEN_EXR_MULTILAYER"
    scene.render.image_settings.color_depth = "32"
    bpy.ops.render.render(write_still=True)
    chans = {name: px.astype(np.float64) for name, px in exr.read_parts(tmp_path / "passes.exr").items()}
    names = list(chans)

    def total(part):
        keys = [n for n in names if part in n]
        assert keys, (part, names)
        return sum(float(np.sum(chans[k])) for k in keys)

    assert total("Diffuse Direct") > 0.0
    assert total("Glossy Direct") > 0.0
    assert total("Emission") == 0.0


def test_extreme_latents_and_statistics_render_finite_and_non_negative(mods, tmp_path):
    """Latents of +-1e6 and whitening means of +-80 (exp overflows float32): the head clamps, nothing escapes."""
    material, _ = mods
    asset = lobe_asset(mods, seed=17)
    rng = np.random.default_rng(0)
    asset.latents = (rng.choice([-1e6, 1e6, 0.0], size=asset.latents.shape)).astype(np.float32)
    asset.whitening.mean[...] = rng.choice([-80.0, 80.0, 0.0], size=asset.whitening.mean.shape)
    scene, plane, _ = bs.reset_scene(8)
    bs.add_sun(scene, bs.direction(89.0, 10.0), strength=1.0)   # grazing light too
    material.build_material(asset, plane)
    img = bs.render_rgb(scene, tmp_path)
    assert np.all(np.isfinite(img)) and np.all(img >= 0.0)
    ref = reference(mods, asset, bs.direction(89.0, 10.0), [0.0, 0.0, 1.0])
    assert np.all(np.isfinite(ref)) and np.all(ref >= 0.0)
