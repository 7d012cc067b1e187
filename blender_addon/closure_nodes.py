# SPDX-License-Identifier: GPL-3.0-or-later
"""The closure node group: closure mode without OSL (GPU Cycles, Cycles with OSL off, EEVEE).

It reads the asset's closure tables (``trainer.core.closure_tables``: closure mode's
lobe parameters as ``m(x) + sum_k c_k(x) B_k(wo)``) and feeds Cycles' SVM
closures, a Diffuse and a Toon BSDF per diffuse_ramp lobe and a GGX Glossy
BSDF, which the renderer lights like any other material. ``trainer.core.closure_tables.reflectance``
is its numpy twin.

Images (float, Non-Color, channel-packed alpha):

* ``closure_mean{q}``: the per-texel means, one RGBA image per channel quad q;
  ``closure_coeffs{g}``: coefficients 4g..4g+3. Read like the latent maps
  (the material's UV Map -> Mapping chain, its interpolation).
* ``closure_basis{k}_{q}``: the table of component k, channel quad q, ``V + 2``
  pixels square: the V x V grid plus a one-pixel border copied from the edge,
  so Linear interpolation at the grid's edge reads the edge value
  (:func:`basis_tiles`). One image a table, not one atlas: every read then
  takes the same coordinates, without the 16 Vector Add nodes that offset
  them into atlas tiles (measured 2.42 -> 2.29 us per camera sample).

View lookup: ``wo = (I.t, I.b, I.n)`` in the tangent frame (the closure
shader's: the UV tangent, the signed UV bitangent from a Normal Map node,
flipped when seen from behind, turned by Rotation); continuous grid index
``i = (s + 1) (V - 1) / 2`` of its stereographic point s (in [0, V - 1]
without a clamp: |s| <= 1), read at pixel ``1 + i + 0.5`` of each table with
Linear interpolation: bilinear in the grid, continuous over the disc.

Closures: per diffuse_ramp lobe a Diffuse BSDF and a diffuse Toon BSDF (Size
``flat_size``, Smooth ``1 - flat_size``: the ramp's flat part,
``closure_tables.ramp_to_closures``), and a GGX Glossy BSDF.
"""

from __future__ import annotations

import bpy
import numpy as np

from ..trainer.core.asset_files import closure_tables_are_older
from ..trainer.core.closure_tables import ClosureTables
from . import material_common as common
from .node_math import Nodes, frame_nodes

GROUP_SUFFIX = "Closures (nodes)"
REEXPORT_HINT = ("re-export the asset with this version's trainer: `python -m trainer tables ASSET` adds them "
                 "(seconds, from the lobe decoder the asset holds; no source BTF needed)")


def tile_size(tables: ClosureTables) -> int:
    return tables.views + 2


def basis_tiles(tables: ClosureTables) -> dict[tuple[int, int], np.ndarray]:
    """(k, q) -> (V + 2, V + 2, 4) float32, row 0 = top (as ``material.ensure_image`` takes it): the table of
    component k for channel quad q with its one-pixel edge border."""
    k, v, q = tables.rank, tables.views, tables.layout.n_quads
    b = np.asarray(tables.basis, np.float32).reshape(k, v, v, q, 4)          # [k, iy, ix, quad, lane]
    # grid row iy = 0 is the bottom row of the image (Blender's pixel order), so flip for row 0 = top
    return {(kk, qq): np.flipud(np.pad(b[kk, :, :, qq], ((1, 1), (1, 1), (0, 0)), mode="edge"))
            for kk in range(k) for qq in range(q)}


def texel_maps(tables: ClosureTables) -> dict[str, list[np.ndarray]]:
    """The per-texel RGBA maps (row 0 = top): ``mean`` (one per quad) and ``coeffs`` (4 per map)."""
    mean = np.asarray(tables.mean, np.float32)
    co = np.asarray(tables.coeffs, np.float32)
    h, w, k = co.shape
    groups = []
    for g in range((k + 3) // 4):
        m = np.zeros((h, w, 4), np.float32)
        m[..., :min(4, k - 4 * g)] = co[..., 4 * g:4 * g + 4]
        groups.append(m)
    return {"mean": [mean[..., 4 * q:4 * q + 4] for q in range(tables.layout.n_quads)], "coeffs": groups}


def group_name(asset) -> str:
    return f"{common.PREFIX} {asset.name} {GROUP_SUFFIX}"


def check_tables(asset):
    """The asset's closure tables, or ``MaterialError`` saying how to re-export the asset."""
    tables = getattr(asset, "closure_tables", None)
    if tables is None:
        entry = (getattr(asset, "manifest", None) or {}).get("files", {}).get("closure_tables")
        what = ("holds closure tables of an older version (without the Toon lobes), which this version's closure "
                "node group cannot read" if closure_tables_are_older(entry) else "holds no closure tables")
        raise common.MaterialError(f"asset {asset.name!r} {what}; the closure node group (GPU, EEVEE, Cycles "
                                    f"without OSL) needs them: {REEXPORT_HINT}")
    if asset.lobe_decoder is not None and tables.layout.ramps != asset.lobe_decoder.layout.ramps:
        raise common.MaterialError(f"asset {asset.name!r}: its closure tables do not match its lobe decoder: "
                                    f"{REEXPORT_HINT}")
    return tables


def build_group(asset, interpolation: str, created: list, image_dir=None):
    """The images and the node group (reused and overwritten when they exist). Inputs: ``Vector`` (texel
    coordinates), ``Tangent``, ``Bitangent``, ``Rotation``; output ``BSDF``."""
    tables = check_tables(asset)
    base = f"{common.PREFIX} {asset.name}"
    maps = texel_maps(tables)
    mean_imgs = [common.ensure_image(f"{base} closure_mean{q}", m, created, image_dir)
                 for q, m in enumerate(maps["mean"])]
    coeff_imgs = [common.ensure_image(f"{base} closure_coeffs{g}", m, created, image_dir)
                  for g, m in enumerate(maps["coeffs"])]
    tiles = {kq: common.ensure_image(f"{base} closure_basis{kq[0]}_{kq[1]}", px, created, image_dir)
             for kq, px in basis_tiles(tables).items()}
    name = group_name(asset)
    ng = bpy.data.node_groups.get(name)
    if ng is None:
        ng = bpy.data.node_groups.new(name, "ShaderNodeTree")
        created.append(ng)
    ng.nodes.clear()
    ng.interface.clear()
    ng.interface.new_socket("BSDF", in_out="OUTPUT", socket_type="NodeSocketShader")
    for sock, stype in (("Vector", "NodeSocketVector"), ("Tangent", "NodeSocketVector"),
                        ("Bitangent", "NodeSocketVector"), ("Rotation", "NodeSocketFloat")):
        ng.interface.new_socket(sock, in_out="INPUT", socket_type=stype)
    from ..trainer.core.decoder import fade_limits  # noqa: PLC0415

    _fill_group(ng, tables, mean_imgs, coeff_imgs, tiles, interpolation, fade_limits(asset.sampling)[1])
    return ng


def _vfma(nb, a, b, c):
    """Vector Math Multiply Add: a * b + c (floats become (f, f, f))."""
    node = nb.new("ShaderNodeVectorMath", operation="MULTIPLY_ADD")
    for i, value in enumerate((a, b, c)):
        nb.feed(node.inputs[i], value)
    return node.outputs[0]


def _fill_group(ng, tables: ClosureTables, mean_imgs, coeff_imgs, tiles, interpolation: str,
                view_fade: float = 0.0) -> None:
    nb = Nodes(ng)
    gin = nb.new("NodeGroupInput")
    gout = nb.new("NodeGroupOutput")
    layout = tables.layout
    k, v = tables.rank, tables.views
    p = tile_size(tables)

    def texel(img):
        node = nb.new("ShaderNodeTexImage", image=img, interpolation=interpolation, extension="REPEAT")
        nb.feed(node.inputs["Vector"], gin.outputs["Vector"])
        return node

    coeffs = []
    for img in coeff_imgs:
        node = texel(img)
        sep = nb.new("ShaderNodeSeparateColor")
        nb.feed(sep.inputs[0], node.outputs["Color"])
        coeffs += [sep.outputs[0], sep.outputs[1], sep.outputs[2], node.outputs["Alpha"]]
    coeffs = coeffs[:k]

    # The closure shader's frame: t from the UV tangent, b = h (n x t) with the UV map's sign h (flipped
    # seen from behind), both turned by Rotation about n.
    geo = nb.new("ShaderNodeNewGeometry")
    n = geo.outputs["Normal"]
    tan = gin.outputs["Tangent"]
    t = nb.vmath("NORMALIZE", nb.vmath("SUBTRACT", tan, nb.vmath("SCALE", n, scale=nb.vmath("DOT_PRODUCT", n, tan))))
    tr, bt = frame_nodes(nb, n, t, gin.outputs["Bitangent"], geo.outputs["Backfacing"], gin.outputs["Rotation"])

    # view -> grid index -> table coordinates (the same in every table)
    inc = geo.outputs["Incoming"]
    wz = nb.math("MAXIMUM", nb.vmath("DOT_PRODUCT", inc, n), 0.0)
    s = nb.vmath("SCALE", nb.combine(nb.vmath("DOT_PRODUCT", inc, tr), nb.vmath("DOT_PRODUCT", inc, bt), 0.0),
                 scale=nb.math("DIVIDE", 1.0, nb.math("ADD", wz, 1.0)))
    half = (v - 1) / 2.0
    # |s| <= 1 (t, b, n orthonormal, wz >= 0), so the index lies in [0, V - 1] without a clamp (a rounding
    # step beyond reads the edge-copy border: the same value)
    uv = _vfma(nb, s, (half / p, half / p, 0.0), ((half + 1.5) / p, (half + 1.5) / p, 0.0))

    quads = []
    for q, img in enumerate(mean_imgs):
        node = texel(img)
        rgb, alpha = node.outputs["Color"], node.outputs["Alpha"]
        for kk in range(k):
            tab = nb.image(tiles[kk, q], uv, interpolation="Linear")
            rgb = _vfma(nb, tab.outputs["Color"], coeffs[kk], rgb)
            alpha = nb.math("MULTIPLY_ADD", tab.outputs["Alpha"], coeffs[kk], alpha)
        quads.append((rgb, alpha))

    off = layout.offsets()
    lanes: dict[int, list] = {}

    def scalar(name):
        i = off[name]
        qq, lane = divmod(i, 4)
        if lane == 3:
            return quads[qq][1]
        if qq not in lanes:
            lanes[qq] = list(nb.separate(quads[qq][0]))
        return lanes[qq][lane]

    fade = None
    if view_fade > 0.0:   # as the closure shader: smoothly to 0 at the view horizon beyond the sampled views
        x = nb.math("MINIMUM", nb.math("DIVIDE", wz, view_fade), 1.0)
        fade = nb.math("MULTIPLY", nb.math("MULTIPLY", x, x), nb.math("SUBTRACT", 3.0, nb.math("MULTIPLY", x, 2.0)))

    def color(name):
        qq, lane = divmod(off[name], 4)
        assert lane == 0, name
        c = nb.vmath("MAXIMUM", quads[qq][0], (0.0, 0.0, 0.0))
        return c if fade is None else nb.vmath("SCALE", c, scale=fade)

    def tilted(prefix):
        d = nb.vmath("ADD", nb.vmath("SCALE", tr, scale=scalar(f"{prefix}_slope_x")),
                     nb.vmath("SCALE", bt, scale=scalar(f"{prefix}_slope_y")))
        return nb.vmath("NORMALIZE", nb.vmath("ADD", n, d))

    shaders = []
    for r in range(layout.ramps):
        normal = n if r == 0 else tilted(f"ramp{r}")
        node = nb.new("ShaderNodeBsdfDiffuse")
        nb.feed(node.inputs["Color"], color(f"ramp{r}_color"))
        node.inputs["Roughness"].default_value = 0.0
        nb.feed(node.inputs["Normal"], normal)
        shaders.append(node.outputs[0])
        # the ramp's flat part (closure_tables.ramp_to_closures): a diffuse Toon BSDF, 1 up to the angle
        # Size pi/2, falling linearly to 0 at the horizon (EEVEE renders it as a Diffuse BSDF)
        node = nb.new("ShaderNodeBsdfToon", component="DIFFUSE")
        nb.feed(node.inputs["Color"], color(f"ramp{r}_flat"))
        node.inputs["Size"].default_value = tables.flat_size
        node.inputs["Smooth"].default_value = 1.0 - tables.flat_size
        nb.feed(node.inputs["Normal"], normal)
        shaders.append(node.outputs[0])
    if layout.specular:
        node = nb.new("ShaderNodeBsdfAnisotropic", distribution="GGX")
        nb.feed(node.inputs["Color"], color("ggx_color"))
        nb.feed(node.inputs["Roughness"], scalar("ggx_roughness"))
        nb.feed(node.inputs["Anisotropy"], scalar("ggx_anisotropy"))
        node.inputs["Rotation"].default_value = 0.0
        nb.feed(node.inputs["Normal"], tilted("ggx"))
        nb.feed(node.inputs["Tangent"], tr)
        shaders.append(node.outputs[0])
    acc = shaders[0]
    for sh in shaders[1:]:
        add = nb.new("ShaderNodeAddShader")
        ng.links.new(acc, add.inputs[0])
        ng.links.new(sh, add.inputs[1])
        acc = add.outputs[0]
    ng.links.new(acc, gout.inputs["BSDF"])
    for node in ng.nodes:   # columns of 40 are unreadable for a group this size: spread them out
        node.location = (node.location[0] * 1.5, node.location[1])


def add_group_node(nt, group, mapping, tangent, bitangent, rotation: float, location=(300, -500)):
    """A group node of ``group`` in the material tree ``nt``, fed the material's mapping and frame nodes."""
    node = nt.nodes.new("ShaderNodeGroup")
    node.node_tree = group
    node.name = "NBTF Closure Nodes"
    node.label = "Closure node group (GPU, EEVEE)"
    node.location = location
    nt.links.new(mapping.outputs["Vector"], node.inputs["Vector"])
    nt.links.new(tangent.outputs["Tangent"], node.inputs["Tangent"])
    nt.links.new(bitangent.outputs["Normal"], node.inputs["Bitangent"])
    node.inputs["Rotation"].default_value = float(rotation)
    return node
