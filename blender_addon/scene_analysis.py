# SPDX-License-Identifier: GPL-3.0-or-later
"""Scene analysis: what the camera sees of a Neural BTF material -> the requirements (``trainer.core.focus``).

``analyze_scene(scene, material, objects=None, camera=None, frames=None, rays=64, grid=None, lights=None,
world_directions=0, shadows=True, margin=2, quantile=0.1) -> trainer.core.focus.Requirements``

Method (docs/focus.md): at each frame, ``rays x rays`` camera rays through the centres of an even grid over the
camera frame (``Camera.view_frame``: sensor fit, shift and aspect included), ``Scene.ray_cast`` on the evaluated
depsgraph (so other objects occlude); a hit counts when its object is one of ``objects`` and its polygon's slot
holds ``material``. For each hit, on the hit triangle (the evaluated mesh's loop triangles):

* the UV by barycentric interpolation of the loop UVs of the material's UV map, then the material's own
  Mapping as it stands (``NBTF Mapping``'s Scale, Rotation about Z and Location, else a group node's
  ``UV Scale`` and ``Rotation``; Point mode ``R (S uv) + L``), then texel ``(x, y) = (u' W, (1 - v') H)``;
* the shaders' frame: n the interpolated corner normal (flipped seen from behind), t the triangle's dP/du
  made orthogonal to n, b = h (n x t), h the sign of (n x dP/du) . dP/dv (flipped seen from behind), both
  turned by the Rotation like ``osl/generator.py`` (``t' = cos r t - sin r b``);
* the view direction (towards the camera) and the light directions in that frame; each light's irradiance
  at normal incidence (Cycles' conventions as ``osl.generator`` models them: sun E, point and spot
  P / (4 pi d^2) inside the cone, area P cos / (pi d^2)) times its colour's luminance and 2^exposure, 0 when a
  shadow ray hits something (``shadows``) or the light is below the triangle;
* the pixel footprint: the rays one pixel to the right and one up, intersected with the hit triangle's plane
  (ray differentials), give d texel / d pixel.

The world: ``world_directions=K`` adds the world's K most important directions (``material.world_suns``) as
lights of kind ``world``, for a constant colour or an equirectangular image only (cheap); other worlds are
skipped, and recorded as such.

Bad input raises :class:`AnalysisError` (a clear sentence) and changes nothing: no camera, a camera that
sees none of the objects, an empty frame list, no object using the material, an unknown texel grid.
The current frame is restored afterwards.
"""

from __future__ import annotations

import json
import math
import os

import bpy
import numpy as np

from ..trainer.core import focus
from ..trainer.core.errors import NBTFError
from . import material as material_mod

DEFAULT_RAYS = 64
DEFAULT_FRAMES = 3
_LUMA = np.array([0.2126, 0.7152, 0.0722])
_SHADOW_EPS = 1e-4


class AnalysisError(NBTFError):
    """The scene cannot be analyzed as asked (the message says why and what to do)."""


# -- inputs --------------------------------------------------------------------------------------
def material_objects(scene, mat) -> list:
    """Mesh objects of ``scene`` that render and have ``mat`` in a slot, in name order."""
    out = []
    for obj in scene.objects:
        if obj.type != "MESH" or obj.hide_render:
            continue
        if any(slot.material == mat for slot in obj.material_slots):
            out.append(obj)
    return sorted(out, key=lambda o: o.name)


def frame_list(start: int, end: int, count: int = DEFAULT_FRAMES) -> list[int]:
    """``count`` frames evenly spread over ``start .. end`` (both ends included; fewer if the range is short)."""
    start, end, count = int(start), int(end), int(count)
    if end < start:
        raise AnalysisError(f"the frame range {start}-{end} is empty")
    if count < 1:
        raise AnalysisError("analyze at least one frame")
    if count == 1 or start == end:
        return [start]
    return sorted({int(round(v)) for v in np.linspace(start, end, count)})


def texel_grid(mat) -> tuple[int, int, dict]:
    """(H, W, asset description) from the material's asset manifest (only the JSON is read), else its source."""
    s = getattr(mat, "nbtf", None)
    if s is not None and s.asset_path:
        path = bpy.path.abspath(s.asset_path)
        man_path = os.path.join(path, "manifest.json")
        try:
            with open(man_path, encoding="utf-8") as f:
                man = json.load(f)
            h, w = int(man["height"]), int(man["width"])
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise AnalysisError(f"cannot read the asset's manifest {man_path}: {exc}") from None
        src = man.get("source") or {}
        uncropped = src.get("uncropped") or {}
        info = {"name": man.get("name"), "path": path, "texel_size_mm": man.get("texel_size_mm"),
                "source_sha256": src.get("sha256"), "source_shape": src.get("shape"), "source_crop": src.get("crop"),
                "source_uncropped_shape": uncropped.get("shape") if isinstance(uncropped, dict) else None}
        focused = src.get("focus")
        if isinstance(focused, dict):   # fit --focus: the asset is its source's tile at a coarser level; analyze
            try:                        # on the level-0 tile, so that the file applies to that source again
                th, tw = (int(v) for v in focused["tile"])
                ox, oy = (int(v) for v in focused.get("offset", (0, 0)))
                level = int(focused.get("level", 0))
            except (KeyError, TypeError, ValueError) as exc:
                raise AnalysisError(f"the asset's manifest {man_path} has a malformed source.focus: {exc}") from None
            shape = src.get("shape") or [th, tw]
            if man.get("texel_size_mm"):
                info["texel_size_mm"] = float(man["texel_size_mm"]) / (1 << level)
            if (ox, oy) != (0, 0) or (int(shape[0]), int(shape[1])) != (th, tw):
                info.update(source_crop=[ox, oy, tw, th], source_uncropped_shape=list(shape))
            return th, tw, info
        return h, w, info
    if s is not None and s.source_width and s.source_height:
        return int(s.source_height), int(s.source_width), {
            "name": None, "path": None, "source_path": bpy.path.abspath(s.source_path) if s.source_path else None,
            "texel_size_mm": s.texel_size_mm or None, "source_shape": None, "source_crop": None}
    raise AnalysisError(f"material {mat.name!r} has no Neural BTF asset or source: the texel grid is unknown "
                        "(import a BTF or load an asset first)")


def material_mapping(mat, obj=None) -> dict:
    """The material's texture mapping as it stands now: uv_map, scale (x, y), rotation (radians), location."""
    nt = mat.node_tree if mat is not None else None
    uv_map = None
    if nt is not None:
        for node in nt.nodes:
            if node.type == "MAPPING" and node.name.startswith(material_mod.MAPPING_NODE):
                vec = node.inputs["Vector"]
                if vec.is_linked and vec.links[0].from_node.type == "UVMAP":
                    uv_map = vec.links[0].from_node.uv_map or None
                return {"uv_map": uv_map, "scale": [float(v) for v in node.inputs["Scale"].default_value[:2]],
                        "rotation": float(node.inputs["Rotation"].default_value[2]),
                        "location": [float(v) for v in node.inputs["Location"].default_value[:2]],
                        "node": node.name}
        for node in nt.nodes:
            if node.type == "GROUP" and material_mod.UV_SCALE_INPUT in node.inputs:
                rot = node.inputs["Rotation"].default_value if "Rotation" in node.inputs else 0.0
                if node.node_tree is not None:
                    uv_map = next((n.uv_map for n in node.node_tree.nodes if n.type == "UVMAP" and n.uv_map), None)
                return {"uv_map": uv_map,
                        "scale": [float(v) for v in node.inputs[material_mod.UV_SCALE_INPUT].default_value[:2]],
                        "rotation": float(rot), "location": [0.0, 0.0], "node": node.name}
    return {"uv_map": None, "scale": [1.0, 1.0], "rotation": 0.0, "location": [0.0, 0.0], "node": None}


def _cheap_world(world) -> bool:
    """A Background of constant colour, or of an unmapped equirectangular image: world_suns needs no render."""
    nt = world.node_tree if world is not None else None
    if nt is None:
        return False
    outs = [n for n in nt.nodes if n.bl_idname == "ShaderNodeOutputWorld" and n.inputs["Surface"].is_linked]
    if not outs:
        return False
    bg = outs[0].inputs["Surface"].links[0].from_node
    if bg.bl_idname != "ShaderNodeBackground" or bg.inputs["Strength"].is_linked:
        return False
    if not bg.inputs["Color"].is_linked:
        return True
    env = bg.inputs["Color"].links[0].from_node
    return env.bl_idname == "ShaderNodeTexEnvironment" and env.projection == "EQUIRECTANGULAR" and \
        not env.inputs["Vector"].is_linked and env.image is not None


# -- geometry ------------------------------------------------------------------------------------
def camera_rays(scene, cam, n: int):
    """(origins, dirs, d_origin_px (2, 3), d_dir_px (2, 3)) in world space for an n x n grid over the frame,
    plus the screen cell (pixels per ray, x and y). Directions are not normalized."""
    data = cam.data
    if data.type not in ("PERSP", "ORTHO"):
        raise AnalysisError(f"camera {cam.name!r} is {data.type.lower()}: only perspective and orthographic "
                            "cameras are analyzed")
    frame = [np.array(v, dtype=np.float64) for v in data.view_frame(scene=scene)]
    xs, ys = [v[0] for v in frame], [v[1] for v in frame]
    z = frame[0][2]
    x0, x1, y0, y1 = min(xs), max(xs), min(ys), max(ys)
    pct = scene.render.resolution_percentage / 100.0
    res_x = max(int(scene.render.resolution_x * pct), 1)
    res_y = max(int(scene.render.resolution_y * pct), 1)
    px, py = (x1 - x0) / res_x, (y1 - y0) / res_y
    mw = np.array(cam.matrix_world.normalized(), dtype=np.float64)
    rot, loc = mw[:3, :3], mw[:3, 3]
    u = x0 + (np.arange(n) + 0.5) / n * (x1 - x0)
    v = y0 + (np.arange(n) + 0.5) / n * (y1 - y0)
    gx, gy = np.meshgrid(u, v)
    local = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, z)], axis=1)
    if data.type == "ORTHO":
        origins = loc + (local * [1.0, 1.0, 0.0]) @ rot.T
        dirs = np.broadcast_to(-rot[:, 2], origins.shape).copy()
        d_origin = np.stack([px * rot[:, 0], py * rot[:, 1]])
        d_dir = np.zeros((2, 3))
    else:
        origins = np.broadcast_to(loc, local.shape).copy()
        dirs = local @ rot.T
        d_origin = np.zeros((2, 3))
        d_dir = np.stack([px * rot[:, 0], py * rot[:, 1]])
    return origins, dirs, d_origin, d_dir, (res_x / n, res_y / n), (res_x, res_y)


def _mesh_arrays(obj_eval, uv_map: str | None) -> dict:
    mesh = obj_eval.data
    mesh.calc_loop_triangles()
    n_tri, n_loop = len(mesh.loop_triangles), len(mesh.loops)
    tri_loops = np.empty(n_tri * 3, np.int32)
    mesh.loop_triangles.foreach_get("loops", tri_loops)
    tri_poly = np.empty(n_tri, np.int32)
    mesh.loop_triangles.foreach_get("polygon_index", tri_poly)
    loop_vert = np.empty(n_loop, np.int32)
    mesh.loops.foreach_get("vertex_index", loop_vert)
    co = np.empty(len(mesh.vertices) * 3, np.float64)
    mesh.vertices.foreach_get("co", co)
    layer = mesh.uv_layers.get(uv_map) if uv_map else None
    if layer is None:
        layer = next((lay for lay in mesh.uv_layers if lay.active_render), None) or mesh.uv_layers.active
    if layer is None:
        raise AnalysisError(f"mesh {obj_eval.name!r} has no UV map: the BTF needs UVs for its texel coordinates")
    uv = np.empty(n_loop * 2, np.float64)
    layer.data.foreach_get("uv", uv)
    normals = np.empty(n_loop * 3, np.float64)
    mesh.corner_normals.foreach_get("vector", normals)
    order = np.argsort(tri_poly, kind="stable")
    counts = np.bincount(tri_poly, minlength=len(mesh.polygons))
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    mw = np.array(obj_eval.matrix_world, dtype=np.float64)
    return {"tri_loops": tri_loops.reshape(-1, 3), "loop_vert": loop_vert, "co": co.reshape(-1, 3),
            "uv": uv.reshape(-1, 2), "normals": normals.reshape(-1, 3), "order": order, "counts": counts,
            "starts": starts, "mw": mw, "uv_name": layer.name}


def _barycentric(p, a, b, c):
    v0, v1, v2 = b - a, c - a, p - a
    d00 = np.einsum("ij,ij->i", v0, v0)
    d01 = np.einsum("ij,ij->i", v0, v1)
    d11 = np.einsum("ij,ij->i", v1, v1)
    d20 = np.einsum("ij,ij->i", v2, v0)
    d21 = np.einsum("ij,ij->i", v2, v1)
    den = d00 * d11 - d01 * d01
    den = np.where(np.abs(den) > 1e-300, den, 1e-300)
    v = (d11 * d20 - d01 * d21) / den
    w = (d00 * d21 - d01 * d20) / den
    return np.stack([1.0 - v - w, v, w], axis=1)


def _normalize(v):
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-300)


def _hit_geometry(arr: dict, polys, hits, origins, dirs, d_origin, d_dir, mapping: dict, grid) -> dict:
    """Texel coordinates, Jacobians and the tangent frame of the hits of one object (world space)."""
    height, width = grid
    mw = arr["mw"]
    normal_mat = np.linalg.inv(mw[:3, :3]).T
    world_co = arr["co"] @ mw[:3, :3].T + mw[:3, 3]
    # the hit's triangle among its polygon's: the one whose barycentrics are least negative
    best_tri = None
    best_score = np.full(len(hits), -np.inf)
    for j in range(int(arr["counts"][polys].max())):
        idx = arr["order"][arr["starts"][polys] + np.minimum(j, arr["counts"][polys] - 1)]
        loops = arr["tri_loops"][idx]
        pts = world_co[arr["loop_vert"][loops]]
        score = _barycentric(hits, pts[:, 0], pts[:, 1], pts[:, 2]).min(axis=1)
        better = score > best_score
        best_tri = idx if best_tri is None else np.where(better, idx, best_tri)
        best_score = np.maximum(score, best_score)
    loops = arr["tri_loops"][best_tri]
    pts = world_co[arr["loop_vert"][loops]]                     # (N, 3 corners, 3)
    uvs = arr["uv"][loops]                                       # (N, 3, 2)
    a, b, c = pts[:, 0], pts[:, 1], pts[:, 2]
    obj_pts = arr["co"][arr["loop_vert"][loops]]
    ng = _normalize(np.cross(obj_pts[:, 1] - obj_pts[:, 0], obj_pts[:, 2] - obj_pts[:, 0]) @ normal_mat.T)

    sx, sy = mapping["scale"]
    rot = mapping["rotation"]
    lx, ly = mapping["location"]
    cr, sr = math.cos(rot), math.sin(rot)

    def texel(points):
        bary = _barycentric(points, a, b, c)
        uv = np.einsum("ni,nij->nj", bary, uvs)
        su, sv = uv[:, 0] * sx, uv[:, 1] * sy
        mu, mv = cr * su - sr * sv + lx, sr * su + cr * sv + ly
        return np.stack([mu * width, (1.0 - mv) * height], axis=1)

    def on_plane(o, d):
        den = np.einsum("ij,ij->i", d, ng)
        den = np.where(np.abs(den) > 1e-12, den, 1e-12)
        t = np.einsum("ij,ij->i", a - o, ng) / den
        return o + t[:, None] * d

    tex = texel(hits)
    jac = np.empty((len(hits), 2, 2))
    for k in range(2):
        jac[:, :, k] = texel(on_plane(origins + d_origin[k], dirs + d_dir[k])) - tex

    bary = _barycentric(hits, a, b, c)
    n = _normalize(np.einsum("ni,nij->nj", bary, arr["normals"][loops]) @ normal_mat.T)
    e1, e2 = b - a, c - a
    du1, dv1 = uvs[:, 1, 0] - uvs[:, 0, 0], uvs[:, 1, 1] - uvs[:, 0, 1]
    du2, dv2 = uvs[:, 2, 0] - uvs[:, 0, 0], uvs[:, 2, 1] - uvs[:, 0, 1]
    det = du1 * dv2 - du2 * dv1
    det = np.where(np.abs(det) > 1e-300, det, 1e-300)
    dpdu = (e1 * dv2[:, None] - e2 * dv1[:, None]) / det[:, None]
    dpdv = (e2 * du1[:, None] - e1 * du2[:, None]) / det[:, None]
    handed = np.where(np.einsum("ij,ij->i", np.cross(n, dpdu), dpdv) < 0, -1.0, 1.0)
    back = np.einsum("ij,ij->i", dirs, ng) > 0
    n = np.where(back[:, None], -n, n)
    ng_side = np.where(back[:, None], -ng, ng)
    handed = np.where(back, -handed, handed)
    t = _normalize(dpdu - n * np.einsum("ij,ij->i", n, dpdu)[:, None])
    bt = handed[:, None] * np.cross(n, t)
    tr = cr * t - sr * bt
    bt = handed[:, None] * np.cross(n, tr)
    return {"texels": tex, "jacobians": jac, "frame": np.stack([tr, bt, n], axis=1), "ng": ng_side}


def _to_frame(frame, d):
    return np.einsum("nij,nj->ni", frame, d)


def _light_terms(light_obj, depsgraph, hits):
    """(directions towards the light (N, 3) world, irradiance at normal incidence (N,), distances (N,))."""
    ev = light_obj.evaluated_get(depsgraph)
    data = ev.data
    mw = np.array(ev.matrix_world, dtype=np.float64)
    pos, z_axis = mw[:3, 3], _normalize(mw[:3, 2])
    power = float(data.energy) * 2.0 ** float(getattr(data, "exposure", 0.0))
    color = np.array(data.color[:3], dtype=np.float64)
    if getattr(data, "use_temperature", False):
        color = color * np.array(data.temperature_color[:3], dtype=np.float64)
    power *= float(color @ _LUMA)
    if data.type == "SUN":
        n = len(hits)
        return np.broadcast_to(z_axis, (n, 3)).copy(), np.full(n, power), np.full(n, np.inf)
    to_light = pos - hits
    dist = np.linalg.norm(to_light, axis=1)
    wi = to_light / np.maximum(dist, 1e-300)[:, None]
    d2 = np.maximum(dist * dist, 1e-12)
    if data.type == "AREA":
        area = {"SQUARE": data.size ** 2, "RECTANGLE": data.size * data.size_y,
                "DISK": math.pi / 4 * data.size ** 2, "ELLIPSE": math.pi / 4 * data.size * data.size_y}
        scale = 1.0 if getattr(data, "normalize", True) else area.get(data.shape, 1.0)
        cos_e = np.maximum(np.einsum("ij,j->i", -wi, -z_axis), 0.0)
        return wi, power * scale * cos_e / (math.pi * d2), dist
    e = power / (4.0 * math.pi * d2)
    if data.type == "SPOT":
        cos_a = np.einsum("ij,j->i", -wi, -z_axis)
        e = np.where(cos_a >= math.cos(float(data.spot_size) / 2.0), e, 0.0)
    return wi, e, dist


def _shadowed(scene, depsgraph, hits, ng, wi, dist) -> np.ndarray:
    out = np.zeros(len(hits), bool)
    for i in range(len(hits)):
        origin = hits[i] + ng[i] * _SHADOW_EPS
        reach = 1e7 if not np.isfinite(dist[i]) else max(float(dist[i]) - 2 * _SHADOW_EPS, 0.0)
        if reach <= 0:
            continue
        out[i] = scene.ray_cast(depsgraph, tuple(origin), tuple(wi[i]), distance=reach)[0]
    return out


# -- the analysis --------------------------------------------------------------------------------
def analyze_scene(scene, mat, objects=None, camera=None, frames=None, rays: int = DEFAULT_RAYS, grid=None,
                  lights=None, world_directions: int = 0, shadows: bool = True, margin: int = focus.DEFAULT_MARGIN,
                  quantile: float = focus.DEFAULT_QUANTILE, asset_info: dict | None = None):
    """The requirements of ``mat`` in ``scene`` (see the module docstring); raises AnalysisError."""
    if mat is None:
        raise AnalysisError("no material to analyze: select an object with a Neural BTF material")
    cam = camera if camera is not None else scene.camera
    if cam is None:
        raise AnalysisError(f"scene {scene.name!r} has no active camera: add one (or set Scene > Camera)")
    if cam.type != "CAMERA":
        raise AnalysisError(f"{cam.name!r} is not a camera")
    objects = material_objects(scene, mat) if objects is None else list(objects)
    if not objects:
        raise AnalysisError(f"no object of scene {scene.name!r} uses material {mat.name!r}: assign it first")
    frames = [scene.frame_current] if frames is None else [int(f) for f in frames]
    if not frames:
        raise AnalysisError("the frame range is empty: nothing to analyze")
    rays = int(rays)
    if not 2 <= rays <= 1024:
        raise AnalysisError(f"rays per side must be in 2..1024, got {rays}")
    if grid is None:
        height, width, info = texel_grid(mat)
    else:
        height, width = (int(v) for v in grid)
        info = {}
    if asset_info:
        info = {**info, **asset_info}
    mapping = material_mapping(mat)
    if lights is None:
        lights = material_mod.scene_lights(scene)
    lights = [lo for lo in lights if getattr(lo, "type", None) == "LIGHT" and lo.data.type in
              ("SUN", "POINT", "SPOT", "AREA")]
    world_lights = []
    world_note = None
    if world_directions > 0 and scene.world is not None:
        if _cheap_world(scene.world):
            for d, rgb in material_mod.world_suns(scene, int(world_directions)):
                world_lights.append((np.asarray(d, np.float64), float(np.asarray(rgb) @ _LUMA)))
        else:
            world_note = "world skipped: not a constant colour or an equirectangular image"
    wanted = {o.name for o in objects}

    out = {k: [] for k in ("texels", "jacobians", "views", "light_dirs", "light_weights")}
    n_rays = 0
    frame_before = scene.frame_current
    subframe_before = scene.frame_subframe
    try:
        for frame in frames:
            scene.frame_set(frame)
            depsgraph = bpy.context.evaluated_depsgraph_get()
            cam_ev = cam.evaluated_get(depsgraph)
            origins, dirs, d_origin, d_dir, cell, resolution = camera_rays(scene, cam_ev, rays)
            n_rays += len(origins)
            per_obj: dict[str, list] = {}
            for i in range(len(origins)):
                ok, loc, _nrm, index, obj, _m = scene.ray_cast(depsgraph, tuple(origins[i]), tuple(dirs[i]))
                if not ok or obj is None:
                    continue
                name = getattr(obj, "original", obj).name
                if name not in wanted:
                    continue
                per_obj.setdefault(name, []).append((i, tuple(loc), index))
            for name, entries in per_obj.items():
                obj_ev = bpy.data.objects[name].evaluated_get(depsgraph)
                slots = [s.material for s in bpy.data.objects[name].material_slots]
                mesh = obj_ev.data
                keep = [e for e in entries if 0 <= e[2] < len(mesh.polygons) and slots and
                        slots[min(mesh.polygons[e[2]].material_index, len(slots) - 1)] == mat]
                if not keep:
                    continue
                idx = np.array([e[0] for e in keep])
                hits = np.array([e[1] for e in keep], np.float64)
                polys = np.array([e[2] for e in keep])
                arr = _mesh_arrays(obj_ev, mapping["uv_map"])
                geo = _hit_geometry(arr, polys, hits, origins[idx], dirs[idx], d_origin, d_dir, mapping,
                                    (height, width))
                frame_m = geo["frame"]
                out["texels"].append(geo["texels"])
                out["jacobians"].append(geo["jacobians"])
                out["views"].append(_to_frame(frame_m, _normalize(-dirs[idx])))
                dirs_l, weights_l = [], []
                for lo in lights:
                    wi, e, dist = _light_terms(lo, depsgraph, hits)
                    e = np.where(np.einsum("ij,ij->i", wi, geo["ng"]) > 0, e, 0.0)
                    if shadows:
                        lit = e > 0
                        if lit.any():
                            sh = np.zeros(len(hits), bool)
                            sh[lit] = _shadowed(scene, depsgraph, hits[lit], geo["ng"][lit], wi[lit], dist[lit])
                            e = np.where(sh, 0.0, e)
                    dirs_l.append(_to_frame(frame_m, wi))
                    weights_l.append(e)
                for d, e_w in world_lights:
                    wi = np.broadcast_to(_normalize(d), hits.shape).copy()
                    e = np.where(np.einsum("ij,ij->i", wi, geo["ng"]) > 0, e_w, 0.0)
                    if shadows and (e > 0).any():
                        lit = e > 0
                        sh = np.zeros(len(hits), bool)
                        sh[lit] = _shadowed(scene, depsgraph, hits[lit], geo["ng"][lit], wi[lit],
                                            np.full(int(lit.sum()), np.inf))
                        e = np.where(sh, 0.0, e)
                    dirs_l.append(_to_frame(frame_m, wi))
                    weights_l.append(e)
                n_l = len(dirs_l)
                out["light_dirs"].append(np.stack(dirs_l, axis=1) if n_l else np.zeros((len(hits), 0, 3)))
                out["light_weights"].append(np.stack(weights_l, axis=1) if n_l else np.zeros((len(hits), 0)))
    finally:
        scene.frame_set(frame_before, subframe=subframe_before)

    if not out["texels"]:
        raise AnalysisError(f"camera {cam.name!r} sees none of the objects using material {mat.name!r} "
                            f"({', '.join(sorted(wanted))}) at frame{'s' if len(frames) > 1 else ''} "
                            f"{', '.join(map(str, frames))}: aim the camera at them")
    light_meta = [{"name": lo.name, "kind": lo.data.type.lower()} for lo in lights]
    light_meta += [{"name": f"world {i}", "kind": "world", "direction_world": [round(float(v), 6) for v in d]}
                   for i, (d, _e) in enumerate(world_lights)]
    scene_info = {"blend": bpy.data.filepath or None, "scene": scene.name, "camera": cam.name,
                  "camera_type": cam.data.type.lower(), "material": mat.name, "objects": sorted(wanted),
                  "frames": frames, "rays_per_side": rays, "resolution": list(resolution), "mapping": mapping,
                  "uv_map": mapping["uv_map"], "shadows": bool(shadows), "world_directions": int(world_directions)}
    if world_note:
        scene_info["world_note"] = world_note
    try:
        return focus.build_requirements(
            height, width, np.concatenate(out["texels"]), np.concatenate(out["jacobians"]),
            np.concatenate(out["views"]), np.concatenate(out["light_dirs"]), np.concatenate(out["light_weights"]),
            light_meta, cell, margin=margin, quantile=quantile, asset=info, scene=scene_info, rays=n_rays)
    except focus.FocusError as exc:
        raise AnalysisError(str(exc)) from None
