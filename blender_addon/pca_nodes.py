# SPDX-License-Identifier: GPL-3.0-or-later
"""The PCA fallback: a node group of plain shader nodes (SVM: GPU Cycles and EEVEE capable, no OSL).

Representation:

* Coefficient maps: ``ceil(k / 4)`` RGBA float images (coefficients 4g..4g+3),
  Closest, Non-Color, packed; plus the whitening ``stats_mean`` / ``stats_std``.
* The PCA mean and basis on a regular ``n x n`` grid in the stereographic
  disc for the light direction and the same grid for the view direction
  (``trainer.core.asset.pca_grid_directions``; grid points outside the unit disc
  are projected onto the horizon). The grid is computed at export time:
  ``trainer.core.asset.write_asset`` stores it as the array ``grid`` of
  ``pca_basis.npz`` (``Asset.pca_grid``), because resampling needs scipy
  (``trainer.core.interpolate``), which Blender does not ship. :func:`basis_grid`
  uses the stored grid; without one it resamples with scipy where that is
  importable and otherwise raises ``MaterialError`` asking to re-export the
  asset. Stored as one float atlas
  image (:func:`atlas_pixels`): tile ``j`` (0 = mean, 1..k = basis vectors)
  is ``n^2 x n^2`` pixels, tiles stacked upwards; inside a tile pixel
  ``(x, y) = (lx + n * vx, ly + n * vy)`` holds configuration (light grid point
  ``(lx, ly)``, view grid point ``(vx, vy)``) as RGB.
* Lookup: bilinear on the grid, in the whitened log space the PCA lives in,
  at the continuous grid index ``i = clamp((s + 1) (n - 1) / 2, 0, n - 1)``
  per axis (``s`` the stereographic coordinate of the direction,
  :func:`grid_coords`). The light axis uses the atlas' Linear interpolation:
  inside a tile the light neighbours ``lx``, ``lx + 1`` (and ``ly``, ``ly + 1``)
  of one view grid point are neighbouring pixels, so a read at pixel
  ``lx_cont + n * vx + 0.5`` interpolates the light grid exactly while
  ``lx_cont`` stays in ``[0, n - 1]`` (at ``n - 1`` the next pixel weighs 0; the
  same keeps ``ly`` inside its tile). The view axis is manual: the four view
  grid points around ``(vx_cont, vy_cont)`` (``floor`` and ``floor + 1``, clamped
  to ``n - 1``) with bilinear weights, so four atlas reads per component and
  light, summed before the de-whitening and the inverse log. At grid
  directions this is the grid value (the nearest lookup of earlier versions
  gave saw-tooth bands between them). Each read's row offset passes through
  the previous read's alpha (1 everywhere), so Cycles' SVM compiler compiles
  the reads one after another instead of holding every read's coordinates on
  its stack at once (``pca_grid``: that capped the earlier group at k = 7 for
  two lights). A group past the envelope measured to fit the stack (many
  lights or area samples and large k; :func:`view_bilinear_fits`, recorded as
  the group's ``nbtf_view_bilinear``) reads the nearest view grid point
  instead, one read per component and light (the light lookup stays
  bilinear). EEVEE samples
  the atlas with the GPU's own Linear filter: as exact as the driver's (the
  software GL context of the test machine is off by up to a few per cent,
  see ``benchmarks/check_eevee_pca.py``), where Cycles interpolates exactly.
  :func:`grid_reference` is the numpy twin of the node group (its
  ``view_bilinear`` as the group's), and at grid directions it equals the numpy
  PCA reconstruction (``trainer.core.reconstruct``).

Lighting modes (like the OSL shader; see ``osl.generator``): ``key_lights``
(sun, point, spot and area lights (through the same sample points as the
shader), the world directions, no shadows) -> emission ``sum f_cos E`` plus the
ambient diffuse closure of the texel's albedo map (``material.ambient_albedo``);
``key_closure`` -> ``min(pi f(wi_key, wo), 1) * diffuse`` plus the emitted rest of
the key light beyond that cap (unshadowed: SVM has no ``trace``). A spot is a point light times the shader's cone factor
(``osl.lights.spot_attenuation``, Cycles' smoothstep blend) in math nodes: the light model is
``osl.lights``' (``blender_addon.node_math.light_entries``), a spot with a radius taking its cone at its centre.

The numpy side (grid, atlas, bilinear fits) is ``pca_grid``, which needs no bpy; it is re-exported here.
"""

from __future__ import annotations

import math

import bpy
import numpy as np

from ..osl import lights as light_model
from ..osl.generator import CLOSURE_ALBEDO_CAP, CLOSURE_COS_FLOOR
from ..trainer.core.asset import compute_pca_grid, pca_grid_size
from ..trainer.core.decoder import fade_limits
from ..trainer.core.errors import UsageError
from . import material_common as common
from . import node_math, world_capture
from .pca_grid import (  # noqa: F401 (the numpy twin, also pca_nodes' interface)
    DEFAULT_GRID,
    MEASURED_ENTRIES,
    MEASURED_TEXTURES,
    atlas_pixels,
    bilinear_corners,
    grid_coords,
    grid_directions,
    grid_index,
    grid_reference,
    grid_stereo,
    svm_stack_fits,
    texture_count,
    view_bilinear_fits,
)

PCA_KINDS = ("sun", "point", "spot", "area")
REEXPORT_HINT = ("re-export the asset with the trainer of this version (python -m trainer fit ..., or "
                 "trainer.core.asset.write_asset, which stores the PCA grid atlas in pca_basis.npz) to render the "
                 "PCA fallback in Blender")


def resample_basis(asset, n: int = DEFAULT_GRID) -> np.ndarray:
    """(k + 1, n*n lights, n*n views, 3) float32: [0] the PCA mean, [1:] the basis, on the grid (needs scipy)."""
    return compute_pca_grid(asset, n)


def basis_grid(asset, n: int | None = None) -> tuple[np.ndarray, int]:
    """(grid, n): the asset's stored grid atlas (``asset.pca_grid``) if it has one (of size ``n`` if given),
    else resampled now with scipy; raises ``MaterialError`` if neither is possible (bpy is needed
    only to raise it)."""
    stored = getattr(asset, "pca_grid", None)
    if stored is not None and (n is None or pca_grid_size(stored) == n):
        grid, n = np.asarray(stored, np.float32), pca_grid_size(stored)
    else:
        n = DEFAULT_GRID if n is None else int(n)
        if n < 2 or n > 33:
            raise common.MaterialError("PCA grid size must be between 2 and 33")
        try:
            grid = resample_basis(asset, n)
        except ImportError as exc:
            raise common.MaterialError(
                f"asset {asset.name!r} holds no PCA grid atlas and resampling the basis here needs "
                f"{exc.name or 'scipy'}, which this Python lacks: {REEXPORT_HINT}") from exc
        except UsageError as exc:   # interpolate refuses a sampling it cannot interpolate; a bug propagates
            raise common.MaterialError(f"cannot resample the PCA basis: {exc}") from exc
    k = asset.pca_coeffs.shape[2]
    if grid.shape != (k + 1, n * n, n * n, 3):
        raise common.MaterialError(f"the PCA grid atlas has shape {grid.shape}, expected ({k + 1}, {n * n}, "
                              f"{n * n}, 3): {REEXPORT_HINT}")
    if not np.all(np.isfinite(grid)):
        raise common.MaterialError("the PCA grid atlas holds NaN or Inf")
    return grid, n


def check_lights(lights) -> None:
    """Raise ``MaterialError`` for a light the fallback cannot model."""
    for lo in lights:
        if common.light_kind(lo) not in PCA_KINDS:
            raise common.MaterialError(f"light {lo.name!r}: the PCA fallback supports "
                                        f"{', '.join(PCA_KINDS)} lights, not {lo.data.type.lower()}")


# -- bpy side -------------------------------------------------------------------------------
def _light_entries(lights, mode, area_samples, n_world) -> tuple[list[str], int]:
    """(kind of each modeled light, the world directions as suns; the light directions the group evaluates:
    an area light counts its sample points, its centre only in ``key_closure``)."""
    kinds = [common.light_kind(lo) for lo in lights] + ["sun"] * int(n_world)
    return kinds, sum(1 if kind != "area" else (1 if mode == "key_closure" else area_samples ** 2) for kind in kinds)


def _check_stack(k: int, lights, mode, area_samples, n_world) -> None:
    """Raise ``MaterialError`` for a group past the envelope measured to fit SVM's stack even with the nearest
    view lookup (``pca_grid.svm_stack_fits``): beyond it Cycles may drop the shader ("out of SVM stack
    space") and render it black."""
    _, n_entries = _light_entries(lights, mode, area_samples, n_world)
    if not svm_stack_fits(k, n_entries, False):
        raise common.MaterialError(
            f"the PCA node group of k = {k} for {n_entries} light directions ({len(lights)} lights, {n_world} world "
            f"directions, area lights at {area_samples} x {area_samples} samples) is larger than any measured to "
            f"fit Cycles' SVM stack ({MEASURED_ENTRIES} light directions, {MEASURED_TEXTURES} image reads), and "
            "Cycles renders a shader that does not fit black: model fewer lights, world directions or area "
            "samples, use a PCA asset of smaller k, or the neural OSL material")


def _build_group(asset, lights, mode, uv_scale, uv_map, rotation, images, atlas_img, n, name, area_samples=2,
                 n_world=0):
    ng = bpy.data.node_groups.get(name)
    if ng is None:
        ng = bpy.data.node_groups.new(name, "ShaderNodeTree")
    ng.nodes.clear()
    ng.interface.clear()
    ng.interface.new_socket("BSDF", in_out="OUTPUT", socket_type="NodeSocketShader")
    ng.interface.new_socket("Rotation", in_out="INPUT", socket_type="NodeSocketFloat")
    ng.interface.new_socket("AmbientStrength", in_out="INPUT", socket_type="NodeSocketFloat")
    kinds, n_entries = _light_entries(lights, mode, area_samples, n_world)
    shapes = [lo.data.shape.lower() if kind == "area" else None for lo, kind in zip(lights, kinds)]
    for i, kind in enumerate(kinds):
        for role, sock_name in light_model.light_sockets(i, kind).items():
            stype = {"color": "NodeSocketColor", "spot_size": "NodeSocketFloat", "spot_blend": "NodeSocketFloat",
                     "radius": "NodeSocketFloat", "soft_falloff": "NodeSocketFloat",
                     "angle": "NodeSocketFloat"}.get(role, "NodeSocketVector")
            ng.interface.new_socket(sock_name, in_out="INPUT", socket_type=stype)
    k = asset.pca_coeffs.shape[2]
    view_bilinear = view_bilinear_fits(k, n_entries)
    ng["nbtf_view_bilinear"] = view_bilinear
    # the Mapping scale comes from the group node, per material: a live tile size, one group for several objects
    scale_sock = ng.interface.new_socket(common.UV_SCALE_INPUT, in_out="INPUT", socket_type="NodeSocketVector")
    scale_sock.default_value = (float(uv_scale[0]), float(uv_scale[1]), 1.0)
    nb = node_math.Nodes(ng)
    gin = nb.new("NodeGroupInput")
    gout = nb.new("NodeGroupOutput")
    comps = k + 1
    t = n * n

    # texel coordinates and the maps
    uv = nb.new("ShaderNodeUVMap", uv_map=uv_map).outputs["UV"]
    mapping = nb.new("ShaderNodeMapping", vector_type="POINT")
    nb.feed(mapping.inputs["Vector"], uv)
    nb.feed(mapping.inputs["Scale"], gin.outputs[common.UV_SCALE_INPUT])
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
    signed = nb.new("ShaderNodeNormalMap", space="TANGENT", uv_map=uv_map)
    signed.inputs["Color"].default_value = (0.5, 1.0, 0.5, 1.0)
    t_rot, b_rot = node_math.frame_nodes(nb, nrm, tan, signed.outputs["Normal"], geo.outputs["Backfacing"],
                               gin.outputs["Rotation"])

    def local(vec):
        return (nb.vmath("DOT_PRODUCT", vec, t_rot), nb.vmath("DOT_PRODUCT", vec, b_rot),
                nb.vmath("DOT_PRODUCT", vec, nrm))

    def grid_coords_nodes(comp_xyz):
        """Continuous grid index (ix, iy) in [0, n - 1] of a tangent-space direction (as :func:`grid_coords`)."""
        x, y, z = comp_xyz
        unit = nb.vmath("NORMALIZE", nb.combine(x, y, z))
        ux, uy, uz = nb.separate(unit)
        denom = nb.math("ADD", nb.math("MAXIMUM", uz, 0.0), 1.0)
        out = []
        for u in (ux, uy):
            s = nb.math("DIVIDE", u, denom)
            i = nb.math("MULTIPLY", nb.math("ADD", s, 1.0), (n - 1) / 2.0)
            out.append(nb.math("MINIMUM", nb.math("MAXIMUM", i, 0.0), float(n - 1)))
        return out, uz

    def view_axis(i):
        """([floor, floor + 1 clamped to n - 1], frac) of a continuous view grid index; ([nearest], None) past
        the measured SVM stack envelope (:func:`view_bilinear_fits`)."""
        if not view_bilinear:
            return [nb.math("FLOOR", nb.math("ADD", i, 0.5))], None
        i0 = nb.math("FLOOR", i)
        return [i0, nb.math("MINIMUM", nb.math("ADD", i0, 1.0), float(n - 1))], nb.math("SUBTRACT", i, i0)

    def fade(z, lim):
        """trainer.core.decoder.smooth_fade: t = clamp(z / lim, 0, 1), t^2 (3 - 2 t)."""
        node = nb.new("ShaderNodeMath", operation="DIVIDE", use_clamp=True)
        nb.feed(node.inputs[0], z)
        node.inputs[1].default_value = float(lim)
        t = node.outputs[0]
        return nb.math("MULTIPLY", nb.math("MULTIPLY", t, t), nb.math("MULTIPLY_ADD", t, -2.0, 3.0))

    fade_cos = fade_limits(asset.sampling)
    wo_l = local(nb.vmath("NORMALIZE", geo.outputs["Incoming"]))
    (vx_c, vy_c), wo_z = grid_coords_nodes(wo_l)
    view_fade = fade(wo_z, fade_cos[1])
    # the view grid points around the view direction (pixel offsets of their cells: y0 x0, y0 x1, y1 x0,
    # y1 x1) and the fractions the bilinear blend takes
    (vys, fy), (vxs, fx) = view_axis(vy_c), view_axis(vx_c)
    view_corners = [(nb.math("MULTIPLY", vx, float(n)), nb.math("MULTIPLY", vy, float(n))) for vy in vys for vx in vxs]

    prev = None   # the last atlas read's alpha (see light_value)

    def light_value(wi_world):
        nonlocal prev
        wi_l = local(wi_world)
        (lx, ly), wi_z = grid_coords_nodes(wi_l)
        # Linear interpolation between neighbouring pixels = bilinear over the light grid (lx, ly in [0, n - 1])
        lx_px = nb.math("ADD", lx, 0.5)
        ly_px = nb.math("ADD", ly, 0.5)
        # per view corner (u, 2 y0, 0): u the atlas column, y0 the row in tile 0, both normalized; a read of
        # component j takes v = y0 + j t / (comps t) as a non-uniform Mix with the factor (0, 1/2, 0)
        ct = float(comps * t)
        corners = [nb.combine(nb.math("DIVIDE", nb.math("ADD", lx_px, view_x), float(t)),
                              nb.math("MULTIPLY", nb.math("ADD", ly_px, view_y), 2.0 / ct), 0.0)
                   for view_x, view_y in view_corners]
        acc = None
        for j in range(comps):
            taps = []
            for corner in corners:
                # the row offset j t taken through the previous read's alpha (1 in every atlas pixel): each
                # read's coordinates wait for the read before, so Cycles' SVM compiler, which compiles any node
                # whose inputs are ready, cannot compute them all first and hold them all on its stack
                # (pca_grid: that capped the earlier group)
                row = ((2.0 * j * t / ct,) * 3 if prev is None
                       else nb.math("MULTIPLY_ADD", prev, 2.0 / ct, 2.0 * (j * t - 1.0) / ct))
                image = nb.image(atlas_img, nb.mix(corner, row, (0.0, 0.5, 0.0), non_uniform=True),
                                 interpolation="Linear")
                prev = image.outputs["Alpha"]
                taps.append(image.outputs["Color"])
            # the bilinear blend as Mix nodes (a third of a Vector Math node's cost, benchmarks/bench_svm_nodes.py)
            col = taps[0] if fx is None else nb.mix(nb.mix(taps[0], taps[1], fx), nb.mix(taps[2], taps[3], fx), fy)
            acc = col if j == 0 else nb.vmath("MULTIPLY_ADD", col, coeffs[j - 1], c=acc)   # one node, not Scale + Add
        # de-whiten and inverse log, per channel, as trainer.core.preprocess.inverse_log
        value = node_math.inverse_log(nb, nb.vmath("ADD", nb.vmath("MULTIPLY", acc, stats["std"]), stats["mean"]))
        mask = nb.math("MULTIPLY", nb.math("GREATER_THAN", wi_z, 0.0), nb.math("GREATER_THAN", wo_z, 0.0))
        # beyond the sampled range, smoothly to 0 at the horizon (trainer.core.decoder.horizon_fade)
        mask = nb.math("MULTIPLY", mask, nb.math("MULTIPLY", fade(wi_z, fade_cos[0]), view_fade))
        value = nb.vmath("SCALE", value, scale=mask)
        f_cos = value if asset.cosine_included else nb.vmath("SCALE", value, scale=nb.math("MAXIMUM", wi_z, 0.0))
        return f_cos, wi_z

    pos = geo.outputs["Position"]
    radiance = None
    key_albedo = None
    for i, kind in enumerate(kinds):
        socks = light_model.light_sockets(i, kind)
        # (world direction towards the light, irradiance at normal incidence): the light model of osl.lights
        offsets = None
        if kind == "area":   # the sample points (the centre only in the closure mode), as the OSL shader
            offsets = light_model.area_offsets(shapes[i], area_samples) if mode != "key_closure" else np.zeros((1, 2))
        entries = node_math.light_entries(nb, kind, {role: gin.outputs[name] for role, name in socks.items()}, pos,
                                          nrm, offsets)
        for wi_world, e in entries:
            f_cos, wi_z = light_value(wi_world)
            if mode == "key_closure":   # capped as the OSL shader: the rest of the key light is emitted
                full = nb.vmath("SCALE", f_cos, scale=nb.math(
                    "DIVIDE", math.pi, nb.math("MAXIMUM", wi_z, CLOSURE_COS_FLOOR)))
                key_albedo = nb.vmath("MINIMUM", full, (CLOSURE_ALBEDO_CAP,) * 3)
                radiance = nb.vmath("MULTIPLY", nb.vmath("SCALE", nb.vmath("SUBTRACT", full, key_albedo),
                                                         scale=nb.math("DIVIDE", wi_z, math.pi)), e)
            else:
                contrib = nb.vmath("MULTIPLY", f_cos, e)
                radiance = contrib if radiance is None else nb.vmath("ADD", radiance, contrib)

    # key_lights: the ambient diffuse of the texel's arithmetic albedo map (as the OSL shader)
    ambient = None
    if images.get("albedo") is not None and mode != "key_closure":
        node = nb.new("ShaderNodeTexImage", image=images["albedo"], interpolation="Closest", extension="REPEAT")
        nb.feed(node.inputs["Vector"], tex_uv)
        albedo = nb.vmath("MINIMUM", nb.vmath("MAXIMUM", node.outputs["Color"], (0.0, 0.0, 0.0)), (1.0, 1.0, 1.0))
        ambient = nb.vmath("SCALE", albedo, scale=nb.math("MAXIMUM", gin.outputs["AmbientStrength"], 0.0))

    add = nb.new("ShaderNodeAddShader")
    if mode == "key_closure":   # no ambient: Cycles lights the capped key closure with the world itself
        main = nb.new("ShaderNodeBsdfDiffuse")
        nb.feed(main.inputs["Color"], node_math.finite(nb, key_albedo))
        nb.feed(main.inputs["Normal"], nrm)
        amb_node = nb.new("ShaderNodeEmission")
        nb.feed(amb_node.inputs["Color"], node_math.finite(nb, radiance))
        amb_node.inputs["Strength"].default_value = 1.0
    else:
        main = nb.new("ShaderNodeEmission")
        nb.feed(main.inputs["Color"], node_math.finite(nb, radiance))
        main.inputs["Strength"].default_value = 1.0
        amb_node = nb.new("ShaderNodeBsdfDiffuse")
        if ambient is not None:
            nb.feed(amb_node.inputs["Color"], ambient)
        else:
            amb_node.inputs["Color"].default_value = (0.0, 0.0, 0.0, 1.0)
        nb.feed(amb_node.inputs["Normal"], nrm)
    ng.links.new(main.outputs[0], add.inputs[0])
    ng.links.new(amb_node.outputs[0], add.inputs[1])
    ng.links.new(add.outputs[0], gout.inputs["BSDF"])
    return ng


def group_name(asset) -> str:
    return f"{common.PREFIX} {asset.name} PCA"


def build_pca_group(asset, lights, mode, uv_scale, uv_map, rotation, grid, n, created: list, area_samples=2,
                    n_world=0, albedo=None):
    """The PCA images (packed) and node group of ``asset`` (reused and overwritten when they exist); a group
    too big for SVM's stack is refused before anything is made or changed.

    ``albedo``: the texel albedo map of the ambient term (``material.ambient_albedo``), or None (no ambient)."""
    k = asset.pca_coeffs.shape[2]
    _check_stack(k, lights, mode, area_samples, n_world)
    base = f"{common.PREFIX} {asset.name}"
    images = {"coeffs": [common.ensure_image(f"{base} pca_coeffs{g}",
                                               common.rgba(asset.pca_coeffs[..., 4 * g:4 * g + 4], 0.0), created)
                         for g in range((k + 3) // 4)],
              # "pca_" names: a neural asset of the same name (representation "both") keeps its own statistics
              "mean": common.ensure_image(f"{base} pca_stats_mean", common.rgba(asset.whitening.mean), created),
              "std": common.ensure_image(f"{base} pca_stats_std", common.rgba(asset.whitening.std), created)}
    if albedo is not None:
        images["albedo"] = common.ensure_image(common.albedo_image_name(asset, pca=True), common.rgba(albedo),
                                                 created)
    atlas = atlas_pixels(grid, n)
    # the atlas is already in Blender row order: flip so ensure_image's flip restores it
    atlas_img = common.ensure_image(f"{base} pca_atlas", np.flipud(atlas), created)
    name = group_name(asset)
    if bpy.data.node_groups.get(name) is None:
        created.append(bpy.data.node_groups.new(name, "ShaderNodeTree"))
    return _build_group(asset, lights, mode, uv_scale, uv_map, rotation, images, atlas_img, n, name,
                        area_samples=area_samples, n_world=n_world)


def add_group_node(nt, group, lights, rotation: float, ambient_strength: float, location=(400, 0), uv_scale=None):
    """A group node of ``group`` in the material tree ``nt``, its light inputs driven by the lights, its texture
    coordinates scaled by ``uv_scale`` (its ``UV Scale`` input: set live by the material's tile size)."""
    node = nt.nodes.new("ShaderNodeGroup")
    node.node_tree = group
    node.name = "NBTF PCA"
    node.label = "PCA fallback"
    node.location = location
    node.inputs["Rotation"].default_value = float(rotation)
    node.inputs["AmbientStrength"].default_value = float(ambient_strength)
    if uv_scale is not None:
        node.inputs[common.UV_SCALE_INPUT].default_value = (float(uv_scale[0]), float(uv_scale[1]), 1.0)
    for i, lo in enumerate(lights):
        common.drive_light(node, i, lo)
    return node


def build_pca_material(asset, obj, lights, mode="key_lights", scene=None, uv_scale=(1.0, 1.0), uv_map="UVMap",
                       rotation=0.0, ambient_strength=0.0, grid: int | None = None, basis=None, created=None,
                       area_samples=2, world=(), slot: int = 0):
    """The PCA fallback material (validated inputs come from ``material.build_material``), in ``slot``.

    ``grid``: the grid size (None: the asset's stored atlas, else DEFAULT_GRID); ``basis``: a
    ``(grid array, n)`` pair already obtained from :func:`basis_grid`; ``world``: the world suns
    [(direction, colour x irradiance)] of ``material.world_suns``.
    """
    check_lights(lights)
    basis_arr, n = basis if basis is not None else basis_grid(asset, grid)
    created = [] if created is None else created
    group = build_pca_group(asset, lights, mode, uv_scale, uv_map, rotation, basis_arr, n, created,
                            area_samples=area_samples, n_world=len(world),
                            albedo=common.ambient_albedo(asset, ambient_strength) if mode == "key_lights" else None)

    mat, nt = common.fresh_material(asset, created)
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    out.location = (700, 0)
    node = add_group_node(nt, group, lights, rotation, ambient_strength, uv_scale=uv_scale)
    for j, (direction, color) in enumerate(world):
        common.set_world_sun(node, len(lights) + j, direction, color)
    nt.links.new(node.outputs["BSDF"], out.inputs["Surface"])
    common.clear_switch(mat)
    mat["nbtf_asset"] = asset.name
    mat["nbtf_mode"] = mode
    mat["nbtf_representation"] = "pca"
    mat["nbtf_lights"] = [lo.name for lo in lights]
    mat["nbtf_pca_grid"] = int(n)
    mat["nbtf_world_directions"] = len(world)
    mat["nbtf_world_fingerprint"] = world_capture.world_fingerprint((scene or bpy.context.scene).world) if world else ""
    common.assign_slot(obj, mat, slot)
    common.update_light_linking(scene or bpy.context.scene, obj, lights, mode, created)
    return mat
