# SPDX-License-Identifier: GPL-3.0-or-later
"""What every generated OSL shader is written with (pure Python, no bpy): safe names and text, float
literals and constant arrays, the latent sockets, the MLP loops and the helper functions both shaders
(``osl.generator``, ``osl.closure_shader``) hold. The light model's helpers are ``osl.lights``'."""

from __future__ import annotations

import math
import re
import textwrap

import numpy as np

from ._trainer import ACTIVATIONS, LEAKY_SLOPE, LOG_EPS, LOG_MAX, LOG_MIN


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


def frame_params() -> list[str]:
    """The shader parameter declarations of the shading frame (normal, UV tangent and bitangent, rotation),
    the same in both shaders. ``Tangent`` and ``Bitangent`` stay linked to the material's Tangent and Normal
    Map nodes but are not read (:func:`frame_lines`)."""
    return [_param("normal Normal = N", "Shading normal"),
            _param("vector Tangent = vector(0.0)", "Tangent node (UV map): linked so that Cycles computes the tangent "
                   "of the UV map, which the shader reads itself"),
            _param("vector Bitangent = vector(0.0)", "Normal Map node (tangent space): linked so that Cycles computes "
                   "the tangent sign of the UV map, which the shader reads itself"),
            _param("float Rotation = 0.0", "Material rotation about the normal (radians)", 'string unit = "radians"')]


def osl_string(text: str) -> str:
    """``text`` as an OSL string literal (quotes and backslashes escaped, control characters dropped)."""
    s = "".join(c for c in str(text) if c >= " " and c != "\x7f")
    return '"' + s.replace("\\", "\\\\").replace('"', '\\"') + '"'


def uv_tangent_attributes(uv_map: str) -> tuple[str, str]:
    """Cycles' attribute names of a UV map's tangent and tangent sign, the ones its Tangent node and a
    tangent-space Normal Map node ask for (the sign only under its undisplaced name: ``.tangent_sign`` is
    not computed for them). No name: the names those nodes ask for when *they* name no UV map. The two must
    agree: with the material's nodes naming their UV map, as the builder's do, the shader must name it too
    (read under the ``geom:`` names, the frame fell back to dPdu: 26 % off in the mirrored-UV test)."""
    if not uv_map:
        return "geom:tangent", "geom:undisplaced_tangent_sign"
    return f"{uv_map}.tangent", f"{uv_map}.undisplaced_tangent_sign"


def frame_lines(uv_map: str) -> str:
    """OSL lines that set ``t`` (the frame's x axis) and ``handed`` (+-1, the UV map's handedness) for the
    normal ``n``, reading the UV tangent and its sign as attributes.

    The Tangent and Normal Map nodes give the same frame, but a Normal Map node makes five attribute reads
    and two transforms; the shader needs two reads and one matrix (bench_closure_parts.py: "frame from
    the nodes"). The nodes stay in the material, linked to sockets the shader does not read, because Cycles
    computes a mesh's tangents only for the nodes that ask for them, and OSL runs no layer whose outputs go
    unread. Object space -> world: the tangent as a vector; the bitangent's sign flips with a negative
    determinant, as the Normal Map node's does. No tangent (another UV map's material): dPdu, right-handed.
    """
    tangent, sign = (osl_string(a) for a in uv_tangent_attributes(uv_map))
    return f"""    matrix o2w = matrix(1.0);
    getmatrix("object", "world", o2w);
    vector t_obj = vector(0.0);
    vector t_world = vector(0.0);
    if (getattribute({tangent}, t_obj))
        t_world = transform(o2w, t_obj);
    float t_sign = 1.0;
    getattribute({sign}, t_sign);
    vector t = nbtf_tangent(n, t_world, dPdu);
    float handed = ((t_sign < 0.0) != (determinant(o2w) < 0.0)) ? -1.0 : 1.0;"""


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

/* trainer.core.decoder.smooth_fade: 1 at and above the cosine lim, smoothstep to 0 at the horizon. */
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



def decoder_helpers() -> str:
    """The key-light shader's own helpers: ``trainer.core.preprocess.inverse_log`` of one de-whitened channel,
    written with its constants, and a finite colour clamp (after :data:`COMMON_HELPERS`)."""
    return DECODER_HELPERS % {"log_min": _f(LOG_MIN), "log_max": _f(LOG_MAX), "log_eps": _f(LOG_EPS)}


DECODER_HELPERS = """
/* trainer.core.preprocess.inverse_log of one de-whitened channel: NaN -> LOG_MIN, clamp, exp, minus LOG_EPS, >= 0. */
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
"""

_ACC = re.compile(r"\bacc\b")


def mlp_loops(weights, n_in: int, last_value: str, indent: str, block: int = 8) -> tuple[list[str], str]:
    """OSL loops of an MLP over the constant arrays W{i}, b{i} (torch Linear layout, row-major), ping-ponging
    between the arrays ``x`` (input) and ``y``: (lines, name of the array holding the output).

    ``last_value`` wraps the last layer's accumulator ``acc`` (e.g. ``"nbtf_raw(acc)"``); the others get
    ``nbtf_activation``. Each pass of the inner loop feeds ``block`` outputs (the last pass of a layer the
    ones left over): a float sum is a chain of dependent multiply-adds that runs at the adder's latency, so
    independent chains are what makes it fast (docs/rendering.md). Every output still sums its terms in the
    same order (bias first, then input 0, 1, ...) as with ``block=1``, so the result is the same to the bit.
    """
    widths = [n_in] + [w.shape[0] for w in weights]
    lines, src, dst = [], "x", "y"
    for li in range(len(weights)):
        nin, nout = widths[li], widths[li + 1]
        value = "nbtf_activation(acc)" if li < len(weights) - 1 else last_value
        full = nout - nout % block
        passes = [(f"for (int o = 0; o < {full}; o += {block})", block)] if full else []
        if full < nout:
            passes.append((f"for (int o = {full}; o < {nout}; o += {nout - full})", nout - full))
        for head, size in passes:
            inits = "\n".join(f"    float a{j} = b{li}[o + {j}];" for j in range(size))
            terms = "\n".join(f"        a{j} += W{li}[row + {j * nin} + i] * v;" for j in range(size))
            outs = "\n".join(f"    {dst}[o + {j}] = {_ACC.sub(f'a{j}', value)};" for j in range(size))
            lines.append(textwrap.indent(f"""{head} {{ /* layer {li}: {nin} -> {nout} */
{inits}
    int row = o * {nin};
    for (int i = 0; i < {nin}; ++i) {{
        float v = {src}[i];
{terms}
    }}
{outs}
}}""", indent))
        src, dst = dst, src
    return lines, src


def _param(decl: str, help_text: str, extra: str = "") -> str:
    meta = f'string help = "{sanitize_text(help_text, 200)}"'
    if extra:
        meta += ", " + extra
    return f"    {decl} [[ {meta} ]]"
