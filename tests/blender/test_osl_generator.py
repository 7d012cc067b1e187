"""osl.generator: structure of the generated source (pure Python) and compilation with Cycles' oslc (bpy)."""

from __future__ import annotations

import re

import bpy_scene as bs
import numpy as np
import pytest

from osl import generator, lights, osl_source, world
from osl.generator import GeneratorOptions, LightSpec, generate_osl
from trainer.core.decoder import DecoderWeights

ARCHS = [(8, (32, 32), "relu"), (8, (64, 64, 64), "leaky_relu"), (8, (106, 106, 106, 106), "tanh"),
         (3, (16,), "relu"), (13, (32, 32), "tanh")]


def _decoder(k, hidden, act, seed=0):
    return bs.random_decoder(k, list(hidden), act, seed, cls=DecoderWeights)


def _params(src: str) -> list[str]:
    head = src[src.index("shader "):]
    head = head[head.index("(") + 1:head.index("\n)\n")]
    return [line.strip() for line in head.splitlines() if line.strip()]


def test_header_helpers_above_shader_and_loops():
    src = generate_osl(_decoder(8, (32, 32), "relu"), [LightSpec("sun")])
    assert src.splitlines()[0] == "// SPDX-License-Identifier: GPL-3.0-or-later"
    assert src.index("float nbtf_activation") < src.index("shader ")
    assert "#include" not in src  # self-contained
    # one loop nest per layer (widths 32, 32, 3: whole blocks of 8 sums, then the 3 RGB sums in one pass),
    # inside one loop over lights
    assert [len(re.findall(rf"/\* layer {i}: ", src)) for i in range(3)] == [1, 1, 1]
    assert src.count("a7 += W") == 2 and src.count("a2 += W") == 3   # independent sums per pass
    assert "for (int li = 0; li < 1; ++li)" in src
    # weights are constant arrays, not unrolled arithmetic
    sizes = [int(m) for m in re.findall(r"float W\d+\[(\d+)\]", src)]
    assert sizes == [12 * 32, 32 * 32, 32 * 3]


def test_weights_round_trip_exactly_as_float32():
    dec = _decoder(5, (7,), "tanh", seed=3)
    src = generate_osl(dec, [LightSpec("point")])
    for i, (w, b) in enumerate(zip(dec.weights, dec.biases)):
        for name, arr in ((f"W{i}", w), (f"b{i}", b)):
            body = re.search(rf"float {name}\[\d+\] = \{{(.*?)\}};", src, re.S).group(1)
            vals = np.array([float(v) for v in body.replace("\n", " ").split(",")], dtype=np.float32)
            np.testing.assert_array_equal(vals, np.asarray(arr, np.float32).ravel())


def test_every_parameter_has_a_default_help_and_pascal_case_name():
    src = generate_osl(_decoder(8, (32, 32), "relu"), [LightSpec("sun"), LightSpec("point"), LightSpec("spot")])
    params = _params(src)
    assert params[-1] == "output closure color BSDF = 0"
    for p in params[:-1]:
        m = re.match(r"(color|float|int|vector|point|normal) ([A-Za-z0-9]+) = ([^\[]+) "
                     r"\[\[ string help = \"[^\"]+\"", p)
        assert m, p
        assert m.group(2)[0].isupper(), p
    names = [re.match(r"\w+ (\w+)", p).group(1) for p in params[:-1]]
    for expected in ("Latents0", "Latents0Alpha", "Latents1", "Latents1Alpha", "StatsMean", "StatsStd", "Tangent",
                     "Rotation", "Shadows", "ShadowOffset", "AmbientStrength", "Light0Direction", "Light0Color",
                     "Light1Position", "Light2SpotDirection", "Light2SpotSize", "Light2SpotBlend"):
        assert expected in names


def test_latent_sockets_group_four_per_image():
    assert osl_source.latent_sockets(5) == [("Latents0", "color", [0, 1, 2]), ("Latents0Alpha", "float", [3]),
                                           ("Latents1", "color", [4])]
    assert [s for s, _, _ in osl_source.latent_sockets(8)] == ["Latents0", "Latents0Alpha", "Latents1",
                                                              "Latents1Alpha"]


def test_code_only_for_the_lights_given():
    dec = _decoder(4, (16,), "relu")
    one = generate_osl(dec, [LightSpec("sun")])
    assert "Light1" not in one and "Position" not in one
    three = generate_osl(dec, [LightSpec("sun"), LightSpec("sun"), LightSpec("spot")])
    assert "Light2SpotSize" in three and "Light3" not in three
    assert "trace(" in three
    closure = generate_osl(dec, [LightSpec("point")], GeneratorOptions(mode="key_closure"))
    # key closure: Cycles shadows the diffuse part; trace() only for the emitted part beyond the albedo cap
    assert "trace(" in closure and "diffuse(n)" in closure and "min(key_albedo, color(1.0))" in closure
    assert "AmbientStrength" not in closure and "Albedo" not in closure.split("output closure")[0].replace(
        "key_albedo", "")


def test_clamps_and_guards_present():
    src = generate_osl(_decoder(4, (16,), "relu"), [LightSpec("sun")])
    assert "isnan" in src and "clamp(v, " in src
    assert "wi[2] > 0.0 && wo[2] > 0.0" in src
    assert "nbtf_finite_color(radiance" in src


def test_names_are_sanitized():
    evil = 'x"; } shader evil() { /* */ \\ \n'
    src = generate_osl(_decoder(4, (16,), "relu"), [LightSpec("sun", evil)],
                       GeneratorOptions(shader_name="3 bad-name " + evil, asset_name=evil))
    assert "shader nbtf_3_bad_name_x_shader_evil(" in src
    assert [line for line in src.splitlines() if line.startswith("shader ")] == [
        "shader nbtf_3_bad_name_x_shader_evil("]
    clean = generator.sanitize_text(evil)
    assert not any(c in clean for c in "{};*\"\\\n")
    for line in src.splitlines():
        if "evil" in line and not line.startswith("shader "):
            assert clean[:20] in line and line.count('"') in (0, 2), line
    for line in src.splitlines():
        if line.lstrip().startswith(("/*", "*")) or "help" in line:
            assert "\\" not in line
    assert generator.sanitize_identifier("") == "nbtf"
    assert generator.sanitize_identifier("9lives") == "nbtf_9lives"


def test_bad_inputs_raise():
    dec = _decoder(4, (16,), "relu")
    with pytest.raises(ValueError):
        generate_osl(dec, [LightSpec("sun"), LightSpec("sun")], GeneratorOptions(mode="key_closure"))
    with pytest.raises(ValueError):
        generate_osl(dec, [], GeneratorOptions())
    with pytest.raises(ValueError):
        generate_osl(dec, [LightSpec("sun")], GeneratorOptions(mode="lobes"))
    with pytest.raises(ValueError):
        LightSpec("lamp")
    with pytest.raises(ValueError):
        LightSpec("area", shape="star")
    with pytest.raises(ValueError):
        LightSpec("area", samples=5)


@pytest.mark.parametrize("shape", lights.AREA_SHAPES)
@pytest.mark.parametrize("samples", [1, 2, 3])
def test_area_offsets_are_stratified_inside_the_shape(shape, samples):
    off = lights.area_offsets(shape, samples)
    assert off.shape == (samples ** 2, 2)
    np.testing.assert_allclose(off.mean(axis=0), 0.0, atol=1e-12)  # symmetric about the centre
    if shape in ("square", "rectangle"):
        assert np.all(np.abs(off) < 0.5)
    else:
        assert np.all(np.hypot(off[:, 0], off[:, 1]) < 0.5)
    assert len({tuple(np.round(o, 9)) for o in off}) == samples ** 2
    pts = lights.area_points([1.0, 2.0, 3.0], [2.0, 0.0, 0.0], [0.0, 0.0, 0.5], shape, samples)
    np.testing.assert_allclose(pts[:, 1], 2.0)
    np.testing.assert_allclose(pts[:, 0], 1.0 + 2.0 * off[:, 0])
    np.testing.assert_allclose(pts[:, 2], 3.0 + 0.5 * off[:, 1])


@pytest.mark.parametrize("count", [1, 4, 15, 16, 32, 64])
def test_world_directions_constant_cover_the_sphere(count):
    dirs, w = world.world_directions_constant(count)
    n = count + count % 2
    assert dirs.shape == (n, 3) and w.shape == (n,)
    np.testing.assert_allclose(np.linalg.norm(dirs, axis=1), 1.0, rtol=1e-12)
    assert np.sum(w) == pytest.approx(4 * np.pi, rel=1e-12) and np.all(w > 0)
    for up in (1.0, -1.0):   # a Lambertian facing +Z or -Z: exact
        assert np.sum(w * np.maximum(up * dirs[:, 2], 0)) == pytest.approx(np.pi, rel=1e-12)
    assert np.sum(dirs[:, 2] > 0) == np.sum(dirs[:, 2] < 0) == n // 2
    if count >= 16:   # any other normal, a sphere's side among them
        rng = np.random.default_rng(0)
        normals = rng.normal(size=(200, 3))
        normals /= np.linalg.norm(normals, axis=1, keepdims=True)
        irradiance = (w[None] * np.maximum(normals @ dirs.T, 0)).sum(axis=1) / np.pi
        assert np.all(np.abs(irradiance - 1) < {16: 0.085, 32: 0.035, 64: 0.017}[count]), irradiance.min()
    with pytest.raises(ValueError):
        world.world_directions_constant(0)


def test_equirect_directions_follow_cycles_mapping():
    h, w = 8, 16
    d = world.equirect_directions(h, w)
    np.testing.assert_allclose(np.linalg.norm(d, axis=-1), 1.0, rtol=1e-12)
    u = (np.arange(w) + 0.5) / w
    v = (np.arange(h) + 0.5) / h
    # Cycles: u = (atan2(y, x) - pi) / (-2 pi), v = (acos(z) - pi) / (-pi)
    np.testing.assert_allclose((np.arctan2(d[..., 1], d[..., 0]) - np.pi) / (-2 * np.pi) % 1.0,
                               np.broadcast_to(u[None], (h, w)), atol=1e-12)
    np.testing.assert_allclose((np.arccos(d[..., 2]) - np.pi) / (-np.pi), np.broadcast_to(v[:, None], (h, w)),
                               atol=1e-12)
    assert d[-1, 0, 2] > 0.98 and d[0, 0, 2] < -0.98  # row 0 = bottom


def test_world_directions_image_importance_sampling():
    h, w = 16, 32
    rgb = np.zeros((h, w, 3))
    rgb[12, 5] = (2.0, 1.0, 0.5)
    dirs, weights, radiance = world.world_directions_image(rgb, 16)
    assert dirs.shape == (1, 3)  # one bright pixel: one direction, all 16 strata merged
    theta = np.pi * (1 - (12 + 0.5) / h)
    d_omega = (2 * np.pi / w) * (np.pi / h) * np.sin(theta)
    assert weights[0] == pytest.approx(d_omega)
    np.testing.assert_allclose(radiance[0], (2.0, 1.0, 0.5))
    np.testing.assert_allclose(dirs[0], world.equirect_directions(h, w)[12, 5])
    # a smooth sky: the estimate of the irradiance on +Z converges to the pixel quadrature
    rows = np.linspace(0, 1, h)[:, None, None]
    sky = np.broadcast_to(0.2 + rows * np.array([0.5, 0.7, 1.0]), (h, w, 3)).copy()
    d = world.equirect_directions(h, w)
    th = np.pi * (1 - (np.arange(h) + 0.5) / h)
    dom = (2 * np.pi / w) * (np.pi / h) * np.sin(th)
    exact = (sky * np.maximum(d[..., 2], 0)[..., None] * dom[:, None, None]).sum(axis=(0, 1))
    dirs, weights, radiance = world.world_directions_image(sky, 64)
    est = (radiance * weights[:, None] * np.maximum(dirs[:, 2:3], 0)).sum(axis=0)
    np.testing.assert_allclose(est, exact, rtol=0.05)
    assert world.world_directions_image(np.zeros((4, 8, 3)), 8)[0].shape == (0, 3)
    with pytest.raises(ValueError):
        world.world_directions_image(sky, 0)


def test_area_light_code_has_one_entry_per_sample_point():
    dec = _decoder(4, (16,), "relu")
    src = generate_osl(dec, [LightSpec("area", "A", "rectangle", 3), LightSpec("sun")])
    assert "vector light_wi[10];" in src and "for (int li = 0; li < 10; ++li)" in src
    assert "float area_a[9]" in src and "Light0AxisU" in src and "Light0AreaNormal" in src
    assert src.count("if (trace(") == 2  # one per light block (the area block loops over its points)
    closure = generate_osl(dec, [LightSpec("area", "A", "disk", 3)], GeneratorOptions(mode="key_closure"))
    assert "vector light_wi[1];" in closure and "float area_a[1]" in closure
    assert LightSpec("area", samples=3).n_points == 9 and LightSpec("point").n_points == 1


# -- compilation with Cycles' own compiler (bpy) ---------------------------------------------------

@pytest.mark.bpy
@pytest.mark.skipif(not bs.have_bpy_osl(), reason="needs bpy with Cycles OSL")
@pytest.mark.parametrize("k,hidden,act", ARCHS)
@pytest.mark.parametrize("mode,kinds", [("key_lights", ("sun", "point", "spot", "area")), ("key_closure", ("spot",)),
                                        ("key_closure", ("area",))])
def test_compiles_with_cycles_oslc(k, hidden, act, mode, kinds):
    bpy_env = bs.load("blender_addon.bpy_env")
    src = generate_osl(_decoder(k, hidden, act), [LightSpec(kind, f"L{i}", shape="disk", samples=2)
                                                  if kind == "area" else LightSpec(kind, f"L{i}")
                                                  for i, kind in enumerate(kinds)],
                       GeneratorOptions(mode=mode, cosine_included=(act != "tanh"), asset_name="arch test"))
    ok, messages = bpy_env.compile_osl_source(src)
    assert ok, messages


@pytest.mark.bpy
@pytest.mark.skipif(not bs.have_bpy_osl(), reason="needs bpy with Cycles OSL")
def test_compile_errors_are_reported():
    bpy_env = bs.load("blender_addon.bpy_env")
    ok, messages = bpy_env.compile_osl_source("shader broken(output closure color BSDF = 0) { BSDF = nope; }\n")
    assert not ok
    assert "nope" in messages


@pytest.mark.bpy
@pytest.mark.skipif(not bs.have_bpy_osl(), reason="needs bpy with Cycles OSL")
def test_oslquery_fix_is_idempotent():
    import sys

    bpy_env = bs.load("blender_addon.bpy_env")
    q1 = bpy_env.ensure_oslquery()
    n = len(sys.path)
    q2 = bpy_env.ensure_oslquery()
    assert q1 is q2 and len(sys.path) == n
