"""Differentiable torch twins of the Cycles OSL closures: same names, signatures and values as
:mod:`trainer.core.closures` (see its docstring for the conventions, the Cycles sources and the
energy terms; ``wi`` towards the light, ``wo`` towards the viewer, results include the light
cosine where Cycles' eval does; pixel = weight * value * E for a sun of strength E).

Works on float32 and float64 tensors (python floats / numpy arrays are converted to the dtype
of the first tensor argument, float32 by default) and broadcasts over leading dims.  Gradients
are finite everywhere: every square root, division, power and arccos whose argument can hit
its singular point is evaluated on a substituted safe argument where the result is masked
out or known in closed form ("double where"), so the forward value is unchanged except in
sets where the exact value is below ~1e-12 (documented per guard).
"""

from __future__ import annotations

import math

import torch

from ..core.closures import FLT_MIN, ROUGHNESS_SQ_THRESH, SUN_FACTOR

INV_PI = 1.0 / math.pi

__all__ = ["SUN_FACTOR", "valid_specular_normal", "diffuse", "oren_nayar", "microfacet_ggx",
           "diffuse_ramp", "phong_ramp", "sheen", "ramp_color", "bump_shadowing"]


def _like(*args):
    for a in args:
        if isinstance(a, torch.Tensor) and a.is_floating_point():
            return a.dtype, a.device
    return torch.float32, None


def _t(x, dtype, device) -> torch.Tensor:
    return torch.as_tensor(x, dtype=dtype, device=device)


def _dot(a, b) -> torch.Tensor:
    return torch.sum(a * b, dim=-1)


def _safe_sqrt(x) -> torch.Tensor:
    """sqrt(max(x, 0)) with a zero (not infinite) gradient at x <= 0."""
    pos = x > 0.0
    return torch.where(pos, torch.sqrt(torch.where(pos, x, torch.ones_like(x))), torch.zeros_like(x))


def _safe_div(num, den, ok) -> torch.Tensor:
    """num / den where ``ok`` (den must be non-zero there), 0 elsewhere; finite gradients."""
    return torch.where(ok, num / torch.where(ok, den, torch.ones_like(den)), torch.zeros_like(num))


def _normalize_fallback(a, fallback) -> torch.Tensor:
    a, fallback = torch.broadcast_tensors(a, fallback)
    len2 = _dot(a, a)[..., None]
    ok = len2 > 0.0
    return torch.where(ok, a / torch.sqrt(torch.where(ok, len2, torch.ones_like(len2))), fallback)


def _setup(n, wi, wo, ng):
    dtype, device = _like(n, wi, wo, ng)
    n, wi, wo, ng = (_t(v, dtype, device) for v in (n, wi, wo, ng))
    ng = torch.where((_dot(ng, wo) < 0.0)[..., None], -ng, ng)
    n = _normalize_fallback(n, ng)
    return n, wi, wo, ng


def _ggx_g1(alpha2, cos_n, eps=1e-6):
    """bsdf_G<GGX>(alpha2, cos_N) for |cos_N| >= eps (callers mask the rest)."""
    c = torch.where(torch.abs(cos_n) >= eps, cos_n, torch.ones_like(cos_n))
    tan2 = torch.clamp(1.0 / (c * c) - 1.0, min=0.0)
    return 1.0 / (1.0 + 0.5 * (torch.sqrt(1.0 + alpha2 * tan2) - 1.0))


def bump_shadowing(ng, n, wi, is_diffuse: bool, bump_map_correction: bool = True) -> torch.Tensor:
    """Cycles' ``bump_shadowing_term`` (kernel/closure/bsdf.h); see trainer.core.closures.bump_shadowing."""
    cos_ns_i = _dot(ng, wi)
    cos_ns_n = _dot(ng, n)
    cos_n_i = _dot(n, wi)
    reject = cos_ns_i * cos_ns_n * cos_n_i < 0.0
    one = torch.ones_like(cos_ns_i)
    if not (is_diffuse and bump_map_correction):
        return torch.where(reject, torch.zeros_like(one), one)
    cos_i = torch.abs(cos_ns_i)
    cos_d = torch.abs(cos_ns_n)
    # alpha2 = saturate(tan^2(d) / 8) is 1 for cos_d < 1/3: the clamp of cos_d changes nothing.
    cd = torch.clamp(cos_d, min=0.25)
    alpha2 = torch.clamp(0.125 * (1.0 / (cd * cd) - 1.0), 0.0, 1.0)
    g = _ggx_g1(alpha2, cos_i)
    g = torch.where(cos_i < 1e-6, torch.zeros_like(g), g)
    g = torch.where((cos_d >= 1.0) | (cos_i >= 1.0), one, g)
    g = torch.where(torch.all(n == ng, dim=-1), one, g)
    return torch.where(reject, torch.zeros_like(g), g)


def valid_specular_normal(ng, wo, n) -> torch.Tensor:
    """Cycles' ``ensure_valid_specular_reflection(Ng, I, N)`` (kernel/closure/bsdf_util.h)."""
    dtype, device = _like(ng, wo, n)
    ng, wo, n = torch.broadcast_tensors(*(_t(v, dtype, device) for v in (ng, wo, n)))
    r = 2.0 * _dot(n, wo)[..., None] * n - wo
    iz = _dot(wo, ng)
    threshold = torch.minimum(0.9 * iz, torch.full_like(iz, 0.01))
    keep = _dot(ng, r) >= threshold
    x = _normalize_fallback(n - _dot(n, ng)[..., None] * ng, n)
    ix = _dot(wo, x)
    a = ix * ix + iz * iz
    b = 2.0 * (a + iz * threshold)
    c = (threshold + iz) ** 2
    disc = _safe_sqrt(b * b - 4.0 * a * c)
    ok = (a > 0.0) & ~keep
    nz2 = torch.where(ix < 0.0, _safe_div(0.25 * (b + disc), a, ok), _safe_div(0.25 * (b - disc), a, ok))
    bent = _safe_sqrt(1.0 - nz2)[..., None] * x + _safe_sqrt(nz2)[..., None] * ng
    return torch.where(keep[..., None], n, bent)


def _specular_normal(n, wo, ng, bump_map_correction):
    return valid_specular_normal(ng, wo, n) if bump_map_correction else n


def diffuse(n, wi, wo, ng, bump_map_correction: bool = True) -> torch.Tensor:
    """OSL ``diffuse(N)`` (Cycles bsdf_diffuse.h): ``max(dot(n, wi), 0) / pi`` * bump shadowing."""
    n, wi, wo, ng = _setup(n, wi, wo, ng)
    value = torch.clamp(_dot(n, wi), min=0.0) * INV_PI
    value = value * bump_shadowing(ng, n, wi, True, bump_map_correction)
    return torch.where(_dot(ng, wi) > 0.0, value, torch.zeros_like(value))


_ON_TAYLOR = 1.0 - 1e-7


def _on_g(cos_t):
    """Cycles' ``bsdf_oren_nayar_G``; above cos = 1 - 1e-7 its leading term theta^3 / 3 (error < 1e-13)."""
    small = cos_t < 1e-6
    big = cos_t > _ON_TAYLOR
    mid = ~(small | big)
    c = torch.where(mid, cos_t, torch.full_like(cos_t, 0.5))
    s = torch.sqrt(1.0 - c * c)
    theta = torch.acos(c)
    g = s * (theta - 2.0 / 3.0 - s * c) + 2.0 / 3.0 * (s / c) * (1.0 - s * s * s)
    one_m_c = torch.clamp(1.0 - torch.where(big, cos_t, torch.zeros_like(cos_t)), min=0.0)
    g_big = (2.0 * one_m_c) ** 1.5 / 3.0
    g = torch.where(big, g_big, g)
    return torch.where(small, (math.pi / 2 - 2.0 / 3.0) - cos_t, g)


def oren_nayar(n, roughness, wi, wo, ng, albedo=1.0, bump_map_correction: bool = True) -> torch.Tensor:
    """OSL ``oren_nayar(N, sigma)`` (Cycles bsdf_oren_nayar.h); see trainer.core.closures.oren_nayar."""
    n, wi, wo, ng = _setup(n, wi, wo, ng)
    sigma = torch.clamp(_t(roughness, n.dtype, n.device), 0.0, 1.0)
    albedo = torch.clamp(_t(albedo, n.dtype, n.device), 0.0, 1.0)
    c1 = math.pi / 2 - 2.0 / 3.0
    k = (2 * math.pi - 5.6) / 3.0
    a = 1.0 / (math.pi + sigma * c1)
    b = sigma * a
    e_avg = a * math.pi + k * b
    one_m_eavg = b * (c1 - k)
    nv = torch.clamp(_dot(n, wo), min=0.0)
    nl = torch.clamp(_dot(n, wi), min=0.0)
    multi = (INV_PI * albedo * albedo * e_avg * b * (c1 - _on_g(nv)) * (c1 - _on_g(nl))
             / ((c1 - k) * (1.0 - albedo * one_m_eavg)))
    t = _dot(wi, wo) - nl * nv
    den = torch.maximum(nl, nv) + FLT_MIN
    t = torch.where(t > 0.0, _safe_div(t, den, torch.maximum(nl, nv) > 0.0), t)
    full = nl * (a + b * t + multi)
    value = torch.where(b <= 0.0, nl * INV_PI, full)
    value = torch.where(_dot(n, wi) > 0.0, value, torch.zeros_like(value))
    value = value * bump_shadowing(ng, n, wi, True, bump_map_correction)
    return torch.where(_dot(ng, wi) > 0.0, value, torch.zeros_like(value))


_COS_EPS = 1e-12


def microfacet_ggx(n, t, alpha_x, alpha_y, wi, wo, ng, bump_map_correction: bool = True) -> torch.Tensor:
    """OSL ``microfacet("ggx", N, T, ax, ay, eta, 0)`` (Cycles bsdf_microfacet.h); see trainer.core.closures.

    Guard: 0 (instead of a value below ~1e-12 * D) for 0 < dot(n, wi) <= 1e-12.
    """
    n, wi, wo, ng = _setup(n, wi, wo, ng)
    dtype, device = n.dtype, n.device
    n = _specular_normal(n, wo, ng, bump_map_correction)
    ax = torch.clamp(_t(alpha_x, dtype, device), 0.0, 1.0)
    ay = torch.clamp(_t(alpha_y, dtype, device), 0.0, 1.0)
    tt = _t(t, dtype, device)
    cos_v = _dot(n, wo)
    cos_l = _dot(n, wi)
    alpha2 = ax * ay
    ok = (cos_v > 0.0) & (cos_l > _COS_EPS) & (alpha2 > ROUGHNESS_SQ_THRESH) & (_dot(ng, wi) > 0.0)
    ok = ok & (bump_shadowing(ng, n, wi, False) > 0.0)
    one = torch.ones_like(ok, dtype=dtype)
    ax_s, ay_s = torch.where(ok, ax, one), torch.where(ok, ay, one)
    alpha2_s = ax_s * ay_s
    cv = torch.where(ok, cos_v, one)
    cl = torch.where(ok, cos_l, one)
    h = _normalize_fallback(wi + wo, n)
    cos_nh = _dot(n, h)
    # isotropic
    c2 = torch.clamp(cos_nh * cos_nh, max=1.0)
    d_iso = alpha2_s / (math.pi * (1.0 - c2 + alpha2_s * c2) ** 2)

    def _lam_iso(c):
        return 0.5 * (torch.sqrt(1.0 + alpha2_s * torch.clamp(1.0 / (c * c) - 1.0, min=0.0)) - 1.0)

    lam_iso = _lam_iso(cv) + _lam_iso(cl)
    # anisotropic (frame of make_orthonormals_tangent; any frame where t is parallel to n)
    y = torch.linalg.cross(n, torch.broadcast_to(tt, n.shape), dim=-1)
    fallback = torch.linalg.cross(n, torch.where(torch.abs(n[..., :1]) < 0.9, _t([1.0, 0.0, 0.0], dtype, device),
                                                 _t([0.0, 1.0, 0.0], dtype, device)), dim=-1)
    y = _normalize_fallback(y, _normalize_fallback(fallback, ng))
    x = torch.linalg.cross(y, n, dim=-1)

    def _lam(v, vz):
        s = ((ax_s * _dot(x, v)) ** 2 + (ay_s * _dot(y, v)) ** 2) / (vz * vz)
        return 0.5 * (torch.sqrt(1.0 + s) - 1.0)

    hl2 = (_dot(x, h) / ax_s) ** 2 + (_dot(y, h) / ay_s) ** 2 + cos_nh * cos_nh
    d_aniso = INV_PI / (alpha2_s * hl2 * hl2)
    lam_aniso = _lam(wo, cv) + _lam(wi, cl)
    iso = ax == ay
    d = torch.where(iso, d_iso, d_aniso)
    lam = torch.where(iso, lam_iso, lam_aniso)
    value = d / cv * 0.25 / (1.0 + lam)
    return torch.where(ok, value, torch.zeros_like(value))


def ramp_color(colors, pos) -> torch.Tensor:
    """Cycles' ``bsdf_*_ramp_get_color``: ``colors (..., 8, 3)``, piecewise linear in ``7 * pos``."""
    dtype, device = _like(colors, pos)
    colors, pos = _t(colors, dtype, device), _t(pos, dtype, device)
    npos = pos * 7.0
    ipos = torch.trunc(npos).detach()
    off = npos - ipos
    lead = torch.broadcast_shapes(colors.shape[:-2], pos.shape)
    colors = colors.expand(lead + colors.shape[-2:])
    i0 = torch.clamp(ipos, 0, 6).long().expand(lead)[..., None, None].expand(lead + (1, colors.shape[-1]))
    c0 = torch.gather(colors, -2, i0)[..., 0, :]
    c1 = torch.gather(colors, -2, i0 + 1)[..., 0, :]
    off = off.expand(lead)[..., None]
    mid = c0 * (1.0 - off) + c1 * off
    ipos = ipos.expand(lead)[..., None]
    out = torch.where(ipos >= 7, colors[..., 7, :], mid)
    return torch.where(ipos < 0, colors[..., 0, :], out)


def diffuse_ramp(n, colors, wi, wo, ng, bump_map_correction: bool = True) -> torch.Tensor:
    """OSL ``diffuse_ramp(N, colors[8])`` (Cycles bsdf_diffuse_ramp.h): ``ramp(cos) / pi``, no cosine."""
    n, wi, wo, ng = _setup(n, wi, wo, ng)
    cos = torch.clamp(_dot(n, wi), min=0.0)
    value = ramp_color(_t(colors, n.dtype, n.device), cos) * INV_PI
    scale = bump_shadowing(ng, n, wi, True, bump_map_correction)
    scale = torch.where((cos > 0.0) & (_dot(ng, wi) > 0.0), scale, torch.zeros_like(scale))
    return value * scale[..., None]


_POW_EPS = 1e-12


def phong_ramp(n, exponent, colors, wi, wo, ng, bump_map_correction: bool = True) -> torch.Tensor:
    """OSL ``phong_ramp(N, exponent, colors[8])`` (Cycles bsdf_phong_ramp.h); see trainer.core.closures.

    Guard: for 0 < dot(r, wi) <= 1e-12 the power is exact but carries no gradient.
    """
    n, wi, wo, ng = _setup(n, wi, wo, ng)
    dtype, device = n.dtype, n.device
    n = _specular_normal(n, wo, ng, bump_map_correction)
    m = torch.clamp(_t(exponent, dtype, device), min=0.0)
    cos_v = _dot(n, wo)
    cos_l = _dot(n, wi)
    r = 2.0 * cos_v[..., None] * n - wo
    cos_ro = _dot(r, wi)
    big = cos_ro > _POW_EPS
    base = torch.where(big, cos_ro, torch.ones_like(cos_ro))
    tiny = torch.clamp(cos_ro, min=0.0).detach() ** m.detach()
    cosp = torch.where(big, base ** m, torch.where(cos_ro > 0.0, tiny, torch.zeros_like(tiny)))
    common = 0.5 * INV_PI * cosp
    out = cos_l * (m + 2.0) * common
    ok = (cos_v > 0.0) & (cos_l > 0.0) & (cos_ro > 0.0) & (common > 0.0) & (_dot(ng, wi) > 0.0)
    ok = ok & (bump_shadowing(ng, n, wi, False) > 0.0)
    out = torch.where(ok, out, torch.zeros_like(out))
    return ramp_color(_t(colors, dtype, device), cosp) * out[..., None]


def sheen(n, roughness, wi, wo, ng, bump_map_correction: bool = True) -> torch.Tensor:
    """OSL ``sheen(N, roughness)``: not implemented (needs Cycles' 32x32x3 LTC table)."""
    raise NotImplementedError("sheen twin not implemented yet")
