# SPDX-License-Identifier: GPL-3.0-or-later
"""Real-world size: the texture Mapping's scale from the asset's texel size and the mesh's UV length, live
(``nbtf.tile_size`` changes only Mapping sockets, no rebuild)."""

from __future__ import annotations

import math

import bpy
import numpy as np

from .material_common import MAPPING_NODE, UV_SCALE_INPUT, MaterialError


def uv_length(obj) -> float:
    """Scene units per UV unit of ``obj``'s active UV map: sqrt(world area / UV area); 0 if it has none."""
    mesh = obj.data
    uv = mesh.uv_layers.active
    if uv is None:
        return 0.0
    world_area = 0.0
    uv_area = 0.0
    mw = obj.matrix_world
    for poly in mesh.polygons:
        idx = list(poly.loop_indices)
        pts = [mw @ mesh.vertices[mesh.loops[i].vertex_index].co for i in idx]
        uvs = [uv.data[i].uv for i in idx]
        for j in range(1, len(idx) - 1):
            world_area += (pts[j] - pts[0]).cross(pts[j + 1] - pts[0]).length / 2
            a, b = uvs[j] - uvs[0], uvs[j + 1] - uvs[0]
            uv_area += abs(a.x * b.y - a.y * b.x) / 2
    if uv_area <= 0 or world_area <= 0:
        return 0.0
    return math.sqrt(world_area / uv_area)


def physical_tile_size(asset, scene=None) -> float:
    """The width of one texture tile (W texels x texel size) in scene units; 0 if the texel size is unknown."""
    texel = getattr(asset, "texel_size_mm", None)
    if not texel:
        return 0.0
    scene = scene or bpy.context.scene
    unit = float(scene.unit_settings.scale_length) if scene is not None else 1.0
    return asset.width * texel * 1e-3 / (unit if unit > 0 else 1.0)


def uv_scale_of(asset, obj, uv_scale) -> tuple[float, float]:
    if uv_scale is not None:
        if np.ndim(uv_scale) == 0:
            uv_scale = (float(uv_scale), float(uv_scale))
        sx, sy = (float(v) for v in uv_scale)
        if not (math.isfinite(sx) and math.isfinite(sy) and sx > 0 and sy > 0):
            raise MaterialError(f"uv_scale must be positive and finite, got {uv_scale}")
        return sx, sy
    tile = physical_tile_size(asset)
    length = uv_length(obj) if tile else 0.0
    if not length:
        return 1.0, 1.0
    return length / tile, length / (tile * asset.height / asset.width)
UV_LENGTH_PROP = "nbtf_uv_length"    # scene units per UV unit of the object the material was fitted to
TILE_ASPECT_PROP = "nbtf_tile_aspect"  # tile height / width (texels)
AUTO_TILE_PROP = "nbtf_auto_tile"    # the tile size a build chose by itself (physical, else one per UV unit)
_recording = False                   # record_mapping sets tile_size: its update must not re-derive the scale


def is_recording() -> bool:
    """Whether :func:`record_mapping` is setting ``nbtf.tile_size`` (its update must not rescale then)."""
    return _recording


def mapping_scales(mat) -> list[tuple[float, float]]:
    """The (x, y) scales of every texture-coordinate Mapping of ``mat`` (the tree's and the PCA group node's)."""
    out = []
    if mat is None or mat.node_tree is None:
        return out
    for node in mat.node_tree.nodes:
        if node.type == "MAPPING" and node.name.startswith(MAPPING_NODE):
            out.append(tuple(float(v) for v in node.inputs["Scale"].default_value[:2]))
        elif node.type == "GROUP" and UV_SCALE_INPUT in node.inputs:
            out.append(tuple(float(v) for v in node.inputs[UV_SCALE_INPUT].default_value[:2]))
    return out


def set_mapping_scale(mat, sx: float, sy: float) -> int:
    """Set every texture-coordinate Mapping of ``mat`` to (sx, sy); return how many were set (no rebuild)."""
    n = 0
    if mat is None or mat.node_tree is None:
        return n
    for node in mat.node_tree.nodes:
        if node.type == "MAPPING" and node.name.startswith(MAPPING_NODE):
            node.inputs["Scale"].default_value = (sx, sy, 1.0)
            n += 1
        elif node.type == "GROUP" and UV_SCALE_INPUT in node.inputs:
            node.inputs[UV_SCALE_INPUT].default_value = (sx, sy, 1.0)
            n += 1
    return n


def apply_tile_size(mat, tile: float | None = None, obj=None) -> bool:
    """Scale ``mat``'s mappings so one tile is ``tile`` scene units wide (default: ``mat.nbtf.tile_size``; 0: the
    size the build chose) on ``obj`` (default: the object it was fitted to, ``mat["nbtf_uv_length"]``).

    Live: only Mapping sockets change. False (nothing changed) for a material this add-on did not build."""
    if mat is None or UV_LENGTH_PROP not in mat.keys():
        return False
    if obj is not None:
        length = uv_length(obj)
        if length:
            mat[UV_LENGTH_PROP] = length
    length = float(mat[UV_LENGTH_PROP])
    if tile is None:
        settings = getattr(mat, "nbtf", None)
        tile = float(settings.tile_size) if settings is not None else 0.0
    if not tile or tile <= 0:
        tile = float(mat.get(AUTO_TILE_PROP, 0.0))
    if not (length > 0 and tile > 0 and math.isfinite(length / tile)):
        return False
    aspect = float(mat.get(TILE_ASPECT_PROP, 1.0)) or 1.0
    return set_mapping_scale(mat, length / tile, length / (tile * aspect)) > 0


def record_mapping(mat, asset, obj, scale) -> None:
    """Remember what a live tile size needs (uv length of ``obj``, tile aspect) and show the built tile size."""
    global _recording
    length = uv_length(obj)
    mat[UV_LENGTH_PROP] = length
    mat[TILE_ASPECT_PROP] = asset.height / asset.width
    if not length:
        return
    tile = length / float(scale[0])
    mat[AUTO_TILE_PROP] = physical_tile_size(asset) or length
    settings = getattr(mat, "nbtf", None)
    if settings is not None:
        _recording = True
        try:
            settings.tile_size = tile
        finally:
            _recording = False
