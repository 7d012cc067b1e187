# SPDX-License-Identifier: GPL-3.0-or-later
"""The closure node group: closure mode without OSL (GPU Cycles, Cycles with OSL off, EEVEE).

It reads the asset's closure tables (``trainer.core.closure_tables``: closure mode's
lobe parameters as ``m(x) + sum_k c_k(x) B_k(wo)``) and feeds Cycles' SVM
closures, a Diffuse and a Toon BSDF per diffuse_ramp lobe and a GGX Glossy
BSDF, which the renderer lights like any other material. ``trainer.core.closure_tables.reflectance``
is its numpy twin.

Images (float, Non-Color, channel-packed alpha), in the form the nodes sum them
(``closure_tables.MixChain``: every channel a chain of Mix nodes,
``S <- mix(S, sigma_k B_k, t_k)``, a quad's RGB lanes in Vector Mixes, its
alpha lane in Float Mixes):

* ``closure_mean{q}``: per texel, the chains' start for channel quad q;
  ``closure_mix{g}``: the chain factors t_k, components 4g..4g+3 (one set for
  every channel). Read like the latent maps (the material's UV Map ->
  Mapping chain, its interpolation; with Linear the chains blend their
  factors, not the sums, between texel centres).
* ``closure_basis{k}_{q}``: the table of component k, channel quad q, times
  sigma_k, ``V + 2`` pixels square: the V x V grid plus a one-pixel border
  copied from the edge, so Linear interpolation at the grid's edge reads the
  edge value (:func:`basis_tiles`). One image a table, so every read takes the
  same coordinates. A quad of scalars only whose tables fit in fewer images
  (:func:`packed_quads`: ramps = 1 with GGX ends in one scalar, ggx_slope_y)
  has them packed lane after lane, ``closure_basis_p_{q}_{j}``.

Cost (docs/rendering.md, "Node costs"): under SVM on the CPU a Vector Math node
costs about 20 ns a shading point, a Mix node in Vector mode about 6, a Math
node 4-7, an image read about 16. So the vector arithmetic here is Mix nodes
(``Nodes.mix``, ``mixf``, ``scaled``, ``third_dot``); one Vector Math cross
product remains, and an Add for the turned GGX tangent, which Cycles folds
away with Rotation 0 (as it folds every rotation step here). The colours need
no clamp at 0: Cycles and EEVEE clamp closure colours themselves (see
``color`` in :func:`_fill_group`).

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
(where the asset's views stop short of the horizon) scales their colours.
"""

from __future__ import annotations

import bpy
import numpy as np

from ..trainer.core.asset_files import closure_tables_are_older
from ..trainer.core.closure_tables import ClosureTables, MixChain
from . import material_common as common
from .node_math import Nodes

GROUP_SUFFIX = "Closures (nodes)"
EEVEE_SUFFIX = "Closures (nodes, EEVEE)"
REEXPORT_HINT = ("re-export the asset with this version's trainer: `python -m trainer tables ASSET` adds them "
                 "(seconds, from the lobe decoder the asset holds; no source BTF needed)")


def tile_size(tables: ClosureTables) -> int:
    return tables.views + 2


def atlas_shape(tables: ClosureTables) -> tuple[int, int]:
    """(columns, rows) of tiles in every table image: one tile a cluster, cluster j at column ``j % columns``,
    row ``j // columns`` from the bottom."""
    m = tables.n_clusters
    cols = int(np.ceil(np.sqrt(m)))
    return cols, -(-m // cols)


def _lanes(layout) -> dict[int, list[bool]]:
    """quad -> which of its 4 lanes hold a channel."""
    lanes: dict[int, list[bool]] = {}
    i = 0
    for name, width in layout.channels():
        for j in range(width):
            q, lane = divmod(i + j, 4)
            lanes.setdefault(q, [False] * 4)[lane] = name != "unused"
        i += width
    return lanes


def packed_quads(tables: ClosureTables) -> dict[int, int]:
    """quad -> its used lanes u, for the quads of scalars only (no colour) whose K tables of u lanes fit in
    fewer images packed lane after lane (``ceil(K u / 4) < K``): with 4 components, ramps = 1 with GGX ends in
    a quad of one scalar (ggx_slope_y), whose 4 tables are then one image, not 4 (an image read costs about as
    much as four Mix nodes, docs/rendering.md "Node costs")."""
    k = tables.rank
    colours = {tables.layout.offsets()[name] // 4 for name, w in tables.layout.channels() if w == 3}
    out = {}
    for q, used in _lanes(tables.layout).items():
        u = sum(used)
        if q not in colours and 0 < u and used[:u] == [True] * u and -(-k * u // 4) < k:
            out[q] = u
    return out


def _free_lanes(tables: ClosureTables) -> list[tuple[str, int, int]]:
    return [("mean", q, lane) for q, used in sorted(_lanes(tables.layout).items()) for lane in range(4)
            if not used[lane]]


def mix_places(tables: ClosureTables) -> list[tuple[str, int, int]]:
    """Where the chain factor t_k of each component k lies: ``("mean", q, lane)``, a lane of the mean map of
    quad q that holds no channel (ramps = 1 with GGX leaves 3 such lanes), else ``("mix", g, lane)``."""
    free = _free_lanes(tables)
    rest = [("mix", i // 4, i % 4) for i in range(max(tables.rank - len(free), 0))]
    return (free + rest)[:tables.rank]


def tile_places(tables: ClosureTables, interpolation: str) -> list[tuple[str, int, int]]:
    """Where each texel's tile centre (u, v) lies (none with one cluster): read Closest, so in the mean maps'
    free lanes after the chain factors when the material reads its maps Closest (the default) and two are
    left, saving an image read; else in a map of its own, ``("tile", 0, lane)``, read Closest whatever the
    material's interpolation (a blend of two tiles' centres points between them)."""
    if tables.n_clusters == 1:
        return []
    free = _free_lanes(tables)[tables.rank:]
    if interpolation == "Closest" and len(free) >= 2:
        return free[:2]
    return [("tile", 0, 0), ("tile", 0, 1)]


def basis_tiles(tables: ClosureTables, chain: MixChain) -> dict[tuple, np.ndarray]:
    """Image key -> float32 RGBA atlas, row 0 = top (as ``material.ensure_image`` takes it): the tables times
    the chain's factors ``sigma_k`` (``MixChain.of(tables)``), a tile of ``V + 2`` pixels square a cluster
    (:func:`atlas_shape`), each with a one-pixel border copied from its edge. Key ``(k, q)``: component k of
    channel quad q; ``("p", q, j)``: image j of a packed quad q (:func:`packed_quads`), whose lane ``i % 4``
    of image ``i // 4`` holds component ``i // u``, lane ``i % u``."""
    m, k, v, q = tables.n_clusters, tables.rank, tables.views, tables.layout.n_quads
    p = tile_size(tables)
    cols, rows = atlas_shape(tables)
    b = (np.asarray(tables.basis, np.float64) * chain.sigma[None, :, None, None, None]).astype(np.float32)
    b = b.reshape(m, k, v, v, q, 4)                                         # [m, k, iy, ix, quad, lane]

    def atlas(px):
        """(M, V, V, 4) grids -> the atlas; grid row iy = 0 is a tile's bottom row (Blender's pixel order),
        built bottom-up and flipped for row 0 = top."""
        out = np.zeros((rows * p, cols * p, 4), np.float32)
        for j in range(m):
            r, c = divmod(j, cols)
            out[r * p:(r + 1) * p, c * p:(c + 1) * p] = np.pad(px[j], ((1, 1), (1, 1), (0, 0)), mode="edge")
        return np.flipud(out)

    packed = packed_quads(tables)
    out = {(kk, qq): atlas(b[:, kk, :, :, qq]) for kk in range(k) for qq in range(q) if qq not in packed}
    for qq, u in packed.items():
        for j in range(-(-k * u // 4)):
            px = np.zeros((m, v, v, 4), np.float32)
            for lane in range(4):
                i = 4 * j + lane
                if i < k * u:
                    px[..., lane] = b[:, i // u, :, :, qq, i % u]
            out["p", qq, j] = atlas(px)
    return out


def tile_name(key: tuple) -> str:
    """The image name of a :func:`basis_tiles` key."""
    return f"closure_basis_p_{key[1]}_{key[2]}" if key[0] == "p" else f"closure_basis{key[0]}_{key[1]}"


def texel_maps(tables: ClosureTables, chain: MixChain, interpolation: str = "Closest") -> dict[str, list[np.ndarray]]:
    """The per-texel RGBA maps (row 0 = top) of ``chain`` (``MixChain.of(tables)``): ``mean`` (one per quad:
    the chains' start, and in its free lanes the factors t_k :func:`mix_places` puts there), ``mix`` (the
    other factors, 4 a map) and ``tile`` (a map of its own, or none: :func:`tile_places`) with where the centre
    of each texel's tile lies in the atlases (:func:`atlas_shape`), as fractions of the atlas (the nodes add
    the view's offset from it)."""
    mean = chain.mean.astype(np.float32)
    h, w, k = chain.mix.shape
    means = [mean[..., 4 * q:4 * q + 4].copy() for q in range(tables.layout.n_quads)]
    places = mix_places(tables)
    mix = [np.zeros((h, w, 4), np.float32) for _ in range(sum(1 for pl in places if pl[0] == "mix" and pl[2] == 0))]
    for kk, (where, i, lane) in enumerate(places):
        (means if where == "mean" else mix)[i][..., lane] = chain.mix[..., kk]
    out = {"mean": means, "mix": mix, "tile": []}
    tplaces = tile_places(tables, interpolation)
    if tplaces:
        cols, rows = atlas_shape(tables)
        cl = np.asarray(tables.clusters)
        p = tile_size(tables)
        inner = (tables.views - 1) / 2.0 + 1.5   # a tile's centre, in pixels (the grid index's offset)
        centre = (((cl % cols) * p + inner) / (cols * p), ((cl // cols) * p + inner) / (rows * p))
        if tplaces[0][0] == "tile":
            out["tile"] = [np.zeros((h, w, 4), np.float32)]
        for (where, i, lane), value in zip(tplaces, centre):
            (out["tile"] if where == "tile" else means)[i][..., lane] = value
    return out


def group_name(asset, eevee: bool = False) -> str:
    return f"{common.PREFIX} {asset.name} {EEVEE_SUFFIX if eevee else GROUP_SUFFIX}"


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
    """The images and the node groups (reused and overwritten when they exist): ``(group, eevee_group)``.
    Inputs: ``Vector`` (texel coordinates), ``Tangent``, ``Bitangent``, ``Rotation``; output ``BSDF``.

    ``eevee_group`` (None with one cluster) reads the table atlases Closest, the nearest grid view: EEVEE
    filters a Linear image read with mipmaps, and where a texel's tile jumps (a cluster boundary) the
    screen-space derivative is the atlas' width, so it read a blur of every tile (the scene test's sun scene:
    relative RMSE 0.93 against EEVEE's Principled BSDF; 0.06 read Closest). The material feeds it to an
    EEVEE-only Material Output (``material_nodes.build_closure_nodes``)."""
    tables = check_tables(asset)
    base = f"{common.PREFIX} {asset.name}"
    chain = MixChain.of(tables)   # the texel maps and the tables' factors sigma_k, solved once
    maps = texel_maps(tables, chain, interpolation)
    mean_imgs = [common.ensure_image(f"{base} closure_mean{q}", m, created, image_dir)
                 for q, m in enumerate(maps["mean"])]
    mix_imgs = [common.ensure_image(f"{base} closure_mix{g}", m, created, image_dir)
                for g, m in enumerate(maps["mix"])]
    tile_imgs = [common.ensure_image(f"{base} closure_tile", m, created, image_dir) for m in maps["tile"]]
    tiles = {key: common.ensure_image(f"{base} {tile_name(key)}", px, created, image_dir)
             for key, px in basis_tiles(tables, chain).items()}
    from ..trainer.core.decoder import fade_limits  # noqa: PLC0415

    groups = []
    for eevee in (False, True):
        if eevee and tables.n_clusters == 1:
            groups.append(None)
            continue
        name = group_name(asset, eevee)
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
        _fill_group(ng, tables, mean_imgs, mix_imgs, tile_imgs, tiles, interpolation,
                    fade_limits(asset.sampling)[1], "Closest" if eevee else "Linear")
        groups.append(ng)
    return groups[0], groups[1]


def _fill_group(ng, tables: ClosureTables, mean_imgs, mix_imgs, tile_imgs, tiles, interpolation: str,
                view_fade: float = 0.0, table_interpolation: str = "Linear") -> None:
    """The group's nodes. Vector arithmetic is done with Mix nodes (``Nodes.mix``, ``scaled``, ``third_dot``: a
    third of a Vector Math node's cost), scalars with Math nodes; the cross product stays a Vector Math node,
    and the turned GGX tangent's Add (folded away with Rotation 0)."""
    nb = Nodes(ng)
    gin = nb.new("NodeGroupInput")
    gout = nb.new("NodeGroupOutput")
    layout = tables.layout
    k, v = tables.rank, tables.views
    p = tile_size(tables)

    def texel(img, how=interpolation):
        node = nb.new("ShaderNodeTexImage", image=img, interpolation=how, extension="REPEAT")
        nb.feed(node.inputs["Vector"], gin.outputs["Vector"])
        return node

    # the per-texel maps, each read once (a tile map Closest: a blend of two tiles' centres points between
    # them); a map's lanes separated where a chain factor or the tile centre lies in them
    mean_nodes = [texel(img) for img in mean_imgs]
    mix_nodes = [texel(img) for img in mix_imgs]
    tile_nodes = [texel(img, "Closest") for img in tile_imgs]
    lane_socks: dict[tuple[str, int], list] = {}

    def lane_of(where, i, lane):
        node = {"mean": mean_nodes, "mix": mix_nodes, "tile": tile_nodes}[where][i]
        if lane == 3:
            return node.outputs["Alpha"]
        if (where, i) not in lane_socks:
            lane_socks[where, i] = list(nb.separate(node.outputs["Color"]))
        return lane_socks[where, i][lane]

    mix = [lane_of(*place) for place in mix_places(tables)]

    # The closure shader's frame. Cycles' Tangent node already returns the UV tangent made orthogonal to the
    # shading normal and unit (svm_node_tangent), so t is its output. b = h (n x t) with the UV map's
    # handedness h (the sign of the signed bitangent, a tangent-space Normal Map of (0, 1, 0), against n x t),
    # flipped seen from behind. Rotation turns both about n; rather than turning vectors, the view's
    # coordinates and the slopes are turned as scalars.
    geo = nb.new("ShaderNodeNewGeometry")
    n = geo.outputs["Normal"]
    t = gin.outputs["Tangent"]
    nxt = nb.vmath("CROSS_PRODUCT", n, t)
    # h = +1 where the UV map is not mirrored (nxt . B >= 0) and the face is seen from the front, or mirrored
    # and seen from behind: Compare (epsilon 1/2) of the two 0 / 1 flags
    mirrored = nb.math("LESS_THAN", nb.third_dot(nxt, gin.outputs["Bitangent"]), 0.0)
    same = nb.math("COMPARE", mirrored, geo.outputs["Backfacing"], 0.5)
    b = nb.scaled(nxt, nb.math("MULTIPLY_ADD", same, 2.0, -1.0))
    cr = nb.math("COSINE", gin.outputs["Rotation"])
    sr = nb.math("SINE", gin.outputs["Rotation"])
    nsr = nb.math("MULTIPLY", sr, -1.0)

    def rotated(x, y, s, ns):
        """``(cr x + s y, cr y + ns x)``: with ``(sr, nsr)`` from the turned frame (t_r = cr t - sr b,
        b_r = cr b + sr t) to along (t, b), with ``(nsr, sr)`` back. Multiplications and an Add, which Cycles
        folds away with Rotation 0 (x * 1, y * 0, + 0), not Multiply Adds."""
        return (nb.math("ADD", nb.math("MULTIPLY", x, cr), nb.math("MULTIPLY", y, s)),
                nb.math("ADD", nb.math("MULTIPLY", y, cr), nb.math("MULTIPLY", x, ns)))

    # view -> stereographic point s in the turned frame -> table coordinates (the same in every table). The
    # view's coordinates are thirds (Nodes.third_dot); the factor 3 goes into the constants.
    inc = geo.outputs["Incoming"]
    x3, y3 = nb.third_dot(inc, t), nb.third_dot(inc, b)
    wz3 = nb.math("MAXIMUM", nb.third_dot(inc, n), 0.0)
    half = (v - 1) / 2.0
    # s_r = (cr x - sr y, sr x + cr y) / (1 + wz); |s_r| <= 1 (t, b, n orthonormal, wz >= 0), so the index
    # (s + 1) (V - 1) / 2 lies in [0, V - 1] without a clamp (a rounding step beyond reads the edge copy)
    off = (half + 1.5) / p
    # with clusters the tables are atlases: the texel's tile centre plus the coordinates within a tile scaled
    # to the atlas
    cols, rows = atlas_shape(tables)
    places = tile_places(tables, interpolation)
    if places:   # the tile's centre (texel_maps)
        off_u, off_w = (lane_of(*pl) for pl in places)
    else:
        off_u, off_w = off, off
    den = nb.math("MULTIPLY_ADD", wz3, 3.0, 1.0)   # 1 + wz
    qu = nb.math("DIVIDE", 3.0 * half / (p * cols), den)
    qw = qu if rows == cols else nb.math("DIVIDE", 3.0 * half / (p * rows), den)
    xr, yr = rotated(x3, y3, nsr, sr)   # s_r's coordinates, thirds
    uv = nb.combine(nb.math("MULTIPLY_ADD", xr, qu, off_u), nb.math("MULTIPLY_ADD", yr, qw, off_w), 0.0)

    # each channel m + sum_k c_k B_k as a chain of Mix nodes (closure_tables.MixChain): a quad's RGB lanes in
    # one Vector Mix a table, its alpha and a packed quad's lanes in Float Mixes
    packed = packed_quads(tables)
    used = _lanes(layout)
    quads: dict[int, tuple] = {}
    packed_lanes: dict[int, list] = {}
    for q, node in enumerate(mean_nodes):
        if q in packed:
            nu = packed[q]
            vals = []
            for j in range(-(-k * nu // 4)):
                tab = nb.image(tiles["p", q, j], uv, interpolation=table_interpolation)
                vals += [*nb.separate(tab.outputs["Color"]), tab.outputs["Alpha"]]
            chains = []
            for lane in range(nu):
                acc = lane_of("mean", q, lane)
                for kk in range(k):
                    acc = nb.mixf(acc, vals[kk * nu + lane], mix[kk])
                chains.append(acc)
            packed_lanes[q] = chains
            continue
        rgb, alpha = node.outputs["Color"], node.outputs["Alpha"]
        for kk in range(k):
            tab = nb.image(tiles[kk, q], uv, interpolation=table_interpolation)
            rgb = nb.mix(rgb, tab.outputs["Color"], mix[kk])
            if used[q][3]:
                alpha = nb.mixf(alpha, tab.outputs["Alpha"], mix[kk])
        quads[q] = (rgb, alpha)

    offsets = layout.offsets()
    lanes: dict[int, list] = {}

    def scalar(name):
        qq, lane = divmod(offsets[name], 4)
        if qq in packed_lanes:
            return packed_lanes[qq][lane]
        if lane == 3:
            return quads[qq][1]
        if qq not in lanes:
            lanes[qq] = list(nb.separate(quads[qq][0]))
        return lanes[qq][lane]

    fade = None
    if view_fade > 0.0:   # as the closure shader: smoothly to 0 at the view horizon beyond the sampled views
        node = nb.new("ShaderNodeMapRange", data_type="FLOAT", interpolation_type="SMOOTHSTEP")
        nb.feed(node.inputs["Value"], wz3)   # smoothstep(0, view_fade, wz): decoder.smooth_fade in one node
        node.inputs["From Min"].default_value = 0.0
        node.inputs["From Max"].default_value = float(view_fade) / 3.0
        fade = node.outputs["Result"]

    def color(name):
        """The colour times the view fade: every closure's colour scaled is the closures scaled, for a Mix node
        a colour instead of a Mix Shader (about 90 ns). No clamp at 0: Cycles (kernel/closure/alloc.h,
        bsdf_alloc: "No negative weights allowed") and EEVEE (its BSDF nodes' ``max(color, 0)``) clamp a
        closure's colour themselves (test_node_group_clamps_colours_that_dip_below_zero), and the fade is
        >= 0."""
        qq, lane = divmod(offsets[name], 4)
        assert lane == 0, name
        return quads[qq][0] if fade is None else nb.scaled(quads[qq][0], fade)

    def tilted(prefix):
        """normalize(n + a t_r + c b_r) up to its length (the closures normalize their Normal): n + a' t + c' b
        in three Mix nodes, (n + a' t) / 2 then 2/3 of it plus c' b / 3."""
        a, c = rotated(scalar(f"{prefix}_slope_x"), scalar(f"{prefix}_slope_y"), sr, nsr)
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
        # t_r = cr t - sr b (the closure takes only its direction about the normal): a Vector Math Add, which
        # Cycles folds to t with Rotation 0 (t * 1 + b * 0)
        nb.feed(node.inputs["Tangent"], nb.vmath("ADD", nb.scaled(t, cr), nb.scaled(b, nsr)))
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


def add_group_node(nt, group, mapping, tangent, bitangent, rotation: float, location=(300, -500),
                   eevee: bool = False):
    """A group node of ``group`` in the material tree ``nt``, fed the material's mapping and frame nodes."""
    node = nt.nodes.new("ShaderNodeGroup")
    node.node_tree = group
    node.name = "NBTF Closure Nodes EEVEE" if eevee else "NBTF Closure Nodes"
    node.label = "Closure node group (EEVEE: nearest table view)" if eevee else "Closure node group (GPU, EEVEE)"
    node.location = location
    nt.links.new(mapping.outputs["Vector"], node.inputs["Vector"])
    nt.links.new(tangent.outputs["Tangent"], node.inputs["Tangent"])
    nt.links.new(bitangent.outputs["Normal"], node.inputs["Bitangent"])
    node.inputs["Rotation"].default_value = float(rotation)
    return node
