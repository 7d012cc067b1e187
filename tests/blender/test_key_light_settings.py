"""Exact key-light mode under Cycles' light settings: each renders like a Diffuse BSDF, or is refused by name.

A neural asset that is exactly Lambertian (decoder output 0 in whitened log space, cosine not included,
whitening mean ``log(a / pi + LOG_EPS)``: f = a / pi everywhere) in the key-light mode against a Diffuse
BSDF of colour ``a``, in the light cases of tests/blender/test_closure_lights_passes.py: a sun with exposure +1, a
sun with a 3000 K blackbody temperature, an unnormalized area light, a light hidden from render after the
build, a spot with blend. Each within 1 % relative RMSE over the lit plane. A spot on a non-uniformly
scaled object (an elliptic cone in Cycles) is refused with a message that names it.

The key-light material is deterministic; the Diffuse reference renders delta lights with 1 sample and the
area light with 1024 (its noise then below 0.3 %); the area light is modeled with 4 x 4 sample points.
"""

from __future__ import annotations

import math

import bpy_scene as bs
import numpy as np
import pytest
from test_closure_lights_passes import AGREE, CASES, RES, lit_rel_rmse
from test_closure_shadows import ALBEDO, _print, surface

pytestmark = [pytest.mark.bpy, pytest.mark.skipif(not bs.have_bpy_osl(), reason="needs bpy with Cycles OSL")]

KEY_CASES = ("sun_exposure", "temperature", "area_unnormalized", "hidden_light", "spot_blend")


def lambert_neural_asset(albedo=ALBEDO, size: int = 8):
    eps = bs.load("trainer.core.preprocess").LOG_EPS
    asset = bs.random_asset(size, latent_dim=4, hidden=(8,), seed=5, uniform=True, cosine_included=False)
    asset.whitening.mean[...] = np.log(np.asarray(albedo) / math.pi + eps)
    asset.whitening.std[...] = 1.0
    asset.decoder.weights[-1][...] = 0.0
    asset.decoder.biases[-1][...] = 0.0
    return asset


def render_case(material, tmp_path, case: str, kind: str) -> np.ndarray:
    setup, samples = CASES[case]
    scene, plane, _ = bs.reset_scene(RES)
    scene.cycles.samples = 1 if kind == "key" or samples == 1 else 1024
    after = setup(scene)
    if kind == "key":
        material.build_material(lambert_neural_asset(), plane, mode="key_lights", area_samples=4)
    else:
        plane.data.materials.append(surface("diffuse", ALBEDO))
    if after is not None:
        after()
    return bs.render_rgb(scene, tmp_path, f"{case}_{kind}").astype(np.float64)


@pytest.mark.parametrize("case", KEY_CASES)
def test_key_lights_follow_every_light_setting_like_a_diffuse_bsdf(material, tmp_path, case):
    key = render_case(material, tmp_path, case, "key")
    diffuse = render_case(material, tmp_path, case, "diffuse")
    assert np.all(np.isfinite(key)) and diffuse.max() > 1e-3
    err = lit_rel_rmse(key, diffuse)
    _print(f"\n[{case}] rel RMSE key lights vs diffuse {err:.3g}")
    assert err < AGREE, err


def test_key_lights_refuse_an_elliptic_spot_by_name(material):
    setup, _ = CASES["spot_scaled"]
    scene, plane, _ = bs.reset_scene(RES)
    setup(scene)
    with pytest.raises(material.MaterialError, match=r"spot light 'Spot' is scaled 1 x 2.*Closures"):
        material.build_material(lambert_neural_asset(), plane, mode="key_lights")
    assert len(plane.data.materials) == 0


def test_key_lights_on_an_object_with_other_slots_need_an_explicit_choice(material, tmp_path):
    """Light linking excludes the whole object: its other materials would lose the modeled light. Refused by
    default, naming them; ``other_slots='exclude'`` accepts it; closure mode needs no choice."""
    import bpy

    scene, plane, _ = bs.reset_scene(RES)
    bs.add_sun(scene, bs.direction(30.0, 20.0), strength=2.0)
    other = surface("diffuse", (0.5, 0.5, 0.5))
    plane.data.materials.append(None)
    plane.data.materials.append(other)          # slot 1: a second material on the same object
    asset = lambert_neural_asset()
    with pytest.raises(material.MaterialError, match=rf"other material slots \({other.name}\).*Closures"):
        material.build_material(asset, plane, mode="key_lights", slot=0)
    assert plane.data.materials[0] is None and len(bpy.data.materials) == 1   # nothing built
    mat = material.build_material(asset, plane, mode="key_lights", slot=0, other_slots="exclude")
    assert plane.data.materials[0] == mat and plane.data.materials[1] == other
    sun = bpy.data.objects["Sun"]
    assert plane.name in sun.light_linking.receiver_collection.objects   # excluded, as accepted
    with pytest.raises(material.MaterialError, match="other_slots must be"):
        material.build_material(asset, plane, mode="key_lights", slot=0, other_slots="maybe")


def test_traced_shadows_are_on_by_default_on_the_cpu_only(material):
    scene, plane, _ = bs.reset_scene(RES)
    bs.add_sun(scene, bs.direction(30.0, 20.0))
    scene.cycles.device = "CPU"
    mat = material.build_material(lambert_neural_asset(), plane, mode="key_lights")
    assert mat.node_tree.nodes["NBTF Decoder"].inputs["Shadows"].default_value is True
    scene.cycles.device = "GPU"          # trace() does not run on the GPU back ends: off there
    mat = material.build_material(lambert_neural_asset(), plane, mode="key_lights")
    assert mat.node_tree.nodes["NBTF Decoder"].inputs["Shadows"].default_value is False
    mat = material.build_material(lambert_neural_asset(), plane, mode="key_lights", shadows=True)
    assert mat.node_tree.nodes["NBTF Decoder"].inputs["Shadows"].default_value is True
    scene.cycles.device = "CPU"
