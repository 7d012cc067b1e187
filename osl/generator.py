# SPDX-License-Identifier: GPL-3.0-or-later
"""Decoder weights -> a self-contained OSL shader for a Cycles Script node (pure Python, no bpy).

The shader implements ``trainer.decoder.evaluate`` followed by
``trainer.preprocess.inverse_log`` (de-whitening with the per-texel
statistics), for exactly the lights it is generated for.

Sockets (PascalCase; every parameter has a default and ``help`` metadata):

* ``Latents{g}`` (color) and ``Latents{g}Alpha`` (float): latent group ``g``
  holds latents ``4g .. 4g+3``; the colour carries ``4g, 4g+1, 4g+2`` and the
  alpha ``4g+3``. One RGBA float image per group feeds them (Image Texture
  Color -> ``Latents{g}``, Alpha -> ``Latents{g}Alpha``, Non-Color,
  ``alpha_mode = 'CHANNEL_PACKED'``). A group with fewer than 4 latents has
  no alpha socket (unused colour channels are ignored). See
  :func:`latent_sockets`.
* ``StatsMean``, ``StatsStd`` (color): the whitening statistics of the texel.
* ``Normal`` (normal, default ``N``), ``Tangent`` (vector, from a Tangent
  node in UV-map mode; if zero, ``dPdu`` is used) and ``Bitangent`` (the
  signed UV bitangent, a tangent-space Normal Map node fed (0.5, 1, 0.5);
  zero: right-handed) define the tangent frame ``(t, b = h (n x t), n)``, h the
  UV map's handedness, flipped seen from behind (as ``osl.closure_shader``): a
  mirrored UV island or a negative object scale mirrors the BTF, a back face
  shows it mirrored like its texels. ``Rotation`` (radians) turns it about ``n``:
  ``t' = cos(r) t - sin(r) b``, which matches a UV mapping rotated by ``r``.
* Per light ``i`` (:func:`light_sockets`): sun ``Light{i}Direction`` (world,
  towards the light); point and spot ``Light{i}Position``; spot also
  ``Light{i}SpotDirection`` (world, the way the spot shines), ``Light{i}SpotSize``
  (full cone angle, radians), ``Light{i}SpotBlend``; all ``Light{i}Color`` =
  light colour x strength (sun: irradiance in W/m^2; point, spot: power in W,
  irradiance ``P / (4 pi d^2)``, as Cycles does for radius 0); point and spot
  also ``Light{i}Radius`` and ``Light{i}SoftFalloff`` (Cycles' facing disc,
  ``P / (4 pi (d^2 + r^2))``, or sphere, ``P / (4 pi max(d^2, r^2))``, clipped
  by the horizon; the BTF at the centre direction; a spot's cone averaged over
  the light's cone of directions). ``BumpMapCorrection``: with ``Normal`` bumped
  away from ``N``, Cycles' diffuse ``bump_shadowing_term`` per light. Area
  ``Light{i}Position`` (centre), ``Light{i}AxisU`` / ``Light{i}AxisV`` (the
  local X / Y axes with the object scale, times size_x / size_y),
  ``Light{i}AreaNormal`` (world, the way it shines), ``Light{i}Color`` =
  colour x power (W). The area light is ``samples**2`` point emitters at
  ``Position + a_j AxisU + b_j AxisV`` (:func:`area_offsets`), each with
  ``1 / samples**2`` of the power and the falloff of a small Lambertian
  emitter, irradiance ``P / (pi N) * max(cos theta_e, 0) / d^2`` (measured in
  Cycles); the closure mode uses the centre only.
* World directions (:func:`world_directions_constant`,
  :func:`world_directions_image`) are given to the generator as suns.
* ``Shadows`` (checkbox) and ``ShadowOffset``: a ``trace()`` shadow test from
  ``P + ShadowOffset * Ng`` (CPU only; in key_closure mode for the emitted part
  of the key light beyond the albedo cap only).
* ``AmbientStrength`` and ``Albedo`` (key_lights only): the ambient term
  ``AmbientStrength * a * diffuse(n)`` with ``a = clamp(Albedo, 0, 1)``, the
  texel's arithmetic directional albedo (``trainer.albedo``: the integral of
  f_cos over the light hemisphere, averaged over views, stored at export; the
  material binds the NBTF albedo map).
* Output ``BSDF`` (closure).

The view direction is ``wo = normalize(I)``: Cycles sets ``I`` to the
direction towards the viewer (``sd->wi``), not along the ray as the OSL
specification has it (measured: tests/test_cycles_parity.py).

Modes:

* ``key_lights``: ``BSDF = emission(sum_i f_cos(wi_i, wo) * E_i * V_i)
  + AmbientStrength * Albedo * diffuse(n)``, with ``f_cos = value`` where the asset's
  values include the light cosine and ``value * cos(theta_i)`` otherwise.
  The modeled lights must be light-linked away from the object (the material
  builder does this), so the ambient closure only sees the world, indirect
  light and unmodeled lights.
* ``key_closure``: exactly one light, the key light. With
  ``b = pi * f(wi_key, wo)``, ``f = f_cos / max(cos(theta_i), 1e-4)``:
  ``BSDF = min(b, 1) * diffuse(n) + emission((b - min(b, 1)) cos(theta_i) / pi * E_key * V)``.
  Exact for the key light: Cycles multiplies the diffuse part by cos theta_i
  and E and supplies its shadows; the part of a specular peak beyond albedo 1
  (9-28 at ordinary specular angles, 1.7e3 at grazing ones) is emitted here,
  shadowed by ``trace()`` where ``Shadows`` is on, so no diffuse closure of
  albedo above 1 multiplies the world and bounce light. Other lights, the
  world and bounces light the capped diffuse closure: a plausible response,
  and no separate ambient term (an ambient emission counted the world twice).

Numerics: directions are normalized with a guard (a zero vector stays zero,
as ``trainer.decoder.normalize``); the decoder output is de-whitened, NaN
mapped to ``LOG_MIN`` and clamped to ``[LOG_MIN, LOG_MAX]`` before ``exp``
exactly as ``inverse_log``; zero below the horizon (light or view); the final
colours are made finite and non-negative before they leave the shader.
Names that reach the source are sanitized (:func:`sanitize_identifier`,
:func:`sanitize_text`).
"""

from __future__ import annotations

import dataclasses
import math
import re
import textwrap

import numpy as np

try:  # inside the extension package (Blender) or the test alias package
    from ..trainer.decoder import ACTIVATIONS, LEAKY_SLOPE, DecoderWeights
    from ..trainer.preprocess import LOG_EPS, LOG_MAX, LOG_MIN
except ImportError:  # `osl` imported as a top-level package (repository root on sys.path)
    from trainer.decoder import ACTIVATIONS, LEAKY_SLOPE, DecoderWeights
    from trainer.preprocess import LOG_EPS, LOG_MAX, LOG_MIN

LIGHT_KINDS = ("sun", "point", "spot", "area")
AREA_SHAPES = ("square", "rectangle", "disk", "ellipse")
MAX_AREA_SAMPLES = 4  # per side: at most 4 x 4 sample points per area light
SPOT_RADIUS_SAMPLES = 8  # per side: the cone of a spot with a radius is averaged over 8 x 8 directions
MODES = ("key_lights", "key_closure")
# A point or spot light of power P (W) gives irradiance P * POINT_IRRADIANCE_FACTOR / d^2
# at normal incidence in Cycles (radius 0; measured, 1 / (4 pi)).
POINT_IRRADIANCE_FACTOR = 1.0 / (4.0 * math.pi)
# An area light of power P (W) is a one-sided Lambertian emitter: a small one gives irradiance
# P * AREA_IRRADIANCE_FACTOR * cos(emission angle) * cos(incidence) / d^2 in Cycles (measured, 1 / pi:
# radiance P / (pi A)).
AREA_IRRADIANCE_FACTOR = 1.0 / math.pi
CLOSURE_COS_FLOOR = 1e-4
CLOSURE_ALBEDO_CAP = 1.0   # key_closure: the diffuse closure's albedo; the rest of the key light goes to emission
MAX_RADIANCE = 1e8


@dataclasses.dataclass(frozen=True)
class LightSpec:
    """One light the shader models. ``kind``: sun | point | spot | area; ``name`` is informational.

    Area lights: ``shape`` (square | rectangle | disk | ellipse) and ``samples`` (per side): the light is
    modeled as ``samples**2`` stratified points (:func:`area_offsets`), each a point emitter with the
    area light's cosine falloff and ``1 / samples**2`` of its power.
    """

    kind: str
    name: str = ""
    shape: str = "square"
    samples: int = 2

    def __post_init__(self) -> None:
        if self.kind not in LIGHT_KINDS:
            raise ValueError(f"light {self.name!r}: unsupported kind {self.kind!r}; "
                             f"supported: {', '.join(LIGHT_KINDS)}")
        if self.kind == "area":
            if self.shape not in AREA_SHAPES:
                raise ValueError(f"area light {self.name!r}: unsupported shape {self.shape!r}; "
                                 f"supported: {', '.join(AREA_SHAPES)}")
            if not (isinstance(self.samples, int) and 1 <= self.samples <= MAX_AREA_SAMPLES):
                raise ValueError(f"area light {self.name!r}: samples per side must be 1..{MAX_AREA_SAMPLES}")

    @property
    def n_points(self) -> int:
        """Sample points (virtual point emitters) of this light in key-light mode."""
        return self.samples ** 2 if self.kind == "area" else 1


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


def world_directions_constant(count: int) -> tuple[np.ndarray, np.ndarray]:
    """Fixed world directions over the whole sphere for a constant world: (directions (n, 3), solid angles (n,)).

    A Fibonacci (golden-angle) sphere of ``n = count`` rounded up to even points, ``z_j = 1 - (2 j + 1) / n``,
    each standing for solid angle ``4 pi / n``. The midpoint rule in z integrates ``max(z, 0)`` exactly, so
    as suns of irradiance ``L w_j`` they light a Lambertian facing +Z or -Z exactly (``sum_{z>0} w_j z_j =
    pi``), and any other normal within 8.2 % (n = 16; RMS 2.8 %), 3.4 % (n = 32) or 1.6 % (n = 64), worst
    case over 20,000 random normals: a sphere's side and underside see
    the world too (a set over the upper hemisphere gave 0.54-0.62 of Cycles at a side-viewed equator).
    """
    k = int(count)
    if k < 1:
        raise ValueError("world direction count must be >= 1")
    n = k + (k % 2)   # even: no point on the equator, the two halves mirror
    j = np.arange(n)
    z = 1.0 - (2.0 * j + 1.0) / n
    r = np.sqrt(np.maximum(1.0 - z * z, 0.0))
    phi = j * math.pi * (3.0 - math.sqrt(5.0))
    dirs = np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)
    return dirs, np.full(n, 4.0 * math.pi / n)


LUMINANCE = (0.2126, 0.7152, 0.0722)  # Rec. 709 / linear sRGB


def equirect_directions(height: int, width: int) -> np.ndarray:
    """(H, W, 3) world directions of the pixel centres of an equirectangular image, row 0 = bottom.

    Cycles' mapping (``direction_to_equirectangular``): ``u = (pi - atan2(y, x)) / (2 pi)``,
    ``v = 1 - acos(z) / pi``; so pixel (row r, column c) looks along theta = pi (1 - v),
    phi = pi - 2 pi u with u = (c + 1/2) / W, v = (r + 1/2) / H.
    """
    u = (np.arange(width) + 0.5) / width
    v = (np.arange(height) + 0.5) / height
    phi = math.pi - 2 * math.pi * u
    theta = math.pi * (1.0 - v)
    st, ct = np.sin(theta)[:, None], np.cos(theta)[:, None]
    return np.stack(np.broadcast_arrays(st * np.cos(phi)[None], st * np.sin(phi)[None], ct), axis=-1)


def world_directions_image(rgb: np.ndarray, count: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """K importance-sampled directions of an equirectangular environment: (dirs (m, 3), weights (m,), radiance (m, 3)).

    ``rgb``: (H, W, 3) linear radiance, row 0 = bottom (Blender pixel order). Pixels are chosen with
    probability ``P_i`` proportional to luminance x pixel solid angle (``lum_i sin(theta_i)``) by
    stratified inversion of the discrete CDF at ``(j + 1/2) / K``; a pixel chosen ``c_i`` times is one
    direction (its centre) with solid-angle weight ``c_i dOmega_i / (K P_i)`` (an unbiased estimate
    of the integral over the sphere; ``m <= K``). A black image gives no directions.
    """
    rgb = np.asarray(rgb, np.float64)
    if rgb.ndim != 3 or rgb.shape[2] < 3:
        raise ValueError(f"expected an (H, W, 3) image, got shape {rgb.shape}")
    k = int(count)
    if k < 1:
        raise ValueError("world direction count must be >= 1")
    rgb = np.nan_to_num(np.maximum(rgb[..., :3], 0.0), nan=0.0, posinf=0.0)
    h, w = rgb.shape[:2]
    theta = math.pi * (1.0 - (np.arange(h) + 0.5) / h)
    d_omega = (2 * math.pi / w) * (math.pi / h) * np.sin(theta)  # per row
    lum = rgb @ np.asarray(LUMINANCE)
    power = (lum * d_omega[:, None]).ravel()
    total = power.sum()
    if not total > 0:
        return np.zeros((0, 3)), np.zeros(0), np.zeros((0, 3))
    cdf = np.cumsum(power) / total
    picks = np.searchsorted(cdf, (np.arange(k) + 0.5) / k, side="right")
    picks = np.minimum(picks, power.size - 1)
    idx, counts = np.unique(picks, return_counts=True)
    prob = power[idx] / total
    rows = idx // w
    weights = counts * d_omega[rows] / (k * prob)
    dirs = equirect_directions(h, w).reshape(-1, 3)[idx]
    return dirs, weights, rgb.reshape(-1, 3)[idx]


@dataclasses.dataclass
class GeneratorOptions:
    mode: str = "key_lights"
    cosine_included: bool = True
    shader_name: str = "nbtf_decoder"
    asset_name: str = ""
    shadow_offset: float = 1e-3
    ambient_strength: float = 0.0
    # cosines below which the response fades to 0 at the horizon (trainer.decoder.horizon_fade):
    # the asset's most grazing sampled light and view; (0, 0): no fade
    fade_cos: tuple[float, float] = (0.0, 0.0)

    def validate(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"unknown mode {self.mode!r}; known: {', '.join(MODES)}")
        if not (math.isfinite(self.shadow_offset) and self.shadow_offset >= 0):
            raise ValueError("shadow_offset must be finite and >= 0")
        if not math.isfinite(self.ambient_strength):
            raise ValueError("ambient_strength must be finite")
        if len(self.fade_cos) != 2 or not all(math.isfinite(c) and 0.0 <= c <= 1.0 for c in self.fade_cos):
            raise ValueError("fade_cos must be two cosines in [0, 1]")


def sanitize_identifier(name: str, prefix: str = "nbtf") -> str:
    """An OSL-safe identifier from any string: [A-Za-z0-9_], not starting with a digit, not empty."""
    s = re.sub(r"[^A-Za-z0-9_]", "_", str(name))
    s = re.sub(r"_+", "_", s).strip("_")
    if not s:
        s = prefix
    if s[0].isdigit():
        s = f"{prefix}_{s}"
    return s[:63]


def sanitize_text(text: str, limit: int = 80) -> str:
    """Text safe inside an OSL string literal or comment: only [A-Za-z0-9 _.,:()+=^/-], others become '_'."""
    s = re.sub(r"[^A-Za-z0-9 _.,:()+=^/-]", "_", str(text))
    return s[:limit]


def latent_sockets(latent_dim: int) -> list[tuple[str, str, list[int]]]:
    """[(socket name, 'color' | 'float', latent indices)] in group order."""
    out = []
    for g in range((latent_dim + 3) // 4):
        idx = list(range(4 * g, min(4 * g + 4, latent_dim)))
        out.append((f"Latents{g}", "color", idx[:3]))
        if len(idx) == 4:
            out.append((f"Latents{g}Alpha", "float", idx[3:]))
    return out


def latent_params(latent_dim: int) -> list[str]:
    """The shader parameter declarations of the latent sockets (both shaders read the same images)."""
    params = []
    for sock, typ, idx in latent_sockets(latent_dim):
        which = ", ".join(str(i) for i in idx)
        if typ == "color":
            params.append(_param(f"color {sock} = color(0.0)",
                                 f"Latents {which} (Image Texture Color; Non-Color float image)"))
        else:
            params.append(_param(f"float {sock} = 0.0", f"Latent {which} (Image Texture Alpha; Channel Packed)"))
    return params


def latent_reads(latent_dim: int, array: str) -> list[str]:
    """OSL lines copying the latent sockets into ``array[0 .. latent_dim - 1]``."""
    lines = []
    for sock, typ, idx in latent_sockets(latent_dim):
        if typ == "color":
            lines += [f"    {array}[{j}] = {sock}[{c}];" for c, j in enumerate(idx)]
        else:
            lines.append(f"    {array}[{idx[0]}] = {sock};")
    return lines


def light_sockets(index: int, kind: str) -> dict[str, str]:
    """Role -> socket name of light ``index``.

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


def _f(x: float) -> str:
    v = float(np.float32(x))
    if not math.isfinite(v):
        raise ValueError("non-finite constant")
    s = f"{v:.9g}"
    if not any(c in s for c in ".e"):
        s += ".0"
    return s


def _array(name: str, values: np.ndarray, per_line: int = 8) -> str:
    flat = np.asarray(values, dtype=np.float32).ravel()
    lines = []
    for i in range(0, flat.size, per_line):
        lines.append("        " + ", ".join(_f(v) for v in flat[i:i + per_line]))
    return f"    float {name}[{flat.size}] = {{\n" + ",\n".join(lines) + "\n    };"


def _activation_body(name: str) -> str:
    if name == "relu":
        return "return max(x, 0.0);"
    if name == "leaky_relu":
        return f"return x > 0.0 ? x : {_f(LEAKY_SLOPE)} * x;"
    if name == "tanh":
        return "return tanh(x);"
    raise ValueError(f"unknown activation {name!r}; known: {', '.join(ACTIVATIONS)}")


# Helpers every generated shader holds (the closure shader too): the activation, a guarded normalize, a
# finite clamp. %(act)s is the activation body.
COMMON_HELPERS = """\
float nbtf_activation(float x)
{
    %(act)s
}

/* d / max(|d|, 1e-12): a zero (or tiny) vector stays (close to) zero, never NaN. */
vector nbtf_normalize(vector d)
{
    float len = length(d);
    if (!(len > 1e-12))
        return vector(0.0);
    return d / len;
}

float nbtf_finite(float x, float hi)
{
    if (isnan(x))
        return 0.0;
    return clamp(x, 0.0, hi);
}

/* trainer.decoder.smooth_fade: 1 at and above the cosine lim, smoothstep to 0 at the horizon. */
float nbtf_fade(float c, float lim)
{
    float t = clamp(c / lim, 0.0, 1.0);
    return t * t * (3.0 - 2.0 * t);
}

/* Stereographic projection of a tangent-space direction, z clamped to >= 0 first. */
void nbtf_stereographic(vector d, output float s0, output float s1)
{
    vector u = nbtf_normalize(d);
    float z = max(u[2], 0.0);
    s0 = u[0] / (1.0 + z);
    s1 = u[1] / (1.0 + z);
}

/* The frame's x axis: the UV tangent made orthogonal to n, else dPdu, else any perpendicular. */
vector nbtf_tangent(vector n, vector tangent, vector dpdu)
{
    vector t = nbtf_normalize(tangent - n * dot(n, tangent));
    if (length(t) == 0.0)
        t = nbtf_normalize(dpdu - n * dot(n, dpdu));
    if (length(t) == 0.0) {
        vector a = fabs(n[0]) < 0.9 ? vector(1.0, 0.0, 0.0) : vector(0.0, 1.0, 0.0);
        t = nbtf_normalize(a - n * dot(n, a));
    }
    return t;
}
"""

_HELPERS = COMMON_HELPERS + """

/* inverse_log of one de-whitened channel: NaN -> LOG_MIN, clamp, exp, minus LOG_EPS, >= 0. */
float nbtf_inverse_log(float z)
{
    float v = isnan(z) ? %(log_min)s : z;
    v = clamp(v, %(log_min)s, %(log_max)s);
    return max(exp(v) - %(log_eps)s, 0.0);
}

color nbtf_finite_color(color c, float hi)
{
    return color(nbtf_finite(c[0], hi), nbtf_finite(c[1], hi), nbtf_finite(c[2], hi));
}

/* Cycles' spot cone: smoothstep((cos_angle - cos_half) / ((1 - cos_half) * blend)), hard edge for blend 0. */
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

/* The cone of a spot of radius r > 0 (sin^2 of the half-angle of its cone of directions from P: s2) as
   Cycles applies it, per point of the light at that point's direction: its mean over the cone of directions
   about l, weighted by the cosine to n, by quadrature at the fixed points (da, db) of the unit disc mapped to
   the cap (equal solid angles). r = 0: the cone at the centre direction. */
float nbtf_spot_cone(vector l, vector n, vector to_surface, float s2, vector spot_direction, float spot_size,
                     float spot_blend, float da[%(spot_n)s], float db[%(spot_n)s])
{
    if (s2 <= 0.0)
        return nbtf_spot_attenuation(to_surface, spot_direction, spot_size, spot_blend);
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

/* A point or spot light of radius r as Cycles has it (kernel/light/point.h): a uniform cone of directions of
   half-angle s, sin^2 s = s2, about the direction to its centre (cos_t = dot(l, n)). Its projected solid
   angle over pi s2 cos_t: 1 while the cone is wholly above the horizon, more once the horizon clips it
   (the closed form for a clipped spherical cap); s2 >= 1 (P inside a sphere light): Cycles lights the
   whole hemisphere, 1 / cos_t. The BTF is still looked up at the centre direction only. */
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


def mlp_loops(weights, n_in: int, last_value: str, indent: str) -> tuple[list[str], str]:
    """OSL loops of an MLP over the constant arrays W{i}, b{i} (torch Linear layout, row-major), ping-ponging
    between the arrays ``x`` (input) and ``y``: (lines, name of the array holding the output).

    ``last_value`` wraps the last layer's ``acc`` (e.g. ``"acc"``); the others get ``nbtf_activation``. Loops
    over constant arrays compile fast and run as fast as unrolled code (docs/rendering.md).
    """
    widths = [n_in] + [w.shape[0] for w in weights]
    lines, src, dst = [], "x", "y"
    for i in range(len(weights)):
        nin, nout = widths[i], widths[i + 1]
        value = "nbtf_activation(acc)" if i < len(weights) - 1 else last_value
        block = f"""for (int o = 0; o < {nout}; ++o) {{ /* layer {i}: {nin} -> {nout} */
    float acc = b{i}[o];
    int row = o * {nin};
    for (int i = 0; i < {nin}; ++i)
        acc += W{i}[row + i] * {src}[i];
    {dst}[o] = {value};
}}"""
        lines.append(textwrap.indent(block, indent))
        src, dst = dst, src
    return lines, src


def _param(decl: str, help_text: str, extra: str = "") -> str:
    meta = f'string help = "{sanitize_text(help_text, 200)}"'
    if extra:
        meta += ", " + extra
    return f"    {decl} [[ {meta} ]]"


def generate_osl(decoder: DecoderWeights, lights: list[LightSpec], options: GeneratorOptions | None = None) -> str:
    """OSL source for ``decoder`` lit by exactly ``lights`` (see the module docstring)."""
    options = options or GeneratorOptions()
    options.validate()
    decoder.validate()
    lights = list(lights)
    for light in lights:
        if not isinstance(light, LightSpec):
            raise TypeError(f"lights must be LightSpec, got {type(light).__name__}")
    if options.mode == "key_closure" and len(lights) != 1:
        raise ValueError(f"key_closure mode needs exactly one key light, got {len(lights)}")
    if options.mode == "key_lights" and not lights:
        raise ValueError("key_lights mode needs at least one light")

    k = decoder.latent_dim
    n_entries = sum(1 if options.mode == "key_closure" else light.n_points for light in lights)
    max_width = max([k + 4] + [w.shape[0] for w in decoder.weights])
    shader = sanitize_identifier(options.shader_name)
    closure = options.mode == "key_closure"

    params = latent_params(k)
    params.append(_param("color StatsMean = color(0.0)", "Per-texel mean of the log ABRDF (whitening)"))
    params.append(_param("color StatsStd = color(1.0)", "Per-texel standard deviation of the log ABRDF (whitening)"))
    params.append(_param("normal Normal = N", "Shading normal"))
    params.append(_param("vector Tangent = vector(0.0)",
                         "Tangent along the UV map's U (Tangent node, UV Map); zero: dPdu"))
    params.append(_param("vector Bitangent = vector(0.0)",
                         "Signed UV bitangent (Normal Map node, tangent space, colour 0.5 1 0.5); zero: right-handed"))
    params.append(_param("float Rotation = 0.0", "Material rotation about the normal (radians)",
                         'string unit = "radians"'))
    params.append(_param("int BumpMapCorrection = 1", "The material's Bump Map Correction (Cycles' terminator "
                         "softening when Normal is bumped)", 'string widget = "checkBox"'))
    params.append(_param("int Shadows = 0", "Shadow test with trace() for the modeled lights (CPU only)"
                         + ("; key closure: for the part of the key light beyond the albedo cap" if closure else ""),
                         'string widget = "checkBox"'))
    params.append(_param(f"float ShadowOffset = {_f(options.shadow_offset)}",
                         "Shadow ray origin offset along the geometric normal (scene units)"))
    if not closure:   # key_closure: Cycles lights the key closure with the world and bounces itself
        params.append(_param(f"float AmbientStrength = {_f(options.ambient_strength)}",
                             "Weight of the ambient term: Albedo x diffuse, lit by the world and indirect light"))
        params.append(_param("color Albedo = color(0.0)",
                             "The texel's arithmetic directional albedo (trainer.albedo; the NBTF albedo map)"))
    for i, light in enumerate(lights):
        socks = light_sockets(i, light.kind)
        who = sanitize_text(f"{light.kind} light {light.name}".strip(), 60)
        if "direction" in socks:
            params.append(_param(f"vector {socks['direction']} = vector(0.0, 0.0, 1.0)",
                                 f"{who}: world direction towards the light"))
        if "position" in socks:
            params.append(_param(f"point {socks['position']} = point(0.0, 0.0, 1.0)", f"{who}: world position"))
        if "angle" in socks:
            params.append(_param(f"float {socks['angle']} = 0.0", f"{who}: angular diameter (radians)"))
        if "spot_direction" in socks:
            params.append(_param(f"vector {socks['spot_direction']} = vector(0.0, 0.0, -1.0)",
                                 f"{who}: world direction the spot shines in"))
            params.append(_param(f"float {socks['spot_size']} = {_f(math.radians(45))}",
                                 f"{who}: full cone angle (radians)", 'string unit = "radians"'))
            params.append(_param(f"float {socks['spot_blend']} = 0.15", f"{who}: cone edge softness"))
        if "radius" in socks:
            params.append(_param(f"float {socks['radius']} = 0.0", f"{who}: radius (shadow_soft_size, scene units)"))
            params.append(_param(f"float {socks['soft_falloff']} = 1.0",
                                 f"{who}: soft falloff (1: Cycles' facing disc, 0: a sphere)"))
        if "axis_u" in socks:
            params.append(_param(f"vector {socks['axis_u']} = vector(1.0, 0.0, 0.0)",
                                 f"{who}: local X axis (world, with scale) x size_x"))
            params.append(_param(f"vector {socks['axis_v']} = vector(0.0, 1.0, 0.0)",
                                 f"{who}: local Y axis (world, with scale) x size_y"))
            params.append(_param(f"vector {socks['area_normal']} = vector(0.0, 0.0, -1.0)",
                                 f"{who}: world direction the area light shines in"))
        unit = "irradiance (W/m^2)" if light.kind == "sun" else "power (W)"
        params.append(_param(f"color {socks['color']} = color(1.0)", f"{who}: colour x {unit}"))
    params.append("    output closure color BSDF = 0")

    out = []
    out.append("// SPDX-License-Identifier: GPL-3.0-or-later")
    out.append("/* Neural BTF decoder shader, generated by osl/generator.py: do not edit.")
    out.append(f" * Asset: {sanitize_text(options.asset_name) or '(unnamed)'}")
    out.append(f" * Decoder: {k + 4} -> {' -> '.join(str(w) for w in decoder.hidden_widths)} -> 3, "
               f"activation {decoder.activation}, {decoder.n_parameters} parameters")
    light_text = ", ".join(l.kind + (f" {l.shape} {l.n_points} points" if l.kind == "area" else "")
                           for l in lights)
    out.append(f" * Mode: {options.mode}; lights: {light_text}; "
               f"cosine included: {'yes' if options.cosine_included else 'no'} */")
    out.append("")
    out.append(_HELPERS % {"act": _activation_body(decoder.activation), "log_min": _f(LOG_MIN),
                           "log_max": _f(LOG_MAX), "log_eps": _f(LOG_EPS), "spot_n": SPOT_RADIUS_SAMPLES ** 2})
    out.append(f"shader {shader}(")
    out.append(",\n".join(params))
    out.append(")")
    out.append("{")
    body = []
    for i, (w, b) in enumerate(zip(decoder.weights, decoder.biases)):
        body.append(_array(f"W{i}", np.asarray(w)))
        body.append(_array(f"b{i}", np.asarray(b)))
    body.append(f"""
    /* Tangent frame: n, t (from the UV tangent, else dPdu, else any perpendicular), b = h (n x t) with the
       UV map's handedness h (a mirrored island or a negative scale mirrors the BTF), flipped seen from behind
       like the closure shader's, so the frame stays on the texture's +u and +v. */
    vector n = nbtf_normalize(Normal);
    if (length(n) == 0.0)
        n = nbtf_normalize(N);
    if (length(n) == 0.0)
        n = vector(0.0, 0.0, 1.0);
    vector t = nbtf_tangent(n, Tangent, dPdu);
    float handed = dot(cross(n, t), Bitangent) < 0.0 ? -1.0 : 1.0;
    if (backfacing())
        handed = -handed;
    vector bt = handed * cross(n, t);
    float cr = cos(Rotation);
    float sr = sin(Rotation);
    vector tr = cr * t - sr * bt;
    bt = handed * cross(n, tr);
    t = tr;

    /* Cycles sets I to the direction towards the viewer (sd->wi), not along the ray as the OSL spec says. */
    vector wo_world = nbtf_normalize(I);
    vector wo = vector(dot(wo_world, t), dot(wo_world, bt), dot(wo_world, n));

    float x[{max_width}];
    float y[{max_width}];
    float lat[{k}];""")
    body.extend(latent_reads(k, "lat"))
    body.append(f"""    float so0, so1;
    nbtf_stereographic(wo, so0, so1);

    /* Lights: tangent-space direction towards each light (sample point) and its irradiance at normal
       incidence; an area light fills one entry per sample point. */
    vector light_wi[{n_entries}];
    color light_e[{n_entries}];""")
    base = 0
    for i, light in enumerate(lights):
        s = light_sockets(i, light.kind)
        body.append(f"    {{ /* light {i}: {light.kind} {sanitize_text(light.name, 40)} */")
        if light.kind == "area":
            off = area_offsets(light.shape, light.samples) if not closure else np.zeros((1, 2))
            npts = off.shape[0]
            body.append("    " + _array("area_a", off[:, 0]).replace("\n", "\n    "))
            body.append("    " + _array("area_b", off[:, 1]).replace("\n", "\n    "))
            body.append(f"        vector area_n = nbtf_normalize({s['area_normal']});")
            body.append(f"        for (int si = 0; si < {npts}; ++si) {{")
            body.append(f"            point sp = {s['position']} + area_a[si] * {s['axis_u']} "
                        f"+ area_b[si] * {s['axis_v']};")
            body.append("            vector to_light = sp - P;")
            body.append("            float d2 = dot(to_light, to_light);")
            body.append("            vector l = nbtf_normalize(to_light);")
            body.append("            float cos_e = max(-dot(l, area_n), 0.0);")
            body.append(f"            color e = d2 > 1e-20 ? {s['color']} * ({_f(AREA_IRRADIANCE_FACTOR / npts)} "
                        "* cos_e / d2) : color(0.0);")
            body.append("            e *= nbtf_bump_shadowing(nbtf_normalize(N), n, l, BumpMapCorrection);")
            body.append("            float maxdist = sqrt(d2);")
            if not closure:
                body.append("            if (Shadows && (e[0] != 0.0 || e[1] != 0.0 || e[2] != 0.0) "
                            "&& dot(l, Ng) > 0.0) {")
                body.append("                point origin = P + ShadowOffset * nbtf_normalize(Ng);")
                body.append("                if (trace(origin, l, \"maxdist\", max(maxdist - ShadowOffset, 0.0)))")
                body.append("                    e = color(0.0);")
                body.append("            }")
            body.append(f"            light_wi[{base} + si] = vector(dot(l, t), dot(l, bt), dot(l, n));")
            body.append(f"            light_e[{base} + si] = e;")
            body.append("        }")
            body.append("    }")
            base += npts
            continue
        if light.kind == "sun":
            body.append(f"        vector l = nbtf_normalize({s['direction']});")
            body.append(f"        color e = {s['color']};")
            # Cycles' sun of angle a: a uniform cone of half-angle a / 2 of irradiance E, clipped by the horizon
            body.append(f"        float sun_s = sin(0.5 * clamp({s['angle']}, 0.0, M_PI));")
            body.append("        e *= nbtf_cone_horizon(dot(l, n), sun_s * sun_s)"
                        " * nbtf_bump_shadowing(nbtf_normalize(N), n, l, BumpMapCorrection);")
            body.append("        float maxdist = 1.0e30;")
        else:
            body.append(f"        vector to_light = {s['position']} - P;")
            body.append("        float d2 = dot(to_light, to_light);")
            body.append("        vector l = nbtf_normalize(to_light);")
            # radius r (Cycles' point.h / spot.h): soft falloff, a disc facing P: P / (4 pi (d^2 + r^2)); off, a
            # sphere: P / (4 pi max(d^2, r^2)); both a uniform cone of directions, clipped by the horizon
            body.append(f"        float lr = max({s['radius']}, 0.0);")
            body.append("        float r2 = lr * lr;")
            body.append(f"        int soft = {s['soft_falloff']} > 0.5;")
            body.append("        float dd = soft ? d2 + r2 : max(d2, r2);")
            body.append(f"        color e = dd > 1e-20 ? {s['color']} * ({_f(POINT_IRRADIANCE_FACTOR)} / dd)"
                        " : color(0.0);")
            body.append("        e *= nbtf_cone_horizon(dot(l, n), dd > 1e-20 ? r2 / dd : 0.0)"
                        " * nbtf_bump_shadowing(nbtf_normalize(N), n, l, BumpMapCorrection);")
            body.append("        float maxdist = sqrt(d2);")
            if light.kind == "spot":   # Cycles: no cone inside a sphere light
                # Cycles attenuates each point of the light by the cone at its own direction: with a radius, the
                # cosine-weighted mean of the cone over the light's cone of directions (SPOT_RADIUS_SAMPLES^2 points)
                sd = np.asarray(area_offsets("disk", SPOT_RADIUS_SAMPLES)) * 2.0   # on the unit disc
                body.append("    " + _array("spot_a", sd[:, 0]).replace("\n", "\n    "))
                body.append("    " + _array("spot_b", sd[:, 1]).replace("\n", "\n    "))
                body.append(f"        e *= (soft || d2 > r2) ? nbtf_spot_cone(l, n, -to_light, r2 / max(dd, 1e-20), "
                            f"{s['spot_direction']}, {s['spot_size']}, {s['spot_blend']}, spot_a, spot_b) : 1.0;")
        # key_closure: only the part of the key light beyond the albedo cap is shadowed here (Cycles does the rest)
        # no shadow ray for a light below Ng (above a smooth N): Cycles lights that band of a smooth closed mesh
        # too (tests/test_key_light_radius_bump.py, the terminator test); a ray into the mesh would darken it
        body.append("        if (Shadows && (e[0] != 0.0 || e[1] != 0.0 || e[2] != 0.0) && dot(l, Ng) > 0.0) {")
        body.append("            point origin = P + ShadowOffset * nbtf_normalize(Ng);")
        body.append("            if (trace(origin, l, \"maxdist\", max(maxdist - ShadowOffset, 0.0)))")
        body.append("                e = color(0.0);")
        body.append("        }")
        body.append(f"        light_wi[{base}] = vector(dot(l, t), dot(l, bt), dot(l, n));")
        body.append(f"        light_e[{base}] = e;")
        body.append("    }")
        base += 1
    body.append(f"""
    color radiance = color(0.0);
    color key_albedo = color(0.0);
    for (int li = 0; li < {n_entries}; ++li) {{
        vector wi = light_wi[li];
        if (!(wi[2] > 0.0 && wo[2] > 0.0))
            continue;
        for (int j = 0; j < {k}; ++j)
            x[j] = lat[j];
        nbtf_stereographic(wi, x[{k}], x[{k + 1}]);
        x[{k + 2}] = so0;
        x[{k + 3}] = so1;""")
    # y = act(W x + b): a helper function taking the arrays measured the same cost, within noise
    loops, src = mlp_loops(decoder.weights, k + 4, "acc", "        ")
    body.extend(loops)
    body.append(f"""        color value = color(nbtf_inverse_log({src}[0] * StatsStd[0] + StatsMean[0]),
                            nbtf_inverse_log({src}[1] * StatsStd[1] + StatsMean[1]),
                            nbtf_inverse_log({src}[2] * StatsStd[2] + StatsMean[2]));""")
    if options.cosine_included:
        body.append("        color f_cos = value;")
    else:
        body.append("        color f_cos = value * wi[2];")
    fade_i, fade_o = (float(c) for c in options.fade_cos)
    if fade_i > 0.0 or fade_o > 0.0:   # beyond the sampled range: smoothly to 0 at the horizon
        body.append(f"        f_cos *= nbtf_fade(wi[2], {_f(max(fade_i, 1e-12))}) * "
                    f"nbtf_fade(wo[2], {_f(max(fade_o, 1e-12))});")
    if closure:   # Cycles' diffuse takes the albedo up to the cap; the rest of the key light is emitted here
        body.append(f"        key_albedo = M_PI * f_cos / max(wi[2], {_f(CLOSURE_COS_FLOOR)});")
        body.append(f"        color capped = min(key_albedo, color({_f(CLOSURE_ALBEDO_CAP)}));")
        body.append("        radiance += (key_albedo - capped) * (wi[2] / M_PI) * light_e[li];")
        body.append("        key_albedo = capped;")
    else:
        body.append("        radiance += f_cos * light_e[li];")
    body.append("    }")
    if closure:
        body.append(f"    BSDF = nbtf_finite_color(key_albedo, {_f(MAX_RADIANCE)}) * diffuse(n)"
                    f" + nbtf_finite_color(radiance, {_f(MAX_RADIANCE)}) * emission();")
    else:
        body.append(f"""
    color ambient_albedo = color(0.0);
    for (int c = 0; c < 3; ++c)
        ambient_albedo[c] = clamp(nbtf_finite(Albedo[c], 1.0), 0.0, 1.0);
    float ambient = nbtf_finite(AmbientStrength, {_f(MAX_RADIANCE)});""")
        body.append(f"    BSDF = nbtf_finite_color(radiance, {_f(MAX_RADIANCE)}) * emission()"
                    f" + (ambient * ambient_albedo) * diffuse(n);")
    out.extend(body)
    out.append("}")
    return "\n".join(out) + "\n"
