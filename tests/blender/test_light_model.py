"""The light model (osl.lights, osl.world), defined once and read three ways: numpy, OSL, math nodes.

* numpy: the distance rule, the horizon-clipped cone, the spot cone (pure numpy, no bpy).
* OSL: the helper source the generator inlines compiles with Cycles' oslc on its own, with a probe shader
  that calls every helper, and is written with the model's constants.
* Per light kind (sun, point, spot, area, the world as directions; a sun with an angle, a point light with
  a radius, soft falloff on and off), one scene rendered twice: the OSL
  key-light shader (CPU, OSL) and the PCA node group (SVM), both on a Lambertian BTF (f = a / pi, the
  cosine not included, the same angular sampling, so the same horizon fade), against the numpy prediction
  ``sum_j f(l_j) E_j`` of ``osl.lights.light_entries`` for the light as the drivers see it
  (``bpy_scene.light_params``). 8 x 8 texels, 1 sample (tests/blender/test_cycles_parity.py's scene); REL 5e-3 and
  ABS 1e-4 (the 0.01 px jitter of the shading position under a near light, as tests/blender/test_pca_spot.py),
  the two renders against each other as well. The spot's cone edge and blend ramp and the area light's
  emission cosine cross the plane, so a change to either in one of the three copies fails here.
"""

from __future__ import annotations

import functools
import math

import bpy_scene as bs
import numpy as np
import pytest

from osl import lights, osl_source, world

REL = 5e-3
ABS = 1e-4
ALBEDO = np.array([0.6, 0.45, 0.3])
UP = np.array([0.0, 0.0, 1.0])

_assert_close = functools.partial(bs.assert_close, rel=REL, abs_=ABS)


# -- numpy ------------------------------------------------------------------------------------------

def test_spot_attenuation_is_cycles_smoothstep():
    axis = np.array([0.0, 0.0, -1.0])
    cos_half = math.cos(math.radians(25.0))
    angles = np.radians([0.0, 10.0, 20.0, 24.0, 24.9, 25.1, 60.0, 120.0])
    v = np.stack([np.sin(angles), np.zeros_like(angles), -np.cos(angles)], axis=-1) * 3.0
    t = np.clip((np.cos(angles) - cos_half) / ((1 - cos_half) * 0.5), 0.0, 1.0)
    want = np.where(np.cos(angles) > cos_half, t * t * (3 - 2 * t), 0.0)
    np.testing.assert_allclose(lights.spot_attenuation(v, axis, math.radians(50.0), 0.5), want, atol=1e-12)
    hard = lights.spot_attenuation(v, axis * 2.0, math.radians(50.0), 0.0)
    np.testing.assert_array_equal(hard, (np.cos(angles) > cos_half).astype(float))


def test_the_distance_rule_drops_a_light_at_the_shading_point():
    d2_min = lights.D2_MIN
    np.testing.assert_array_equal(lights.inverse_square([0.0, d2_min, -1.0]), [0.0, 0.0, 0.0])
    assert lights.inverse_square(2.0 * d2_min) == pytest.approx(0.5 / d2_min)
    assert lights.inverse_square(4.0) == 0.25
    # a point or spot light on the surface gives 0 (not a clamped MAX_RADIANCE), the same as the node group
    pts = np.zeros((2, 3))
    pts[1] = [1e-11, 0.0, 0.0]   # d^2 = 1e-22 <= D2_MIN
    for kind, extra in (("point", {}), ("spot", {"spot_direction": [0, 0, -1], "spot_size": 1.0, "spot_blend": 0.1})):
        (_, e), = lights.light_entries(kind, {"position": [0.0, 0.0, 0.0], "color": [5.0, 5.0, 5.0], **extra},
                                       pts, UP)
        assert np.all(np.isfinite(e)) and np.all(e == 0.0)
    (_, e), = lights.light_entries("area", {"position": [0, 0, 0], "axis_u": [0, 0, 0], "axis_v": [0, 0, 0],
                                            "area_normal": [0, 0, -1], "color": [1, 1, 1]}, pts, UP, samples=1)
    assert np.all(e == 0.0)
    # with a radius the effective distance is at least r: the rule does not act
    e, s2 = lights.point_irradiance(0.0, 1.0, radius=0.5, soft_falloff=True)
    assert e == pytest.approx(lights.POINT_IRRADIANCE_FACTOR / 0.25) and s2 == pytest.approx(1.0)


def test_cone_horizon_limits():
    cos_t = np.array([-0.2, 0.0, 0.3, 0.8, 1.0])
    np.testing.assert_array_equal(lights.cone_horizon(cos_t, 0.0), [0.0, 0.0, 1.0, 1.0, 1.0])
    np.testing.assert_allclose(lights.cone_horizon(cos_t[2:], 1.0), 1.0 / cos_t[2:])
    # continuous where the horizon starts to clip the cone (cos_t^2 = s2), and above 1 below it
    s2 = 0.09
    edge = lights.cone_horizon(np.array([0.3 + 1e-7, 0.3 - 1e-7, 0.1]), s2)
    assert edge[0] == 1.0 and edge[1] == pytest.approx(1.0, abs=1e-4) and edge[2] > 1.0


def test_spot_cone_with_a_small_radius_is_the_cone_at_the_centre():
    l = lights.normalize(np.array([[0.3, -0.2, 1.0], [0.0, 0.45, 1.0]]))
    args = (np.array([0.0, 0.0, -1.0]), math.radians(60.0), 0.4)
    centre = lights.spot_attenuation(-l, *args)
    np.testing.assert_allclose(lights.spot_cone(l, UP, -l, 1e-10, *args), centre, atol=1e-6)
    np.testing.assert_array_equal(lights.spot_cone(l, UP, -l, 0.0, *args), centre)
    wide = lights.spot_cone(l, UP, -l, 0.05, *args)
    assert np.all((wide >= 0.0) & (wide <= 1.0)) and not np.allclose(wide, centre)


def test_osl_text_and_node_group_take_the_model_constants():
    src = lights.osl_helpers()
    for value in (lights.D2_MIN, lights.POINT_IRRADIANCE_FACTOR, lights.AREA_IRRADIANCE_FACTOR):
        assert osl_source._f(value) in src
    assert f"float da[{lights.SPOT_RADIUS_SAMPLES ** 2}]" in src
    gen = osl_source.decoder_helpers()
    assert osl_source._f(bs.load("trainer.core.preprocess").LOG_EPS) in gen


# -- OSL: the helper source, compiled on its own ----------------------------------------------------

PROBE = """
shader nbtf_light_probe(
    vector L = vector(0.3, 0.2, 1.0),
    float Radius = 0.1,
    output color Out = 0)
{
    vector n = nbtf_normalize(N);
    float s2;
    color e = nbtf_point_light(color(1.0), dot(L, L), dot(nbtf_normalize(L), n), Radius, 1.0, s2);
    e *= nbtf_spot_factor(L, n, s2, Radius, 0.0, vector(0.0, 0.0, -1.0), 1.0, 0.2);
    e += nbtf_sun_light(color(1.0), 0.01, L[2]) + nbtf_area_light(color(1.0), L, vector(0.0, 0.0, -1.0), 0.25);
    e *= nbtf_bump_shadowing(N, n, L, 1) * nbtf_inverse_log(L[0]);
    Out = nbtf_finite_color(e, 1.0e8) * nbtf_fade(L[2], 0.1);
}
"""


@pytest.mark.bpy
@pytest.mark.skipif(not bs.have_bpy_osl(), reason="needs bpy with Cycles OSL")
def test_light_helpers_compile_with_cycles_oslc():
    bpy_env = bs.load("blender_addon.bpy_env")
    src = (osl_source.COMMON_HELPERS % {"act": "return x;"} + osl_source.decoder_helpers() + lights.osl_helpers()
           + PROBE)
    ok, messages = bpy_env.compile_osl_source(src)
    assert ok, messages
    gen = bs.load("osl.generator")
    shader = gen.generate_osl(bs.random_decoder(4, [8], cls=gen.DecoderWeights), [gen.LightSpec("spot")])
    assert shader.count(lights.osl_helpers()) == 1   # inlined once, from this one source
    assert "1e-20" not in shader and "1.00000001e-20" not in shader.replace(lights.osl_helpers(), "")


# -- one scene per light kind: numpy, OSL, node group -----------------------------------------------

def _lambert_assets(size: int = 8):
    """A neural and a PCA asset of the same Lambertian BTF, f = ALBEDO / pi, the cosine not included."""
    pre, asset_mod = bs.load("trainer.core.preprocess"), bs.load("trainer.core.asset")
    neural = bs.random_asset(size, latent_dim=4, hidden=(8,), seed=5, uniform=True, cosine_included=False,
                             name="lambert neural")
    mean = np.broadcast_to(np.log(ALBEDO / math.pi + pre.LOG_EPS), (size, size, 3)).astype(np.float32)
    neural.whitening = pre.Whitening(mean.copy(), np.ones((size, size, 3), np.float32))
    neural.decoder.weights[-1][...] = 0.0
    neural.decoder.biases[-1][...] = 0.0
    k, n, c = 2, 3, neural.sampling.n_configs
    pca = asset_mod.Asset("lambert pca", "pca", size, size, neural.sampling, False, None,
                          pre.Whitening(mean.copy(), np.ones((size, size, 3), np.float32)),
                          pca_coeffs=np.zeros((size, size, k), np.float32),
                          pca_basis=np.zeros((k, c, 3), np.float32), pca_mean=np.zeros((c, 3), np.float32),
                          pca_grid=np.zeros((k + 1, n * n, n * n, 3), np.float32))
    return neural, pca


def _sun(scene):
    return [bs.add_sun(scene, bs.direction(40.0, 30.0), strength=2.0, color=(1.0, 0.8, 0.6))]


def _point(scene):
    return [bs.add_point(scene, (-0.4, 0.3, 1.3), power=25.0, color=(1.0, 0.9, 0.7))]


def _spot(scene):
    import bpy

    data = bpy.data.lights.new("Spot", "SPOT")
    data.energy, data.color, data.shadow_soft_size = 60.0, (1.0, 0.8, 0.6), 0.0
    data.spot_size, data.spot_blend = math.radians(55.0), 0.5
    obj = bpy.data.objects.new("Spot", data)
    scene.collection.objects.link(obj)
    obj.location = (0.3, -0.2, 1.4)
    obj.rotation_euler = (math.radians(12.0), math.radians(-8.0), math.radians(30.0))
    return [obj]


def _area(scene):
    import bpy

    data = bpy.data.lights.new("Area", "AREA")
    data.shape, data.size, data.size_y, data.energy, data.color = "RECTANGLE", 0.8, 0.4, 60.0, (1.0, 0.8, 0.6)
    obj = bpy.data.objects.new("Area", data)
    scene.collection.objects.link(obj)
    obj.location = (0.3, -0.2, 0.6)
    obj.rotation_euler = (0.9, -0.2, 0.5)   # tilted: the emission cosine varies over the plane
    return [obj]


def _sun_angle(scene):   # grazing with a 40 degree disc: the horizon clips its cone
    sun = bs.add_sun(scene, bs.direction(80.0, 30.0), strength=2.0, color=(1.0, 0.8, 0.6))
    sun.data.angle = math.radians(40.0)
    return [sun]


def _point_radius(scene, soft: bool = True):   # low and wide: 1 / (d^2 + r^2) and the clipped cone
    point = bs.add_point(scene, (-0.4, 0.3, 0.35), power=25.0, color=(1.0, 0.9, 0.7))
    point.data.shadow_soft_size, point.data.use_soft_falloff = 0.45, soft
    return [point]


def _world(scene):
    bg = scene.world.node_tree.nodes["Background"]
    bg.inputs["Color"].default_value = (0.2, 0.3, 0.5, 1.0)
    bg.inputs["Strength"].default_value = 1.5
    return []


WORLD_DIRECTIONS = 4
CASES = {"sun": _sun, "point": _point, "spot": _spot, "area": _area, "world": _world, "sun_angle": _sun_angle,
         "point_radius": _point_radius, "point_sphere": functools.partial(_point_radius, soft=False)}


def _prediction(neural, light_objs, texels, world_on: bool) -> np.ndarray:
    entries = []
    for obj in light_objs:
        kind, params = bs.light_params(obj)
        shape = obj.data.shape.lower() if kind == "area" else "square"
        entries += lights.light_entries(kind, params, texels, UP, shape=shape, samples=2)
    if world_on:
        radiance = 1.5 * np.array([0.2, 0.3, 0.5])
        dirs, weights = world.world_directions_constant(WORLD_DIRECTIONS)
        for d, w in zip(dirs, weights):
            entries += lights.light_entries("sun", {"direction": d, "color": radiance * w}, texels, UP)
    return sum(bs.reference(neural, to_light, bs.WO_TOP, e) for to_light, e in entries)


def _prediction_without_size(neural, kind, params, texels) -> np.ndarray:
    params = dict(params, radius=0.0, angle=0.0)
    return sum(bs.reference(neural, to_light, bs.WO_TOP, e)
               for to_light, e in lights.light_entries(kind, params, texels, UP))


@pytest.mark.bpy
@pytest.mark.skipif(not bs.have_bpy_osl(), reason="needs bpy with Cycles OSL")
@pytest.mark.parametrize("case", list(CASES))
def test_numpy_osl_and_node_group_agree(material, tmp_path, case):
    import bpy

    neural, pca = _lambert_assets()
    scene, plane, _ = bs.reset_scene(8)
    light_objs = CASES[case](scene)
    bpy.context.view_layer.update()
    n_world = WORLD_DIRECTIONS if case == "world" else 0
    texels = bs.texel_centres(8, 8)
    pred = _prediction(neural, light_objs, texels, bool(n_world))
    material.build_material(neural, plane, mode="key_lights", area_samples=2, world_directions=n_world)
    osl_img = bs.render_rgb(scene, tmp_path, "osl").astype(np.float64)
    material.build_material(pca, plane, mode="key_lights", representation="pca", area_samples=2,
                            world_directions=n_world)
    scene.cycles.shading_system = False   # the node group in SVM, as on the GPU
    nodes_img = bs.render_rgb(scene, tmp_path, "nodes").astype(np.float64)
    lit = np.count_nonzero(pred[..., 0] > 0.0)
    assert lit == 64 if case not in ("spot", "area") else 0 < lit < 64   # the cone, the emitter's back
    if case in ("sun_angle", "point_radius", "point_sphere"):   # the radius or angle matters here
        kind, params = bs.light_params(light_objs[0])
        sharp = _prediction_without_size(neural, kind, params, texels)
        assert np.max(np.abs(pred - sharp) / np.maximum(np.abs(pred), 1e-6)) > 0.05
    if case == "spot":   # the cone's edge and its blend ramp lie on the plane
        _, params = bs.light_params(light_objs[0])
        cone = lights.spot_attenuation(texels - params["position"], params["spot_direction"], params["spot_size"],
                                       params["spot_blend"])
        assert np.any((cone > 0.05) & (cone < 0.95)) and np.any(cone == 1.0)
    _assert_close(osl_img, pred)
    _assert_close(nodes_img, pred)
    _assert_close(nodes_img, osl_img)
