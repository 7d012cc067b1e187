# SPDX-License-Identifier: GPL-3.0-or-later
"""Asset -> Cycles material: latent images, the generated OSL script node, drivers, light linking.

``build_material(asset, obj, lights=None, mode=None, representation="neural", ...,
fallback_asset=None, area_samples=2, world_directions=0, slot=None)``

* ``mode="closure"`` (:data:`CLOSURE_MODE`; the default for a neural asset without a PCA
  fallback, else ``"key_lights"``): the lobe decoder's
  shader (``osl.closure_shader``) returns closures that Cycles lights like any
  material: every light, the world, emissive meshes and bounce light, with
  its own shadows, passes and light groups. The builder reads no light and
  touches no light linking (it only removes the object from receiver
  collections it made itself in an earlier key-light build), and writes only
  the chosen material slot. The asset needs a lobe decoder.
* ``mode="key_lights"`` ("Exact key lights") and ``"key_closure"``: the
  paper's decoder evaluated per modeled light (``osl.generator``), below.
* ``slot``: the material slot to write; None = the active slot
  (``obj.active_material_index``) of an object with several slots, else slot 0.

* ``representation``: ``"neural"`` (the OSL script node), ``"pca"`` (the PCA
  fallback node group, SVM) or ``"both"``: a neural ``asset`` plus a PCA
  ``fallback_asset`` of the same texel grid (passing ``fallback_asset`` with
  ``"neural"`` means ``"both"``). The material then holds the script node and
  the PCA group, mixed by a Mix Shader whose factor is the Value node
  ``NBTF Representation``, driven by the material's custom property
  ``nbtf_pca`` (0 = Neural OSL, 1 = PCA fallback; :func:`set_representation`).
* Area lights (square, rectangle, disk, ellipse) are modeled as
  ``area_samples**2`` stratified sample points (``osl.lights.area_offsets``),
  each a point emitter with the area light's cosine falloff and an equal
  share of its power; drivers feed the light's position, its local X / Y
  axes times size_x / size_y, and its -Z axis.
* ``world_directions=K`` (key_lights only) adds the world as (at most) K
  suns in fixed world directions with irradiance ``radiance x solid angle``
  (:func:`world_suns`), over the whole sphere: a constant world colour uses
  the Fibonacci sphere of ``osl.world.world_directions_constant`` (K
  rounded up to even); an equirectangular Environment Texture is
  importance-sampled by luminance (``osl.world.world_directions_image``);
  any other world is rendered once by Cycles to a small equirectangular
  image (``world_capture``) and sampled the same way. These are computed at
  build time; ``mat["nbtf_world_fingerprint"]`` lets the panel flag a world
  changed since (Update Lights).

* Validates everything first (asset, object, lights, Simplify, OSL, the OSL
  source compiles) and raises :class:`MaterialError` without touching the
  scene; only then builds.
* Idempotent: the material ``NBTF <asset name>``, its images
  (``NBTF <name> latents<g>``, ``... stats_mean``, ``... stats_std``) and its
  text block (``NBTF <name>.osl``) are reused and overwritten; the node tree
  and its drivers are rebuilt; nothing accumulates.
* Images: float RGBA, Non-Color, ``CHANNEL_PACKED`` alpha, full float
  precision, packed into the .blend (exact, stored as float EXR), or saved
  as 32-bit EXR files in ``image_dir``. Asset maps
  have row 0 at the top (EXR order); Blender images have row 0 at the
  bottom, so rows are flipped. Texel (row r, column c) covers
  u in [c/W, (c+1)/W], v in [1 - (r+1)/H, 1 - r/H] of one texture repeat.
  The tangent frame's x is +u, y is +v.
* Texture coordinates: UV map -> Mapping (scale, rotation about the normal)
  -> Image Texture (Closest, Repeat). The scale is ``uv_scale`` if given,
  else from ``asset.texel_size_mm`` and the mesh's world-space area per UV
  area (real-world size), else 1.
* Drivers feed each modeled light's sockets: world position
  (``LOC_X/Y/Z``), direction (the local Z axis: RNA path ``matrix_world[2][i]``, column-major; a spot shines along
  -Z), colour x energy, spot size and blend. Moving or animating a light
  updates the shader inputs.
* Light linking (key_lights mode): each modeled light excludes the object
  (``light.light_linking.receiver_collection``), so Cycles does not add the
  light again. In key_closure mode the key light stays linked (Cycles
  supplies its sampling and shadows). A light without a receiver collection
  gets ``NBTF receivers <light>``; one that already has the user's collection
  gets the object added to it as EXCLUDE, its earlier state recorded in
  ``obj["nbtf_light_links"]``. A rebuild, a closure build, ``nbtf.remove_material``
  and a slot swapped by hand (``handlers.py``) undo exactly what was added.

A point or spot light's radius (soft falloff on or off) and a sun's angle
reach the shader by drivers: the irradiance of Cycles' uniform cone of
directions, clipped by the horizon; the BTF is looked up at the light's
centre direction (the PCA group ignores radius and angle). The world cannot be light-linked:
with ``world_directions`` keep ``ambient_strength`` at 0, or the ambient
closure sees the world a second time.
"""

from __future__ import annotations

import math
import os
from typing import Any

import bpy
import numpy as np

from ..osl import closure_shader, generator
from ..osl import lights as light_model
from ..osl import world as world_model
from ..trainer.decoder import fade_limits
from . import bpy_env

PREFIX = "NBTF"
RECEIVER_PREFIX = "NBTF receivers"
REPRESENTATIONS = ("neural", "pca", "both")
_KIND = {"SUN": "sun", "POINT": "point", "SPOT": "spot", "AREA": "area"}
SWITCH_NODE = "NBTF Representation"
SWITCH_PROP = "nbtf_pca"
BACKEND_NODE = "NBTF Backend"
MAX_WORLD_DIRECTIONS = 64
CLOSURE_MODE = "closure"
MODES = (CLOSURE_MODE, *generator.MODES)


def light_kind(light_obj) -> str:
    """sun | point | spot | area of a light object (KeyError for other types)."""
    return _KIND[light_obj.data.type]


class MaterialError(RuntimeError):
    """A clear, user-facing reason why the material cannot be built (the scene is unchanged)."""


def material_name(asset) -> str:
    return f"{PREFIX} {asset.name}"


def image_names(asset) -> list[str]:
    k = int(np.shape(_maps(asset))[2])
    return [f"{PREFIX} {asset.name} latents{g}" for g in range((k + 3) // 4)] + \
           [f"{PREFIX} {asset.name} stats_mean", f"{PREFIX} {asset.name} stats_std"]


def albedo_image_name(asset, pca: bool = False) -> str:
    return f"{PREFIX} {asset.name} {'pca_' if pca else ''}albedo"


def ambient_albedo(asset, ambient_strength: float):
    """The texel albedo map (H, W, 3) the ambient term uses: stored in the asset (``fit``), else computed
    here (``trainer.albedo``, seconds for 32 x 32 texels) when the ambient is on; None when it is off and
    the asset has none (the ambient then adds nothing: rebuild with ambient_strength > 0)."""
    stored = getattr(asset, "albedo", None)
    if stored is not None:
        return np.asarray(stored, np.float32)
    if not float(ambient_strength) > 0.0:
        return None
    cached = asset.__dict__.get("_albedo")
    if cached is None:
        from ..trainer.albedo import directional_albedo  # noqa: PLC0415

        cached = asset.__dict__["_albedo"] = directional_albedo(asset)
    return cached


def text_name(asset) -> str:
    return f"{PREFIX} {asset.name}.osl"


def _maps(asset):
    return asset.latents if asset.method == "neural" else asset.pca_coeffs


# -- validation (no side effects) ---------------------------------------------------------------

def fresh_material(asset, created: list):
    """The asset's material (made and recorded in ``created`` if new) with an empty node tree and no drivers.

    Rebuilding reuses the material, so nothing accumulates across builds.
    """
    mat = bpy.data.materials.get(material_name(asset))
    if mat is None:
        mat = bpy.data.materials.new(material_name(asset))
        created.append(mat)
    if mat.node_tree is None:  # Blender < 5 (5.x: always nodes; use_nodes is deprecated)
        mat.use_nodes = True
    nt = mat.node_tree
    if nt.animation_data is not None:
        nt.animation_data_clear()
    nt.nodes.clear()
    return mat, nt


def check_simplify(scene) -> None:
    if scene.render.use_simplify:
        limit = getattr(scene.cycles, "texture_limit_render", "OFF")
        if limit != "OFF":
            raise MaterialError(
                f"Simplify > Texture Limit (render) is set to {limit}: it would downsample the latent and "
                "statistics maps and corrupt the BTF. Set it to 'No Limit' (or turn Simplify off) and build again.")


def _validate_asset(asset, representation: str) -> None:
    if asset is None:
        raise MaterialError("no asset given")
    try:
        asset.validate()
    except Exception as exc:  # AssetError or a plain ValueError from a test double
        raise MaterialError(f"asset {getattr(asset, 'name', '?')!r} is invalid: {exc}") from exc
    if representation in ("neural", "both") and asset.method != "neural":
        raise MaterialError(f"asset {asset.name!r} is a {asset.method} asset; the neural representation "
                            "needs a neural asset (use representation='pca')")
    if representation == "pca" and asset.method != "pca":
        raise MaterialError(f"asset {asset.name!r} is a {asset.method} asset; the PCA fallback needs a PCA asset")


def scene_lights(scene) -> list:
    """Light objects of the scene that render (visible in renders), in name order."""
    out = []
    for obj in scene.objects:
        if obj.type == "LIGHT" and not obj.hide_render:
            out.append(obj)
    return sorted(out, key=lambda o: o.name)


def _resolve_lights(scene, lights, mode: str, world_directions: int = 0) -> list:
    if lights is None:
        lights = scene_lights(scene)
    lights = list(lights)
    for lo in lights:
        if getattr(lo, "type", None) != "LIGHT":
            raise MaterialError(f"{getattr(lo, 'name', lo)!r} is not a light object")
        if lo.data.type not in _KIND:
            raise MaterialError(f"light {lo.name!r} is a {lo.data.type} light; supported: sun, point, spot, area")
        if lo.data.type == "AREA":
            if getattr(lo.data.cycles, "is_portal", False):
                raise MaterialError(f"area light {lo.name!r} is a portal: portals emit nothing to model; "
                                    "hide it from renders or pass lights=[...] without it")
            spread = float(getattr(lo.data, "spread", math.pi))
            if spread < math.pi - 1e-4:
                raise MaterialError(f"area light {lo.name!r} has Spread {math.degrees(spread):.1f} degrees; the "
                                    "sample-point model assumes 180 degrees (a Lambertian emitter)")
        if lo.data.type == "SPOT":
            scale = lo.scale if lo.parent is None else lo.matrix_world.to_scale()   # (a fresh scale: no update yet)
            sx, sy = (float(abs(v)) for v in scale[:2])
            if abs(sx - sy) > 1e-4 * max(sx, sy, 1e-12):
                raise MaterialError(f"spot light {lo.name!r} is scaled {sx:.3g} x {sy:.3g}: Cycles makes its cone "
                                    "elliptic, the exact key-light modes model a round cone; scale it uniformly, "
                                    "or use the lighting mode Closures, which Cycles lights itself")
        if getattr(lo.data, "node_tree", None) is not None and getattr(lo.data, "use_nodes", False):
            raise MaterialError(f"light {lo.name!r} has a light node tree, which the exact key-light modes do not "
                                "model; remove it, or use the lighting mode Closures")
    if len({lo.name for lo in lights}) != len(lights):
        raise MaterialError("the same light is given twice")
    if mode == "key_lights" and not lights and not world_directions:
        raise MaterialError("key-light mode needs at least one sun, point, spot or area light in the scene; "
                            "add a light (or pass lights=[...]) and build again")
    if mode == "key_closure" and len(lights) != 1:
        raise MaterialError(f"key-closure mode models exactly one key light, got {len(lights)}: "
                            "pass lights=[key_light]")
    return lights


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


def _uv_scale(asset, obj, uv_scale) -> tuple[float, float]:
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


# -- real-world size: the Mapping scale, live ---------------------------------------------------
MAPPING_NODE = "NBTF Mapping"
UV_SCALE_INPUT = "UV Scale"          # the PCA node group's input (its own Mapping node reads it)
UV_LENGTH_PROP = "nbtf_uv_length"    # scene units per UV unit of the object the material was fitted to
TILE_ASPECT_PROP = "nbtf_tile_aspect"  # tile height / width (texels)
AUTO_TILE_PROP = "nbtf_auto_tile"    # the tile size a build chose by itself (physical, else one per UV unit)
_recording = False                   # record_mapping sets tile_size: its update must not re-derive the scale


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


def _validate_object(obj, uv_map: str | None) -> str:
    if obj is None or getattr(obj, "type", None) != "MESH":
        raise MaterialError(f"{getattr(obj, 'name', obj)!r} is not a mesh object")
    layers = obj.data.uv_layers
    if not len(layers):
        raise MaterialError(f"mesh {obj.name!r} has no UV map: the BTF needs UVs for its texel coordinates and "
                            "tangent frame")
    if uv_map:
        if uv_map not in layers:
            raise MaterialError(f"mesh {obj.name!r} has no UV map {uv_map!r}")
        return uv_map
    return layers.active.name


# -- building ----------------------------------------------------------------------------------

def _ensure_image(name: str, data: np.ndarray, created: list, image_dir=None) -> bpy.types.Image:
    """A float RGBA image holding ``data`` (H, W, 4), row 0 = top: packed, or saved as EXR in ``image_dir``."""
    h, w = data.shape[:2]
    img = bpy.data.images.get(name)
    if img is not None and (tuple(img.size) != (w, h) or not img.is_float):
        bpy.data.images.remove(img)
        img = None
    if img is None:
        img = bpy.data.images.new(name, w, h, alpha=True, float_buffer=True, is_data=True)
        created.append(img)
    img.colorspace_settings.is_data = True
    img.colorspace_settings.name = "Non-Color"
    img.alpha_mode = "CHANNEL_PACKED"
    if hasattr(img, "use_half_precision"):
        img.use_half_precision = False
    flat = np.ascontiguousarray(np.flipud(np.asarray(data, dtype=np.float32))).ravel()
    img.pixels.foreach_set(flat)
    img.update()
    if image_dir is None:
        img.pack()
        return img
    if img.packed_file is not None:
        img.unpack(method="REMOVE")
        img.pixels.foreach_set(flat)
    path = os.path.join(os.fspath(image_dir), generator.sanitize_identifier(name) + ".exr")
    img.filepath_raw = path
    img.file_format = "OPEN_EXR"
    img.save()  # full float (32-bit) EXR for float images
    return img


def _rgba(maps: np.ndarray, fill_alpha: float = 1.0) -> np.ndarray:
    h, w, c = maps.shape
    out = np.zeros((h, w, 4), np.float32)
    out[..., 3] = fill_alpha
    out[..., :c] = maps
    return out


def _add_driver(target, path: str, index: int, sources: list[tuple[str, Any, str, str]], expression: str | None):
    """Driver on ``target.path[index]``; sources: (var name, id, id_type, data_path | 'LOC_X' ...)."""
    fc = target.driver_add(path, index) if index >= 0 else target.driver_add(path)
    drv = fc.driver
    for var in list(drv.variables):
        drv.variables.remove(var)
    for name, id_block, id_type, prop in sources:
        var = drv.variables.new()
        var.name = name
        if prop.startswith("LOC_"):
            var.type = "TRANSFORMS"
            t = var.targets[0]
            t.id = id_block
            t.transform_type = prop
            t.transform_space = "WORLD_SPACE"
        else:
            var.type = "SINGLE_PROP"
            t = var.targets[0]
            t.id_type = id_type
            t.id = id_block
            t.data_path = prop
    if expression is None:
        drv.type = "AVERAGE"
    else:
        drv.type = "SCRIPTED"
        drv.expression = expression
    return fc


# Area (in units of size x size_y) of an area light's shape: Cycles divides a normalized light's power by it.
_SHAPE_AREA = {"SQUARE": "s * s", "RECTANGLE": "s * t", "DISK": "0.7853981633974483 * s * s",
               "ELLIPSE": "0.7853981633974483 * s * t"}


def light_power_driver(light_obj, channel: int) -> tuple[list, str]:
    """(driver sources, simple expression) of a modeled light's colour x strength, channel ``channel``, as Cycles
    emits it: colour (times the blackbody colour when ``use_temperature``) x energy x 2^exposure, 0 once the
    light is hidden from render; an area light with ``normalize`` off emits its power per unit area, i.e.
    its normalized power times its area. Simple expressions only: they run without Python scripts."""
    data = light_obj.data
    sources = [("c", data, "LIGHT", f"color[{channel}]"), ("e", data, "LIGHT", "energy"),
               ("x", data, "LIGHT", "exposure"), ("h", light_obj, "OBJECT", "hide_render"),
               ("u", data, "LIGHT", "use_temperature"), ("k", data, "LIGHT", f"temperature_color[{channel}]")]
    expression = "c * e * pow(2, x) * (1 - h) * (k if u else 1)"
    if data.type == "AREA":
        sources += [("n", data, "LIGHT", "normalize"), ("s", data, "LIGHT", "size"),
                    ("t", data, "LIGHT", "size_y")]
        expression += f" * (1 if n else {_SHAPE_AREA[data.shape]})"
    return sources, expression


def _drive_light(node, index: int, light_obj) -> None:
    kind = _KIND[light_obj.data.type]
    socks = light_model.light_sockets(index, kind)
    data = light_obj.data
    for role, sock_name in socks.items():
        sock = node.inputs[sock_name]
        if role == "position":
            for i, axis in enumerate("XYZ"):
                _add_driver(sock, "default_value", i, [("v", light_obj, "OBJECT", f"LOC_{axis}")], None)
        elif role == "direction":
            for i in range(3):
                _add_driver(sock, "default_value", i, [("v", light_obj, "OBJECT", f"matrix_world[2][{i}]")], None)
        elif role == "spot_direction":
            for i in range(3):
                _add_driver(sock, "default_value", i, [("v", light_obj, "OBJECT", f"matrix_world[2][{i}]")], "-v")
        elif role == "color":
            for i in range(3):
                sources, expression = light_power_driver(light_obj, i)
                _add_driver(sock, "default_value", i, sources, expression)
        elif role in ("axis_u", "axis_v"):
            col = 0 if role == "axis_u" else 1
            size = "size_y" if role == "axis_v" and data.shape in ("RECTANGLE", "ELLIPSE") else "size"
            for i in range(3):
                _add_driver(sock, "default_value", i, [("v", light_obj, "OBJECT", f"matrix_world[{col}][{i}]"),
                                                       ("s", data, "LIGHT", size)], "v * s")
        elif role == "area_normal":
            for i in range(3):
                _add_driver(sock, "default_value", i, [("v", light_obj, "OBJECT", f"matrix_world[2][{i}]")], "-v")
        elif role == "spot_size":
            _add_driver(sock, "default_value", -1, [("v", data, "LIGHT", "spot_size")], None)
        elif role == "spot_blend":
            _add_driver(sock, "default_value", -1, [("v", data, "LIGHT", "spot_blend")], None)
        elif role == "radius":
            _add_driver(sock, "default_value", -1, [("v", data, "LIGHT", "shadow_soft_size")], None)
        elif role == "angle":
            _add_driver(sock, "default_value", -1, [("v", data, "LIGHT", "angle")], None)
        elif role == "soft_falloff":
            _add_driver(sock, "default_value", -1, [("v", data, "LIGHT", "use_soft_falloff")], None)


LINK_RECORD = "nbtf_light_links"   # obj[...]: {light name: the object's link state before we excluded it}


def _unlink_receiver(light_obj, obj) -> None:
    """Undo this add-on's exclusion of ``obj`` from ``light_obj`` (our collection, or the user's one we joined)."""
    coll = light_obj.light_linking.receiver_collection
    record = obj.get(LINK_RECORD)
    before = record.get(light_obj.name) if record is not None else None
    if coll is not None and coll.name.startswith(RECEIVER_PREFIX):
        if obj.name in coll.objects:
            coll.objects.unlink(obj)
        if not len(coll.objects) and not len(coll.children):
            light_obj.light_linking.receiver_collection = None
            if coll.users == 0:
                bpy.data.collections.remove(coll)
    elif coll is not None and before is not None and obj.name in coll.objects:
        if before == "ABSENT":      # the user's collection: leave it as we found it
            coll.objects.unlink(obj)
        else:
            coll.collection_objects[list(coll.objects).index(obj)].light_linking.link_state = before
    if before is not None:
        del record[light_obj.name]
        if not len(record):
            del obj[LINK_RECORD]


def _exclude_receiver(light_obj, obj, created: list) -> None:
    coll = light_obj.light_linking.receiver_collection
    if coll is None:
        name = f"{RECEIVER_PREFIX} {light_obj.name}"
        coll = bpy.data.collections.get(name) or bpy.data.collections.new(name)
        if coll not in created and coll.users == 0:
            created.append(coll)
        light_obj.light_linking.receiver_collection = coll
    record = obj.get(LINK_RECORD)
    if record is None:
        obj[LINK_RECORD] = {}
        record = obj[LINK_RECORD]
    if light_obj.name not in record:   # the state to restore, taken once (a rebuild must not record our own)
        if obj.name in coll.objects:
            record[light_obj.name] = coll.collection_objects[list(coll.objects).index(obj)].light_linking.link_state
        else:
            record[light_obj.name] = "ABSENT"
    if obj.name not in coll.objects:
        coll.objects.link(obj)
    i = list(coll.objects).index(obj)
    coll.collection_objects[i].light_linking.link_state = "EXCLUDE"


def _update_light_linking(scene, obj, modeled: list, mode: str, created: list) -> None:
    keep = {lo.name for lo in modeled} if mode == "key_lights" else set()
    for lo in bpy.data.objects:
        if lo.type == "LIGHT" and lo.name not in keep:
            _unlink_receiver(lo, obj)
    if mode == "key_lights":
        for lo in modeled:
            _exclude_receiver(lo, obj, created)


def needs_light_exclusion(obj) -> bool:
    """Whether a slot of ``obj`` holds an Exact Key Lights material (the one mode that excludes the object)."""
    return any(slot.material is not None and slot.material.get("nbtf_mode") == "key_lights"
               for slot in obj.material_slots)


def release_light_linking(obj) -> int:
    """Remove every light-linking exclusion this add-on made for ``obj``; return how many lights it touched.

    Called when the BTF material is removed or replaced (``nbtf.remove_material``, and the handler in
    ``handlers.py`` when a slot's material is swapped by hand), so the object gets its lights back."""
    touched = 0
    for lo in bpy.data.objects:
        if lo.type != "LIGHT":
            continue
        coll = lo.light_linking.receiver_collection
        record = obj.get(LINK_RECORD)
        ours = coll is not None and coll.name.startswith(RECEIVER_PREFIX) and obj.name in coll.objects
        if ours or (record is not None and lo.name in record):
            _unlink_receiver(lo, obj)
            touched += 1
    if LINK_RECORD in obj:
        del obj[LINK_RECORD]
    return touched


def world_suns(scene, count: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """The world as at most ``count`` suns over the whole sphere: [(world direction towards the light,
    colour x irradiance (3,))].

    * A Background node with Color and Strength unconnected (constant radiance ``L = colour x strength``):
      the Fibonacci sphere of ``osl.world.world_directions_constant`` (suns of irradiance ``L w_j``).
    * A Background whose Color is an equirectangular Environment Texture (its Vector unconnected) and
      whose Strength is unconnected: the image's luminance is importance-sampled
      (``osl.world.world_directions_image``), each chosen pixel a sun of ``radiance x strength x w_j``.
    * Any other world node tree (Sky Texture, Mapping, mixes, ...): Cycles renders it once to a small
      equirectangular image (``world_capture.capture_world``), which is importance-sampled the same way.
    """
    world = scene.world
    if world is None:
        raise MaterialError("world_directions needs a world (the scene has no world): add one, or set World "
                            "Directions to 0")
    nt = world.node_tree
    bg = None
    if nt is not None:
        outs = [nd for nd in nt.nodes if nd.bl_idname == "ShaderNodeOutputWorld" and nd.inputs["Surface"].is_linked]
        out = next((nd for nd in outs if nd.is_active_output), outs[0] if outs else None)
        if out is None:
            raise MaterialError("world_directions: the world's output is not connected (the world is black); set "
                                "World Directions to 0")
        bg = out.inputs["Surface"].links[0].from_node
        if bg.bl_idname != "ShaderNodeBackground" or bg.inputs["Strength"].is_linked:
            bg = None
    if bg is not None and not bg.inputs["Color"].is_linked:
        radiance = np.array(tuple(bg.inputs["Color"].default_value)[:3], np.float64) * \
            float(bg.inputs["Strength"].default_value)
        dirs, weights = world_model.world_directions_constant(count)
        return [(d, radiance * w) for d, w in zip(dirs, weights)]
    env = bg.inputs["Color"].links[0].from_node if bg is not None else None
    if env is not None and env.bl_idname == "ShaderNodeTexEnvironment" and env.projection == "EQUIRECTANGULAR" \
            and not env.inputs["Vector"].is_linked and env.image is not None and not env.mute:
        rgb = _image_linear_rgb(env.image)   # exact: the image itself, not a render of it
        strength = float(bg.inputs["Strength"].default_value)
    else:
        from . import world_capture  # noqa: PLC0415

        rgb, strength = world_capture.capture_world(world), 1.0
    dirs, weights, radiance = world_model.world_directions_image(rgb, count)
    return [(d, r * strength * w) for d, w, r in zip(dirs, weights, radiance)]


def world_fingerprint(world) -> str:
    from .world_capture import world_fingerprint as fingerprint  # noqa: PLC0415

    return fingerprint(world)


def world_changed(mat, scene) -> bool:
    """Whether the world differs from the one ``mat``'s world directions were computed from."""
    return bool(mat.get("nbtf_world_directions")) and \
        mat.get("nbtf_world_fingerprint", "") != world_fingerprint(scene.world)


def _image_linear_rgb(img) -> np.ndarray:
    """(H, W, 3) float64 pixels of ``img`` (row 0 = bottom), sRGB byte images linearized."""
    w, h = img.size
    if w < 1 or h < 1:
        raise MaterialError(f"environment image {img.name!r} has no pixels (missing file?)")
    px = np.empty(w * h * img.channels, np.float32)
    img.pixels.foreach_get(px)
    px = px.reshape(h, w, img.channels).astype(np.float64)
    rgb = px[..., :3] if img.channels >= 3 else np.repeat(px[..., :1], 3, axis=2)
    if not img.is_float and img.colorspace_settings.name in ("sRGB", "sRGB EOTF"):
        rgb = np.where(rgb <= 0.04045, rgb / 12.92, ((rgb + 0.055) / 1.055) ** 2.4)
    return rgb


def set_representation(mat, value: float) -> None:
    """The material's switch: 0 = Neural OSL, 1 = PCA fallback (materials built with both)."""
    if SWITCH_PROP not in mat.keys():
        raise MaterialError(f"material {mat.name!r} holds one representation only (build it with fallback_asset)")
    mat[SWITCH_PROP] = float(min(max(value, 0.0), 1.0))
    mat.node_tree.nodes[SWITCH_NODE].outputs[0].default_value = mat[SWITCH_PROP]  # also without driver update


def _clear_switch(mat) -> None:
    for key in (SWITCH_PROP, "nbtf_fallback_asset", "nbtf_pca_grid"):
        if key in mat.keys():
            del mat[key]


def _check_image_dir(image_dir):
    """None (pack the images), or a writable folder as a str; else MaterialError."""
    if image_dir is None:
        return None
    image_dir = os.fspath(image_dir)
    if not os.path.isdir(image_dir) or not os.access(image_dir, os.W_OK):
        raise MaterialError(f"image folder {image_dir!r} does not exist or is not writable")
    return image_dir


def _check_compiles(source: str) -> None:
    """The generated source compiles and the script node can be compiled (oslquery); else MaterialError."""
    ok, messages = bpy_env.compile_osl_source(source)
    if not ok:
        raise MaterialError(f"the generated OSL shader does not compile:\n{messages}")
    try:
        bpy_env.ensure_oslquery()
    except bpy_env.OSLCompileError as exc:
        raise MaterialError(str(exc)) from exc


def _closure_shader_source(asset) -> str:
    if getattr(asset, "lobe_decoder", None) is None:
        raise MaterialError(f"asset {asset.name!r} has no lobe decoder, which closure mode needs: fit one "
                            "(Fit Closures in the Neural BTF panel, or `python -m trainer lobes ASSET SRC`), or "
                            "choose the lighting mode Exact Key Lights")
    try:
        return closure_shader.generate_closure_shader(
            asset.lobe_decoder, closure_shader.ClosureShaderOptions(shader_name=f"nbtf_{asset.name}_closures",
                                                                    asset_name=asset.name,
                                                                    view_fade=fade_limits(asset.sampling)[1]))
    except ValueError as exc:
        raise MaterialError(f"cannot generate the closure shader: {exc}") from exc


def _check_slot(obj, slot) -> int:
    n = len(obj.data.materials)
    if slot is None:
        return int(obj.active_material_index) if n > 1 else 0
    if isinstance(slot, bool) or not isinstance(slot, int) or slot < 0 or (n and slot >= n) or (not n and slot):
        raise MaterialError(f"material slot {slot!r} does not exist on {obj.name!r} ({n} slots)")
    return slot


def _check_other_slots(asset, obj, slot: int, mode: str, other_slots: str) -> None:
    if other_slots not in ("refuse", "exclude"):
        raise MaterialError(f"other_slots must be 'refuse' or 'exclude', got {other_slots!r}")
    if mode != "key_lights" or other_slots == "exclude":
        return
    others = sorted({m.name for i, m in enumerate(obj.data.materials)
                     if i != slot and m is not None and m.name != material_name(asset)})
    if others:
        raise MaterialError(f"object {obj.name!r} has other material slots ({', '.join(others)}): the exact key-light "
                            "mode excludes the whole object from its modeled lights (light linking), so they would "
                            "lose those lights too. Use the lighting mode Closures (no light linking), or accept it "
                            "(Exclude Whole Object in the panel, other_slots='exclude')")


def _assign_slot(obj, mat, slot: int) -> None:
    slots = obj.data.materials
    if len(slots):
        if slots[slot] is None or slots[slot].name != mat.name:
            slots[slot] = mat
    else:
        slots.append(mat)


def build_material(asset, obj, lights=None, mode: str | None = None, representation: str = "neural",
                   image_dir=None, *, scene=None, shadows: bool | None = None, ambient_strength: float = 0.0,
                   rotation: float = 0.0, uv_scale=None, uv_map: str | None = None,
                   interpolation: str = "Closest", fallback_asset=None, area_samples: int = 2,
                   world_directions: int = 0, pca_grid: int | None = None, slot: int | None = None,
                   other_slots: str = "refuse") -> bpy.types.Material:
    """Build (or rebuild) the BTF material of ``asset`` on ``obj`` for ``lights`` (default: the scene's).

    ``image_dir``: None (default) packs the images into the .blend (exact, as
    float EXR); a folder saves them there as 32-bit float EXR files
    (``NBTF_<name>_latents0.exr`` ...) referenced by path instead (neural maps only).
    ``fallback_asset``: a PCA asset of the same texel grid: the material holds both representations
    and the switch (see the module docstring). ``area_samples``: sample points per side of each
    area light (1..4). ``world_directions``: K suns for a constant world (0: none).
    ``pca_grid``: the PCA grid size (None: the asset's stored atlas, else 9).
    ``other_slots`` (key_lights mode): light linking excludes the whole object from the modeled lights, so
    an object whose other slots hold other materials is refused (``"refuse"``) unless ``"exclude"``
    accepts that they lose those lights too.
    ``shadows`` (key_lights, OSL): traced shadows of the modeled lights; None (default): on where the scene
    renders on the CPU (``trace`` needs it). Raises :class:`MaterialError` (scene unchanged) on any invalid input.
    """
    scene = scene or bpy.context.scene
    if shadows is None:
        shadows = scene.cycles.device == "CPU"
    if mode is None:   # closures for a neural asset; the PCA group and the switch are emission-based
        mode = CLOSURE_MODE if representation == "neural" and fallback_asset is None else "key_lights"
    if fallback_asset is not None and representation == "neural":
        representation = "both"
    if representation not in REPRESENTATIONS:
        raise MaterialError(f"unknown representation {representation!r}; known: {', '.join(REPRESENTATIONS)}")
    if mode not in MODES:
        raise MaterialError(f"unknown mode {mode!r}; known: {', '.join(MODES)}")
    if interpolation not in ("Closest", "Linear"):
        raise MaterialError("interpolation must be 'Closest' or 'Linear'")
    if mode == CLOSURE_MODE:
        return _build_closure_material(asset, obj, representation, fallback_asset, scene, rotation, uv_scale,
                                       uv_map, interpolation, image_dir, slot)
    _validate_asset(asset, representation)
    pca_asset = asset if representation == "pca" else None
    if representation == "both":
        if fallback_asset is None:
            raise MaterialError("representation='both' needs fallback_asset (a PCA asset of the same texels)")
        _validate_asset(fallback_asset, "pca")
        if (fallback_asset.height, fallback_asset.width) != (asset.height, asset.width):
            raise MaterialError(f"the fallback asset's texel grid {fallback_asset.width} x {fallback_asset.height} "
                                f"differs from the neural asset's {asset.width} x {asset.height}")
        if bool(fallback_asset.cosine_included) != bool(asset.cosine_included):
            raise MaterialError("the neural and the fallback asset disagree on cosine_included")
        pca_asset = fallback_asset
    elif fallback_asset is not None:
        raise MaterialError("fallback_asset goes with representation='neural' or 'both', not 'pca'")
    uv_name = _validate_object(obj, uv_map)
    slot = _check_slot(obj, slot)
    _check_other_slots(asset, obj, slot, mode, other_slots)
    check_simplify(scene)
    if not (math.isfinite(float(ambient_strength)) and math.isfinite(float(rotation))):
        raise MaterialError("ambient_strength and rotation must be finite")
    if mode == "key_closure" and float(ambient_strength) != 0.0:
        raise MaterialError("key_closure mode has no ambient term: Cycles lights its key closure with the world and "
                            "bounce light itself (an ambient would count the world twice); ambient_strength is for "
                            "mode='key_lights'")
    if not (isinstance(area_samples, int) and 1 <= area_samples <= light_model.MAX_AREA_SAMPLES):
        raise MaterialError(f"area_samples must be an integer 1..{light_model.MAX_AREA_SAMPLES}")
    if not (isinstance(world_directions, int) and 0 <= world_directions <= MAX_WORLD_DIRECTIONS):
        raise MaterialError(f"world_directions must be an integer 0..{MAX_WORLD_DIRECTIONS}")
    if world_directions and mode != "key_lights":
        raise MaterialError("world_directions needs mode='key_lights' (the closure mode models one key light)")
    lights = _resolve_lights(scene, lights, mode, world_directions)
    suns = world_suns(scene, world_directions) if world_directions else []
    if not lights and not suns:
        raise MaterialError("nothing to model: no lights and the world is black (world_directions found no light)")
    scale = _uv_scale(asset, obj, uv_scale)
    image_dir = _check_image_dir(image_dir)

    pca = None
    if pca_asset is not None:
        from . import pca_nodes  # noqa: PLC0415

        pca_nodes.check_lights(lights)
        pca = (pca_asset, pca_nodes.basis_grid(pca_asset, pca_grid))

    if representation == "pca":
        created: list = []
        try:
            mat = pca_nodes.build_pca_material(asset, obj, lights, mode=mode, scene=scene, uv_scale=scale,
                                               uv_map=uv_name, rotation=rotation, ambient_strength=ambient_strength,
                                               basis=pca[1], created=created, area_samples=area_samples,
                                               world=suns, slot=slot)
            record_mapping(mat, asset, obj, scale)
            return mat
        except Exception:
            _remove_created(created)
            raise

    if not bpy_env.osl_available():
        raise MaterialError("this Blender has no OSL support; use representation='pca'")
    specs = _light_specs(lights, area_samples) + [generator.LightSpec("sun", f"World {j}") for j in range(len(suns))]
    options = generator.GeneratorOptions(mode=mode, cosine_included=bool(asset.cosine_included),
                                         shader_name=f"nbtf_{asset.name}", asset_name=asset.name,
                                         ambient_strength=float(ambient_strength),
                                         fade_cos=fade_limits(asset.sampling))
    try:
        source = generator.generate_osl(asset.decoder, specs, options)
    except ValueError as exc:
        raise MaterialError(f"cannot generate the shader: {exc}") from exc
    _check_compiles(source)

    created = []
    try:
        mat = _build_neural(asset, obj, lights, mode, scene, source, scale, uv_name, shadows, ambient_strength,
                            rotation, interpolation, created, image_dir, pca=pca, suns=suns,
                            area_samples=area_samples, slot=slot)
        record_mapping(mat, asset, obj, scale)
        return mat
    except Exception:
        _remove_created(created)
        raise


def _build_closure_material(asset, obj, representation, fallback_asset, scene, rotation, uv_scale, uv_map,
                            interpolation, image_dir, slot) -> bpy.types.Material:
    """Closure mode: validate everything, then build (see the module docstring)."""
    from . import closure_nodes  # noqa: PLC0415

    if representation not in ("neural", "pca") or fallback_asset is not None:
        raise MaterialError("closure mode renders the neural asset's lobes: representation 'neural' (OSL where the "
                            "scene renders with OSL, else the closure node group) or 'pca' (the node group always); "
                            "a PCA fallback asset goes with the Exact Key Lights mode")
    _validate_asset(asset, "neural")
    with_osl = bpy_env.osl_available()
    source = _closure_shader_source(asset)
    closure_nodes.check_tables(asset)
    uv_name = _validate_object(obj, uv_map)
    slot = _check_slot(obj, slot)
    check_simplify(scene)
    if not math.isfinite(float(rotation)):
        raise MaterialError("rotation must be finite")
    scale = _uv_scale(asset, obj, uv_scale)
    image_dir = _check_image_dir(image_dir)
    if with_osl:
        _check_compiles(source)
    created: list = []
    try:
        mat = _build_closure_nodes(asset, source if with_osl else None, scale, uv_name, rotation, interpolation,
                                   created, image_dir)
        mat["nbtf_asset"] = asset.name
        mat["nbtf_mode"] = CLOSURE_MODE
        mat["nbtf_lights"] = []
        mat["nbtf_world_directions"] = 0
        mat["nbtf_representation"] = "both"
        record_mapping(mat, asset, obj, scale)
        mat[SWITCH_PROP] = 0.0     # the key first: set_representation switches only a two-back-end material
        _switch_ui(mat)
        set_representation(mat, 1.0 if representation == "pca" else 0.0)
        _assign_slot(obj, mat, slot)
        # Our own receiver collections from an earlier key-light build would still exclude the object.
        _update_light_linking(scene, obj, [], CLOSURE_MODE, created)
        if with_osl and osl_runs_on(scene):
            scene.cycles.shading_system = True   # the script node where OSL runs; the device is left as it is
        return mat
    except Exception:
        _remove_created(created)
        raise


def osl_runs_on(scene) -> bool:
    """Whether Cycles can run OSL on ``scene``'s device: the CPU, or a GPU through OptiX (no other GPU back end)."""
    if scene.cycles.device != "GPU":
        return True
    try:
        prefs = bpy.context.preferences.addons["cycles"].preferences
        return prefs.compute_device_type == "OPTIX"
    except (KeyError, AttributeError):
        return False


def _switch_ui(mat) -> None:
    ui = mat.id_properties_ui(SWITCH_PROP)
    ui.update(min=0.0, max=1.0, soft_min=0.0, soft_max=1.0, step=100,
              description="BTF representation: 0 = Neural OSL (CPU), 1 = PCA fallback (GPU, EEVEE)")


def _latent_images(asset, created, image_dir) -> list:
    """The latent group images (RGBA, 4 latents each) of ``asset``."""
    k = asset.latents.shape[2]
    names = image_names(asset)
    return [_ensure_image(names[g], _rgba(asset.latents[..., 4 * g:4 * g + 4], 0.0), created, image_dir)
            for g in range((k + 3) // 4)]


def _shader_text(asset, source: str, created):
    text = bpy.data.texts.get(text_name(asset))
    if text is None:
        text = bpy.data.texts.new(text_name(asset))
        created.append(text)
    text.clear()
    text.write(source)
    return text


def _base_nodes(nt, uv_name: str, scale, rotation):
    """Output, UV Map -> Mapping (scale, rotation) and a UV Tangent node: (output, mapping, tangent)."""
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    out.location = (900, 0)
    out.target = "ALL"
    uv = nt.nodes.new("ShaderNodeUVMap")
    uv.uv_map = uv_name
    uv.location = (-900, 0)
    mapping = nt.nodes.new("ShaderNodeMapping")
    mapping.name = MAPPING_NODE
    mapping.vector_type = "POINT"
    mapping.inputs["Scale"].default_value = (scale[0], scale[1], 1.0)
    mapping.inputs["Rotation"].default_value = (0.0, 0.0, float(rotation))
    mapping.location = (-700, 0)
    nt.links.new(uv.outputs["UV"], mapping.inputs["Vector"])
    tangent = nt.nodes.new("ShaderNodeTangent")
    tangent.direction_type = "UV_MAP"
    tangent.uv_map = uv_name
    tangent.location = (-300, -600)
    return out, mapping, tangent


def _bitangent_node(nt, uv_name: str):
    """The signed UV bitangent: a tangent-space Normal Map of (0, 1, 0) is sign * (n x t), Cycles' own sign."""
    bitangent = nt.nodes.new("ShaderNodeNormalMap")
    bitangent.name = "NBTF Bitangent"
    bitangent.space = "TANGENT"
    bitangent.uv_map = uv_name
    bitangent.inputs["Color"].default_value = (0.5, 1.0, 0.5, 1.0)
    bitangent.location = (-300, -800)
    return bitangent


def _script_node(nt, text, name: str, label: str):
    script = nt.nodes.new("ShaderNodeScript")
    script.name = name
    script.label = label
    script.location = (300, 0)
    script.mode = "INTERNAL"
    script.script = text
    bpy_env.compile_script_node(script)
    return script


def _texture_node(nt, mapping, img, interpolation: str, y: float, name: str):
    node = nt.nodes.new("ShaderNodeTexImage")
    node.name = name
    node.image = img
    node.interpolation = interpolation
    node.extension = "REPEAT"
    node.location = (-400, y)
    nt.links.new(mapping.outputs["Vector"], node.inputs["Vector"])
    return node


def _link_latents(nt, script, nodes) -> None:
    for g, node in enumerate(nodes):
        nt.links.new(node.outputs["Color"], script.inputs[f"Latents{g}"])
        if f"Latents{g}Alpha" in script.inputs:
            nt.links.new(node.outputs["Alpha"], script.inputs[f"Latents{g}Alpha"])


def _build_closure_nodes(asset, source, scale, uv_name, rotation, interpolation, created, image_dir):
    """The closure material: the OSL closure shader (if ``source``) and the closure node group, mixed by
    ``IsOSL x (1 - switch)``: the script's IsOSL output is 1 under OSL, and under SVM and EEVEE, which drop a
    script node's links, the Math node's own default 0 takes its place, so the node group renders."""
    from . import closure_nodes  # noqa: PLC0415

    mat, nt = fresh_material(asset, created)
    out, mapping, tangent = _base_nodes(nt, uv_name, scale, rotation)
    bitangent = _bitangent_node(nt, uv_name)
    group = closure_nodes.build_group(asset, interpolation, created, image_dir)
    gnode = closure_nodes.add_group_node(nt, group, mapping, tangent, bitangent, rotation)

    switch = nt.nodes.new("ShaderNodeValue")
    switch.name = SWITCH_NODE
    switch.label = "Representation: 0 Neural OSL (where OSL runs), 1 node group"
    switch.location = (300, 400)   # set by set_representation (no driver: closure mode reads nothing live)
    neural = nt.nodes.new("ShaderNodeMath")
    neural.operation = "SUBTRACT"
    neural.inputs[0].default_value = 1.0
    neural.location = (450, 400)
    nt.links.new(switch.outputs[0], neural.inputs[1])
    backend = nt.nodes.new("ShaderNodeMath")
    backend.name = BACKEND_NODE
    backend.label = "OSL x neural (0 without OSL)"
    backend.operation = "MULTIPLY"
    backend.inputs[0].default_value = 0.0          # what SVM and EEVEE see: the script's link is dropped
    backend.location = (600, 300)
    nt.links.new(neural.outputs[0], backend.inputs[1])
    mix = nt.nodes.new("ShaderNodeMixShader")
    mix.name = "NBTF Mix"
    mix.location = (750, 0)
    nt.links.new(backend.outputs[0], mix.inputs["Fac"])
    nt.links.new(gnode.outputs["BSDF"], mix.inputs[1])
    nt.links.new(mix.outputs["Shader"], out.inputs["Surface"])
    if source is not None:
        latent_images = _latent_images(asset, created, image_dir)
        mean_img = _ensure_image(image_names(asset)[-2], _rgba(asset.whitening.mean), created, image_dir)
        text = _shader_text(asset, source, created)
        script = _script_node(nt, text, "NBTF Closures", f"Neural BTF {asset.name} (closures)")
        nodes = [_texture_node(nt, mapping, img, interpolation, 300 - 280 * g, f"NBTF Latents{g}")
                 for g, img in enumerate(latent_images)]
        _link_latents(nt, script, nodes)
        mean_node = _texture_node(nt, mapping, mean_img, interpolation, 300 - 280 * len(nodes), "NBTF StatsMean")
        nt.links.new(mean_node.outputs["Color"], script.inputs["StatsMean"])
        nt.links.new(tangent.outputs["Tangent"], script.inputs["Tangent"])
        nt.links.new(bitangent.outputs["Normal"], script.inputs["Bitangent"])
        script.inputs["Rotation"].default_value = float(rotation)
        nt.links.new(script.outputs["IsOSL"], backend.inputs[0])
        nt.links.new(script.outputs["BSDF"], mix.inputs[2])
    return mat


def _light_specs(lights, area_samples: int) -> list:
    out = []
    for lo in lights:
        kind = light_kind(lo)
        if kind == "area":
            out.append(generator.LightSpec("area", lo.name, shape=lo.data.shape.lower(), samples=area_samples))
        else:
            out.append(generator.LightSpec(kind, lo.name))
    return out


def _set_world_sun(node, index: int, direction, color) -> None:
    socks = light_model.light_sockets(index, "sun")
    node.inputs[socks["direction"]].default_value = tuple(float(v) for v in direction)
    sock = node.inputs[socks["color"]]
    value = tuple(float(v) for v in color)
    sock.default_value = value + (1.0,) if len(sock.default_value) == 4 else value


def _remove_created(created: list) -> None:
    for block in reversed(created):  # best effort: remove what this call created
        try:
            for coll_name in ("materials", "images", "texts", "collections", "node_groups"):
                coll = getattr(bpy.data, coll_name)
                if block.name in coll and coll[block.name] == block:
                    coll.remove(block)
                    break
        except ReferenceError:
            pass


def _build_neural(asset, obj, lights, mode, scene, source, scale, uv_name, shadows, ambient_strength, rotation,
                  interpolation, created, image_dir=None, pca=None, suns=(), area_samples=2,
                  slot: int = 0) -> bpy.types.Material:
    names = image_names(asset)
    latent_images = _latent_images(asset, created, image_dir)
    mean_img = _ensure_image(names[-2], _rgba(asset.whitening.mean), created, image_dir)
    std_img = _ensure_image(names[-1], _rgba(asset.whitening.std), created, image_dir)
    text = _shader_text(asset, source, created)
    mat, nt = fresh_material(asset, created)
    out, mapping, tangent = _base_nodes(nt, uv_name, scale, rotation)
    script = _script_node(nt, text, "NBTF Decoder", f"Neural BTF {asset.name}")
    nodes = [_texture_node(nt, mapping, img, interpolation, 300 - 280 * g, f"NBTF Latents{g}")
             for g, img in enumerate(latent_images)]
    _link_latents(nt, script, nodes)
    y = 300 - 280 * len(nodes)
    mean_node = _texture_node(nt, mapping, mean_img, interpolation, y, "NBTF StatsMean")
    std_node = _texture_node(nt, mapping, std_img, interpolation, y - 280, "NBTF StatsStd")
    nt.links.new(mean_node.outputs["Color"], script.inputs["StatsMean"])
    nt.links.new(std_node.outputs["Color"], script.inputs["StatsStd"])
    nt.links.new(tangent.outputs["Tangent"], script.inputs["Tangent"])
    nt.links.new(_bitangent_node(nt, uv_name).outputs["Normal"], script.inputs["Bitangent"])
    script.inputs["Rotation"].default_value = float(rotation)
    if "AmbientStrength" in script.inputs:    # key_lights: the ambient diffuse of the texel's albedo
        script.inputs["AmbientStrength"].default_value = float(ambient_strength)
        albedo = ambient_albedo(asset, ambient_strength)
        if albedo is not None:
            img = _ensure_image(albedo_image_name(asset), _rgba(albedo), created, image_dir)
            node = _texture_node(nt, mapping, img, interpolation, y - 560, "NBTF Albedo")
            nt.links.new(node.outputs["Color"], script.inputs["Albedo"])
    if "Shadows" in script.inputs:
        script.inputs["Shadows"].default_value = bool(shadows)
    if "BumpMapCorrection" in script.inputs:   # Cycles' bump terminator softening: the material's own setting
        _add_driver(script.inputs["BumpMapCorrection"], "default_value", -1,
                    [("v", mat, "MATERIAL", "cycles.use_bump_map_correction")], None)
    for i, lo in enumerate(lights):
        _drive_light(script, i, lo)
    for j, (direction, color) in enumerate(suns):
        _set_world_sun(script, len(lights) + j, direction, color)

    if pca is None:
        nt.links.new(script.outputs["BSDF"], out.inputs["Surface"])
        _clear_switch(mat)
        mat["nbtf_representation"] = "neural"
    else:
        from . import pca_nodes  # noqa: PLC0415

        pca_asset, (grid, n) = pca
        group = pca_nodes.build_pca_group(pca_asset, lights, mode, scale, uv_name, rotation, grid, n, created,
                                          area_samples=area_samples, n_world=len(suns),
                                          albedo=ambient_albedo(pca_asset, ambient_strength)
                                          if mode == "key_lights" else None)
        gnode = pca_nodes.add_group_node(nt, group, lights, rotation, ambient_strength, location=(300, -500),
                                         uv_scale=scale)
        for j, (direction, color) in enumerate(suns):
            _set_world_sun(gnode, len(lights) + j, direction, color)
        switch = nt.nodes.new("ShaderNodeValue")
        switch.name = SWITCH_NODE
        switch.label = "Representation: 0 Neural OSL, 1 PCA"
        switch.location = (300, 300)
        mix = nt.nodes.new("ShaderNodeMixShader")
        mix.name = "NBTF Mix"
        mix.location = (650, 0)
        nt.links.new(switch.outputs[0], mix.inputs["Fac"])
        nt.links.new(script.outputs["BSDF"], mix.inputs[1])
        nt.links.new(gnode.outputs["BSDF"], mix.inputs[2])
        nt.links.new(mix.outputs["Shader"], out.inputs["Surface"])
        value = float(mat.get(SWITCH_PROP, 0.0))
        mat[SWITCH_PROP] = value
        _switch_ui(mat)
        switch.outputs[0].default_value = value
        _add_driver(switch.outputs[0], "default_value", -1, [("v", mat, "MATERIAL", f'["{SWITCH_PROP}"]')], None)
        mat["nbtf_representation"] = "both"
        mat["nbtf_fallback_asset"] = pca_asset.name
        mat["nbtf_pca_grid"] = int(n)

    mat["nbtf_asset"] = asset.name
    mat["nbtf_mode"] = mode
    mat["nbtf_lights"] = [lo.name for lo in lights]
    mat["nbtf_world_directions"] = len(suns)
    mat["nbtf_world_fingerprint"] = world_fingerprint(scene.world) if suns else ""

    _assign_slot(obj, mat, slot)
    _update_light_linking(scene, obj, lights, mode, created)
    scene.cycles.shading_system = True  # script nodes need OSL; the device is left as it is
    return mat
