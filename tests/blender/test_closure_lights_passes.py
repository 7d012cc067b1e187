"""Closure mode under every kind of Cycles light, and in the light-group and denoising passes.

The closure-mode Lambert asset of tests/blender/test_closure_shadows.py (``lambert_asset``: one ramp on the
normal, knots ``a * i / 7``, exactly a Lambertian of albedo ``a``) against a Diffuse BSDF of colour
``a`` (Cycles' ``diffuse_ramp`` and ``diffuse`` closures both sample the cosine hemisphere, so the
same seed gives the same paths and the two renders agree far below the sampling noise):

1. Each light setting renders alike, within 1% relative RMSE over the lit plane (pixels brighter
   than 1e-3 of the brightest): a sun with exposure +1, a sun with a 3000 K blackbody temperature,
   an unnormalized area light, a light hidden from render after the material was built (no light
   from it), a spot on an object scaled (1, 2, 1), a spot with blend, a point light with radius 0.5,
   an emissive mesh beside the plane (no lamp), and a light group (the group's pass equals the
   combined pass when its light is the only one).
2. The denoiser's passes: the normal pass is the plane's normal (Cycles writes it in its camera
   space, +z away from the camera) for closure mode as for the Diffuse BSDF, and the albedo pass is
   not the beauty, and it is the Diffuse BSDF's albedo ``a``: Cycles takes a closure's albedo from its
   weight, so the shader puts each ramp's colour (its largest knot) in the weight and the shape in the
   knots.

Scene: tests/bpy_scene.py (16 x 16 px, orthographic camera filling the plane, black world, no
bounces); 1 sample for the delta lights, 16 for the others, the same seed for both materials.
NBTF_PRINT_ERRORS=1 prints the errors measured.
"""

from __future__ import annotations

import math
import os

import bpy_scene as bs
import numpy as np
import pytest
from test_closure_shadows import ALBEDO, _print, lambert_asset, node_material, rel_rmse, surface

pytestmark = [pytest.mark.bpy, pytest.mark.skipif(not bs.have_bpy_osl(), reason="needs bpy with Cycles OSL")]

RES = 16
AGREE = 0.01          # relative RMSE over the lit plane, closure vs Diffuse BSDF (same seed)
LIT = 1e-3            # lit: brighter than this fraction of the brightest pixel
ALBEDO_AGREE = 0.05   # denoising albedo, closure vs Diffuse BSDF


# -- lights -----------------------------------------------------------------------------------------
def new_light(scene, kind: str, energy: float, location=(0.0, 0.0, 0.0), radius: float = 0.0, name=None):
    import bpy

    data = bpy.data.lights.new(name or kind.title(), kind)
    data.energy = energy
    if kind == "SUN":
        data.angle = 0.0
    else:
        data.shadow_soft_size = radius
    obj = bpy.data.objects.new(data.name, data)
    scene.collection.objects.link(obj)
    obj.location = location
    return obj


def sun(scene, theta=30.0, phi=20.0, strength=2.0, name="Sun"):
    obj = new_light(scene, "SUN", strength, name=name)
    bs.point_sun(obj, bs.direction(theta, phi))
    return obj


def case_sun_exposure(scene):
    sun(scene).data.exposure = 1.0


def case_temperature(scene):
    data = sun(scene).data
    data.use_temperature = True
    data.temperature = 3000.0


def case_area_unnormalized(scene):
    data = new_light(scene, "AREA", 20.0, location=(0.2, -0.1, 1.2)).data
    data.shape = "RECTANGLE"
    data.size, data.size_y = 0.6, 0.3
    data.normalize = False


def case_hidden(scene):
    """A point light stays, a sun is hidden from render once the material is built."""
    new_light(scene, "POINT", 40.0, location=(-0.3, 0.2, 1.5))
    hidden = sun(scene, theta=50.0, phi=-40.0, strength=3.0, name="Hidden")

    def hide():
        hidden.hide_render = True
    return hide


def case_spot_scaled(scene):
    obj = new_light(scene, "SPOT", 60.0, location=(0.1, 0.0, 1.5))
    obj.data.spot_size = math.radians(50.0)
    obj.data.spot_blend = 0.0
    obj.scale = (1.0, 2.0, 1.0)        # an elliptic cone: twice as wide along y


def case_spot_blend(scene):
    obj = new_light(scene, "SPOT", 60.0, location=(-0.1, 0.1, 1.5))
    obj.data.spot_size = math.radians(60.0)
    obj.data.spot_blend = 0.6


def case_point_radius(scene):
    new_light(scene, "POINT", 40.0, location=(0.3, -0.2, 1.0), radius=0.5)


def case_emissive_mesh(scene):
    """A 1 m emissive plane outside the view (x 1.25 .. 1.75), tilted to face the BTF plane."""
    import bpy

    bpy.ops.mesh.primitive_plane_add(size=1.0, location=(1.5, 0.0, 0.8))
    emitter = bpy.context.active_object
    emitter.rotation_euler = (0.0, math.radians(-120.0), 0.0)   # normal (-0.87, 0, -0.5)

    def make(nodes, links, out):
        e = nodes.new("ShaderNodeEmission")
        e.inputs["Color"].default_value = (1.0, 0.9, 0.7, 1.0)
        e.inputs["Strength"].default_value = 8.0
        links.new(e.outputs["Emission"], out.inputs["Surface"])
    emitter.data.materials.append(node_material("emitter", make))


CASES = {
    "sun_exposure": (case_sun_exposure, 1),
    "temperature": (case_temperature, 1),
    "area_unnormalized": (case_area_unnormalized, 16),
    "hidden_light": (case_hidden, 16),
    "spot_scaled": (case_spot_scaled, 1),
    "spot_blend": (case_spot_blend, 1),
    "point_radius": (case_point_radius, 16),
    "emissive_mesh": (case_emissive_mesh, 16),
}


def build_plane(mods, plane, kind: str) -> None:
    material, lobes = mods
    if kind == "closure":
        material.build_material(lambert_asset(lobes), plane, mode="closure")
    else:
        plane.data.materials.append(surface("diffuse", ALBEDO))


def case_render(mods, tmp_path, case: str, kind: str, seed: int = 0) -> np.ndarray:
    setup, samples = CASES[case]
    scene, plane, _ = bs.reset_scene(RES)
    scene.cycles.samples = samples
    scene.cycles.seed = seed
    after = setup(scene)
    build_plane(mods, plane, kind)
    if after is not None:
        after()
    return bs.render_rgb(scene, tmp_path, f"{case}_{kind}_{seed}").astype(np.float64)


def lit_rel_rmse(img, ref) -> float:
    lum = ref.mean(axis=-1)
    lit = lum > LIT * lum.max()
    assert lit.sum() >= 16, int(lit.sum())
    return rel_rmse(img[lit], ref[lit])


@pytest.mark.parametrize("case", list(CASES))
def test_every_light_renders_like_a_diffuse_bsdf(mods, tmp_path, case):
    closure = case_render(mods, tmp_path, case, "closure")
    diffuse = case_render(mods, tmp_path, case, "diffuse")
    assert np.all(np.isfinite(closure)) and diffuse.max() > 1e-3
    err = lit_rel_rmse(closure, diffuse)
    msg = f"\n[{case}] rel RMSE closure vs diffuse {err:.3g}"
    if CASES[case][1] > 1 and os.environ.get("NBTF_PRINT_ERRORS"):   # the sampling noise, for scale
        other = case_render(mods, tmp_path, case, "diffuse", seed=1)
        msg += f"; noise (diffuse, seeds 0 and 1) {lit_rel_rmse(other, diffuse):.3g}"
    _print(msg)
    assert err < AGREE, err
    if case == "sun_exposure":   # exposure +1 doubles the strength: E 2 a cos / pi
        expected = 2.0 * 2.0 * np.asarray(ALBEDO) * bs.direction(30.0, 20.0)[2] / math.pi
        assert np.allclose(closure, expected, rtol=2e-3)
    if case == "hidden_light":   # with the remaining light hidden too, the plane is black
        import bpy

        bpy.data.objects["Point"].hide_render = True
        assert np.max(bs.render_rgb(bpy.context.scene, tmp_path, "hidden_all")) == 0.0


# -- multilayer passes ------------------------------------------------------------------------------
def render_layers(scene, path: str) -> dict[str, np.ndarray]:
    """Render a multilayer EXR: pass name (``Combined``, ``Denoising Albedo``, ...) -> (H, W, C),
    channels in the order R G B / X Y Z, alpha dropped."""
    import bpy

    from trainer.core import exr

    scene.render.filepath = path
    settings = scene.render.image_settings
    settings.media_type = "MULTI_LAYER_IMAGE"
    settings.color_depth = "32"
    bpy.ops.render.render(write_still=True)
    return {name.split(".", 1)[-1]: px.astype(np.float64) for name, px in exr.read_layers(path, "RGBXYZ").items()}


def test_light_group_pass_is_the_combined_pass_of_its_only_light(mods, tmp_path):
    out = {}
    for kind in ("closure", "diffuse"):
        scene, plane, _ = bs.reset_scene(RES)
        key = sun(scene, theta=40.0, phi=60.0, strength=2.5, name="Key")
        scene.view_layers[0].lightgroups.add(name="key")
        key.lightgroup = "key"
        build_plane(mods, plane, kind)
        out[kind] = render_layers(scene, str(tmp_path / f"lightgroup_{kind}.exr"))
    closure, diffuse = out["closure"], out["diffuse"]
    assert "Combined_key" in closure, sorted(closure)
    group, combined = closure["Combined_key"], closure["Combined"]
    err = lit_rel_rmse(group, diffuse["Combined_key"])
    _print(f"\n[light group] max |group - combined| {np.max(np.abs(group - combined)):.3g} "
           f"(max {combined.max():.3g}); group pass, closure vs diffuse rel RMSE {err:.3g}")
    assert group.min() > 0.0
    assert np.allclose(group, combined, rtol=1e-6, atol=0.0)
    assert err < AGREE


def denoising_render(mods, tmp_path, kind: str) -> dict[str, np.ndarray]:
    """The plane tilted by 20 degrees about x (scaled to fill the view), a sun, the denoising passes stored."""
    scene, plane, _ = bs.reset_scene(RES)
    plane.rotation_euler = (math.radians(20.0), 0.0, 0.0)
    plane.scale = (2.0, 2.0, 1.0)
    sun(scene, theta=30.0, phi=80.0)
    scene.view_layers[0].cycles.denoising_store_passes = True
    build_plane(mods, plane, kind)
    return render_layers(scene, str(tmp_path / f"denoising_{kind}.exr"))


# Cycles' camera space looks along +z: a normal towards the camera has z < 0. The tilted plane's
# world normal (0, -sin 20, cos 20), seen by a camera with no rotation, is (0, -sin 20, -cos 20).
PLANE_NORMAL_CAMERA = np.array([0.0, -math.sin(math.radians(20.0)), -math.cos(math.radians(20.0))])


def test_denoising_normal_is_the_plane_normal_and_albedo_is_not_the_beauty(mods, tmp_path):
    closure = denoising_render(mods, tmp_path, "closure")
    diffuse = denoising_render(mods, tmp_path, "diffuse")
    normal, albedo, beauty = closure["Denoising Normal"], closure["Denoising Albedo"], closure["Combined"]
    _print(f"\n[denoising] closure normal {normal.reshape(-1, 3).mean(0)}, diffuse normal "
           f"{diffuse['Denoising Normal'].reshape(-1, 3).mean(0)}; closure albedo "
           f"{albedo.reshape(-1, 3).mean(0)}, diffuse albedo {diffuse['Denoising Albedo'].reshape(-1, 3).mean(0)}, "
           f"closure beauty {beauty.reshape(-1, 3).mean(0)}")
    assert np.allclose(normal, PLANE_NORMAL_CAMERA, atol=1e-5)
    assert np.allclose(diffuse["Denoising Normal"], PLANE_NORMAL_CAMERA, atol=1e-5)
    assert np.all(np.isfinite(albedo)) and albedo.min() > 0.0
    assert rel_rmse(albedo, beauty) > 0.1


def test_denoising_albedo_is_the_diffuse_albedo(mods, tmp_path):
    closure = denoising_render(mods, tmp_path, "closure")["Denoising Albedo"]
    diffuse = denoising_render(mods, tmp_path, "diffuse")["Denoising Albedo"]
    assert np.allclose(diffuse, ALBEDO, rtol=1e-5)
    assert np.max(np.abs(closure / diffuse - 1.0)) < ALBEDO_AGREE, closure.reshape(-1, 3).mean(0)
