# SPDX-License-Identifier: GPL-3.0-or-later
"""The closure node group: closure mode without OSL (GPU Cycles, Cycles with OSL off, EEVEE).

It reads the asset's closure tables (``trainer.core.closure_tables``: closure mode's
lobe parameters as ``m(x) + sum_k c_k(x) B_k(wo)``) and feeds Cycles' SVM
closures, a Diffuse and a Toon BSDF per diffuse_ramp lobe and a GGX Glossy
BSDF, which the renderer lights like any other material. ``trainer.core.closure_tables.reflectance``
is its numpy twin.

Images (float, Non-Color, channel-packed alpha), in the form the nodes sum them
(``closure_tables.MixChain``: each quad's RGB lanes as a chain of Mix nodes,
``S <- mix(S, sigma_k B_k, t_k)``, its alpha lane as Math Multiply Adds):

* ``closure_mean{q}``: per texel, the chains' start (RGB) and the plain mean
  (alpha) of channel quad q; ``closure_mix{g}`` and ``closure_coeffs{g}``: the
  chain factors t_k and the alpha lanes' coefficients c_k / sigma_k,
  components 4g..4g+3. Read like the latent maps (the material's UV Map ->
  Mapping chain, its interpolation; with Linear the chains blend their
  factors, not the sums, between texel centres).
* ``closure_basis{k}_{q}``: the table of component k, channel quad q, times
  sigma_k, ``V + 2`` pixels square: the V x V grid plus a one-pixel border
  copied from the edge, so Linear interpolation at the grid's edge reads the
  edge value (:func:`basis_tiles`). One image a table, so every read takes the
  same coordinates.

Cost (docs/rendering.md, "Node costs"): under SVM on the CPU a Vector Math node
costs about 20 ns a shading point, a Mix node in Vector mode about 6, a Math
node 4-7, an image read about 16. So the vector arithmetic here is Mix nodes
(``Nodes.mix``, ``scaled``, ``dot``); one Vector Math cross product and the
three colour clamps remain.

View lookup: ``wo = (I.t, I.b, I.n)`` in the closure shader's tangent frame
(the UV tangent, the signed bitangent ``h (n x t)`` with the handedness of a
Normal Map node, flipped seen from behind), its stereographic point turned by
Rotation as two scalars; continuous grid index ``i = (s + 1) (V - 1) / 2``
(in [0, V - 1] without a clamp: |s| <= 1), read at pixel ``1 + i + 0.5`` of
each table with Linear interpolation: bilinear in the grid, continuous over
the disc.

Closures: per diffuse_ramp lobe a Diffuse BSDF and a diffuse Toon BSDF (Size
``flat_size``, Smooth ``1 - flat_size``: the ramp's flat part,
``closure_tables.ramp_to_closures``), and a GGX Glossy BSDF; the view fade
(where the asset's views stop short of the horizon) is one Mix Shader on
their sum.
"""

from __future__ import annotations

import bpy
import numpy as np

from ..trainer.core.asset_files import closure_tables_are_older
from ..trainer.core.closure_tables import ClosureTables, MixChain
from . import material_common as common
from .node_math import Nodes

GROUP_SUFFIX = "Closures (nodes)"
REEXPORT_HINT = ("re-export the asset with this version's trainer: `python -m trainer tables ASSET` adds them "
                 "(seconds, from the lobe decoder the asset holds; no source BTF needed)")


def tile_size(tables: ClosureTables) -> int:
    return tables.views + 2


def basis_tiles(tables: ClosureTables, chain: MixChain) -> dict[tuple[int, int], np.ndarray]:
    """(k, q) -> (V + 2, V + 2, 4) float32, row 0 = top (as ``material.ensure_image`` takes it): the table of
    component k for channel quad q, times the chain's factor ``sigma_k`` (``MixChain.of(tables)``), with its
    one-pixel edge border."""
    k, v, q = tables.rank, tables.views, tables.layout.n_quads
    sigma = chain.sigma
    b = (np.asarray(tables.basis, np.float64) * sigma[:, None, None, None]).astype(np.float32)
    b = b.reshape(k, v, v, q, 4)                                               # [k, iy, ix, quad, lane]
    # grid row iy = 0 is the bottom row of the image (Blender's pixel order), so flip for row 0 = top
    return {(kk, qq): np.flipud(np.pad(b[kk, :, :, qq], ((1, 1), (1, 1), (0, 0)), mode="edge"))
            for kk in range(k) for qq in range(q)}


def texel_maps(tables: ClosureTables, chain: MixChain) -> dict[str, list[np.ndarray]]:
    """The per-texel RGBA maps (row 0 = top) of ``chain`` (``MixChain.of(tables)``): ``mean`` (one per quad:
    the chains' start on RGB, the plain mean on alpha), ``mix`` (the chains' factors t_k) and ``coeffs`` (the
    alpha lanes' c_k / sigma_k), 4 components a map."""
    mean = chain.mean.astype(np.float32)
    h, w, k = chain.mix.shape

    def groups(a):
        out = []
        for g in range((k + 3) // 4):
            m = np.zeros((h, w, 4), np.float32)
            m[..., :min(4, k - 4 * g)] = a[..., 4 * g:4 * g + 4]
            out.append(m)
        return out

    return {"mean": [mean[..., 4 * q:4 * q + 4] for q in range(tables.layout.n_quads)],
            "mix": groups(chain.mix), "coeffs": groups(chain.plain)}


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
    chain = MixChain.of(tables)   # the texel maps and the tables' factors sigma_k, solved once
    maps = texel_maps(tables, chain)
    mean_imgs = [common.ensure_image(f"{base} closure_mean{q}", m, created, image_dir)
                 for q, m in enumerate(maps["mean"])]
    coeff_imgs = [common.ensure_image(f"{base} closure_coeffs{g}", m, created, image_dir)
                  for g, m in enumerate(maps["coeffs"])]
    mix_imgs = [common.ensure_image(f"{base} closure_mix{g}", m, created, image_dir)
                for g, m in enumerate(maps["mix"])]
    tiles = {kq: common.ensure_image(f"{base} closure_basis{kq[0]}_{kq[1]}", px, created, image_dir)
             for kq, px in basis_tiles(tables, chain).items()}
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

    _fill_group(ng, tables, mean_imgs, coeff_imgs, mix_imgs, tiles, interpolation,
                fade_limits(asset.sampling)[1])
    return ng


def _fill_group(ng, tables: ClosureTables, mean_imgs, coeff_imgs, mix_imgs, tiles, interpolation: str,
                view_fade: float = 0.0) -> None:
    """The group's nodes. Vector arithmetic is done with Mix nodes (``Nodes.mix``, ``scaled``, ``dot``: a third
    of a Vector Math node's cost), scalars with Math nodes; only the cross product stays a Vector Math node."""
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

    def components(imgs):
        out = []
        for img in imgs:
            node = texel(img)
            r, g, b = nb.separate(node.outputs["Color"])
            out += [r, g, b, node.outputs["Alpha"]]
        return out[:k]

    plain, mix = components(coeff_imgs), components(mix_imgs)

    # The closure shader's frame. Cycles' Tangent node already returns the UV tangent made orthogonal to the
    # shading normal and unit (svm_node_tangent), so t is its output. b = h (n x t) with the UV map's
    # handedness h (the sign of the signed bitangent, a tangent-space Normal Map of (0, 1, 0), against n x t),
    # flipped seen from behind. Rotation turns both about n; rather than turning vectors, the view's
    # coordinates and the slopes are turned as scalars.
    geo = nb.new("ShaderNodeNewGeometry")
    n = geo.outputs["Normal"]
    t = gin.outputs["Tangent"]
    nxt = nb.vmath("CROSS_PRODUCT", n, t)
    mirrored = nb.math("LESS_THAN", nb.dot(nxt, gin.outputs["Bitangent"]), 0.0)
    handed = nb.math("MULTIPLY", nb.math("MULTIPLY_ADD", mirrored, -2.0, 1.0),
                     nb.math("MULTIPLY_ADD", geo.outputs["Backfacing"], -2.0, 1.0))
    b = nb.scaled(nxt, handed)
    cr = nb.math("COSINE", gin.outputs["Rotation"])
    sr = nb.math("SINE", gin.outputs["Rotation"])
    nsr = nb.math("MULTIPLY", sr, -1.0)

    def turned(x, y):
        """(x, y) in the turned frame (t_r = cr t - sr b, b_r = cr b + sr t) -> along (t, b)."""
        return (nb.math("MULTIPLY_ADD", x, cr, nb.math("MULTIPLY", y, sr)),
                nb.math("MULTIPLY_ADD", y, cr, nb.math("MULTIPLY", x, nsr)))

    # view -> stereographic point s in the turned frame -> table coordinates (the same in every table)
    inc = geo.outputs["Incoming"]
    x, y = nb.dot(inc, t), nb.dot(inc, b)
    wz = nb.math("MAXIMUM", nb.dot(inc, n), 0.0)
    inv = nb.math("DIVIDE", 1.0, nb.math("ADD", wz, 1.0))
    half = (v - 1) / 2.0
    kx = nb.math("MULTIPLY", cr, half / p)
    ks = nb.math("MULTIPLY", sr, half / p)
    nks = nb.math("MULTIPLY", nsr, half / p)
    # s_r = (cr x - sr y, sr x + cr y) / (1 + wz); |s_r| <= 1 (t, b, n orthonormal, wz >= 0), so the index
    # (s + 1) (V - 1) / 2 lies in [0, V - 1] without a clamp (a rounding step beyond reads the edge copy)
    off = (half + 1.5) / p
    u = nb.math("MULTIPLY_ADD", nb.math("MULTIPLY_ADD", x, kx, nb.math("MULTIPLY", y, nks)), inv, off)
    w = nb.math("MULTIPLY_ADD", nb.math("MULTIPLY_ADD", x, ks, nb.math("MULTIPLY", y, kx)), inv, off)
    uv = nb.combine(u, w, 0.0)

    quads = []
    for q, img in enumerate(mean_imgs):
        node = texel(img)
        rgb, alpha = node.outputs["Color"], node.outputs["Alpha"]
        for kk in range(k):
            tab = nb.image(tiles[kk, q], uv, interpolation="Linear")
            rgb = nb.mix(rgb, tab.outputs["Color"], mix[kk])
            alpha = nb.math("MULTIPLY_ADD", tab.outputs["Alpha"], plain[kk], alpha)
        quads.append((rgb, alpha))

    offsets = layout.offsets()
    lanes: dict[int, list] = {}

    def scalar(name):
        qq, lane = divmod(offsets[name], 4)
        if lane == 3:
            return quads[qq][1]
        if qq not in lanes:
            lanes[qq] = list(nb.separate(quads[qq][0]))
        return lanes[qq][lane]

    def color(name):
        qq, lane = divmod(offsets[name], 4)
        assert lane == 0, name
        return nb.vmath("MAXIMUM", quads[qq][0], (0.0, 0.0, 0.0))

    def tilted(prefix):
        """normalize(n + a t_r + c b_r) up to its length (the closures normalize their Normal): n + a' t + c' b
        in three Mix nodes, (n + a' t) / 2 then 2/3 of it plus c' b / 3."""
        a, c = turned(scalar(f"{prefix}_slope_x"), scalar(f"{prefix}_slope_y"))
        return nb.mix(nb.mix(n, nb.scaled(t, a), 0.5), nb.scaled(b, c), 1.0 / 3.0)

    shaders = []
    for r in range(layout.ramps):
        normal = None if r == 0 else tilted(f"ramp{r}")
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
        # t_r = cr t - sr b, up to its length (the closure takes only its direction about the normal)
        nb.feed(node.inputs["Tangent"], nb.mix(nb.scaled(t, cr), nb.scaled(b, nsr), 0.5))
        shaders.append(node.outputs[0])
    acc = shaders[0]
    for sh in shaders[1:]:
        add = nb.new("ShaderNodeAddShader")
        ng.links.new(acc, add.inputs[0])
        ng.links.new(sh, add.inputs[1])
        acc = add.outputs[0]
    if view_fade > 0.0:   # as the closure shader: smoothly to 0 at the view horizon beyond the sampled views
        xf = nb.math("MINIMUM", nb.math("MULTIPLY", wz, 1.0 / view_fade), 1.0)
        fade = nb.math("MULTIPLY", nb.math("MULTIPLY", xf, xf), nb.math("MULTIPLY_ADD", xf, -2.0, 3.0))
        # every closure's weight times the fade: a Mix Shader towards nothing (its weight, not three colours)
        mixs = nb.new("ShaderNodeMixShader")
        nb.feed(mixs.inputs["Fac"], nb.math("SUBTRACT", 1.0, fade))
        ng.links.new(acc, mixs.inputs[1])
        acc = mixs.outputs[0]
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
