# SPDX-License-Identifier: GPL-3.0-or-later
"""The PCA fallback: a node group of plain shader nodes (SVM: GPU Cycles and EEVEE capable, no OSL).

Representation:

* Coefficient maps: ``ceil(k / 4)`` RGBA float images (coefficients 4g..4g+3),
  Closest, Non-Color, packed; plus the whitening ``stats_mean`` / ``stats_std``.
* The PCA mean and basis, resampled onto a regular ``n x n`` grid in the
  stereographic disc for the light direction and the same grid for the view
  direction (:func:`grid_directions`; grid points outside the unit disc are
  projected onto the horizon), by the trainer's own interpolation
  (``trainer.reconstruct.pca_at_directions``). Stored as one float atlas
  image (:func:`atlas_pixels`): tile ``j`` (0 = mean, 1..k = basis vectors)
  is ``n^2 x n^2`` pixels, tiles stacked upwards; inside a tile pixel
  ``(x, y) = (lx + n * vx, ly + n * vy)`` holds configuration (light grid point
  ``(lx, ly)``, view grid point ``(vx, vy)``) as RGB.
* Lookup: the nearest grid point (``floor(i + 0.5)`` of the continuous grid
  index, Closest interpolation): one texture read per component and light.
  :func:`grid_reference` is the numpy twin of the node group, and at grid
  directions it equals the numpy PCA reconstruction (``trainer.reconstruct``).

Lighting modes (like the OSL shader; see ``osl.generator``): ``key_lights``
(sun and point lights, no shadows) -> emission ``sum f_cos E`` plus the ambient
diffuse closure; ``key_closure`` -> ``(pi f(wi_key, wo)) * diffuse`` plus an
ambient emission. Spot and area lights are not supported by the fallback.

The numpy functions here do not need bpy (it is imported inside the builders).
"""

from __future__ import annotations

import math

import numpy as np

from ..osl import generator
from ..trainer.decoder import horizon_mask, stereographic
from ..trainer.preprocess import LOG_EPS, LOG_MAX, LOG_MIN, Whitening

DEFAULT_GRID = 9  # odd: the grid holds the normal direction exactly
PCA_KINDS = ("sun", "point")


# -- numpy side -------------------------------------------------------------------------------

def grid_stereo(n: int) -> np.ndarray:
    return np.linspace(-1.0, 1.0, int(n))


def grid_directions(n: int) -> np.ndarray:
    """(n * n, 3) unit directions of the grid points, index ``iy * n + ix`` (x fastest)."""
    s = grid_stereo(n)
    sx, sy = np.meshgrid(s, s, indexing="xy")
    sx, sy = sx.reshape(-1), sy.reshape(-1)
    r = np.sqrt(sx ** 2 + sy ** 2)
    scale = np.where(r > 1.0, 1.0 / np.maximum(r, 1e-12), 1.0)
    sx, sy = sx * scale, sy * scale
    r2 = sx ** 2 + sy ** 2
    return np.stack([2 * sx, 2 * sy, 1.0 - r2], axis=1) / (1.0 + r2)[:, None]


def grid_index(dirs: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Nearest grid point (ix, iy) of tangent-space directions (..., 3)."""
    s = stereographic(dirs)
    i = np.floor((s + 1.0) * (n - 1) / 2.0 + 0.5)
    i = np.clip(i, 0, n - 1).astype(np.int64)
    return i[..., 0], i[..., 1]


def resample_basis(asset, n: int = DEFAULT_GRID) -> np.ndarray:
    """(k + 1, n*n lights, n*n views, 3) float32: [0] the PCA mean, [1:] the basis, on the grid."""
    # trainer.reconstruct -> trainer.interpolate needs scipy, which Blender does not ship: import late
    from ..trainer import reconstruct as trainer_reconstruct  # noqa: PLC0415

    dirs = grid_directions(n)
    m = dirs.shape[0]
    wi = np.repeat(dirs, m, axis=0)  # light index major
    wo = np.tile(dirs, (m, 1))
    mean, basis = trainer_reconstruct.pca_at_directions(asset, wi, wo)
    out = np.concatenate([mean[None], basis], axis=0).reshape(-1, m, m, 3)
    return out.astype(np.float32)


def atlas_pixels(grid: np.ndarray, n: int) -> np.ndarray:
    """The atlas as (H, W, 4) float32 in Blender pixel order (row 0 = bottom)."""
    comps = grid.shape[0]
    t = n * n
    g = grid.reshape(comps, n, n, n, n, 3)  # (j, ly, lx, vy, vx, c)
    # row y = ly + n * vy, column x = lx + n * vx
    tile = g.transpose(0, 3, 1, 4, 2, 5).reshape(comps, t, t, 3)  # (j, vy, ly, vx, lx, c)
    out = np.ones((comps * t, t, 4), np.float32)
    out[..., :3] = tile.reshape(comps * t, t, 3)
    return out


def grid_reference(asset, grid: np.ndarray, n: int, wi: np.ndarray, wo: np.ndarray) -> np.ndarray:
    """Linear RGB (H, W, 3) the node group computes (before E and the cosine), directions (3,) or (H, W, 3)."""
    H, W, k = asset.pca_coeffs.shape
    wi = np.broadcast_to(np.asarray(wi, np.float64), (H, W, 3)).reshape(-1, 3)
    wo = np.broadcast_to(np.asarray(wo, np.float64), (H, W, 3)).reshape(-1, 3)
    lx, ly = grid_index(wi, n)
    vx, vy = grid_index(wo, n)
    li, vi = ly * n + lx, vy * n + vx
    comps = grid[:, li, vi].astype(np.float64)  # (k+1, N, 3)
    c = asset.pca_coeffs.reshape(-1, k).astype(np.float64)
    y = comps[0] + np.einsum("nk,knc->nc", c, comps[1:])
    wh = Whitening(asset.whitening.mean.reshape(-1, 3), asset.whitening.std.reshape(-1, 3))
    lin = wh.inverse(y[:, None, :])[:, 0, :].astype(np.float64)
    return (lin * horizon_mask(wi, wo)[:, None]).reshape(H, W, 3)


# -- bpy side -------------------------------------------------------------------------------

class _Nodes:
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


def _build_group(asset, lights, mode, uv_scale, uv_map, rotation, images, atlas_img, n, name):
    import bpy  # noqa: PLC0415

    ng = bpy.data.node_groups.get(name)
    if ng is None:
        ng = bpy.data.node_groups.new(name, "ShaderNodeTree")
    ng.nodes.clear()
    ng.interface.clear()
    ng.interface.new_socket("BSDF", in_out="OUTPUT", socket_type="NodeSocketShader")
    ng.interface.new_socket("Rotation", in_out="INPUT", socket_type="NodeSocketFloat")
    ng.interface.new_socket("AmbientStrength", in_out="INPUT", socket_type="NodeSocketFloat")
    kinds = []
    for i, lo in enumerate(lights):
        kind = {"SUN": "sun", "POINT": "point"}[lo.data.type]
        kinds.append(kind)
        for role, sock_name in generator.light_sockets(i, kind).items():
            stype = "NodeSocketColor" if role == "color" else "NodeSocketVector"
            ng.interface.new_socket(sock_name, in_out="INPUT", socket_type=stype)
    nb = _Nodes(ng)
    gin = nb.new("NodeGroupInput")
    gout = nb.new("NodeGroupOutput")
    k = asset.pca_coeffs.shape[2]
    comps = k + 1
    t = n * n

    # texel coordinates and the maps
    uv = nb.new("ShaderNodeUVMap", uv_map=uv_map).outputs["UV"]
    mapping = nb.new("ShaderNodeMapping", vector_type="POINT")
    nb.feed(mapping.inputs["Vector"], uv)
    mapping.inputs["Scale"].default_value = (uv_scale[0], uv_scale[1], 1.0)
    nb.feed(mapping.inputs["Rotation"], nb.combine(0.0, 0.0, gin.outputs["Rotation"]))
    tex_uv = mapping.outputs["Vector"]
    coeffs = []
    for img in images["coeffs"]:
        node = nb.new("ShaderNodeTexImage", image=img, interpolation="Closest", extension="REPEAT")
        nb.feed(node.inputs["Vector"], tex_uv)
        sep = nb.new("ShaderNodeSeparateColor")
        nb.feed(sep.inputs[0], node.outputs["Color"])
        for c in range(3):
            coeffs.append(sep.outputs[c])
        coeffs.append(node.outputs["Alpha"])
    coeffs = coeffs[:k]
    stats = {}
    for key in ("mean", "std"):
        node = nb.new("ShaderNodeTexImage", image=images[key], interpolation="Closest", extension="REPEAT")
        nb.feed(node.inputs["Vector"], tex_uv)
        stats[key] = node.outputs["Color"]

    # tangent frame (n, t, b = n x t), rotated by Rotation about n
    geo = nb.new("ShaderNodeNewGeometry")
    nrm = geo.outputs["Normal"]
    tan = nb.new("ShaderNodeTangent", direction_type="UV_MAP", uv_map=uv_map).outputs["Tangent"]
    bit = nb.vmath("CROSS_PRODUCT", nrm, tan)
    cr = nb.math("COSINE", gin.outputs["Rotation"])
    sr = nb.math("SINE", gin.outputs["Rotation"])
    t_rot = nb.vmath("SUBTRACT", nb.vmath("SCALE", tan, scale=cr), nb.vmath("SCALE", bit, scale=sr))
    b_rot = nb.vmath("CROSS_PRODUCT", nrm, t_rot)

    def local(vec):
        return (nb.vmath("DOT_PRODUCT", vec, t_rot), nb.vmath("DOT_PRODUCT", vec, b_rot),
                nb.vmath("DOT_PRODUCT", vec, nrm))

    def grid_ij(comp_xyz):
        x, y, z = comp_xyz
        unit = nb.vmath("NORMALIZE", nb.combine(x, y, z))
        ux, uy, uz = nb.separate(unit)
        denom = nb.math("ADD", nb.math("MAXIMUM", uz, 0.0), 1.0)
        out = []
        for u in (ux, uy):
            s = nb.math("DIVIDE", u, denom)
            i = nb.math("FLOOR", nb.math("ADD", nb.math("MULTIPLY", nb.math("ADD", s, 1.0), (n - 1) / 2.0), 0.5))
            out.append(nb.math("MINIMUM", nb.math("MAXIMUM", i, 0.0), float(n - 1)))
        return out, uz

    wo_l = local(nb.vmath("NORMALIZE", geo.outputs["Incoming"]))
    (vx, vy), wo_z = grid_ij(wo_l)
    view_x = nb.math("MULTIPLY", vx, float(n))
    view_y = nb.math("MULTIPLY", vy, float(n))

    def light_value(wi_world):
        wi_l = local(wi_world)
        (lx, ly), wi_z = grid_ij(wi_l)
        u = nb.math("DIVIDE", nb.math("ADD", nb.math("ADD", lx, view_x), 0.5), float(t))
        y0 = nb.math("ADD", nb.math("ADD", ly, view_y), 0.5)
        acc = None
        for j in range(comps):
            v = nb.math("DIVIDE", nb.math("ADD", y0, float(j * t)), float(comps * t))
            col = nb.image(atlas_img, nb.combine(u, v, 0.0)).outputs["Color"]
            term = col if j == 0 else nb.vmath("SCALE", col, scale=coeffs[j - 1])
            acc = term if acc is None else nb.vmath("ADD", acc, term)
        # de-whiten and inverse log, per channel, as trainer.preprocess.inverse_log
        z = nb.vmath("ADD", nb.vmath("MULTIPLY", acc, stats["std"]), stats["mean"])
        chans = []
        for c in nb.separate(z):
            cl = nb.math("MINIMUM", nb.math("MAXIMUM", c, LOG_MIN), LOG_MAX)
            chans.append(nb.math("MAXIMUM", nb.math("SUBTRACT", nb.math("EXPONENT", cl), LOG_EPS), 0.0))
        value = nb.combine(*chans)
        mask = nb.math("MULTIPLY", nb.math("GREATER_THAN", wi_z, 0.0), nb.math("GREATER_THAN", wo_z, 0.0))
        value = nb.vmath("SCALE", value, scale=mask)
        f_cos = value if asset.cosine_included else nb.vmath("SCALE", value, scale=nb.math("MAXIMUM", wi_z, 0.0))
        return f_cos, wi_z

    pos = geo.outputs["Position"]
    radiance = None
    key_albedo = None
    for i, kind in enumerate(kinds):
        socks = generator.light_sockets(i, kind)
        color = gin.outputs[socks["color"]]
        if kind == "sun":
            wi_world = nb.vmath("NORMALIZE", gin.outputs[socks["direction"]])
            e = color
        else:
            to_light = nb.vmath("SUBTRACT", gin.outputs[socks["position"]], pos)
            wi_world = nb.vmath("NORMALIZE", to_light)
            d2 = nb.math("MAXIMUM", nb.vmath("DOT_PRODUCT", to_light, to_light), 1e-20)
            e = nb.vmath("SCALE", color, scale=nb.math("DIVIDE", generator.POINT_IRRADIANCE_FACTOR, d2))
        f_cos, wi_z = light_value(wi_world)
        if mode == "key_closure":
            key_albedo = nb.vmath("SCALE", f_cos, scale=nb.math(
                "DIVIDE", math.pi, nb.math("MAXIMUM", wi_z, generator.CLOSURE_COS_FLOOR)))
        else:
            contrib = nb.vmath("MULTIPLY", f_cos, e)
            radiance = contrib if radiance is None else nb.vmath("ADD", radiance, contrib)

    # ambient albedo from the texel's mean reflectance (as the OSL shader)
    factor = math.pi * (2.0 if asset.cosine_included else 1.0)
    amb = []
    for c in nb.separate(stats["mean"]):
        cl = nb.math("MINIMUM", nb.math("MAXIMUM", c, LOG_MIN), LOG_MAX)
        val = nb.math("MAXIMUM", nb.math("SUBTRACT", nb.math("EXPONENT", cl), LOG_EPS), 0.0)
        amb.append(nb.math("MINIMUM", nb.math("MAXIMUM", nb.math("MULTIPLY", val, factor), 0.0), 1.0))
    ambient = nb.vmath("SCALE", nb.combine(*amb), scale=nb.math("MAXIMUM", gin.outputs["AmbientStrength"], 0.0))

    def finite(vec):
        return nb.vmath("MINIMUM", nb.vmath("MAXIMUM", vec, (0.0, 0.0, 0.0)),
                        (generator.MAX_RADIANCE,) * 3)

    add = nb.new("ShaderNodeAddShader")
    if mode == "key_closure":
        main = nb.new("ShaderNodeBsdfDiffuse")
        nb.feed(main.inputs["Color"], finite(key_albedo))
        nb.feed(main.inputs["Normal"], nrm)
        amb_node = nb.new("ShaderNodeEmission")
        nb.feed(amb_node.inputs["Color"], ambient)
        amb_node.inputs["Strength"].default_value = 1.0
    else:
        main = nb.new("ShaderNodeEmission")
        nb.feed(main.inputs["Color"], finite(radiance))
        main.inputs["Strength"].default_value = 1.0
        amb_node = nb.new("ShaderNodeBsdfDiffuse")
        nb.feed(amb_node.inputs["Color"], ambient)
        nb.feed(amb_node.inputs["Normal"], nrm)
    ng.links.new(main.outputs[0], add.inputs[0])
    ng.links.new(amb_node.outputs[0], add.inputs[1])
    ng.links.new(add.outputs[0], gout.inputs["BSDF"])
    return ng


def build_pca_material(asset, obj, lights, mode="key_lights", scene=None, uv_scale=(1.0, 1.0), uv_map="UVMap",
                       rotation=0.0, ambient_strength=0.0, grid: int = DEFAULT_GRID):
    """The PCA fallback material (validated inputs come from ``material.build_material``)."""
    import bpy  # noqa: PLC0415

    from . import material as mat_mod  # noqa: PLC0415

    for lo in lights:
        if lo.data.type not in ("SUN", "POINT"):
            raise mat_mod.MaterialError(f"light {lo.name!r}: the PCA fallback supports sun and point lights, "
                                        f"not {lo.data.type.lower()}")
    if grid < 2 or grid > 33:
        raise mat_mod.MaterialError("PCA grid size must be between 2 and 33")
    try:
        basis_grid = resample_basis(asset, grid)
    except ImportError as exc:
        raise mat_mod.MaterialError(f"resampling the PCA basis needs {exc.name or 'scipy'}, which this Python "
                                    "lacks: resample with the trainer (python -m trainer) instead") from exc
    except Exception as exc:  # noqa: BLE001 (interpolation needs a valid sampling)
        raise mat_mod.MaterialError(f"cannot resample the PCA basis: {exc}") from exc
    if not np.all(np.isfinite(basis_grid)):
        raise mat_mod.MaterialError("the resampled PCA basis holds NaN or Inf")

    created: list = []
    k = asset.pca_coeffs.shape[2]
    base = f"{mat_mod.PREFIX} {asset.name}"
    images = {"coeffs": [mat_mod._ensure_image(f"{base} pca_coeffs{g}",
                                               mat_mod._rgba(asset.pca_coeffs[..., 4 * g:4 * g + 4], 0.0), created)
                         for g in range((k + 3) // 4)],
              "mean": mat_mod._ensure_image(f"{base} stats_mean", mat_mod._rgba(asset.whitening.mean), created),
              "std": mat_mod._ensure_image(f"{base} stats_std", mat_mod._rgba(asset.whitening.std), created)}
    atlas = atlas_pixels(basis_grid, grid)
    # the atlas is already in Blender row order: flip so _ensure_image's flip restores it
    atlas_img = mat_mod._ensure_image(f"{base} pca_atlas", np.flipud(atlas), created)
    group = _build_group(asset, lights, mode, uv_scale, uv_map, rotation, images, atlas_img, grid,
                         f"{base} PCA")

    mat = bpy.data.materials.get(mat_mod.material_name(asset))
    if mat is None:
        mat = bpy.data.materials.new(mat_mod.material_name(asset))
    if mat.node_tree is None:  # Blender < 5
        mat.use_nodes = True
    nt = mat.node_tree
    if nt.animation_data is not None:
        nt.animation_data_clear()
    nt.nodes.clear()
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    out.location = (400, 0)
    node = nt.nodes.new("ShaderNodeGroup")
    node.node_tree = group
    node.name = "NBTF PCA"
    node.inputs["Rotation"].default_value = float(rotation)
    node.inputs["AmbientStrength"].default_value = float(ambient_strength)
    nt.links.new(node.outputs["BSDF"], out.inputs["Surface"])
    for i, lo in enumerate(lights):
        mat_mod._drive_light(node, i, lo)
    mat["nbtf_asset"] = asset.name
    mat["nbtf_mode"] = mode
    mat["nbtf_representation"] = "pca"
    mat["nbtf_lights"] = [lo.name for lo in lights]
    slots = obj.data.materials
    if mat.name not in [m.name for m in slots if m is not None]:
        if len(slots):
            slots[0] = mat
        else:
            slots.append(mat)
    mat_mod._update_light_linking(scene or bpy.context.scene, obj, lights, mode, created)
    return mat
