"""The ambient of the exact key-light modes (issue 12, item 5).

* key_lights: the ambient diffuse uses each texel's arithmetic directional albedo (``trainer.core.albedo``),
  not ``pi * exp(mean log)``, a geometric mean far below it for a peaky BTF;
* key_closure: no ambient emission on top of the key closure, which Cycles already lights with the world
  (it glowed at 0.999 where 0.499 is right);
* key_closure: the closure albedo ``pi f / cos`` is capped at 1 and the rest of the key light emitted
  (shadowed by ``trace()``), so no diffuse closure of albedo 9-28 multiplies the world and bounces.
"""

from __future__ import annotations

import math

import bpy_scene as bs
import numpy as np
import pytest
from test_key_light_settings import lambert_neural_asset as lambert_asset  # value = albedo / pi

albedo_mod = bs.load("trainer.core.albedo")




# -- the albedo map (numpy) ---------------------------------------------------------------------------------------
def test_a_lambertian_has_its_albedo():
    rho = albedo_mod.directional_albedo(lambert_asset((0.2, 0.5, 0.9), size=4))
    assert rho.shape == (4, 4, 3) and rho.dtype == np.float32
    # the horizon fade of the 89-degree sampling takes a little at grazing light and view
    np.testing.assert_allclose(rho.mean(axis=(0, 1)), (0.2, 0.5, 0.9), rtol=5e-3)


def test_quadrature_agrees_with_an_independent_monte_carlo_estimate():
    asset = bs.random_asset(4, latent_dim=4, hidden=(16, 16), seed=7)
    rho = albedo_mod.directional_albedo(asset)
    rec, dec = bs.load("trainer.core.reconstruct"), bs.load("trainer.core.decoder")
    rng = np.random.default_rng(0)
    n = 40000
    wi = rng.normal(size=(n, 3))
    wi[:, 2] = np.abs(wi[:, 2])
    wi /= np.linalg.norm(wi, axis=1, keepdims=True)   # uniform over the hemisphere: pdf 1 / (2 pi)
    r, phi = np.sqrt(rng.uniform(size=n)), rng.uniform(0, 2 * math.pi, n)
    wo = np.stack([r * np.cos(phi), r * np.sin(phi), np.sqrt(1 - r * r)], axis=1)   # cosine-weighted views
    fade = dec.horizon_fade(wi, wo, dec.fade_limits(asset.sampling))
    for ty, tx in ((0, 0), (1, 3), (3, 2)):
        f = rec.reconstruct(asset, ty, tx, wi, wo).astype(np.float64) * fade[:, None]
        mc = 2 * math.pi * f.mean(axis=0)
        np.testing.assert_allclose(rho[ty, tx], mc, rtol=0.04)


def test_satin_arithmetic_albedo_against_the_old_geometric_mean():
    """The issue's numbers: on the synthetic satin, the geometric mean of the log values gave (0.44, 0.047,
    0.082) where the albedo is (0.56, 0.27, 0.29)."""
    synth = bs.load("trainer.synth").make_synthetic("satin", 8, bs.load("trainer.core.sampling").parse_spec(
        "ubo2014:every=3"), seed=0)
    pre = bs.load("trainer.core.preprocess")

    class Texels:   # the closed-form truth as the model to integrate
        height, width, sampling, cosine_included = synth.height, synth.width, synth.sampling, True

    rho = albedo_mod.directional_albedo(Texels, evaluate=synth.evaluate).mean(axis=(0, 1))
    values = synth.block(0, 0, 8, 8)
    geometric = np.clip(2 * math.pi * pre.inverse_log(pre.log_transform(values).mean(axis=2)), 0, 1).mean(axis=(0, 1))
    print(f"\n[satin] arithmetic {rho}, geometric {geometric}")
    np.testing.assert_allclose(rho, (0.56, 0.27, 0.29), atol=0.03)
    assert np.all(geometric[1:] < 0.5 * rho[1:])


# -- in Cycles ----------------------------------------------------------------------------------------------------


def _world(scene, radiance):
    bg = scene.world.node_tree.nodes["Background"]
    bg.inputs["Color"].default_value = (1.0, 1.0, 1.0, 1.0)
    bg.inputs["Strength"].default_value = radiance


@pytest.mark.bpy
@pytest.mark.skipif(not bs.have_bpy_osl(), reason="needs bpy with Cycles OSL")
@pytest.mark.parametrize("representation", ["neural", "pca"])
def test_ambient_is_the_albedo_map_lit_by_the_world(material, tmp_path, representation):
    """Against a Cycles Diffuse BSDF textured with ``0.7 x albedo``: same closure, same seed, same world."""
    import bpy

    asset = bs.random_asset(8, latent_dim=4, hidden=(32, 32), seed=25) if representation == "neural" else \
        bs.random_pca_asset(8, k=4, seed=25)
    scene, plane, _ = bs.reset_scene(8)
    scene.cycles.samples = 16
    _world(scene, 0.8)
    bs.add_sun(scene, bs.direction(120.0, 0.0), strength=1.0)   # below the horizon: the key light adds nothing
    material.build_material(asset, plane, mode="key_lights", representation=representation, ambient_strength=0.7)
    img = bs.render_rgb(scene, tmp_path, "ambient").astype(np.float64)
    rho = np.clip(material.ambient_albedo(asset, 0.7), 0, 1)
    assert 0.02 < rho.min() and np.ptp(rho) > 0.05
    ref_img = bpy.data.images.new("ref albedo", 8, 8, alpha=True, float_buffer=True)
    px = np.ones((8, 8, 4), np.float32)
    px[..., :3] = 0.7 * rho[::-1]   # Blender rows start at the bottom
    ref_img.pixels.foreach_set(px.ravel())
    ref_img.update()
    ref_img.pack()
    ref_img.colorspace_settings.name = "Non-Color"
    bs.diffuse_material(plane, ref_img)
    ref = bs.render_rgb(scene, tmp_path, "reference").astype(np.float64)
    assert ref.mean() > 0.05
    np.testing.assert_allclose(img, ref, rtol=2e-3, atol=1e-5)


@pytest.mark.bpy
@pytest.mark.skipif(not bs.have_bpy_osl(), reason="needs bpy with Cycles OSL")
@pytest.mark.parametrize("representation", ["neural", "pca"])
def test_key_closure_has_no_ambient_glow(material, tmp_path, representation):
    """A Lambertian of albedo 0.5 under a white world of 1, its key light off: 0.5, as a Diffuse BSDF (it was
    0.999: an ambient emission on top of the closure that the world already lights). ambient_strength is
    refused in this mode."""
    asset = lambert_asset(0.5, size=8)
    if representation == "pca":
        asset = bs.random_pca_asset(8, k=4, seed=3)
    scene, plane, _ = bs.reset_scene(8)
    scene.cycles.samples = 16
    _world(scene, 1.0)
    bs.add_sun(scene, bs.direction(30.0, 0.0), strength=0.0)   # sets the closure's albedo, adds no light
    with pytest.raises(material.MaterialError, match="key_closure mode has no ambient"):
        material.build_material(asset, plane, mode="key_closure", representation=representation,
                                ambient_strength=0.5)
    material.build_material(asset, plane, mode="key_closure", representation=representation)
    img = bs.render_rgb(scene, tmp_path, "kc").astype(np.float64)
    if representation == "neural":
        bs.diffuse_material(plane, (0.5, 0.5, 0.5))
        ref = bs.render_rgb(scene, tmp_path, "diffuse").astype(np.float64)
        np.testing.assert_allclose(img, ref, rtol=2e-3, atol=1e-5)
    else:   # the world through the capped key closure only: never above the world's own radiance
        assert 0.0 < img.max() <= 1.0 + 1e-3


@pytest.mark.bpy
@pytest.mark.skipif(not bs.have_bpy_osl(), reason="needs bpy with Cycles OSL")
def test_key_closure_caps_the_albedo_and_emits_the_rest(material, tmp_path):
    """A Lambertian of albedo 3 (a specular-peak stand-in): under its key sun the image is still exactly
    f_cos E (capped diffuse + emitted rest); the world sees a closure of albedo 1, not 3; with a blocker
    over half the plane the emitted rest is shadowed too."""
    import bpy

    asset = lambert_asset(3.0, size=8)
    wi = bs.direction(30.0, 0.0)
    scene, plane, _ = bs.reset_scene(8)
    sun = bs.add_sun(scene, wi, strength=1.0)
    material.build_material(asset, plane, mode="key_closure")
    key = bs.render_rgb(scene, tmp_path, "key").astype(np.float64)
    np.testing.assert_allclose(key, 3.0 / math.pi * wi[2], rtol=2e-3)     # exact for the key light

    bpy.data.objects.remove(sun)   # the world alone: the diffuse closure's albedo is capped at 1
    scene.cycles.samples = 16
    _world(scene, 0.2)
    material.build_material(asset, plane, mode="key_closure", lights=[bs.add_sun(scene, wi, 0.0)])
    world_only = bs.render_rgb(scene, tmp_path, "world").astype(np.float64)
    bs.diffuse_material(plane, (1.0, 1.0, 1.0))
    ref = bs.render_rgb(scene, tmp_path, "white").astype(np.float64)
    np.testing.assert_allclose(world_only, ref, rtol=2e-3, atol=1e-5)     # uncapped: 3 x this
    assert "min(key_albedo" in bpy.data.texts[material.text_name(asset)].as_string()

    scene, plane, _ = bs.reset_scene(8)   # a blocker over the half x < 0, between the plane and the sun
    bs.add_sun(scene, wi, strength=1.0)
    bpy.ops.mesh.primitive_plane_add(size=1.0, location=(-0.5 + 2 * wi[0] / wi[2], 0.0, 2.0))
    bpy.context.active_object.scale = (1.0, 4.0, 1.0)
    bpy.context.active_object.visible_camera = False
    material.build_material(asset, plane, mode="key_closure")
    shadowed = bs.render_rgb(scene, tmp_path, "shadow").astype(np.float64)
    assert shadowed[:, :4].max() < 1e-6 and shadowed[:, 4:].min() > 0.5    # x < 0: nothing leaks


# -- stored at export ---------------------------------------------------------------------------------------------
def test_fit_stores_the_albedo_and_the_asset_round_trips_it(tmp_path):
    asset_mod, cli_fit = bs.load("trainer.core.asset"), bs.load("trainer.commands.cli_fit")
    asset = bs.random_asset(4, latent_dim=4, hidden=(8,), seed=9)
    assert asset.albedo is None
    assert cli_fit._write_and_report(asset, tmp_path / "a.nbtf", False, None, False) == 0
    back = asset_mod.read_asset(tmp_path / "a.nbtf")
    assert back.manifest["files"]["albedo"]["file"] == "albedo.exr"
    np.testing.assert_array_equal(back.albedo, asset.albedo)
    np.testing.assert_allclose(back.albedo, albedo_mod.directional_albedo(asset), rtol=1e-6)
    material = bs.load("blender_addon.material") if bs.have_bpy_osl() else None
    if material is not None:   # the builder takes the stored map, computing nothing
        back.albedo[...] = 0.25
        np.testing.assert_array_equal(material.ambient_albedo(back, 1.0), 0.25)
    bad = bs.random_asset(4, latent_dim=4, hidden=(8,), seed=9)
    bad.albedo = np.full((4, 3, 3), 0.5, np.float32)
    with pytest.raises(asset_mod.AssetError, match="albedo map has shape"):
        asset_mod.write_asset(bad, tmp_path / "bad.nbtf")
    assert not (tmp_path / "bad.nbtf").exists()
