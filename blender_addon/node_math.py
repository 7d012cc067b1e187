# SPDX-License-Identifier: GPL-3.0-or-later
"""Math-node twins of the numpy models, for the node groups (SVM: GPU Cycles and EEVEE): a small node
builder (:class:`Nodes`), the OSL shaders' tangent frame (:func:`frame_nodes`), the light model of
``osl.lights`` (:func:`light_entries`, the distance rule :func:`inverse_square`, the spot cone
:func:`spot_attenuation`) and ``trainer.core.preprocess.inverse_log`` (:func:`inverse_log`), all written with the
constants of those modules. The node group models radius 0 and a sun angle of 0 (it has their sockets but
no horizon-clipped cone: ``osl.lights.cone_horizon`` is the shader's alone).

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

    def vmath(self, op: str, a, b=None, scale=None):
        node = self.new("ShaderNodeVectorMath", operation=op)
        self.feed(node.inputs[0], a)
        if b is not None:
            self.feed(node.inputs[1], b)
        if scale is not None:
            self.feed(node.inputs[3], scale)
        return node.outputs[1] if op in ("DOT_PRODUCT", "LENGTH", "DISTANCE") else node.outputs[0]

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


def light_entries(nb, kind: str, socks: dict, pos, offsets=None) -> list:
    """``osl.lights.light_entries`` in nodes, radius 0: [(world direction towards the light, E)] at the shading
    position ``pos``; ``socks``: role -> socket (``osl.lights.light_sockets``); ``offsets``: an area light's
    sample points (``osl.lights.area_offsets``, (n, 2))."""
    color = socks["color"]
    if kind == "sun":
        return [(nb.vmath("NORMALIZE", socks["direction"]), color)]
    if kind in ("point", "spot"):
        to_light = nb.vmath("SUBTRACT", socks["position"], pos)
        factor = nb.math("MULTIPLY", inverse_square(nb, nb.vmath("DOT_PRODUCT", to_light, to_light)),
                         light_model.POINT_IRRADIANCE_FACTOR)
        if kind == "spot":
            factor = nb.math("MULTIPLY", factor, spot_attenuation(
                nb, nb.vmath("SCALE", to_light, scale=-1.0), socks["spot_direction"], socks["spot_size"],
                socks["spot_blend"]))
        return [(nb.vmath("NORMALIZE", to_light), nb.vmath("SCALE", color, scale=factor))]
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
