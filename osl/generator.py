# SPDX-License-Identifier: GPL-3.0-or-later
"""Decoder weights -> a self-contained OSL shader for a Cycles Script node (pure Python, no bpy).

The shader implements ``trainer.core.decoder.evaluate`` followed by
``trainer.core.preprocess.inverse_log`` (de-whitening with the per-texel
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
* ``Normal`` (normal, default ``N``) and the UV map's tangent and tangent sign,
  which the shader reads as attributes (``osl_source.frame_lines``; ``Tangent``
  and ``Bitangent`` stay linked to the material's Tangent and Normal Map nodes,
  unread, so that Cycles computes them), define the tangent frame
  ``(t, b = h (n x t), n)``, h the UV map's handedness, flipped seen from behind (as ``osl.closure_shader``): a
  mirrored UV island or a negative object scale mirrors the BTF, a back face
  shows it mirrored like its texels. ``Rotation`` (radians) turns it about ``n``:
  ``t' = cos(r) t - sin(r) b``, which matches a UV mapping rotated by ``r``.
* Per light ``i`` (``osl.lights.light_sockets``): sun ``Light{i}Direction`` (world,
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
  ``Position + a_j AxisU + b_j AxisV`` (``osl.lights.area_offsets``), each with
  ``1 / samples**2`` of the power and the falloff of a small Lambertian
  emitter, irradiance ``P / (pi N) * max(cos theta_e, 0) / d^2`` (measured in
  Cycles); the closure mode uses the centre only.
* World directions (``osl.world.world_directions_constant``,
  ``osl.world.world_directions_image``) are given to the generator as suns.
* The light model (the irradiances above, the spot cone, the horizon-clipped cone of a radius, the
  distance rule) is ``osl.lights``': its OSL helpers (``osl.lights.osl_helpers``) are inlined here.
* ``Shadows`` (checkbox) and ``ShadowOffset``: a ``trace()`` shadow test from
  ``P + ShadowOffset * Ng`` (CPU only; in key_closure mode for the emitted part
  of the key light beyond the albedo cap only).
* ``AmbientStrength`` and ``Albedo`` (key_lights only): the ambient term
  ``AmbientStrength * a * diffuse(n)`` with ``a = clamp(Albedo, 0, 1)``, the
  texel's arithmetic directional albedo (``trainer.core.albedo``: the integral of
  f_cos over the light hemisphere, averaged over views, stored at export; the
  material binds the NBTF albedo map).
* Output ``BSDF`` (closure).

The view direction is ``wo = normalize(I)``: Cycles sets ``I`` to the
direction towards the viewer (``sd->wi``), not along the ray as the OSL
specification has it (measured: tests/blender/test_cycles_parity.py).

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
as ``trainer.core.decoder.normalize``); the decoder output is de-whitened, NaN
mapped to ``LOG_MIN`` and clamped to ``[LOG_MIN, LOG_MAX]`` before ``exp``
exactly as ``inverse_log``; zero below the horizon (light or view); the final
colours are made finite and non-negative before they leave the shader.
Names that reach the source are sanitized (:func:`sanitize_identifier`,
:func:`sanitize_text`).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from . import lights as light_model
from ._trainer import DecoderWeights
from .lights import (
    AREA_SHAPES,
    LIGHT_KINDS,
    MAX_AREA_SAMPLES,
    MAX_RADIANCE,
    area_offsets,
    light_sockets,
)
from .osl_source import (
    COMMON_HELPERS,
    _activation_body,
    _array,
    _f,
    _param,
    decoder_helpers,
    frame_lines,
    frame_params,
    latent_params,
    latent_reads,
    mlp_loops,
    sanitize_identifier,
    sanitize_text,
)

MODES = ("key_lights", "key_closure")
CLOSURE_COS_FLOOR = 1e-4
CLOSURE_ALBEDO_CAP = 1.0   # key_closure: the diffuse closure's albedo; the rest of the key light goes to emission


@dataclasses.dataclass(frozen=True)
class LightSpec:
    """One light the shader models. ``kind``: sun | point | spot | area; ``name`` is informational.

    Area lights: ``shape`` (square | rectangle | disk | ellipse) and ``samples`` (per side): the light is
    modeled as ``samples**2`` stratified points (``osl.lights.area_offsets``), each a point emitter with the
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




@dataclasses.dataclass
class GeneratorOptions:
    mode: str = "key_lights"
    cosine_included: bool = True
    shader_name: str = "nbtf_decoder"
    asset_name: str = ""
    shadow_offset: float = 1e-3
    ambient_strength: float = 0.0
    # cosines below which the response fades to 0 at the horizon (trainer.core.decoder.horizon_fade):
    # the asset's most grazing sampled light and view; (0, 0): no fade
    fade_cos: tuple[float, float] = (0.0, 0.0)
    uv_map: str = ""   # the UV map the material's Tangent and Normal Map nodes name (osl_source.uv_tangent_attributes)

    def validate(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"unknown mode {self.mode!r}; known: {', '.join(MODES)}")
        if not (math.isfinite(self.shadow_offset) and self.shadow_offset >= 0):
            raise ValueError("shadow_offset must be finite and >= 0")
        if not math.isfinite(self.ambient_strength):
            raise ValueError("ambient_strength must be finite")
        if len(self.fade_cos) != 2 or not all(math.isfinite(c) and 0.0 <= c <= 1.0 for c in self.fade_cos):
            raise ValueError("fade_cos must be two cosines in [0, 1]")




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
    params.extend(frame_params())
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
                             "The texel's arithmetic directional albedo (trainer.core.albedo; the NBTF albedo map)"))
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
    out.append(COMMON_HELPERS % {"act": _activation_body(decoder.activation)})
    out.append(decoder_helpers())
    out.append(light_model.osl_helpers())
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
{frame_lines(options.uv_map)}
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
    bump = "nbtf_bump_shadowing(nbtf_normalize(N), n, l, BumpMapCorrection)"
    for i, light in enumerate(lights):
        s = light_sockets(i, light.kind)
        body.append(f"    {{ /* light {i}: {light.kind} {sanitize_text(light.name, 40)} */")
        ind, entry = "        ", f"{base}"
        if light.kind == "area":   # the light model: osl.lights (nbtf_area_light ...)
            off = area_offsets(light.shape, light.samples) if not closure else np.zeros((1, 2))
            npts = off.shape[0]
            body.append("    " + _array("area_a", off[:, 0]).replace("\n", "\n    "))
            body.append("    " + _array("area_b", off[:, 1]).replace("\n", "\n    "))
            body.append(f"        vector area_n = nbtf_normalize({s['area_normal']});")
            body.append(f"        for (int si = 0; si < {npts}; ++si) {{")
            ind, entry = "            ", f"{base} + si"
            body.append(f"{ind}vector to_light = {s['position']} + area_a[si] * {s['axis_u']} "
                        f"+ area_b[si] * {s['axis_v']} - P;")
            body.append(f"{ind}vector l = nbtf_normalize(to_light);")
            body.append(f"{ind}color e = nbtf_area_light({s['color']}, to_light, area_n, {_f(1.0 / npts)}) * {bump};")
            body.append(f"{ind}float maxdist = length(to_light);")
        elif light.kind == "sun":
            body.append(f"{ind}vector l = nbtf_normalize({s['direction']});")
            body.append(f"{ind}color e = nbtf_sun_light({s['color']}, {s['angle']}, dot(l, n)) * {bump};")
            body.append(f"{ind}float maxdist = 1.0e30;")
        else:
            body.append(f"{ind}vector to_light = {s['position']} - P;")
            body.append(f"{ind}vector l = nbtf_normalize(to_light);")
            body.append(f"{ind}float s2;")
            body.append(f"{ind}color e = nbtf_point_light({s['color']}, dot(to_light, to_light), dot(l, n), "
                        f"{s['radius']}, {s['soft_falloff']}, s2) * {bump};")
            body.append(f"{ind}float maxdist = length(to_light);")
            if light.kind == "spot":
                body.append(f"{ind}e *= nbtf_spot_factor(to_light, n, s2, {s['radius']}, {s['soft_falloff']}, "
                            f"{s['spot_direction']}, {s['spot_size']}, {s['spot_blend']});")
        # key_closure: only the part of the key light beyond the albedo cap is shadowed here (Cycles does the rest;
        # an area light's sample points are not traced there). No shadow ray for a light below Ng (above a smooth
        # N): Cycles lights that band of a smooth closed mesh too (tests/blender/test_key_light_radius_bump.py, the
        # terminator test); a ray into the mesh would darken it
        if not (closure and light.kind == "area"):
            body.append(f"{ind}if (Shadows && (e[0] != 0.0 || e[1] != 0.0 || e[2] != 0.0) && dot(l, Ng) > 0.0) {{")
            body.append(f"{ind}    point origin = P + ShadowOffset * nbtf_normalize(Ng);")
            body.append(f"{ind}    if (trace(origin, l, \"maxdist\", max(maxdist - ShadowOffset, 0.0)))")
            body.append(f"{ind}        e = color(0.0);")
            body.append(f"{ind}}}")
        body.append(f"{ind}light_wi[{entry}] = vector(dot(l, t), dot(l, bt), dot(l, n));")
        body.append(f"{ind}light_e[{entry}] = e;")
        if light.kind == "area":
            body.append("        }")
            base += npts - 1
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
