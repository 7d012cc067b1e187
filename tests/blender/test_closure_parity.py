"""Cycles renders of single OSL closures equal their numpy twins (trainer/core/closures.py).

Scene (tests/bpy_scene.py): a large plane (ng = +z), an orthographic camera (tilted with
bs.tilt_camera, view direction ``wo`` constant over the frame), one sun of angle 0 towards
``wi``, 1 sample, black world, no bounces.  Every pixel is a different configuration: the
generated OSL shader finds its pixel from the camera-space position (x right, y up, in
units of the ortho scale) and reads that pixel's closure normal / tangent / parameters from
float arrays baked into the source as float32 literals; the twin gets the same float32 values.

Sun normalization (measured): a strength-E sun gives pixel = weight * value * E, i.e.
SUN_FACTOR = 1 (white diffuse(N) at normal incidence, strength 1: 1/pi).

Tolerance: |render - twin| <= 1e-3 |twin| + 1e-6 per pixel and channel (float32 OSL against
float64 numpy).
"""

from __future__ import annotations

import math

import bpy_scene as bs
import numpy as np
import pytest

from trainer.core import closures as cl

pytestmark = [pytest.mark.bpy, pytest.mark.skipif(not bs.have_bpy_osl(), reason="needs bpy with Cycles OSL")]

RES = 16
SCALE = 0.5
REL = 1e-3
ABS = 1e-6
NG = np.array([0.0, 0.0, 1.0])

# (sun theta, sun phi, camera theta, camera phi) in degrees: head-on, oblique, grazing light,
# grazing view, both grazing, near-mirror.
CONFIGS = [(0.0, 0.0, 0.0, 0.0), (60.0, 30.0, 45.0, 200.0), (85.0, 120.0, 30.0, -60.0),
           (40.0, -20.0, 87.0, 10.0), (89.0, 0.0, 80.0, 180.0), (55.0, 0.0, 55.0, 180.0)]


def _bpy_env():
    env = bs.load("blender_addon.bpy_env")
    env.ensure_oslquery()
    return env


def _literal(values) -> str:
    return ", ".join(repr(float(v)) for v in np.asarray(values, np.float32).ravel())


def _source(arrays: dict[str, np.ndarray], body: str, header: str = "") -> str:
    decls = "\n".join(f"    float {name}[{RES * RES}] = {{{_literal(v)}}};" for name, v in arrays.items())
    return f"""shader closure_parity(output closure color BSDF = 0)
{{
{decls}
{header}
    point pc = transform("camera", P);
    int col = clamp((int)floor((pc[0] / {SCALE!r} + 0.5) * {RES}), 0, {RES - 1});
    int row = clamp((int)floor((0.5 - pc[1] / {SCALE!r}) * {RES}), 0, {RES - 1});
    int k = row * {RES} + col;
    normal Nc = normal(NX[k], NY[k], NZ[k]);
    {body}
}}
"""


def _colors_literal(colors: np.ndarray) -> str:
    items = ", ".join(f"color({_literal(c)})" for c in np.asarray(colors, np.float32))
    return f"    color C[8] = {{{items}}};"


def _render(tmp_path, source: str, sun_theta, sun_phi, cam_theta, cam_phi, name="r"):
    import bpy

    env = _bpy_env()
    scene, plane, cam = bs.reset_scene(RES)
    plane.scale = (60.0, 60.0, 1.0)
    cam.data.ortho_scale = SCALE
    cam.data.clip_end = 1000.0
    wo = bs.tilt_camera(cam, cam_theta, cam_phi, distance=20.0)
    wi = bs.direction(sun_theta, sun_phi)
    bs.add_sun(scene, wi, strength=1.0)
    mat = bpy.data.materials.new("closure_parity")
    nt = mat.node_tree
    for node in list(nt.nodes):
        if node.type != "OUTPUT_MATERIAL":
            nt.nodes.remove(node)
    out = next(n for n in nt.nodes if n.type == "OUTPUT_MATERIAL")
    text = bpy.data.texts.new("closure_parity.osl")
    text.from_string(source)
    script = nt.nodes.new("ShaderNodeScript")
    script.mode = "INTERNAL"
    script.script = text
    env.compile_script_node(script)
    nt.links.new(script.outputs["BSDF"], out.inputs["Surface"])
    plane.data.materials.append(mat)
    img = bs.render_rgb(scene, tmp_path, name)
    return img.astype(np.float64), wi, wo


def _normals(rng, max_tilt_deg=80.0) -> np.ndarray:
    """Per-pixel unit closure normals (RES*RES, 3): random tilts, some exactly ng, a few below."""
    m = RES * RES
    tilt = np.radians(max_tilt_deg) * np.sqrt(rng.uniform(0.0, 1.0, m))
    phi = rng.uniform(0.0, 2 * np.pi, m)
    n = np.stack([np.sin(tilt) * np.cos(phi), np.sin(tilt) * np.sin(phi), np.cos(tilt)], -1)
    n[:8] = NG
    n[8:12] = [[0.3, 0.0, -0.2], [0.3, 1.0, 0.0], [-0.6, 0.2, 0.05], [0.2, -0.9, 0.01]]
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    return n.astype(np.float32).astype(np.float64)


def _normal_arrays(n):
    return {"NX": n[:, 0], "NY": n[:, 1], "NZ": n[:, 2]}


def _f32(x) -> np.ndarray:
    return np.asarray(x, np.float32).astype(np.float64)


def _check(img, ref, name):
    ref = np.broadcast_to(ref.reshape(RES, RES, -1), img.shape)
    bs.assert_close(img, ref, rel=REL, abs_=ABS)
    return int(np.count_nonzero(np.max(ref, axis=-1) > 1e-4))


def _run(tmp_path, make, configs=CONFIGS, min_pairs=50):
    """``make(rng) -> (arrays, header, body, twin(wi, wo) -> (RES*RES[, 3]))`` per config."""
    pairs = 0
    grazing = 0
    for i, (st, sp, ct, cp) in enumerate(configs):
        rng = np.random.default_rng(100 + i)
        arrays, header, body, twin = make(rng)
        img, wi, wo = _render(tmp_path, _source(arrays, body, header), st, sp, ct, cp, name=f"c{i}")
        ref = twin(wi, wo)
        ref = ref[..., None] if ref.ndim == 1 else ref
        lit = _check(img, ref, f"config {i}")
        pairs += lit
        if max(st, ct) >= 80.0:
            grazing += lit
    assert pairs >= min_pairs and grazing >= 10, (pairs, grazing)


def test_diffuse(tmp_path):
    def make(rng):
        n = _normals(rng)
        return _normal_arrays(n), "", "BSDF = diffuse(Nc);", lambda wi, wo: cl.diffuse(n, wi, wo, NG)

    _run(tmp_path, make)


def test_microfacet_ggx(tmp_path):
    def make(rng):
        n = _normals(rng, 70.0)
        m = RES * RES
        ax = _f32(np.exp(rng.uniform(np.log(0.05), 0.0, m)))
        ay = _f32(np.where(rng.uniform(size=m) < 0.4, ax, np.exp(rng.uniform(np.log(0.05), 0.0, m))))
        # clamps: alpha > 1 acts as 1, alpha_x * alpha_y <= 2e-10 has no eval
        ax[12:16], ay[12:16] = [1.5, 3.0, 1e-5, 0.3], [1.5, 0.5, 1e-5, -0.2]
        tphi = rng.uniform(0.0, np.pi, m)
        t = _f32(np.stack([np.cos(tphi), np.sin(tphi), rng.uniform(-0.3, 0.3, m)], -1))
        arrays = _normal_arrays(n) | {"TX": t[:, 0], "TY": t[:, 1], "TZ": t[:, 2], "AX": ax, "AY": ay}
        body = 'BSDF = microfacet("ggx", Nc, vector(TX[k], TY[k], TZ[k]), AX[k], AY[k], 1.5, 0);'
        return arrays, "", body, lambda wi, wo: cl.microfacet_ggx(n, t, ax, ay, wi, wo, NG)

    _run(tmp_path, make)


def _ramp_colors(rng):
    c = rng.uniform(0.0, 1.0, (8, 3))
    c[0] = [0.9, 0.1, 0.5]  # colors[0] != 0: the jump at cos = 0 is visible
    return _f32(c)


def test_diffuse_ramp(tmp_path):
    def make(rng):
        n = _normals(rng)
        c = _ramp_colors(rng)
        return (_normal_arrays(n), _colors_literal(c), "BSDF = diffuse_ramp(Nc, C);",
                lambda wi, wo: cl.diffuse_ramp(n, c, wi, wo, NG))

    _run(tmp_path, make)


def test_phong_ramp(tmp_path):
    def make(rng):
        n = _normals(rng, 70.0)
        c = _ramp_colors(rng)
        e = _f32(np.exp(rng.uniform(0.0, np.log(200.0), RES * RES)))
        e[12:16] = [0.0, -3.0, 0.5, 1.0]  # exponent < 0 acts as 0
        return (_normal_arrays(n) | {"E": e}, _colors_literal(c), "BSDF = phong_ramp(Nc, E[k], C);",
                lambda wi, wo: cl.phong_ramp(n, e, c, wi, wo, NG))

    _run(tmp_path, make)


def test_oren_nayar(tmp_path):
    def make(rng):
        n = _normals(rng)
        m = RES * RES
        r = _f32(rng.uniform(0.0, 1.0, m))
        r[12:16] = [0.0, 1.0, 1.7, -0.5]  # sigma = saturate(roughness)
        w = _f32(rng.uniform(0.2, 1.0, m))
        w[16:18] = [1.0, 1.4]  # the albedo is saturate(weight)
        body = "BSDF = color(W[k]) * oren_nayar(Nc, R[k]);"

        def twin(wi, wo):
            return w * cl.oren_nayar(n, r, wi, wo, NG, albedo=w)

        return _normal_arrays(n) | {"R": r, "W": w}, "", body, twin

    _run(tmp_path, make)


def test_lights_below_the_geometric_horizon_give_zero(tmp_path):
    # Closure normals tilted towards a sun below the plane: dot(n, wi) > 0 but dot(ng, wi) < 0;
    # half of them are below the plane themselves (then the bump shadowing test does not reject).
    n = np.tile(bs.direction(60.0, 40.0), (RES * RES, 1))
    n[1::2] = bs.direction(100.0, 40.0)
    n = _f32(n)
    t = np.array([1.0, 0.0, 0.0])
    cases = {"BSDF = diffuse(Nc);": lambda wi, wo: cl.diffuse(n, wi, wo, NG),
             "BSDF = oren_nayar(Nc, 0.5);": lambda wi, wo: cl.oren_nayar(n, 0.5, wi, wo, NG),
             'BSDF = microfacet("ggx", Nc, vector(1, 0, 0), 0.5, 0.5, 1.5, 0);':
                 lambda wi, wo: cl.microfacet_ggx(n, t, 0.5, 0.5, wi, wo, NG)}
    for body, twin in cases.items():
        img, wi, wo = _render(tmp_path, _source(_normal_arrays(n), body), 95.0, 40.0, 30.0, 220.0)
        assert np.all(n @ wi > 0.3) and np.all(n[1::2] @ NG < 0.0)
        assert np.all(img == 0.0)
        assert np.all(twin(wi, wo) == 0.0)


def test_sun_normalization(tmp_path):
    n = _f32(np.tile(NG, (RES * RES, 1)))
    img, wi, wo = _render(tmp_path, _source(_normal_arrays(n), "BSDF = diffuse(Nc);"), 0.0, 0.0, 0.0, 0.0)
    np.testing.assert_allclose(img, cl.SUN_FACTOR / math.pi, rtol=1e-6)
