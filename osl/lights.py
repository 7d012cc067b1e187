# SPDX-License-Identifier: GPL-3.0-or-later
"""The light model of the key-light modes, defined once (pure numpy, no bpy).

What a modeled light gives a shading point ``P`` of normal ``n``: a direction towards it ``l`` and an
irradiance at normal incidence ``E`` (the BTF, looked up at ``l``, multiplies ``E``). Everything below
has three readers, which must agree: the numpy functions here (tests, ``render_cmp``), the OSL text
:func:`osl_helpers` (inlined by ``osl.generator`` into every key-light shader: Blender compiles an
internal script without a user include path) and the PCA node group's math nodes
(``blender_addon.node_math``); the constants the OSL text and the nodes are written with come from here.

* sun of colour x irradiance ``C`` and angle ``a``: ``E = C * cone_horizon(cos_t, sin^2(a / 2))``.
* point / spot of colour x power ``C``, radius ``r``, soft falloff (Cycles' facing disc) or not (a sphere):
  ``dd = d^2 + r^2`` or ``max(d^2, r^2)``, ``E = C * POINT_IRRADIANCE_FACTOR * inverse_square(dd) *
  cone_horizon(cos_t, r^2 inverse_square(dd))`` (:func:`point_irradiance`); a spot times
  :func:`spot_factor` (Cycles' smoothstep cone, :func:`spot_attenuation`, averaged over the light's cone of
  directions with a radius, :func:`spot_cone`; none inside a sphere light).
* area of colour x power ``C``: ``samples^2`` points (:func:`area_points`), each
  ``E = C * AREA_IRRADIANCE_FACTOR / samples^2 * max(cos theta_e, 0) * inverse_square(d^2)``
  (:func:`area_irradiance`).
* the world: suns from ``osl.world``.

The distance rule (:func:`inverse_square`): ``1 / dd`` where ``dd > D2_MIN``, else 0: a light whose
(effective) squared distance is at most ``D2_MIN`` contributes nothing, in the shader and in the node
group alike. Why a drop and not a clamp ``1 / max(dd, D2_MIN)``: there the direction to the light is
already undefined (``normalize`` returns 0 for ``|d| <= 1e-12``, so the BTF sees no light above the
horizon), and a clamp would emit ``C / (4 pi D2_MIN)``, i.e. ``MAX_RADIANCE`` after the final clamp, a
white pixel for a light sitting on the surface. With a radius ``dd >= r^2``: the rule only acts on
radius 0. (Before, the shader dropped such a light and the node group clamped it.)

``inverse_log`` is ``trainer.core.preprocess.inverse_log`` (re-exported here); its OSL text is
``osl.osl_source.INVERSE_LOG`` and its nodes ``blender_addon.node_math.inverse_log``, both written with
the same ``LOG_*`` constants.
"""

from __future__ import annotations

import math

import numpy as np

from ._trainer import inverse_log, normalize  # noqa: F401 (inverse_log re-exported: the one inverse log)
from .osl_source import _array, _f

LIGHT_KINDS = ("sun", "point", "spot", "area")
AREA_SHAPES = ("square", "rectangle", "disk", "ellipse")
MAX_AREA_SAMPLES = 4  # per side: at most 4 x 4 sample points per area light
SPOT_RADIUS_SAMPLES = 8  # per side: the cone of a spot with a radius is averaged over 8 x 8 directions
# A point or spot light of power P (W) gives irradiance P * POINT_IRRADIANCE_FACTOR / d^2
# at normal incidence in Cycles (radius 0; measured, 1 / (4 pi)).
POINT_IRRADIANCE_FACTOR = 1.0 / (4.0 * math.pi)
# An area light of power P (W) is a one-sided Lambertian emitter: a small one gives irradiance
# P * AREA_IRRADIANCE_FACTOR * cos(emission angle) * cos(incidence) / d^2 in Cycles (measured, 1 / pi:
# radiance P / (pi A)).
AREA_IRRADIANCE_FACTOR = 1.0 / math.pi
D2_MIN = 1e-20   # the distance rule: a light at squared distance <= D2_MIN gives 0 (see the module docstring)
MAX_RADIANCE = 1e8   # the final clamp of what the shader and the node group emit


def light_sockets(index: int, kind: str) -> dict[str, str]:
    """Role -> socket name of light ``index`` (the OSL shader's parameters, the node group's inputs).

    Roles: direction, position, color, angle (sun), spot_direction, spot_size, spot_blend, radius, soft_falloff,
    axis_u, axis_v, area_normal.
    """
    p = f"Light{index}"
    if kind == "sun":
        return {"direction": f"{p}Direction", "color": f"{p}Color", "angle": f"{p}Angle"}
    if kind == "point":
        return {"position": f"{p}Position", "color": f"{p}Color", "radius": f"{p}Radius",
                "soft_falloff": f"{p}SoftFalloff"}
    if kind == "spot":
        return {"position": f"{p}Position", "color": f"{p}Color", "spot_direction": f"{p}SpotDirection",
                "spot_size": f"{p}SpotSize", "spot_blend": f"{p}SpotBlend", "radius": f"{p}Radius",
                "soft_falloff": f"{p}SoftFalloff"}
    if kind == "area":
        return {"position": f"{p}Position", "color": f"{p}Color", "axis_u": f"{p}AxisU", "axis_v": f"{p}AxisV",
                "area_normal": f"{p}AreaNormal"}
    raise ValueError(f"unsupported light kind {kind!r}")


def area_offsets(shape: str, samples: int) -> np.ndarray:
    """(samples**2, 2) sample points of an area light, in units of its full size along its local X and Y.

    square / rectangle: the centres of a ``samples x samples`` grid of equal cells over
    ``[-1/2, 1/2]^2``; disk / ellipse: the same cell centres mapped onto the disc of diameter 1 by
    Shirley and Chiu's concentric (area-preserving) map, so each point again stands for an equal
    share of the area. Order: x fastest.
    """
    if shape not in AREA_SHAPES:
        raise ValueError(f"unsupported area shape {shape!r}")
    n = int(samples)
    c = (np.arange(n) + 0.5) / n - 0.5
    ax, ay = np.meshgrid(c, c, indexing="xy")
    ax, ay = ax.ravel(), ay.ravel()
    if shape in ("square", "rectangle"):
        return np.stack([ax, ay], axis=1)
    a, b = 2 * ax, 2 * ay  # [-1, 1]^2
    out = np.zeros((a.size, 2))
    for i, (u, v) in enumerate(zip(a, b)):
        if u == 0 and v == 0:
            continue
        if abs(u) > abs(v):
            r, phi = u, (math.pi / 4) * (v / u)
        else:
            r, phi = v, math.pi / 2 - (math.pi / 4) * (u / v)
        out[i] = 0.5 * r * math.cos(phi), 0.5 * r * math.sin(phi)
    return out


def area_points(position, axis_u, axis_v, shape: str, samples: int) -> np.ndarray:
    """World positions (samples**2, 3) of the sample points (numpy twin of the shader):
    ``position + a * axis_u + b * axis_v`` with (a, b) from :func:`area_offsets`; ``axis_u`` / ``axis_v``
    are the light's local X / Y axes (world, with the object scale) times its size_x / size_y."""
    off = area_offsets(shape, samples)
    return (np.asarray(position, np.float64)[None] + off[:, :1] * np.asarray(axis_u, np.float64)[None]
            + off[:, 1:] * np.asarray(axis_v, np.float64)[None])


def spot_disc() -> np.ndarray:
    """(SPOT_RADIUS_SAMPLES**2, 2) quadrature points on the unit disc of :func:`spot_cone` (equal areas)."""
    return area_offsets("disk", SPOT_RADIUS_SAMPLES) * 2.0


# -- the model, numpy ---------------------------------------------------------------------------

def inverse_square(dd) -> np.ndarray:
    """The distance rule: ``1 / dd`` where ``dd > D2_MIN``, else 0 (the light is dropped)."""
    dd = np.asarray(dd, np.float64)
    return np.where(dd > D2_MIN, 1.0 / np.maximum(dd, D2_MIN), 0.0)


def _dot(a, b) -> np.ndarray:
    return np.sum(np.asarray(a, np.float64) * np.asarray(b, np.float64), axis=-1)


def cone_horizon(cos_t, s2) -> np.ndarray:
    """A uniform cone of directions of half-angle s (``sin^2 s = s2``) about a light at ``cos_t`` to the
    normal (Cycles' point.h): its projected solid angle over ``pi s2 cos_t``, 1 while wholly above the
    horizon, more once the horizon clips it (a clipped spherical cap); ``s2 >= 1``: ``1 / cos_t``; 0 below."""
    cos_t, s2 = np.broadcast_arrays(np.asarray(cos_t, np.float64), np.asarray(s2, np.float64))
    c = np.maximum(cos_t, 1e-3)
    sin_t = np.sqrt(np.maximum(1.0 - cos_t * cos_t, 0.0))
    s2c = np.clip(s2, 1e-30, 1.0)
    x = np.sqrt(1.0 / s2c - 1.0)
    y = np.clip(-x * cos_t / np.maximum(sin_t, 1e-12), -1.0, 1.0)
    sty = sin_t * np.sqrt(np.maximum(1.0 - y * y, 0.0))
    part = (cos_t * np.arccos(y) - x * sty) * s2c + np.arctan2(sty, x)
    clipped = np.maximum(part, 0.0) / (math.pi * s2c * c)
    out = np.where((s2 <= 0.0) | (cos_t * cos_t > s2), 1.0, clipped)
    out = np.where(s2 >= 1.0, 1.0 / c, out)
    return np.where(cos_t <= 0.0, 0.0, out)


def sun_irradiance(cos_t, angle: float) -> np.ndarray:
    """Per unit colour x irradiance: Cycles' sun of angle ``angle``, a cone of half-angle ``angle / 2``."""
    s = math.sin(0.5 * min(max(float(angle), 0.0), math.pi))
    return cone_horizon(cos_t, s * s)


def point_irradiance(d2, cos_t, radius: float = 0.0, soft_falloff: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """(E per unit colour x power (...,), s2 (...,)) of a point or spot light at squared distance ``d2``, at
    ``cos_t`` to the normal: the facing disc (soft falloff) or the sphere of radius ``radius``, clipped by the
    horizon; ``s2`` the sin^2 of the half-angle of its cone of directions."""
    r2 = max(float(radius), 0.0) ** 2
    d2 = np.asarray(d2, np.float64)
    dd = d2 + r2 if soft_falloff else np.maximum(d2, r2)
    inv = inverse_square(dd)
    s2 = r2 * inv
    return POINT_IRRADIANCE_FACTOR * inv * cone_horizon(cos_t, s2), s2


def spot_attenuation(to_surface, spot_direction, spot_size: float, spot_blend: float) -> np.ndarray:
    """Cycles' spot cone (...,): ``smoothstep((c - cos_half) / ((1 - cos_half) blend))`` for ``c`` the cosine
    between ``to_surface`` (..., 3, from the light to the point) and ``spot_direction`` (the way it shines)
    beyond ``cos_half = cos(spot_size / 2)``, 0 inside; a hard edge for blend 0."""
    c = _dot(normalize(np.asarray(to_surface, np.float64)), normalize(np.asarray(spot_direction, np.float64)))
    cos_half = math.cos(0.5 * min(max(float(spot_size), 0.0), math.pi))
    width = (1.0 - cos_half) * max(float(spot_blend), 0.0)
    if width <= 0.0:
        return np.where(c > cos_half, 1.0, 0.0)
    x = np.clip((c - cos_half) / width, 0.0, 1.0)
    return np.where(c > cos_half, x * x * (3.0 - 2.0 * x), 0.0)


def spot_cone(l, n, to_surface, s2, spot_direction, spot_size: float, spot_blend: float) -> np.ndarray:
    """The cone of a spot of radius r > 0 as Cycles applies it, per point of the light at that point's
    direction: the mean of :func:`spot_attenuation` over the light's cone of directions about ``l``
    (``sin^2`` of its half-angle ``s2``), weighted by the cosine to ``n``, by quadrature at :func:`spot_disc`
    mapped to the cap (equal solid angles); ``s2 <= 0``: the cone at ``to_surface``."""
    l, n = np.broadcast_arrays(normalize(np.asarray(l, np.float64)), np.asarray(n, np.float64))
    s2 = np.broadcast_to(np.asarray(s2, np.float64), l.shape[:-1])
    centre = spot_attenuation(to_surface, spot_direction, spot_size, spot_blend)
    omc = 1.0 - np.sqrt(np.maximum(1.0 - np.minimum(s2, 1.0), 0.0))
    helper = np.where((np.abs(l[..., 2]) < 0.9)[..., None], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0])
    bu = normalize(np.cross(l, helper))
    bv = np.cross(l, bu)
    asum = np.zeros(l.shape[:-1])
    wsum = np.zeros(l.shape[:-1])
    for da, db in spot_disc():
        rho2 = da * da + db * db
        ct = 1.0 - rho2 * omc
        st = np.sqrt(np.maximum(1.0 - ct * ct, 0.0))
        side = (st / math.sqrt(rho2))[..., None] * (da * bu + db * bv) if rho2 > 0 else 0.0
        w = ct[..., None] * l + side
        wc = np.maximum(_dot(w, n), 0.0)
        asum += wc * spot_attenuation(-w, spot_direction, spot_size, spot_blend)
        wsum += wc
    cone = np.where(wsum > 0, asum / np.maximum(wsum, 1e-300), centre)
    return np.where(s2 <= 0.0, centre, cone)


def spot_factor(to_light, n, spot_direction, spot_size: float, spot_blend: float, radius: float = 0.0,
                soft_falloff: bool = True) -> np.ndarray:
    """The spot's factor on :func:`point_irradiance` (...,): :func:`spot_cone` of the light's cone of
    directions, 1 inside a sphere light (soft falloff off, ``d <= r``: Cycles has no cone there)."""
    to_light = np.asarray(to_light, np.float64)
    d2 = _dot(to_light, to_light)
    r2 = max(float(radius), 0.0) ** 2
    dd = d2 + r2 if soft_falloff else np.maximum(d2, r2)
    cone = spot_cone(to_light, n, -to_light, r2 * inverse_square(dd), spot_direction, spot_size, spot_blend)
    return cone if soft_falloff else np.where(d2 > r2, cone, 1.0)


def area_irradiance(to_light, area_normal, share: float) -> np.ndarray:
    """E per unit colour x power (...,) of one sample point of an area light (``share`` of its power; the
    shader's ``1 / samples^2``): a small Lambertian emitter facing ``area_normal``."""
    to_light = np.asarray(to_light, np.float64)
    cos_e = np.maximum(-_dot(normalize(to_light), normalize(np.asarray(area_normal, np.float64))), 0.0)
    return AREA_IRRADIANCE_FACTOR * float(share) * cos_e * inverse_square(_dot(to_light, to_light))


def light_entries(kind: str, params: dict, points, normal, shape: str = "square", samples: int = 2,
                  closure: bool = False) -> list[tuple[np.ndarray, np.ndarray]]:
    """The shader's light loop in numpy (no shadows, no bump): [(world direction towards the light (..., 3),
    E (..., 3))] for the shading points ``points`` (..., 3) of normal ``normal`` (3,) or (..., 3). ``params``:
    the light's socket values by role (:func:`light_sockets`; missing radius / angle: 0, soft falloff: on);
    an area light gives one entry per sample point (its centre only with ``closure``)."""
    points = np.asarray(points, np.float64)
    n = np.broadcast_to(normalize(np.asarray(normal, np.float64)), points.shape)
    color = np.asarray(params["color"], np.float64)[:3]
    if kind == "sun":
        l = np.broadcast_to(normalize(np.asarray(params["direction"], np.float64)), points.shape)
        return [(l, sun_irradiance(_dot(l, n), params.get("angle", 0.0))[..., None] * color)]
    if kind in ("point", "spot"):
        to_light = np.asarray(params["position"], np.float64) - points
        radius, soft = float(params.get("radius", 0.0)), bool(params.get("soft_falloff", 1.0) > 0.5)
        e, _ = point_irradiance(_dot(to_light, to_light), _dot(normalize(to_light), n), radius, soft)
        if kind == "spot":
            e = e * spot_factor(to_light, n, params["spot_direction"], params["spot_size"], params["spot_blend"],
                                radius, soft)
        return [(to_light, e[..., None] * color)]
    if kind == "area":
        pts = (np.asarray(params["position"], np.float64)[None] if closure else
               area_points(params["position"], params["axis_u"], params["axis_v"], shape, samples))
        return [(p - points, area_irradiance(p - points, params["area_normal"], 1.0 / len(pts))[..., None] * color)
                for p in pts]
    raise ValueError(f"unsupported light kind {kind!r}")


# -- the model, OSL -----------------------------------------------------------------------------
# Needs nbtf_normalize (osl.osl_source.COMMON_HELPERS) above it. %(name)s: constants from this module.
_OSL = """
/* osl.lights.inverse_square, the distance rule: 1 / dd beyond D2_MIN, else 0 (the light is dropped). */
float nbtf_inverse_square(float dd)
{
    return dd > %(d2_min)s ? 1.0 / dd : 0.0;
}

/* osl.lights.cone_horizon: a point or spot light of radius r as Cycles has it (kernel/light/point.h), a
   uniform cone of directions of half-angle s, sin^2 s = s2, about the direction to its centre
   (cos_t = dot(l, n)). Its projected solid angle over pi s2 cos_t: 1 while the cone is wholly above the
   horizon, more once the horizon clips it (the closed form for a clipped spherical cap); s2 >= 1 (P inside
   a sphere light): Cycles lights the whole hemisphere, 1 / cos_t. The BTF is still looked up at the
   centre direction only. */
float nbtf_cone_horizon(float cos_t, float s2)
{
    if (cos_t <= 0.0)
        return 0.0;
    float c = max(cos_t, 1.0e-3);
    if (s2 >= 1.0)
        return 1.0 / c;
    if (s2 <= 0.0 || cos_t * cos_t > s2)
        return 1.0;
    float sin_t = sqrt(max(1.0 - cos_t * cos_t, 0.0));
    float x = sqrt(1.0 / s2 - 1.0);
    float y = clamp(-x * cos_t / max(sin_t, 1.0e-12), -1.0, 1.0);
    float sty = sin_t * sqrt(max(1.0 - y * y, 0.0));
    float part = (cos_t * acos(y) - x * sty) * s2 + atan2(sty, x);
    return max(part, 0.0) / (M_PI * s2 * c);
}

/* osl.lights.sun_irradiance: Cycles' sun of angle a, a uniform cone of half-angle a / 2, clipped by the
   horizon; irradiance = colour x strength. */
color nbtf_sun_light(color irradiance, float angle, float cos_t)
{
    float s = sin(0.5 * clamp(angle, 0.0, M_PI));
    return irradiance * nbtf_cone_horizon(cos_t, s * s);
}

/* osl.lights.point_irradiance: a point or spot light of colour x power P and radius r; soft falloff on,
   Cycles' facing disc, P / (4 pi (d^2 + r^2)); off, a sphere, P / (4 pi max(d^2, r^2)); clipped by the
   horizon. s2: sin^2 of the half-angle of its cone of directions. */
color nbtf_point_light(color power, float d2, float cos_t, float radius, float soft_falloff, output float s2)
{
    float r = max(radius, 0.0);
    float dd = soft_falloff > 0.5 ? d2 + r * r : max(d2, r * r);
    float inv = nbtf_inverse_square(dd);
    s2 = r * r * inv;
    return power * (%(point_factor)s * inv * nbtf_cone_horizon(cos_t, s2));
}

/* osl.lights.spot_attenuation, Cycles' spot cone: smoothstep((cos_angle - cos_half) / ((1 - cos_half) *
   blend)), hard edge for blend 0. */
float nbtf_spot_attenuation(vector to_surface, vector spot_direction, float spot_size, float spot_blend)
{
    float cos_half = cos(0.5 * clamp(spot_size, 0.0, M_PI));
    float c = dot(nbtf_normalize(to_surface), nbtf_normalize(spot_direction));
    if (c <= cos_half)
        return 0.0;
    float width = (1.0 - cos_half) * max(spot_blend, 0.0);
    if (width <= 0.0)
        return 1.0;
    return smoothstep(0.0, 1.0, (c - cos_half) / width);
}

/* osl.lights.spot_cone: the cone of a spot of radius r > 0 (s2 as nbtf_point_light's) as Cycles applies
   it, per point of the light at that point's direction: its mean over the cone of directions about l,
   weighted by the cosine to n, by quadrature at the fixed points (da, db) of the unit disc
   (osl.lights.spot_disc) mapped to the cap (equal solid angles). r = 0: the cone at the centre direction. */
float nbtf_spot_cone(vector l, vector n, vector to_surface, float s2, vector spot_direction, float spot_size,
                     float spot_blend)
{
    if (s2 <= 0.0)
        return nbtf_spot_attenuation(to_surface, spot_direction, spot_size, spot_blend);
%(spot_disc)s
    float one_minus_cos = 1.0 - sqrt(max(1.0 - min(s2, 1.0), 0.0));
    vector bu = nbtf_normalize(cross(l, fabs(l[2]) < 0.9 ? vector(0.0, 0.0, 1.0) : vector(1.0, 0.0, 0.0)));
    vector bv = cross(l, bu);
    float wsum = 0.0;
    float asum = 0.0;
    for (int j = 0; j < %(spot_n)s; ++j) {
        float rho2 = da[j] * da[j] + db[j] * db[j];
        float ct = 1.0 - rho2 * one_minus_cos;
        float st = sqrt(max(1.0 - ct * ct, 0.0));
        float rho = sqrt(rho2);
        vector w = ct * l + (rho > 0.0 ? (st / rho) * (da[j] * bu + db[j] * bv) : vector(0.0));
        float wc = max(dot(w, n), 0.0);
        asum += wc * nbtf_spot_attenuation(-w, spot_direction, spot_size, spot_blend);
        wsum += wc;
    }
    return wsum > 0.0 ? asum / wsum : nbtf_spot_attenuation(to_surface, spot_direction, spot_size, spot_blend);
}

/* osl.lights.spot_factor: a spot's factor on nbtf_point_light, none inside a sphere light (Cycles). */
float nbtf_spot_factor(vector to_light, vector n, float s2, float radius, float soft_falloff,
                       vector spot_direction, float spot_size, float spot_blend)
{
    float r = max(radius, 0.0);
    if (!(soft_falloff > 0.5 || dot(to_light, to_light) > r * r))
        return 1.0;
    return nbtf_spot_cone(nbtf_normalize(to_light), n, -to_light, s2, spot_direction, spot_size, spot_blend);
}

/* osl.lights.area_irradiance: one sample point of an area light of colour x power P, share of its power,
   a small Lambertian emitter facing area_n: P share / pi * max(cos theta_e, 0) / d^2. */
color nbtf_area_light(color power, vector to_light, vector area_n, float share)
{
    float cos_e = max(-dot(nbtf_normalize(to_light), area_n), 0.0);
    return power * (%(area_factor)s * share * cos_e * nbtf_inverse_square(dot(to_light, to_light)));
}

/* Cycles' bump_shadowing_term (kernel/closure/bsdf.h) for a diffuse closure of normal nb on a surface whose
   smoothed normal is ns (OSL's N, Cycles' sd->N): 1 without a bump (nb == ns); 0 where l and nb lie on
   different sides of ns (light behind the surface leaks no more past the terminator); with the material's
   Bump Map Correction, the GGX shadowing G1(cos theta_i) of roughness alpha^2 = tan^2(theta_d) / 8,
   theta_d the bump's tilt, theta_i the light's angle to ns. */
float nbtf_bump_shadowing(vector ns, vector nb, vector l, int correction)
{
    if (ns == nb)
        return 1.0;
    float cos_si = dot(ns, l);
    float cos_sn = dot(ns, nb);
    if (cos_si * cos_sn * dot(nb, l) < 0.0)
        return 0.0;
    if (!correction)
        return 1.0;
    float cos_i = fabs(cos_si);
    float cos_d = fabs(cos_sn);
    if (cos_d >= 1.0 || cos_i >= 1.0)
        return 1.0;
    if (cos_i < 1.0e-6)
        return 0.0;
    float alpha2 = clamp(0.125 * (1.0 / (cos_d * cos_d) - 1.0), 0.0, 1.0);
    return 2.0 / (1.0 + sqrt(1.0 + alpha2 * max(1.0 / (cos_i * cos_i) - 1.0, 0.0)));
}
"""


def osl_helpers() -> str:
    """The OSL text of the light model (one function per numpy function above), for ``osl.generator`` to
    inline after ``osl.osl_source.COMMON_HELPERS``; oslc checks it (tests/blender/test_light_model.py)."""
    disc = spot_disc()
    arrays = "\n".join("    " + line for line in
                       (_array("da", disc[:, 0]) + "\n" + _array("db", disc[:, 1])).splitlines())
    return _OSL % {"d2_min": _f(D2_MIN), "point_factor": _f(POINT_IRRADIANCE_FACTOR),
                   "area_factor": _f(AREA_IRRADIANCE_FACTOR), "spot_n": len(disc), "spot_disc": arrays}
