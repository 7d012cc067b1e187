# SPDX-License-Identifier: GPL-3.0-or-later
"""Lobe decoder weights -> the OSL shader of closure mode (pure Python, no bpy).

The shader implements ``trainer.core.lobes.evaluate`` up to the closures: it runs
the lobe decoder once per shading point, applies the head
(``trainer.core.lobes.lobe_params``) and returns the closures themselves, which
Cycles evaluates for every light sample, world sample and bounce, with its own
shadows, MIS, passes and light groups. No light is read: no drivers, no light
linking, no ``trace``.

Sockets:

* ``Latents{g}`` / ``Latents{g}Alpha`` and ``StatsMean``: as the emission
  shader (``osl.generator``: latent groups of 4, one RGBA float image each;
  ``StatsMean`` the whitening mean, which sets each texel's colour scale).
* ``Normal`` (default ``N``). ``Tangent`` and ``Bitangent`` are linked to the
  material's Tangent and Normal Map nodes but not read: the shader reads the UV
  map's tangent and tangent sign itself (``osl_source.frame_lines``), and the
  sign is the UV map's handedness, so a mirrored UV island or a negative object
  scale mirrors the BTF instead of turning it by 180 degrees.
* ``Rotation`` (radians) turns the frame about ``n`` like the emission shader.
* Outputs ``BSDF``, and ``IsOSL`` = 1: the material mixes its closures with the
  closure node group's by it, and SVM and EEVEE, which drop a script node's
  links, see the mix factor's own default 0 instead (``blender_addon.material``).

The view direction ``wo = normalize(I)`` (Cycles' I points towards the viewer).
Where it is below the shading normal's horizon the normal is bent first, with
Cycles' own ``ensure_valid_specular_reflection`` (what Cycles does to the
normals of its closures), so the decoder sees a valid view.

Numerics: raw outputs are clamped to +-RAW_CLAMP (NaN -> 0) and every parameter
leaves the head inside its range (colours >= 0 and finite, alpha in
[ALPHA_MIN, ALPHA_MAX], axes unit length), so no NaN, Inf or negative weight
reaches a closure.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ._trainer import lobes
from .osl_source import (
    COMMON_HELPERS,
    _activation_body,
    _array,
    _f,
    _param,
    frame_lines,
    frame_params,
    latent_params,
    latent_reads,
    mlp_loops,
    sanitize_identifier,
    sanitize_text,
)

MAX_COLOR = 1e6
GGX_ETA = 1.5   # unused by Cycles' plain "ggx" reflection (no Fresnel), but the closure takes one


@dataclasses.dataclass
class ClosureShaderOptions:
    shader_name: str = "nbtf_closures"
    asset_name: str = ""
    # cosine of the most grazing sampled view (trainer.core.decoder.fade_limits): the closures fade to 0 at the
    # view horizon beyond it, where the lobe decoder has seen no data; 0 = no fade
    view_fade: float = 0.0
    uv_map: str = ""   # the UV map the material's Tangent and Normal Map nodes name (osl_source.uv_tangent_attributes)


_HELPERS = COMMON_HELPERS + """
float nbtf_raw(float x)
{
    return isnan(x) ? 0.0 : clamp(x, -%(raw_clamp)s, %(raw_clamp)s);
}

float nbtf_softplus(float x)
{
    return max(x, 0.0) + log(1.0 + exp(-fabs(x)));
}

float nbtf_sigmoid(float x)
{
    return 0.5 * (1.0 + tanh(0.5 * x));
}

/* A unit direction of the upper hemisphere from a tilt offset on the stereographic disc. */
vector nbtf_tilt(float r0, float r1)
{
    float rho = sqrt(r0 * r0 + r1 * r1 + %(tilt_eps)s);
    float f = %(tilt)s * tanh(rho) / rho;
    float s0 = f * r0;
    float s1 = f * r1;
    float r2 = s0 * s0 + s1 * s1;
    return vector(2.0 * s0, 2.0 * s1, 1.0 - r2) / (1.0 + r2);
}

/* Cycles' ensure_valid_specular_reflection (kernel/closure/bsdf_util.h): bend N so that the mirror
   direction of the view I lies above the geometric normal Ng. */
vector nbtf_valid_normal(vector Ngeo, vector Iv, vector Nsh)
{
    vector R = 2.0 * dot(Nsh, Iv) * Nsh - Iv;
    float Iz = dot(Iv, Ngeo);
    float threshold = min(0.9 * Iz, 0.01);
    if (dot(Ngeo, R) >= threshold)
        return Nsh;
    vector X = Nsh - dot(Nsh, Ngeo) * Ngeo;
    float lx = length(X);
    X = lx > 1e-12 ? X / lx : Nsh;
    float Ix = dot(Iv, X);
    float a = Ix * Ix + Iz * Iz;
    float b = 2.0 * (a + Iz * threshold);
    float c = (threshold + Iz) * (threshold + Iz);
    float disc = sqrt(max(b * b - 4.0 * a * c, 0.0));
    float Nz2 = (Ix < 0.0) ? 0.25 * (b + disc) / a : 0.25 * (b - disc) / a;
    float Nx = sqrt(max(1.0 - Nz2, 0.0));
    float Nz = sqrt(max(Nz2, 0.0));
    return Nx * X + Nz * Ngeo;
}
"""


def generate_closure_shader(dec: lobes.LobeDecoderWeights, options: ClosureShaderOptions | None = None) -> str:
    """OSL source of closure mode for ``dec`` (see the module docstring)."""
    options = options or ClosureShaderOptions()
    dec.validate()
    layout = dec.layout
    sl = layout.slices()
    k = dec.latent_dim
    shader = sanitize_identifier(options.shader_name)
    widths = [k + 2] + [w.shape[0] for w in dec.weights]
    max_width = max(widths)

    params = latent_params(k)
    params.append(_param("color StatsMean = color(0.0)", "Per-texel mean of the log ABRDF: the colour scale"))
    params.extend(frame_params())
    params.append("    output closure color BSDF = 0")
    params.append("    output float IsOSL = 1.0")

    out = ["// SPDX-License-Identifier: GPL-3.0-or-later",
           "/* Neural BTF closure-mode shader, generated by osl/closure_shader.py: do not edit.",
           f" * Asset: {sanitize_text(options.asset_name) or '(unnamed)'}",
           f" * Lobe decoder: {k + 2} -> {' -> '.join(str(w) for w in dec.hidden_widths)} -> "
           f"{layout.n_outputs}, activation {dec.activation}, {dec.n_parameters} parameters",
           f" * Closures: {layout.ramps} diffuse_ramp"
           + (", 1 microfacet ggx (anisotropic, tilted)" if layout.specular else "") + " */",
           "",
           _HELPERS % {"act": _activation_body(dec.activation), "raw_clamp": _f(lobes.RAW_CLAMP),
                       "tilt": _f(lobes.TILT_S_MAX), "tilt_eps": _f(lobes.TILT_EPS)},
           f"shader {shader}(", ",\n".join(params), ")", "{"]
    body = []
    for i, (w, b) in enumerate(zip(dec.weights, dec.biases)):
        body.append(_array(f"W{i}", np.asarray(w)))
        body.append(_array(f"b{i}", np.asarray(b)))
    body.append(f"""
    /* Shading normal, bent as Cycles bends its closures' normals when the view is below its horizon. */
    vector ng = nbtf_normalize(Ng);
    vector iv = nbtf_normalize(I);
    vector n = nbtf_normalize(Normal);
    if (length(n) == 0.0)
        n = nbtf_normalize(N);
    if (length(n) == 0.0)
        n = ng;
    if (dot(iv, ng) > 0.0)
        n = nbtf_normalize(nbtf_valid_normal(ng, iv, n));
    /* Tangent frame (t, b, n), b = handed * (n x t): the sign is the UV map's handedness. */
{frame_lines(options.uv_map)}
    /* Seen from behind, Cycles flips the normal, so the frame flips its handedness to stay on the texture's +u
       and +v: a back face shows the BTF mirrored, like its texel layout. */
    if (backfacing())
        handed = -handed;
    float cr = cos(Rotation);
    float sr = sin(Rotation);
    vector bt = handed * cross(n, t);
    vector tr = cr * t - sr * bt;
    bt = handed * cross(n, tr);
    t = tr;

    vector wo = vector(dot(iv, t), dot(iv, bt), dot(iv, n));
    float woz = max(wo[2], 0.0);
    float x[{max_width}];
    float y[{max_width}];""")
    body.extend(latent_reads(k, "x"))
    body.append(f"    nbtf_stereographic(wo, x[{k}], x[{k + 1}]);")
    loops, src = mlp_loops(dec.weights, k + 2, "nbtf_raw(acc)", "    ")
    body.extend(loops)
    body.append(f"""
    color scale = color(0.0);
    for (int c = 0; c < 3; ++c) {{
        float m = isnan(StatsMean[c]) ? {_f(lobes.COLOR_LOG_MIN)} : StatsMean[c];
        scale[c] = exp(clamp(m, {_f(lobes.COLOR_LOG_MIN)}, {_f(lobes.COLOR_LOG_MAX)}));
    }}
    closure color result = 0;
    if (woz > 0.0) {{""")
    for r in range(layout.ramps):
        ks = sl[f"ramp{r}_knots"]
        body.append("    {")
        if r == 0:
            body.append("        vector axis = n;")
        else:
            ts = sl[f"ramp{r}_tilt"]
            body.append(f"        vector a = nbtf_tilt({src}[{ts.start}], {src}[{ts.start + 1}]);")
            body.append("        vector axis = nbtf_normalize(a[0] * t + a[1] * bt + a[2] * n);")
        body.append(f"        color knots[{lobes.RAMP_KNOTS}];")
        body.append("        knots[0] = color(0.0);   /* knot j is scaled by j / 7: 0 at the horizon */")
        body.append(f"        for (int j = 1; j < {lobes.RAMP_KNOTS}; ++j)")
        body.append("            for (int c = 0; c < 3; ++c)")
        body.append(f"                knots[j][c] = nbtf_finite(nbtf_softplus({src}[{ks.start} + 3 * j + c]) "
                    f"* scale[c] * (j / {_f(lobes.RAMP_KNOTS - 1)}), {_f(MAX_COLOR)});")
        # The weight carries the colour (Cycles' denoising albedo and passes read it), the knots the shape.
        body.append("        color w = color(0.0);")
        body.append(f"        for (int j = 1; j < {lobes.RAMP_KNOTS}; ++j)")
        body.append("            w = max(w, knots[j]);")
        body.append("        color inv_w = color(0.0);   /* one division per channel, not per knot */")
        body.append("        for (int c = 0; c < 3; ++c)")
        body.append("            inv_w[c] = w[c] > 0.0 ? 1.0 / w[c] : 0.0;")
        body.append(f"        for (int j = 1; j < {lobes.RAMP_KNOTS}; ++j)")
        body.append("            knots[j] *= inv_w;")
        body.append("        result += w * diffuse_ramp(axis, knots);")
        body.append("    }")
    if layout.specular:
        tint, alpha, tilt = sl["ggx_tint"], sl["ggx_alpha"], sl["ggx_tilt"]
        a_min, a_span = _f(lobes.ALPHA_MIN), _f(lobes.ALPHA_MAX - lobes.ALPHA_MIN)
        body.append(f"""    {{
        vector m = nbtf_tilt({src}[{tilt.start}], {src}[{tilt.start + 1}]);
        /* anisotropy axis: the frame's x made orthogonal to the lobe normal */
        vector tl = nbtf_normalize(vector(1.0, 0.0, 0.0) - m * m[0]);
        vector mw = nbtf_normalize(m[0] * t + m[1] * bt + m[2] * n);
        vector tw = nbtf_normalize(tl[0] * t + tl[1] * bt + tl[2] * n);
        float ax = {a_min} + {a_span} * nbtf_sigmoid({src}[{alpha.start}]);
        float ay = {a_min} + {a_span} * nbtf_sigmoid({src}[{alpha.start + 1}]);
        color tint = color(0.0);
        for (int c = 0; c < 3; ++c)
            tint[c] = nbtf_finite(nbtf_softplus({src}[{tint.start} + c]) * scale[c], {_f(MAX_COLOR)});
        result += tint * microfacet("ggx", mw, tw, ax, ay, {_f(GGX_ETA)}, 0);
    }}""")
    body.append("    }")
    if options.view_fade > 0.0:   # beyond the sampled views: smoothly to 0 at the horizon (trainer.core.lobes.evaluate)
        body.append(f"    BSDF = nbtf_fade(woz, {_f(options.view_fade)}) * result;")
    else:
        body.append("    BSDF = result;")
    out.extend(body)
    out.append("}")
    return "\n".join(out) + "\n"
