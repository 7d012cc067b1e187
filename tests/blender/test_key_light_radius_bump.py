"""Exact key-light mode: a point or spot light's radius (soft falloff on and off) and a bumped normal, as Cycles.

1. Radius. Cycles (kernel/light/point.h, spot.h; scene/light.cpp) makes a point or spot light of radius r
   and power P either a disc facing the shading point (``use_soft_falloff``, the default) or a sphere, both
   of radiance ``P / (4 pi^2 r^2)``: seen from P, a uniform cone of directions about the centre, so a
   Lambertian receives ``P / (4 pi (d^2 + r^2)) cos`` (disc) or ``P / (4 pi max(d^2, r^2)) cos`` (sphere)
   while the cone is above the horizon, and the projected solid angle of the clipped cap once the horizon
   cuts it. The key-light shader gives that irradiance (the BTF still looked up at the centre direction).
   The Lambertian neural asset of tests/blender/test_key_light_settings.py in key-light mode against a Diffuse BSDF
   of the same albedo: a point light of radius 0.5 at 1-1.9 m with soft falloff on and off, one low over
   the plane (the horizon clips its cone), a wide spot of radius 0.5 with soft falloff on and off, and a
   60-degree spot with blend 0.6 whose edge falls on the plane: Cycles attenuates each point of the light by
   the cone at its own direction, which blurs the edge (the shader averages the cone over 8 x 8 directions).
   Each within 1 % relative RMSE over the lit plane; the Diffuse reference (1024 samples) has its noise
   measured with a second seed, and that noise must stay below a quarter of the bound.
2. Bump. Cycles' Diffuse BSDF with a bumped normal (bsdf.h ``bump_shadowing_term``) gives nothing for a light
   on the other side of the smoothed normal than the bumped one sees it, and softens the terminator with a
   GGX shadowing term when the material's Bump Map Correction is on (the default). A plane whose normal a
   Normal Map node tilts by 30 degrees, lit by a sun just below the plane (above the tilted normal), at
   the terminator and well above it: the key-light material fed the same normal renders like the Diffuse
   BSDF (the sun below the plane: exactly black for both), with the correction on and off.

NBTF_PRINT_ERRORS=1 prints the errors measured.
"""

from __future__ import annotations

import math

import bpy_scene as bs
import numpy as np
import pytest
from test_closure_lights_passes import AGREE, RES, lit_rel_rmse, new_light
from test_closure_shadows import ALBEDO, _print, surface
from test_key_light_settings import lambert_neural_asset

pytestmark = [pytest.mark.bpy, pytest.mark.skipif(not bs.have_bpy_osl(), reason="needs bpy with Cycles OSL")]

SOFT_SAMPLES = 1024   # the Diffuse reference under a light with a radius (noise about 0.05 %)


# -- 1. radius ------------------------------------------------------------------------------------
def _point(location, soft: bool):
    def setup(scene):
        new_light(scene, "POINT", 40.0, location=location, radius=0.5).data.use_soft_falloff = soft
    return setup


def _spot(soft: bool, size: float = 130.0, blend: float = 0.0):
    """130 degrees: the whole plane inside the cone for every point of the light; 60: a cone edge on the plane,
    which Cycles blurs (each point of the light has its own cone)."""
    def setup(scene):
        obj = new_light(scene, "SPOT", 60.0, location=(-0.1, 0.1, 1.5), radius=0.5)
        obj.data.spot_size = math.radians(size)
        obj.data.spot_blend = blend
        obj.data.use_soft_falloff = soft
    return setup


def _sun(elevation_deg: float, angle_deg: float = 20.0):
    """A sun of angular diameter ``angle_deg``: Cycles' uniform cone of irradiance E, clipped by the horizon
    when the sun is lower than half its angle (light.angle; the shader: nbtf_cone_horizon)."""
    def setup(scene):
        obj = new_light(scene, "SUN", 2.0)
        obj.data.angle = math.radians(angle_deg)
        bs.point_sun(obj, bs.direction(90.0 - elevation_deg, 30.0))
    return setup


RADIUS_CASES = {
    "sun_angle_high": _sun(50.0),
    "sun_angle_low": _sun(4.0),      # the cone's lower part lies below the horizon
    "point_radius_soft": _point((0.3, -0.2, 1.2), True),
    "point_radius_sphere": _point((0.3, -0.2, 1.2), False),
    "point_radius_low_soft": _point((1.4, 0.0, 0.3), True),      # the horizon clips the cone at the far side
    "point_radius_low_sphere": _point((1.4, 0.0, 0.3), False),
    "spot_radius_soft": _spot(True),
    "spot_radius_sphere": _spot(False),
    "spot_radius_edge_soft": _spot(True, 60.0, 0.6),
    "spot_radius_edge_sphere": _spot(False, 60.0, 0.6),
}


def radius_render(material, tmp_path, case: str, kind: str, seed: int = 0) -> np.ndarray:
    scene, plane, _ = bs.reset_scene(RES)
    scene.cycles.samples = 1 if kind == "key" else SOFT_SAMPLES
    scene.cycles.seed = seed
    RADIUS_CASES[case](scene)
    if kind == "key":
        material.build_material(lambert_neural_asset(), plane, mode="key_lights")
    else:
        plane.data.materials.append(surface("diffuse", ALBEDO))
    return bs.render_rgb(scene, tmp_path, f"{case}_{kind}_{seed}").astype(np.float64)


@pytest.mark.parametrize("case", list(RADIUS_CASES))
def test_key_lights_model_a_light_radius_like_cycles(material, tmp_path, case):
    key = radius_render(material, tmp_path, case, "key")
    diffuse = radius_render(material, tmp_path, case, "diffuse")
    noise = lit_rel_rmse(radius_render(material, tmp_path, case, "diffuse", seed=1), diffuse)
    assert np.all(np.isfinite(key)) and diffuse.max() > 1e-3
    err = lit_rel_rmse(key, diffuse)
    _print(f"\n[{case}] rel RMSE key lights vs diffuse {err:.3g}; noise (diffuse, seeds 0 and 1) {noise:.3g}")
    assert noise < AGREE / 4, noise
    assert err < AGREE, err


def test_the_radius_follows_the_light_after_the_build(material, tmp_path):
    """Radius and soft falloff reach the shader by drivers: changed after the build, the render follows."""
    scene, plane, _ = bs.reset_scene(RES)
    light = new_light(scene, "POINT", 40.0, location=(0.3, -0.2, 1.2), radius=0.0)
    mat = material.build_material(lambert_neural_asset(), plane, mode="key_lights")
    node = mat.node_tree.nodes["NBTF Decoder"]
    before = bs.render_rgb(scene, tmp_path, "r0").astype(np.float64)
    light.data.shadow_soft_size = 0.5
    light.data.use_soft_falloff = True
    soft = bs.render_rgb(scene, tmp_path, "r_soft").astype(np.float64)
    assert node.inputs["Light0Radius"].default_value == pytest.approx(0.5)
    light.data.use_soft_falloff = False
    sphere = bs.render_rgb(scene, tmp_path, "r_sphere").astype(np.float64)
    assert node.inputs["Light0SoftFalloff"].default_value == 0.0
    # the disc: E d^2 / (d^2 + r^2) of radius 0 everywhere; the sphere (wholly above the horizon): radius 0's
    d2 = _d2((0.3, -0.2, 1.2))
    assert np.allclose(soft, before * (d2 / (d2 + 0.25))[..., None], rtol=2e-3, atol=1e-6)
    assert np.allclose(sphere, before, rtol=2e-3, atol=1e-6)


def _d2(location) -> np.ndarray:
    """Squared distance from each pixel's point of the plane to ``location``, (RES, RES), row 0 at the top."""
    c = -1.0 + (np.arange(RES) + 0.5) * 2.0 / RES
    x, y = np.meshgrid(c, -c)
    lx, ly, lz = location
    return (x - lx) ** 2 + (y - ly) ** 2 + lz ** 2


# -- 2. bump --------------------------------------------------------------------------------------
TILT = 30.0   # degrees, the bumped normal leans towards +x


def _normal_map(nt):
    """A world-space Normal Map node giving the normal tilted by TILT towards +x."""
    t = math.radians(TILT)
    node = nt.nodes.new("ShaderNodeNormalMap")
    node.space = "WORLD"
    node.inputs["Color"].default_value = ((math.sin(t) + 1) / 2, 0.5, (math.cos(t) + 1) / 2, 1.0)
    return node


def bump_render(material, tmp_path, elevation: float, kind: str, correction: bool) -> np.ndarray:
    """The plane lit by a sun at ``elevation`` degrees above the plane, from +x (the side the normal leans to)."""
    scene, plane, _ = bs.reset_scene(8)
    e = math.radians(elevation)
    bs.add_sun(scene, (math.cos(e), 0.0, math.sin(e)), strength=3.0)
    if kind == "key":
        mat = material.build_material(lambert_neural_asset(), plane, mode="key_lights")
        node = mat.node_tree.nodes["NBTF Decoder"]
    else:
        mat = surface("diffuse", ALBEDO)
        plane.data.materials.append(mat)
        node = next(n for n in mat.node_tree.nodes if n.type == "BSDF_DIFFUSE")
    mat.node_tree.links.new(_normal_map(mat.node_tree).outputs["Normal"], node.inputs["Normal"])
    mat.cycles.use_bump_map_correction = correction
    return bs.render_rgb(scene, tmp_path, f"bump_{kind}_{elevation}_{correction}").astype(np.float64)


@pytest.mark.parametrize("correction", [True, False])
@pytest.mark.parametrize("elevation", [-10.0, 4.0, 25.0])
def test_key_lights_with_a_bumped_normal_match_cycles_at_the_terminator(material, tmp_path, elevation, correction):
    key = bump_render(material, tmp_path, elevation, "key", correction)
    diffuse = bump_render(material, tmp_path, elevation, "diffuse", correction)
    lit = 3.0 / math.pi * np.asarray(ALBEDO) * math.cos(math.radians(90.0 - TILT - elevation))  # no term
    _print(f"\n[bump {elevation:+.0f} deg, correction {correction}] key {key.mean((0, 1))}, diffuse "
           f"{diffuse.mean((0, 1))}, unshadowed {lit}")
    assert np.all(np.isfinite(key))
    if elevation < 0.0:   # below the plane, above the bumped normal: Cycles gives nothing, so do the key lights
        assert diffuse.max() == 0.0
        assert key.max() == 0.0, key.max()
    else:
        assert np.allclose(key, diffuse, rtol=2e-3, atol=1e-6), (key.mean((0, 1)), diffuse.mean((0, 1)))
        if correction and elevation < 10.0:   # the softening is visible: far from the unshadowed value
            assert np.all(diffuse.mean((0, 1)) < 0.5 * lit)


# -- 3. the terminator of a smooth-shaded closed mesh --------------------------------------------------------------
def test_smooth_closed_mesh_terminator_with_shadows_like_cycles(material, tmp_path):
    """A coarse smooth-shaded sphere, sun at 60 degrees, Shadows on. Where the smoothed normal faces the sun but
    the facet (Ng) does not, Cycles' Diffuse BSDF is still lit (measured); the shader casts no shadow ray for a
    light below Ng, so it is lit there too. A shadow ray from below Ng would run into the sphere and darken
    that band (12 of the sphere's pixels here, where Cycles is lit)."""
    import bpy

    res = 32
    scene, plane, cam = bs.reset_scene(res)
    bpy.data.objects.remove(plane)
    bpy.ops.mesh.primitive_uv_sphere_add(radius=1.0, segments=10, ring_count=6)
    sphere = bpy.context.active_object
    bpy.ops.object.shade_smooth()
    cam.data.ortho_scale = 2.4
    scene.render.film_transparent = True   # alpha: the sphere's pixels
    bs.add_sun(scene, bs.direction(60.0, 0.0), strength=2.0)
    renders = {}
    for kind in ("diffuse", "key"):   # diffuse first: the key-light build light-links the sun away
        sphere.data.materials.clear()
        if kind == "key":
            material.build_material(lambert_neural_asset(), sphere, mode="key_lights", shadows=True)
        else:
            sphere.data.materials.append(surface("diffuse", ALBEDO))
        renders[kind] = bs.render(scene, str(tmp_path / f"terminator_{kind}.exr"))
    on = renders["diffuse"]["A"] > 0.999
    key, diffuse = (bs.rgb(renders[k]).astype(np.float64)[..., 0] for k in ("key", "diffuse"))
    wrongly_dark = on & (diffuse > 1e-6) & (key < 1e-6)
    wrongly_lit = on & (diffuse < 1e-6) & (key > 1e-6)
    _print(f"\n[terminator] sphere pixels {int(on.sum())}: dark where Cycles is lit {int(wrongly_dark.sum())}, "
           f"lit where Cycles is dark {int(wrongly_lit.sum())}")
    assert on.sum() > 200 and (diffuse[on] < 1e-6).sum() > 20
    assert wrongly_dark.sum() == 0 and wrongly_lit.sum() == 0
