"""Exact float64 numpy twins of the Cycles (Blender 5.0) closures an OSL shader can return.

Each function returns what Cycles' ``bsdf_eval`` (kernel/closure/bsdf.h) returns for the
closure with weight 1, *including* the light cosine wherever Cycles' eval includes it, and
including the terms ``bsdf_eval`` multiplies in (the bump shadowing term).  For a sun of
strength ``E`` (angle 0) and a closure weight ``w`` the rendered pixel is
``w * value * E * SUN_FACTOR`` with ``SUN_FACTOR = 1`` (measured: a strength-1 sun at normal
incidence on a white ``diffuse(N)`` renders 1/pi = 0.3183).  The factor is a light
normalization and is therefore not applied by the twins.

Conventions (this project's, NOT Cycles' kernel names):

* ``wi``: unit direction towards the LIGHT (Cycles' kernel calls it ``wo``),
* ``wo``: unit direction towards the VIEWER (Cycles' ``sd->wi``; OSL's ``I``),
* ``n``: the closure's normal (OSL ``N`` argument), any length (Cycles normalizes it, falling
  back to ``ng`` for a zero vector),
* ``ng``: the unit geometric normal, which on flat geometry is also Cycles' smooth normal
  ``sd->N``.  Cycles flips both to the viewer's side for back faces; so does every twin,
* all vectors in one common frame, shape ``(..., 3)``; results broadcast over leading dims.

Terms shared by every closure (kernel/closure/bsdf.h, integrator/surface_shader.h, light/tree.h):

* lights below the geometric horizon (``dot(ng, wi) <= 0``) are never sampled for reflective
  closures (light tree importance 0): value 0;
* ``bump_shadowing_term``: 0 when ``dot(ng, wi) * dot(ng, n) * dot(n, wi) < 0``; for the
  diffuse-type closures (diffuse, oren_nayar, diffuse_ramp, sheen) and ``n != ng``, with
  "Bump Map Correction" on (material default), the GGX G1 of ``alpha^2 = min(tan^2(d) / 8, 1)``
  (``d`` the angle between ``n`` and ``ng``) at ``|dot(ng, wi)|``;
* ``maybe_ensure_valid_specular_reflection`` (kernel/closure/bsdf_util.h) bends ``n`` of the
  glossy closures (microfacet, phong_ramp) so that the mirror direction of ``wo`` stays above
  ``ng`` (only with Bump Map Correction on);
* a closure is only accumulated where its pdf is non-zero (``_surface_shader_bsdf_eval_mis``):
  this is what zeroes ``diffuse_ramp`` at ``dot(n, wi) = 0``.
"""

from __future__ import annotations

import numpy as np

INV_PI = 1.0 / np.pi
#: pixel = weight * value * E * SUN_FACTOR for a sun of strength E (angle 0), measured.
SUN_FACTOR = 1.0
#: Cycles' ``BSDF_ROUGHNESS_SQ_THRESH`` (kernel/svm/types.h): below it alpha_x * alpha_y has no eval.
ROUGHNESS_SQ_THRESH = 2e-10
FLT_MIN = 1.17549435e-38

__all__ = ["SUN_FACTOR", "valid_specular_normal", "diffuse", "oren_nayar", "microfacet_ggx",
           "diffuse_ramp", "phong_ramp", "sheen", "diffuse_toon", "toon_intensity", "ramp_color",
           "bump_shadowing"]


def _f(x) -> np.ndarray:
    return np.asarray(x, dtype=np.float64)


def _dot(a, b) -> np.ndarray:
    return np.sum(a * b, axis=-1)


def _normalize_fallback(a, fallback) -> np.ndarray:
    """Cycles' ``safe_normalize_fallback``."""
    a, fallback = np.broadcast_arrays(a, fallback)
    length = np.sqrt(_dot(a, a))[..., None]
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(length != 0.0, a / np.where(length != 0.0, length, 1.0), fallback)


def _facing(ng, wo) -> np.ndarray:
    """``ng`` flipped to the viewer's side (Cycles' back-face flip of Ng and N)."""
    ng = _f(ng)
    return np.where((_dot(ng, _f(wo)) < 0.0)[..., None], -ng, ng)


def _setup(n, wi, wo, ng):
    wi, wo = _f(wi), _f(wo)
    ng = _facing(ng, wo)
    n = _normalize_fallback(_f(n), ng)
    return n, wi, wo, ng


def _ggx_g1(alpha2, cos_n):
    """Cycles' ``bsdf_G<GGX>(alpha2, cos_N)`` (kernel/closure/bsdf_microfacet.h)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        tan2 = np.maximum(1.0 / (cos_n * cos_n) - 1.0, 0.0)
        lam = 0.5 * (np.sqrt(1.0 + alpha2 * tan2) - 1.0)
    return 1.0 / (1.0 + lam)


def bump_shadowing(ng, n, wi, is_diffuse: bool, bump_map_correction: bool = True) -> np.ndarray:
    """Cycles' ``bump_shadowing_term(sd, sc, wo, is_eval=true)`` (kernel/closure/bsdf.h).

    ``ng`` plays ``sd->N`` (flat geometry), ``n`` the (normalized, possibly bent) closure normal.
    """
    ng, n, wi = _f(ng), _f(n), _f(wi)
    cos_ns_i = _dot(ng, wi)
    cos_ns_n = _dot(ng, n)
    cos_n_i = _dot(n, wi)
    reject = cos_ns_i * cos_ns_n * cos_n_i < 0.0
    if not (is_diffuse and bump_map_correction):
        return np.where(reject, 0.0, 1.0)
    cos_i = np.abs(cos_ns_i)
    cos_d = np.abs(cos_ns_n)
    with np.errstate(divide="ignore", invalid="ignore"):
        tan2_d = 1.0 / (cos_d * cos_d) - 1.0
    alpha2 = np.clip(np.nan_to_num(0.125 * tan2_d, nan=1.0, posinf=1.0), 0.0, 1.0)
    g = _ggx_g1(alpha2, cos_i)
    g = np.where(cos_i < 1e-6, 0.0, g)
    g = np.where((cos_d >= 1.0) | (cos_i >= 1.0), 1.0, g)
    g = np.where(np.all(n == ng, axis=-1), 1.0, g)
    return np.where(reject, 0.0, g)


def valid_specular_normal(ng, wo, n) -> np.ndarray:
    """Cycles' ``ensure_valid_specular_reflection(Ng, I, N)`` (kernel/closure/bsdf_util.h).

    ``ng`` unit geometric normal, ``wo`` unit direction towards the viewer (Cycles' ``I``),
    ``n`` unit shading normal.  Returns ``n`` unless the mirror direction of ``wo`` about ``n``
    lies below ``min(0.9 * dot(wo, ng), 0.01)``; then ``n`` rotated towards ``ng`` (in the plane
    of ``n`` and ``ng``) until the mirror direction is exactly at that threshold.
    """
    ng, wo, n = np.broadcast_arrays(_f(ng), _f(wo), _f(n))
    n_dot_i = _dot(n, wo)
    r = 2.0 * n_dot_i[..., None] * n - wo
    iz = _dot(wo, ng)
    threshold = np.minimum(0.9 * iz, 0.01)
    keep = _dot(ng, r) >= threshold
    x = _normalize_fallback(n - _dot(n, ng)[..., None] * ng, n)
    ix = _dot(wo, x)
    a = ix * ix + iz * iz
    b = 2.0 * (a + iz * threshold)
    c = (threshold + iz) ** 2
    disc = np.sqrt(np.maximum(b * b - 4.0 * a * c, 0.0))
    with np.errstate(divide="ignore", invalid="ignore"):
        nz2 = np.where(ix < 0.0, 0.25 * (b + disc) / a, 0.25 * (b - disc) / a)
    nx = np.sqrt(np.maximum(1.0 - nz2, 0.0))
    nz = np.sqrt(np.maximum(nz2, 0.0))
    bent = nx[..., None] * x + nz[..., None] * ng
    return np.where(keep[..., None], n, bent)


def _specular_normal(n, wo, ng, bump_map_correction):
    """Cycles' ``maybe_ensure_valid_specular_reflection`` for a (normalized) closure normal."""
    if not bump_map_correction:
        return n
    return valid_specular_normal(ng, wo, n)


def diffuse(n, wi, wo, ng, bump_map_correction: bool = True) -> np.ndarray:
    """OSL ``diffuse(N)``: Cycles' ``bsdf_diffuse_eval`` (kernel/closure/bsdf_diffuse.h).

    ``max(dot(n, wi), 0) / pi`` (Lambert BRDF 1/pi times the light cosine), times the bump
    shadowing term; 0 for lights below ``ng``.  A white diffuse reflects exactly 1 for ``n = ng``.
    """
    n, wi, wo, ng = _setup(n, wi, wo, ng)
    value = np.maximum(_dot(n, wi), 0.0) * INV_PI
    value = value * bump_shadowing(ng, n, wi, True, bump_map_correction)
    return np.where(_dot(ng, wi) > 0.0, value, 0.0)


def _on_g(cos_t):
    """Cycles' ``bsdf_oren_nayar_G`` (kernel/closure/bsdf_oren_nayar.h)."""
    cos_t = _f(cos_t)
    small = cos_t < 1e-6
    c = np.where(small, 0.5, cos_t)
    s = np.sqrt(np.maximum(1.0 - c * c, 0.0))
    theta = np.arccos(np.clip(c, -1.0, 1.0))
    g = s * (theta - 2.0 / 3.0 - s * c) + 2.0 / 3.0 * (s / c) * (1.0 - s * s * s)
    return np.where(small, (np.pi / 2 - 2.0 / 3.0) - cos_t, g)


def oren_nayar(n, roughness, wi, wo, ng, albedo=1.0, bump_map_correction: bool = True) -> np.ndarray:
    """OSL ``oren_nayar(N, sigma)``: Cycles' ``bsdf_oren_nayar_eval`` / ``_get_intensity`` / ``_setup``.

    Fujii's improved Oren-Nayar with Cycles' energy compensation (kernel/closure/bsdf_oren_nayar.h),
    light cosine included: ``nl * (A + B * t + Ems * (1 - Ev) * (1 - El))`` with
    ``sigma = saturate(roughness)``, ``A = 1 / (pi + sigma * (pi/2 - 2/3))``, ``B = sigma * A``,
    ``t = dot(wi, wo) - nl * nv`` divided by ``max(nl, nv)`` where positive.  The multiple
    scattering term depends on the closure's weight (``albedo = saturate(weight)``), so the
    render is ``w * oren_nayar(..., albedo=w)``; pass per channel for coloured weights.
    Zero where ``dot(n, wi) <= 0``; bump shadowing term as for diffuse.
    """
    n, wi, wo, ng = _setup(n, wi, wo, ng)
    sigma = np.clip(_f(roughness), 0.0, 1.0)
    albedo = np.clip(_f(albedo), 0.0, 1.0)
    c1 = np.pi / 2 - 2.0 / 3.0
    k = (2 * np.pi - 5.6) / 3.0
    a = 1.0 / (np.pi + sigma * c1)
    b = sigma * a
    e_avg = a * np.pi + k * b
    # Cycles: Ems * (1 - Ev) * (1 - El) with Ems = alb^2 / pi * Eavg / (1 - Eavg) / (1 - alb (1 - Eavg));
    # 1 - Eavg = b (c1 - k), 1 - Ev = b (c1 - G(nv)), 1 - El = b (c1 - G(nl)) exactly (a pi = 1 - b c1):
    # the same value without the 0 / 0 at sigma = 0.
    one_m_eavg = b * (c1 - k)
    nv = np.maximum(_dot(n, wo), 0.0)
    nl = np.maximum(_dot(n, wi), 0.0)
    multi = (INV_PI * albedo * albedo * e_avg * b * (c1 - _on_g(nv)) * (c1 - _on_g(nl))
             / ((c1 - k) * (1.0 - albedo * one_m_eavg)))
    t = _dot(wi, wo) - nl * nv
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(t > 0.0, t / (np.maximum(nl, nv) + FLT_MIN), t)
    full = nl * (a + b * t + multi)
    value = np.where(b <= 0.0, nl * INV_PI, full)
    value = np.where(_dot(n, wi) > 0.0, value, 0.0)
    value = value * bump_shadowing(ng, n, wi, True, bump_map_correction)
    return np.where(_dot(ng, wi) > 0.0, value, 0.0)


def _ggx_lambda_iso(alpha2, cos_n):
    with np.errstate(divide="ignore", invalid="ignore"):
        tan2 = np.maximum(1.0 / (cos_n * cos_n) - 1.0, 0.0)
        return 0.5 * (np.sqrt(1.0 + alpha2 * tan2) - 1.0)


def microfacet_ggx(n, t, alpha_x, alpha_y, wi, wo, ng, bump_map_correction: bool = True) -> np.ndarray:
    """OSL ``microfacet("ggx", N, T, ax, ay, eta, 0)``: ``bsdf_microfacet_eval<GGX>`` (bsdf_microfacet.h).

    Setup (kernel/osl/closures_setup.h ``osl_closure_microfacet_setup`` ->
    ``bsdf_microfacet_ggx_setup``): ``n`` bent by ``maybe_ensure_valid_specular_reflection``,
    ``alpha = saturate(alpha)`` (so alpha > 1 acts as 1), Fresnel type NONE (F = 1, ``eta`` is
    unused for reflection) and energy_scale 1 (no multiple-scattering compensation); no eval
    (value 0) when ``alpha_x * alpha_y <= 2e-10``.

    Value (light cosine included, i.e. BRDF * cos_light):
    ``D(h) * G2 / (4 * dot(n, wo))`` with the Smith height-correlated
    ``G2 = 1 / (1 + Lambda(wo) + Lambda(wi))``, ``h = normalize(wi + wo)``; zero where
    ``dot(n, wo) <= 0`` or ``dot(n, wi) < 0``.  Anisotropic frame: ``Y = normalize(cross(n, t))``,
    ``X = cross(Y, n)`` (``make_orthonormals_tangent``); ``alpha_x`` along ``X``.  The isotropic
    formula is used where ``alpha_x == alpha_y`` (then ``t`` is unused).
    """
    n, wi, wo, ng = _setup(n, wi, wo, ng)
    n = _specular_normal(n, wo, ng, bump_map_correction)
    ax = np.clip(_f(alpha_x), 0.0, 1.0)
    ay = np.clip(_f(alpha_y), 0.0, 1.0)
    cos_v = _dot(n, wo)  # Cycles' cos_NI
    cos_l = _dot(n, wi)  # Cycles' cos_NO
    h = wi + wo
    len_h = np.sqrt(_dot(h, h))
    with np.errstate(divide="ignore", invalid="ignore"):
        h = h * np.where(len_h != 0.0, 1.0 / len_h, 0.0)[..., None]
        cos_nh = _dot(n, h)
        alpha2 = ax * ay
        # isotropic
        c2 = np.minimum(cos_nh * cos_nh, 1.0)
        d_iso = alpha2 / (np.pi * (1.0 - c2 + alpha2 * c2) ** 2)
        lam_iso = _ggx_lambda_iso(alpha2, cos_v) + _ggx_lambda_iso(alpha2, cos_l)
        # anisotropic
        tt = np.broadcast_to(_f(t), n.shape)
        y = np.cross(n, tt)
        y = y / np.sqrt(_dot(y, y))[..., None]
        x = np.cross(y, n)

        def _lam(v, vz):
            s = ((ax * _dot(x, v)) ** 2 + (ay * _dot(y, v)) ** 2) / (vz * vz)
            return 0.5 * (np.sqrt(1.0 + s) - 1.0)

        hl = np.stack([_dot(x, h) / ax, _dot(y, h) / ay, cos_nh], axis=-1)
        d_aniso = INV_PI / (alpha2 * _dot(hl, hl) ** 2)
        lam_aniso = _lam(wo, cos_v) + _lam(wi, cos_l)
        iso = ax == ay
        d = np.where(iso, d_iso, d_aniso)
        lam = np.where(iso, lam_iso, lam_aniso)
        value = d / cos_v * 0.25 / (1.0 + lam)
    ok = (cos_v > 0.0) & (cos_l >= 0.0) & (alpha2 > ROUGHNESS_SQ_THRESH) & (_dot(ng, wi) > 0.0)
    ok = ok & (bump_shadowing(ng, n, wi, False) > 0.0)
    return np.where(ok, np.nan_to_num(value, nan=0.0, posinf=0.0), 0.0)


def ramp_color(colors, pos) -> np.ndarray:
    """Cycles' ``bsdf_diffuse_ramp_get_color`` / ``bsdf_phong_ramp_get_color``: ``colors (..., 8, 3)``.

    ``npos = 7 * pos``, ``i = int(npos)`` (truncation), linear between ``colors[i]`` and
    ``colors[i + 1]``; ``colors[7]`` for ``i >= 7``, ``colors[0]`` for ``i < 0``.
    """
    colors, pos = _f(colors), _f(pos)
    npos = pos * 7.0
    ipos = np.trunc(npos)
    off = npos - ipos
    i0 = np.clip(ipos, 0, 6).astype(np.int64)
    lead = np.broadcast_shapes(colors.shape[:-2], pos.shape)
    colors = np.broadcast_to(colors, lead + colors.shape[-2:])
    c0 = np.take_along_axis(colors, np.broadcast_to(i0, lead)[..., None, None], axis=-2)[..., 0, :]
    c1 = np.take_along_axis(colors, np.broadcast_to(i0 + 1, lead)[..., None, None], axis=-2)[..., 0, :]
    mid = c0 * (1.0 - off)[..., None] + c1 * off[..., None]
    out = np.where((ipos >= 7)[..., None], colors[..., 7, :], mid)
    return np.where((ipos < 0)[..., None], colors[..., 0, :], out)


def diffuse_ramp(n, colors, wi, wo, ng, bump_map_correction: bool = True) -> np.ndarray:
    """OSL ``diffuse_ramp(N, colors[8])``: Cycles' ``bsdf_diffuse_ramp_eval`` (bsdf_diffuse_ramp.h).

    ``ramp(colors, cos) / pi`` with ``cos = dot(n, wi)``: NOTE no light cosine factor (Cycles'
    eval returns the ramp colour / pi, the cosine only selects the colour); 0 where
    ``cos <= 0`` (pdf 0: a jump there when colors[0] != 0); bump shadowing as for diffuse.
    Returns ``(..., 3)``.
    """
    n, wi, wo, ng = _setup(n, wi, wo, ng)
    cos = np.maximum(_dot(n, wi), 0.0)
    value = ramp_color(colors, cos) * INV_PI
    scale = bump_shadowing(ng, n, wi, True, bump_map_correction)
    scale = np.where((cos > 0.0) & (_dot(ng, wi) > 0.0), scale, 0.0)
    return value * scale[..., None]


def toon_intensity(size, smooth, cos_t) -> np.ndarray:
    """Cycles' ``bsdf_toon_get_intensity`` at ``angle = acos(max(cos_t, 0))``, Size and Smooth in units of pi/2
    (saturated): 1 below ``size pi/2``, falling linearly to 0 over ``smooth pi/2``, 0 beyond."""
    max_angle = np.clip(_f(size), 0.0, 1.0) * (np.pi / 2)
    soft = np.clip(_f(smooth), 0.0, 1.0) * (np.pi / 2)
    angle = np.arccos(np.clip(np.maximum(_f(cos_t), 0.0), -1.0, 1.0))
    with np.errstate(divide="ignore", invalid="ignore"):
        ramp = np.where(soft != 0.0, 1.0 - (angle - max_angle) / np.where(soft != 0.0, soft, 1.0), 0.0)
    return np.where(angle < max_angle, 1.0, np.where(angle < max_angle + soft, ramp, 0.0))


def diffuse_toon(n, size, smooth, wi, wo, ng, bump_map_correction: bool = True) -> np.ndarray:
    """SVM's Toon BSDF, component Diffuse: Cycles' ``bsdf_diffuse_toon_eval`` (kernel/closure/bsdf_toon.h).

    ``I(angle) / (2 pi (1 - cos(min(max + smooth, pi/2))))`` with ``angle = acos(dot(n, wi))``,
    ``max = size pi/2``, ``smooth`` in units of pi/2 too (both saturated), ``I`` 1 below ``max``, falling
    linearly to 0 over ``smooth`` (0 beyond; a step without smooth). The value is f times the light cosine,
    as every eval here: ``size = 1`` is f_cos = 1 / (2 pi) over the hemisphere, albedo 1. Bump shadowing
    as for diffuse.
    """
    n, wi, wo, ng = _setup(n, wi, wo, ng)
    intensity = toon_intensity(size, smooth, _dot(n, wi))
    sample_angle = np.minimum((np.clip(_f(size), 0.0, 1.0) + np.clip(_f(smooth), 0.0, 1.0)) * (np.pi / 2), np.pi / 2)
    with np.errstate(divide="ignore", invalid="ignore"):
        value = np.where(intensity > 0.0, intensity * 0.5 * INV_PI / (1.0 - np.cos(sample_angle)), 0.0)
    value = value * bump_shadowing(ng, n, wi, True, bump_map_correction)
    return np.where(_dot(ng, wi) > 0.0, value, 0.0)


def phong_ramp(n, exponent, colors, wi, wo, ng, bump_map_correction: bool = True) -> np.ndarray:
    """OSL ``phong_ramp(N, exponent, colors[8])``: Cycles' ``bsdf_phong_ramp_eval`` (bsdf_phong_ramp.h).

    ``n`` bent by ``maybe_ensure_valid_specular_reflection``; ``m = max(exponent, 0)``;
    ``r = 2 dot(n, wo) n - wo`` (mirrored view), ``c = dot(r, wi)^m``;
    value ``ramp(colors, c) * dot(n, wi) * (m + 2) * c / (2 pi)`` (light cosine included; the
    normalized Phong lobe) where ``dot(n, wo) > 0``, ``dot(n, wi) > 0``, ``dot(r, wi) > 0``,
    else 0.  Returns ``(..., 3)``.
    """
    n, wi, wo, ng = _setup(n, wi, wo, ng)
    n = _specular_normal(n, wo, ng, bump_map_correction)
    m = np.maximum(_f(exponent), 0.0)
    cos_v = _dot(n, wo)
    cos_l = _dot(n, wi)
    r = 2.0 * cos_v[..., None] * n - wo
    cos_ro = _dot(r, wi)
    cosp = np.power(np.maximum(cos_ro, 0.0), m)
    common = 0.5 * INV_PI * cosp
    out = cos_l * (m + 2.0) * common
    ok = (cos_v > 0.0) & (cos_l > 0.0) & (cos_ro > 0.0) & (common > 0.0) & (_dot(ng, wi) > 0.0)
    ok = ok & (bump_shadowing(ng, n, wi, False) > 0.0)
    return ramp_color(colors, cosp) * np.where(ok, out, 0.0)[..., None]


def sheen(n, roughness, wi, wo, ng, bump_map_correction: bool = True) -> np.ndarray:
    """OSL ``sheen(N, roughness)``: not implemented (needs Cycles' 32x32x3 LTC table)."""
    raise NotImplementedError("sheen twin not implemented yet")
