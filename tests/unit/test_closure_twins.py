"""The numpy (trainer/core/closures.py) and torch (trainer/training/closures_torch.py) closure twins agree,
have finite gradients everywhere, and satisfy known analytic properties (no bpy needed; the
renders are compared in tests/blender/test_closure_parity.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from trainer.core import closures as cl
from trainer.training import closures_torch as ct

NG = np.array([0.0, 0.0, 1.0])
N_SAMPLES = 4000


def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _hemi(rng, m, max_theta_deg=90.0, below=0.0):
    """Unit directions, cos-theta uniform up to max_theta, with a fraction ``below`` the horizon."""
    z = rng.uniform(math.cos(math.radians(max_theta_deg)), 1.0, m)
    z = np.where(rng.uniform(size=m) < below, -z, z)
    phi = rng.uniform(0.0, 2 * np.pi, m)
    s = np.sqrt(np.maximum(1.0 - z * z, 0.0))
    return np.stack([s * np.cos(phi), s * np.sin(phi), z], -1)


def _grazing(rng, m):
    """Directions 85..90 degrees from ng."""
    theta = np.radians(rng.uniform(85.0, 90.0, m))
    phi = rng.uniform(0.0, 2 * np.pi, m)
    return np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], -1)


def _inputs(seed=0, m=N_SAMPLES):
    """Random configurations: 1/4 with grazing light, 1/4 grazing view, normals up to 89 deg off ng,
    some n == ng, some lights below the horizon, extreme alphas / exponents / roughness."""
    rng = np.random.default_rng(seed)
    wi = _hemi(rng, m, below=0.1)
    wo = _hemi(rng, m)
    wi[: m // 4] = _grazing(rng, m // 4)
    wo[m // 4: m // 2] = _grazing(rng, m // 4)
    n = _hemi(rng, m, 89.0)
    n[::7] = NG
    n[3::11] *= 2.5  # unnormalized closure normals are normalized by Cycles
    t = _unit(np.stack([rng.normal(size=m), rng.normal(size=m), 0.3 * rng.normal(size=m)], -1))
    ax = np.exp(rng.uniform(np.log(1e-4), np.log(1.5), m))
    ay = np.where(rng.uniform(size=m) < 0.3, ax, np.exp(rng.uniform(np.log(1e-4), np.log(1.5), m)))
    ax[:20], ay[:20] = 1e-6, 1e-6  # below the eval threshold
    colors = rng.uniform(0.0, 1.0, (m, 8, 3))
    exponent = np.exp(rng.uniform(np.log(0.05), np.log(2000.0), m))
    exponent[:20] = 0.0
    rough = rng.uniform(0.0, 1.0, m)
    rough[:20] = 0.0
    rough[20:40] = 1.0
    albedo = rng.uniform(0.0, 1.0, m)
    return dict(n=n, nu=_unit(n), t=t, ax=ax, ay=ay, colors=colors, exponent=exponent, rough=rough, albedo=albedo,
                wi=wi, wo=wo)


def _call(mod, name, d, ng=NG):
    n, wi, wo = d["n"], d["wi"], d["wo"]
    if name == "diffuse":
        return mod.diffuse(n, wi, wo, ng)
    if name == "oren_nayar":
        return mod.oren_nayar(n, d["rough"], wi, wo, ng, albedo=d["albedo"])
    if name == "microfacet_ggx":
        return mod.microfacet_ggx(n, d["t"], d["ax"], d["ay"], wi, wo, ng)
    if name == "diffuse_ramp":
        return mod.diffuse_ramp(n, d["colors"], wi, wo, ng)
    if name == "phong_ramp":
        return mod.phong_ramp(n, d["exponent"], d["colors"], wi, wo, ng)
    if name == "valid_specular_normal":
        return mod.valid_specular_normal(ng, wo, d["nu"])
    raise KeyError(name)


NAMES = ["diffuse", "oren_nayar", "microfacet_ggx", "diffuse_ramp", "phong_ramp", "valid_specular_normal"]


def _torch_inputs(d, dtype, grad=False):
    out = {k: torch.tensor(v, dtype=dtype, requires_grad=grad) for k, v in d.items()}
    return out


@pytest.mark.parametrize("name", NAMES)
def test_numpy_and_torch_agree_float64(name):
    d = _inputs(1)
    ref = _call(cl, name, d)
    got = _call(ct, name, _torch_inputs(d, torch.float64)).detach().numpy()
    assert got.shape == ref.shape
    assert np.all(np.isfinite(ref)) and np.all(ref >= 0.0 if name != "valid_specular_normal" else True)
    np.testing.assert_allclose(got, ref, rtol=1e-9, atol=1e-12 * max(1.0, float(np.max(np.abs(ref)))))
    if name != "valid_specular_normal":
        assert np.count_nonzero(ref) > N_SAMPLES // 4  # not vacuous


@pytest.mark.parametrize("name", NAMES)
def test_torch_float32_close_to_float64(name):
    d = _inputs(2)
    ref = _call(cl, name, d)
    got = _call(ct, name, _torch_inputs(d, torch.float32)).detach().numpy()
    assert got.dtype == np.float32 and np.all(np.isfinite(got))
    ok = np.isclose(got, ref, rtol=1e-2, atol=1e-4 * max(1.0, float(np.max(np.abs(ref)))))
    assert np.mean(ok) > 0.995  # float32 differs near the (measure-zero) discontinuities only


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("name", NAMES)
def test_gradients_finite(name, dtype):
    d = _inputs(3)
    # add the exact singular points: cos = 0, n = ng, alpha at the limits, wi = wo, grazing 90 deg
    d["wi"][40:50] = [1.0, 0.0, 0.0]
    d["wo"][50:60] = [0.0, 1.0, 0.0]
    d["wi"][60:70] = d["wo"][60:70]
    d["n"][70:80] = [1.0, 0.0, 0.0]
    d["ax"][80:90], d["ay"][80:90] = 0.0, 1.0
    d["ax"][90:100], d["ay"][90:100] = 1.0, 1.0
    d["exponent"][100:110] = 0.5
    s = math.sqrt(0.5)  # mirror direction of wo exactly perpendicular to wi: cos_ro = 0 (pow at 0)
    d["n"][110:120], d["wi"][110:120], d["wo"][110:120] = NG, [s, 0.0, s], [s, 0.0, s]
    d["exponent"][110:120] = 0.5
    d["n"][120:130], d["wo"][120:130], d["wi"][125:130] = NG, NG, NG  # cos = 1 (acos at 1)
    tin = _torch_inputs(d, dtype, grad=True)
    out = _call(ct, name, tin)
    loss = torch.sum(out * torch.linspace(0.5, 1.5, out.numel(), dtype=dtype).reshape(out.shape))
    loss.backward()
    for k, v in tin.items():
        if v.grad is not None:
            assert torch.all(torch.isfinite(v.grad)), k
    assert torch.all(torch.isfinite(out))


def test_broadcasting_over_leading_dims():
    d = _inputs(4, m=24)
    n = d["n"].reshape(2, 3, 4, 3)
    wi = d["wi"][:4]  # (4, 3) broadcast against (2, 3, 4, 3)
    for mod in (cl, ct):
        v = mod.diffuse(n, wi, NG, NG)
        assert tuple(v.shape) == (2, 3, 4)
        g = mod.microfacet_ggx(n, [1.0, 0.0, 0.0], 0.3, 0.1, wi, NG, NG)
        assert tuple(g.shape) == (2, 3, 4)
        r = mod.diffuse_ramp(n, d["colors"][0], wi, NG, NG)
        assert tuple(r.shape) == (2, 3, 4, 3)


# -- analytic values ---------------------------------------------------------------------------

def _cos_weighted_integral(f, rng, m=200_000):
    """Integral over the hemisphere of f(wi) dwi by uniform hemisphere sampling (pdf 1 / 2pi)."""
    wi = _hemi(rng, m)
    return 2 * np.pi * np.mean(f(wi), axis=0)


def test_diffuse_white_reflects_one():
    rng = np.random.default_rng(5)
    wo = bs_dir(30.0, 10.0)
    total = _cos_weighted_integral(lambda wi: cl.diffuse(NG, wi, wo, NG), rng)
    assert abs(total - 1.0) < 5e-3
    assert cl.diffuse(NG, NG, NG, NG) == pytest.approx(1.0 / math.pi)


def bs_dir(theta, phi):
    th, ph = math.radians(theta), math.radians(phi)
    return np.array([math.sin(th) * math.cos(ph), math.sin(th) * math.sin(ph), math.cos(th)])


@pytest.mark.parametrize("alpha", [0.2, 0.6, 1.0])
@pytest.mark.parametrize("theta_o", [0.0, 60.0, 85.0])
def test_ggx_energy_at_most_one(alpha, theta_o):
    # Single-scattering GGX (F = 1): directional albedo <= 1, close to 1 for smooth surfaces at normal view.
    rng = np.random.default_rng(6)
    wo = bs_dir(theta_o, 0.0)
    e = _cos_weighted_integral(lambda wi: cl.microfacet_ggx(NG, [1.0, 0.0, 0.0], alpha, alpha, wi, wo, NG), rng,
                               m=400_000)
    assert e <= 1.0 + 1e-2
    if alpha == 0.2 and theta_o == 0.0:
        assert e > 0.95
    if alpha == 1.0:
        assert e < 0.9  # the multiple-scattering energy is missing


def test_ggx_reciprocity_and_peak():
    # value / cos_light is the BRDF: symmetric in (wi, wo) when n == ng; D(h = n) = 1 / (pi alpha^2).
    rng = np.random.default_rng(7)
    wi, wo = _hemi(rng, 500, 80.0), _hemi(rng, 500, 80.0)
    for ax, ay in ((0.3, 0.3), (0.5, 0.1)):
        f1 = cl.microfacet_ggx(NG, [1.0, 0.0, 0.0], ax, ay, wi, wo, NG) / wi[:, 2]
        f2 = cl.microfacet_ggx(NG, [1.0, 0.0, 0.0], ax, ay, wo, wi, NG) / wo[:, 2]
        np.testing.assert_allclose(f1, f2, rtol=1e-10)
    a = 0.25
    v = cl.microfacet_ggx(NG, [1.0, 0.0, 0.0], a, a, NG, NG, NG)
    assert v == pytest.approx(1.0 / (math.pi * a * a) / 4.0)  # G2 = 1 at normal incidence
    # anisotropy: alpha_x along the tangent (x): a lobe wider along x than along y
    wo = bs_dir(30.0, 180.0)
    along_x = cl.microfacet_ggx(NG, [1.0, 0.0, 0.0], 0.5, 0.05, bs_dir(45.0, 0.0), wo, NG)
    along_y = cl.microfacet_ggx(NG, [1.0, 0.0, 0.0], 0.05, 0.5, bs_dir(45.0, 0.0), wo, NG)
    assert along_x > 10 * along_y
    # alpha clamps: > 1 acts as 1; alpha_x * alpha_y <= 2e-10 has no eval
    assert cl.microfacet_ggx(NG, [1, 0, 0], 3.0, 3.0, bs_dir(20, 0), wo, NG) == \
        cl.microfacet_ggx(NG, [1, 0, 0], 1.0, 1.0, bs_dir(20, 0), wo, NG)
    assert cl.microfacet_ggx(NG, [1, 0, 0], 1e-5, 1e-5, bs_dir(30, 0), wo, NG) == 0.0
    assert cl.microfacet_ggx(NG, [1, 0, 0], 2e-5, 2e-5, bs_dir(30, 0), wo, NG) > 0.0


def test_oren_nayar_limits():
    rng = np.random.default_rng(8)
    wi, wo = _hemi(rng, 300), _hemi(rng, 300)
    n = _unit(_hemi(rng, 300, 40.0))
    np.testing.assert_allclose(cl.oren_nayar(n, 0.0, wi, wo, NG), cl.diffuse(n, wi, wo, NG), rtol=1e-12)
    # white Oren-Nayar with Cycles' energy compensation conserves energy (albedo ~1)
    for sigma in (0.3, 1.0):
        for theta in (0.0, 70.0):
            e = _cos_weighted_integral(lambda wi, s=sigma, t=theta: cl.oren_nayar(NG, s, wi, bs_dir(t, 0.0), NG), rng)
            assert abs(e - 1.0) < 1e-2, (sigma, theta, e)


def test_ramps():
    colors = np.linspace(0.0, 1.0, 8)[:, None] * np.array([1.0, 0.5, 0.25])
    # the ramp is linear in 7 * pos, colors[7] at pos >= 1
    pos = np.array([0.0, 0.5 / 7, 3.25 / 7, 1.0, 1.5])
    np.testing.assert_allclose(cl.ramp_color(colors, pos)[:, 0], np.minimum(pos, 1.0), rtol=1e-12)
    # index truncation: between colors[3] and colors[4] at 7 * pos = 3.75 (a rounding index gives 13.75)
    squares = (np.arange(8.0) ** 2)[:, None] * np.ones(3)
    assert cl.ramp_color(squares, 3.75 / 7)[0] == pytest.approx(14.25, rel=1e-12)
    got = ct.ramp_color(torch.tensor(squares), torch.tensor(3.75 / 7, dtype=torch.float64))[0].item()
    assert got == pytest.approx(14.25, rel=1e-12)
    # diffuse_ramp has no cosine factor: ramp(cos) / pi; 0 at cos <= 0
    wi = bs_dir(60.0, 0.0)
    const = np.ones((8, 3))
    assert cl.diffuse_ramp(NG, const, wi, NG, NG)[0] == pytest.approx(1.0 / math.pi)
    assert cl.diffuse_ramp(NG, const, bs_dir(95.0, 0.0), NG, NG)[0] == 0.0
    # phong_ramp with a white ramp is the normalized Phong lobe: (m + 2) / (2 pi) cos^m(r, wi) cos(n, wi)
    m = 20.0
    v = cl.phong_ramp(NG, m, const, wi, bs_dir(60.0, 180.0), NG)
    assert v[0] == pytest.approx((m + 2) / (2 * math.pi) * 0.5)
    assert cl.phong_ramp(NG, -1.0, const, wi, bs_dir(50.0, 180.0), NG)[0] == pytest.approx(2 / (2 * math.pi) * 0.5)


def test_valid_specular_normal_properties():
    rng = np.random.default_rng(9)
    wo = _hemi(rng, 2000)
    n = _unit(_hemi(rng, 2000, 89.0))
    n2 = cl.valid_specular_normal(NG, wo, n)
    np.testing.assert_allclose(np.linalg.norm(n2, axis=-1), 1.0, rtol=1e-10)
    r = 2 * np.sum(n2 * wo, -1, keepdims=True) * n2 - wo
    threshold = np.minimum(0.9 * wo[:, 2], 0.01)
    assert np.all(r[:, 2] >= threshold - 1e-9)
    bent = np.any(n2 != n, axis=-1)
    assert 0 < np.count_nonzero(bent) < 2000
    np.testing.assert_allclose(r[bent, 2], threshold[bent], atol=1e-9)  # just at the threshold
    # bent in the plane of n and ng, towards ng
    assert np.all(n2[bent, 2] > n[bent, 2])
    np.testing.assert_allclose(np.sum(np.cross(n[bent], NG) * n2[bent], -1), 0.0, atol=1e-9)


def test_bump_shadowing_and_horizon():
    wi = bs_dir(80.0, 0.0)
    n = bs_dir(20.0, 0.0)
    # tilted normal: diffuse is damped by the GGX G1 of alpha^2 = tan^2(20 deg) / 8
    a2 = math.tan(math.radians(20.0)) ** 2 / 8
    tan2 = math.tan(math.radians(80.0)) ** 2
    g1 = 1.0 / (1.0 + 0.5 * (math.sqrt(1.0 + a2 * tan2) - 1.0))
    assert cl.diffuse(n, wi, NG, NG) == pytest.approx(np.dot(n, wi) / math.pi * g1, rel=1e-12)
    assert cl.diffuse(n, wi, NG, NG, bump_map_correction=False) == pytest.approx(np.dot(n, wi) / math.pi)
    # lights below the geometric horizon give 0 even where dot(n, wi) > 0
    below = bs_dir(95.0, 0.0)
    n_towards = bs_dir(60.0, 0.0)
    for f in (lambda: cl.diffuse(n_towards, below, NG, NG),
              lambda: cl.oren_nayar(n_towards, 0.5, below, NG, NG),
              lambda: cl.microfacet_ggx(n_towards, [0, 1, 0], 0.5, 0.5, below, NG, NG)):
        assert np.all(f() == 0.0)
    # back faces: ng is flipped towards the viewer
    assert cl.diffuse(-NG, NG, NG, -NG) == pytest.approx(0.0)
    assert cl.diffuse(NG, NG, NG, -NG) == pytest.approx(1.0 / math.pi)


def test_sheen_not_implemented():
    with pytest.raises(NotImplementedError):
        cl.sheen(NG, 0.5, NG, NG, NG)
