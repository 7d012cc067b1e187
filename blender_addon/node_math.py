# SPDX-License-Identifier: GPL-3.0-or-later
"""Math-node twins of the numpy models, for the node groups (SVM: GPU Cycles and EEVEE): a small node
builder (:class:`Nodes`), the OSL shaders' tangent frame (:func:`frame_nodes`), the light model of
``osl.lights`` (:func:`light_entries`, the distance rule :func:`inverse_square`, the spot cone
:func:`spot_attenuation`) and ``trainer.core.preprocess.inverse_log`` (:func:`inverse_log`), all written with the
constants of those modules: a sun's angle and a point or spot light's radius and soft falloff with the
horizon-clipped cone (:func:`cone_horizon`) as the shader has them. One difference is left: a spot with a
radius takes its cone at the direction to its centre (the shader averages it over the light's cone of
directions, ``osl.lights.spot_cone``, 8 x 8 directions that would cost 64 copies of the cone in nodes).

bpy is imported inside the functions that need it.
"""

from __future__ import annotations

import math

import numpy as np

from ..osl import lights as light_model
from ..trainer.core.preprocess import LOG_EPS, LOG_MAX, LOG_MIN


class Nodes:
    """Small helper to add and link shader nodes (values or sockets as inputs)."""

    def __init__(self, tree):
        self.tree = tree
        self.count = 0

    def new(self, kind: str, **props):
        node = self.tree.nodes.new(kind)
        for key, value in props.items():
            setattr(node, key, value)
        node.location = (200 * (self.count // 40), -60 * (self.count % 40))
        self.count += 1
        return node

    def feed(self, sock, value):
        import bpy  # noqa: PLC0415

        if isinstance(value, bpy.types.NodeSocket):
            self.tree.links.new(value, sock)
        elif value is not None:
            if isinstance(value, (int, float)) and hasattr(sock.default_value, "__len__"):
                value = (float(value),) * len(sock.default_value)   # a scalar for a vector socket: broadcast
            if isinstance(value, (tuple, list, np.ndarray)) and len(sock.default_value) == 4 and len(value) == 3:
                value = tuple(value) + (1.0,)
            sock.default_value = value

    def math(self, op: str, a, b=0.0, c=None):
        node = self.new("ShaderNodeMath", operation=op)
        self.feed(node.inputs[0], a)
        self.feed(node.inputs[1], b)
        if c is not None:
            self.feed(node.inputs[2], c)
        return node.outputs[0]

    def vmath(self, op: str, a, b=None, scale=None, c=None):
        """Vector Math ``op`` of ``a``, ``b`` and, for the three-operand ops (Multiply Add: ``a * b + c``), ``c``."""
        node = self.new("ShaderNodeVectorMath", operation=op)
        self.feed(node.inputs[0], a)
        if b is not None:
            self.feed(node.inputs[1], b)
        if c is not None:
            self.feed(node.inputs[2], c)
        if scale is not None:
            self.feed(node.inputs[3], scale)
        return node.outputs[1] if op in ("DOT_PRODUCT", "LENGTH", "DISTANCE") else node.outputs[0]

    def mix(self, a, b, fac, non_uniform: bool = False):
        """Mix node, Vector mode: ``a (1 - fac) + b fac`` (``fac`` a vector when ``non_uniform``). About 6 ns a
        shading point under SVM on the CPU, where every Vector Math node costs about 20 ns (docs/rendering.md,
        "Node costs"), so the closure node group does its vector arithmetic with these."""
        node = self.new("ShaderNodeMix", data_type="VECTOR", clamp_factor=False)
        if non_uniform:
            node.factor_mode = "NON_UNIFORM"
        self.feed(node.inputs[1] if non_uniform else node.inputs[0], fac)
        self.feed(node.inputs[4], (0.0, 0.0, 0.0) if a is None else a)
        self.feed(node.inputs[5], b)
        return node.outputs[1]

    def mixf(self, a, b, fac):
        """Mix node, Float mode: ``a (1 - fac) + b fac``, factor unclamped (a Math node's cost)."""
        node = self.new("ShaderNodeMix", data_type="FLOAT", clamp_factor=False)
        self.feed(node.inputs[0], fac)
        self.feed(node.inputs[2], a)
        self.feed(node.inputs[3], b)
        return node.outputs[0]

    def scaled(self, v, f):
        """``f v`` (a Mix node from 0)."""
        return self.mix(None, v, f)

    def third_dot(self, a, b):
        """``a . b / 3`` wherever a float input takes it: the product by components (a non-uniform Mix from 0),
        a vector socket, which Cycles (SVM's vector-to-float conversion) and EEVEE turn into a float by the mean
        of its components. One Mix and one conversion, where the product's components separated and added
        compile to six SVM instructions (docs/rendering.md, "Closure node group")."""
        return self.mix(None, a, b, non_uniform=True)

    def combine(self, x, y, z):
        node = self.new("ShaderNodeCombineXYZ")
        for i, v in enumerate((x, y, z)):
            self.feed(node.inputs[i], v)
        return node.outputs[0]

    def separate(self, v):
        node = self.new("ShaderNodeSeparateXYZ")
        self.feed(node.inputs[0], v)
        return node.outputs[0], node.outputs[1], node.outputs[2]

    def image(self, img, vector, interpolation="Closest"):
        node = self.new("ShaderNodeTexImage", image=img, interpolation=interpolation, extension="EXTEND")
        self.feed(node.inputs["Vector"], vector)
        return node


def frame_nodes(nb, n, tangent, signed_bitangent, backfacing, rotation):
    """The OSL shaders' tangent frame in nodes (osl.generator, osl.closure_shader): (t, b) with
    b = h (n x t), h the UV map's handedness (the sign of the signed bitangent, a tangent-space Normal Map of
    (0, 1, 0), against n x t) flipped seen from behind, both turned by ``rotation`` about n."""
    nxt = nb.vmath("CROSS_PRODUCT", n, tangent)
    mirrored = nb.math("LESS_THAN", nb.vmath("DOT_PRODUCT", nxt, signed_bitangent), 0.0)
    handed = nb.math("MULTIPLY", nb.math("MULTIPLY_ADD", mirrored, -2.0, 1.0),
                     nb.math("MULTIPLY_ADD", backfacing, -2.0, 1.0))
    cr = nb.math("COSINE", rotation)
    sr = nb.math("SINE", rotation)
    b0 = nb.vmath("SCALE", nxt, scale=handed)
    t_rot = nb.vmath("SUBTRACT", nb.vmath("SCALE", tangent, scale=cr), nb.vmath("SCALE", b0, scale=sr))
    return t_rot, nb.vmath("SCALE", nb.vmath("CROSS_PRODUCT", n, t_rot), scale=handed)


def inverse_square(nb, dd):
    """``osl.lights.inverse_square``, the distance rule: ``(dd > D2_MIN) / max(dd, D2_MIN)``."""
    d2_min = light_model.D2_MIN
    return nb.math("DIVIDE", nb.math("GREATER_THAN", dd, d2_min), nb.math("MAXIMUM", dd, d2_min))


def _select(nb, cond, a, b):
    """``a`` where the 0 / 1 socket ``cond`` is 1, else ``b`` (both finite)."""
    return nb.math("MULTIPLY_ADD", cond, nb.math("SUBTRACT", a, b), b)


def cone_horizon(nb, cos_t, s2):
    """``osl.lights.cone_horizon`` in nodes: a uniform cone of directions (``sin^2`` of its half-angle ``s2``)
    about a light at ``cos_t`` to the normal, its projected solid angle over ``pi s2 cos_t``. Every branch
    stays finite (``s2`` clamped to [1e-30, 1], float32 holds 1e30), so the selects never see a NaN."""
    c = nb.math("MAXIMUM", cos_t, 1e-3)
    cos2 = nb.math("MULTIPLY", cos_t, cos_t)
    sin_t = nb.math("SQRT", nb.math("MAXIMUM", nb.math("SUBTRACT", 1.0, cos2), 0.0))
    s2c = nb.math("MINIMUM", nb.math("MAXIMUM", s2, 1e-30), 1.0)
    x = nb.math("SQRT", nb.math("SUBTRACT", nb.math("DIVIDE", 1.0, s2c), 1.0))
    y = nb.math("DIVIDE", nb.math("MULTIPLY", nb.math("MULTIPLY", x, cos_t), -1.0), nb.math("MAXIMUM", sin_t, 1e-12))
    y = nb.math("MINIMUM", nb.math("MAXIMUM", y, -1.0), 1.0)
    sty = nb.math("MULTIPLY", sin_t, nb.math("SQRT", nb.math("MAXIMUM", nb.math("SUBTRACT", 1.0,
                                                                                 nb.math("MULTIPLY", y, y)), 0.0)))
    part = nb.math("MULTIPLY_ADD", nb.math("SUBTRACT", nb.math("MULTIPLY", cos_t, nb.math("ARCCOSINE", y)),
                                           nb.math("MULTIPLY", x, sty)), s2c, nb.math("ARCTAN2", sty, x))
    clipped = nb.math("DIVIDE", nb.math("MAXIMUM", part, 0.0), nb.math("MULTIPLY", nb.math("MULTIPLY", s2c, c),
                                                                       math.pi))
    whole = nb.math("MAXIMUM", nb.math("LESS_THAN", s2, 1e-37), nb.math("GREATER_THAN", cos2, s2))   # s2 <= 0
    out = _select(nb, whole, 1.0, clipped)
    out = _select(nb, nb.math("GREATER_THAN", s2, 1.0 - 1e-7), nb.math("DIVIDE", 1.0, c), out)        # s2 >= 1
    return nb.math("MULTIPLY", nb.math("GREATER_THAN", cos_t, 0.0), out)


def spot_attenuation(nb, to_surface, spot_direction, spot_size, spot_blend):
    """``osl.lights.spot_attenuation``, Cycles' smoothstep cone (hard edge for blend 0); sockets or values."""
    size = nb.math("MINIMUM", nb.math("MAXIMUM", spot_size, 0.0), math.pi)
    cos_half = nb.math("COSINE", nb.math("MULTIPLY", size, 0.5))
    c = nb.vmath("DOT_PRODUCT", nb.vmath("NORMALIZE", to_surface), nb.vmath("NORMALIZE", spot_direction))
    width = nb.math("MULTIPLY", nb.math("SUBTRACT", 1.0, cos_half), nb.math("MAXIMUM", spot_blend, 0.0))
    # width 0: the tiny divisor sends any c > cos_half to x = 1 (a hard edge)
    x = nb.math("DIVIDE", nb.math("SUBTRACT", c, cos_half), nb.math("MAXIMUM", width, 1e-30))
    x = nb.math("MINIMUM", nb.math("MAXIMUM", x, 0.0), 1.0)
    smooth = nb.math("MULTIPLY", nb.math("MULTIPLY", x, x), nb.math("SUBTRACT", 3.0, nb.math("MULTIPLY", x, 2.0)))
    return nb.math("MULTIPLY", nb.math("GREATER_THAN", c, cos_half), smooth)


def light_entries(nb, kind: str, socks: dict, pos, normal, offsets=None) -> list:
    """``osl.lights.light_entries`` in nodes: [(world direction towards the light, E)] at the shading position
    ``pos`` of normal ``normal``; ``socks``: role -> socket (``osl.lights.light_sockets``); ``offsets``: an
    area light's sample points (``osl.lights.area_offsets``, (n, 2))."""
    color = socks["color"]
    if kind == "sun":   # osl.lights.sun_irradiance: a cone of half-angle angle / 2
        l_dir = nb.vmath("NORMALIZE", socks["direction"])
        s = nb.math("SINE", nb.math("MULTIPLY", nb.math("MINIMUM", nb.math("MAXIMUM", socks["angle"], 0.0),
                                                         math.pi), 0.5))
        cone = cone_horizon(nb, nb.vmath("DOT_PRODUCT", l_dir, normal), nb.math("MULTIPLY", s, s))
        return [(l_dir, nb.vmath("SCALE", color, scale=cone))]
    if kind in ("point", "spot"):   # osl.lights.point_irradiance: the facing disc (soft falloff) or a sphere
        to_light = nb.vmath("SUBTRACT", socks["position"], pos)
        l_dir = nb.vmath("NORMALIZE", to_light)
        d2 = nb.vmath("DOT_PRODUCT", to_light, to_light)
        r = nb.math("MAXIMUM", socks["radius"], 0.0)
        r2 = nb.math("MULTIPLY", r, r)
        soft = nb.math("GREATER_THAN", socks["soft_falloff"], 0.5)
        dd = _select(nb, soft, nb.math("ADD", d2, r2), nb.math("MAXIMUM", d2, r2))
        inv = inverse_square(nb, dd)
        cone = cone_horizon(nb, nb.vmath("DOT_PRODUCT", l_dir, normal), nb.math("MULTIPLY", r2, inv))
        factor = nb.math("MULTIPLY", nb.math("MULTIPLY", inv, cone), light_model.POINT_IRRADIANCE_FACTOR)
        if kind == "spot":   # the cone at the centre; none inside a sphere light (osl.lights.spot_factor)
            spot = spot_attenuation(nb, nb.vmath("SCALE", to_light, scale=-1.0), socks["spot_direction"],
                                    socks["spot_size"], socks["spot_blend"])
            inside = nb.math("MULTIPLY", nb.math("SUBTRACT", 1.0, soft), nb.math("LESS_THAN", d2, r2))
            factor = nb.math("MULTIPLY", factor, _select(nb, inside, 1.0, spot))
        return [(l_dir, nb.vmath("SCALE", color, scale=factor))]
    if kind != "area":
        raise ValueError(f"unsupported light kind {kind!r}")
    area_n = nb.vmath("NORMALIZE", socks["area_normal"])
    share = light_model.AREA_IRRADIANCE_FACTOR / len(offsets)
    entries = []
    for a, b in np.asarray(offsets, np.float64):
        sp = nb.vmath("ADD", socks["position"], nb.vmath("ADD", nb.vmath("SCALE", socks["axis_u"], scale=float(a)),
                                                         nb.vmath("SCALE", socks["axis_v"], scale=float(b))))
        to_light = nb.vmath("SUBTRACT", sp, pos)
        l_dir = nb.vmath("NORMALIZE", to_light)
        cos_e = nb.math("MAXIMUM", nb.math("MULTIPLY", nb.vmath("DOT_PRODUCT", l_dir, area_n), -1.0), 0.0)
        factor = nb.math("MULTIPLY", nb.math("MULTIPLY", cos_e, share),
                         inverse_square(nb, nb.vmath("DOT_PRODUCT", to_light, to_light)))
        entries.append((l_dir, nb.vmath("SCALE", color, scale=factor)))
    return entries


def inverse_log(nb, z):
    """``trainer.core.preprocess.inverse_log`` per channel of the de-whitened vector ``z``: clamp to
    ``[LOG_MIN, LOG_MAX]``, exp, minus ``LOG_EPS``, at least 0 (a vector output)."""
    chans = []
    for c in nb.separate(z):
        cl = nb.math("MINIMUM", nb.math("MAXIMUM", c, LOG_MIN), LOG_MAX)
        chans.append(nb.math("MAXIMUM", nb.math("SUBTRACT", nb.math("EXPONENT", cl), LOG_EPS), 0.0))
    return nb.combine(*chans)


def finite(nb, vec):
    """Non-negative and at most ``osl.lights.MAX_RADIANCE`` per channel (the shader's nbtf_finite_color)."""
    return nb.vmath("MINIMUM", nb.vmath("MAXIMUM", vec, (0.0, 0.0, 0.0)), (light_model.MAX_RADIANCE,) * 3)
