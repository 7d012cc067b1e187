# SPDX-License-Identifier: GPL-3.0-or-later
"""Asset -> Cycles material: latent images, the generated OSL script node, drivers, light linking.

``build_material(asset, obj, lights=None, mode="key_lights", representation="neural")``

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
  gets the object added to it as EXCLUDE (only our own collections are
  cleaned up again on a later rebuild).

Modeled lights are treated as radius 0 (soft sizes and sun angle are
ignored by the shader); area lights are not supported yet.
"""

from __future__ import annotations

import math
import os
from typing import Any

import bpy
import numpy as np

from ..osl import generator
from . import bpy_env

PREFIX = "NBTF"
RECEIVER_PREFIX = "NBTF receivers"
REPRESENTATIONS = ("neural", "pca")
_KIND = {"SUN": "sun", "POINT": "point", "SPOT": "spot"}


class MaterialError(RuntimeError):
    """A clear, user-facing reason why the material cannot be built (the scene is unchanged)."""


def material_name(asset) -> str:
    return f"{PREFIX} {asset.name}"


def image_names(asset) -> list[str]:
    k = int(np.shape(_maps(asset))[2])
    return [f"{PREFIX} {asset.name} latents{g}" for g in range((k + 3) // 4)] + \
           [f"{PREFIX} {asset.name} stats_mean", f"{PREFIX} {asset.name} stats_std"]


def text_name(asset) -> str:
    return f"{PREFIX} {asset.name}.osl"


def _maps(asset):
    return asset.latents if asset.method == "neural" else asset.pca_coeffs


# -- validation (no side effects) ---------------------------------------------------------------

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
    if representation == "neural" and asset.method != "neural":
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


def _resolve_lights(scene, lights, mode: str) -> list:
    if lights is None:
        lights = scene_lights(scene)
    lights = list(lights)
    for lo in lights:
        if getattr(lo, "type", None) != "LIGHT":
            raise MaterialError(f"{getattr(lo, 'name', lo)!r} is not a light object")
        if lo.data.type not in _KIND:
            raise MaterialError(f"light {lo.name!r} is a {lo.data.type} light; supported: sun, point, spot")
    if len({lo.name for lo in lights}) != len(lights):
        raise MaterialError("the same light is given twice")
    if mode == "key_lights" and not lights:
        raise MaterialError("key-light mode needs at least one sun, point or spot light in the scene; "
                            "add a light (or pass lights=[...]) and build again")
    if mode == "key_closure" and len(lights) != 1:
        raise MaterialError(f"key-closure mode models exactly one key light, got {len(lights)}: "
                            "pass lights=[key_light]")
    return lights


def _uv_scale(asset, obj, uv_scale) -> tuple[float, float]:
    if uv_scale is not None:
        if np.ndim(uv_scale) == 0:
            uv_scale = (float(uv_scale), float(uv_scale))
        sx, sy = (float(v) for v in uv_scale)
        if not (math.isfinite(sx) and math.isfinite(sy) and sx > 0 and sy > 0):
            raise MaterialError(f"uv_scale must be positive and finite, got {uv_scale}")
        return sx, sy
    texel = getattr(asset, "texel_size_mm", None)
    if not texel:
        return 1.0, 1.0
    mesh = obj.data
    uv = mesh.uv_layers.active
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
        return 1.0, 1.0
    metres_per_uv = math.sqrt(world_area / uv_area)
    return (metres_per_uv / (asset.width * texel * 1e-3), metres_per_uv / (asset.height * texel * 1e-3))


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


def _drive_light(node, index: int, light_obj) -> None:
    kind = _KIND[light_obj.data.type]
    socks = generator.light_sockets(index, kind)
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
                _add_driver(sock, "default_value", i,
                            [("c", data, "LIGHT", f"color[{i}]"), ("e", data, "LIGHT", "energy")], "c * e")
        elif role == "spot_size":
            _add_driver(sock, "default_value", -1, [("v", data, "LIGHT", "spot_size")], None)
        elif role == "spot_blend":
            _add_driver(sock, "default_value", -1, [("v", data, "LIGHT", "spot_blend")], None)


def _unlink_receiver(light_obj, obj) -> None:
    coll = light_obj.light_linking.receiver_collection
    if coll is None or not coll.name.startswith(RECEIVER_PREFIX):
        return
    if obj.name in coll.objects:
        coll.objects.unlink(obj)
    if not len(coll.objects) and not len(coll.children):
        light_obj.light_linking.receiver_collection = None
        if coll.users == 0:
            bpy.data.collections.remove(coll)


def _exclude_receiver(light_obj, obj, created: list) -> None:
    coll = light_obj.light_linking.receiver_collection
    if coll is None:
        name = f"{RECEIVER_PREFIX} {light_obj.name}"
        coll = bpy.data.collections.get(name) or bpy.data.collections.new(name)
        if coll not in created and coll.users == 0:
            created.append(coll)
        light_obj.light_linking.receiver_collection = coll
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


def build_material(asset, obj, lights=None, mode: str = "key_lights", representation: str = "neural",
                   image_dir=None, *, scene=None, shadows: bool = False, ambient_strength: float = 0.0,
                   rotation: float = 0.0, uv_scale=None, uv_map: str | None = None,
                   interpolation: str = "Closest") -> bpy.types.Material:
    """Build (or rebuild) the BTF material of ``asset`` on ``obj`` for ``lights`` (default: the scene's).

    ``image_dir``: None (default) packs the images into the .blend (exact, as
    float EXR); a folder saves them there as 32-bit float EXR files
    (``NBTF_<name>_latents0.exr`` ...) referenced by path instead.
    Raises :class:`MaterialError` (scene unchanged) on any invalid input.
    """
    scene = scene or bpy.context.scene
    if representation not in REPRESENTATIONS:
        raise MaterialError(f"unknown representation {representation!r}; known: {', '.join(REPRESENTATIONS)}")
    if mode not in generator.MODES:
        raise MaterialError(f"unknown mode {mode!r}; known: {', '.join(generator.MODES)}")
    if interpolation not in ("Closest", "Linear"):
        raise MaterialError("interpolation must be 'Closest' or 'Linear'")
    _validate_asset(asset, representation)
    uv_name = _validate_object(obj, uv_map)
    check_simplify(scene)
    if not (math.isfinite(float(ambient_strength)) and math.isfinite(float(rotation))):
        raise MaterialError("ambient_strength and rotation must be finite")
    lights = _resolve_lights(scene, lights, mode)
    scale = _uv_scale(asset, obj, uv_scale)
    if image_dir is not None:
        image_dir = os.fspath(image_dir)
        if not os.path.isdir(image_dir) or not os.access(image_dir, os.W_OK):
            raise MaterialError(f"image folder {image_dir!r} does not exist or is not writable")

    if representation == "pca":
        from . import pca_nodes  # noqa: PLC0415
        return pca_nodes.build_pca_material(asset, obj, lights, mode=mode, scene=scene, uv_scale=scale,
                                            uv_map=uv_name, rotation=rotation, ambient_strength=ambient_strength)

    if not bpy_env.osl_available():
        raise MaterialError("this Blender has no OSL support; use representation='pca'")
    specs = [generator.LightSpec(_KIND[lo.data.type], lo.name) for lo in lights]
    options = generator.GeneratorOptions(mode=mode, cosine_included=bool(asset.cosine_included),
                                         shader_name=f"nbtf_{asset.name}", asset_name=asset.name,
                                         ambient_strength=float(ambient_strength))
    try:
        source = generator.generate_osl(asset.decoder, specs, options)
    except ValueError as exc:
        raise MaterialError(f"cannot generate the shader: {exc}") from exc
    ok, messages = bpy_env.compile_osl_source(source)
    if not ok:
        raise MaterialError(f"the generated OSL shader does not compile:\n{messages}")
    try:
        bpy_env.ensure_oslquery()
    except bpy_env.OSLCompileError as exc:
        raise MaterialError(str(exc)) from exc

    created: list = []
    try:
        return _build_neural(asset, obj, lights, mode, scene, source, scale, uv_name, shadows, ambient_strength,
                             rotation, interpolation, created, image_dir)
    except Exception:
        for block in created:  # best effort: remove what this call created
            try:
                for coll_name in ("materials", "images", "texts", "collections"):
                    coll = getattr(bpy.data, coll_name)
                    if block.name in coll and coll[block.name] == block:
                        coll.remove(block)
                        break
            except ReferenceError:
                pass
        raise


def _build_neural(asset, obj, lights, mode, scene, source, scale, uv_name, shadows, ambient_strength, rotation,
                  interpolation, created, image_dir=None) -> bpy.types.Material:
    k = asset.latents.shape[2]
    names = image_names(asset)
    latent_images = []
    for g in range((k + 3) // 4):
        group = asset.latents[..., 4 * g:4 * g + 4]
        latent_images.append(_ensure_image(names[g], _rgba(group, 0.0), created, image_dir))
    mean_img = _ensure_image(names[-2], _rgba(asset.whitening.mean), created, image_dir)
    std_img = _ensure_image(names[-1], _rgba(asset.whitening.std), created, image_dir)

    text = bpy.data.texts.get(text_name(asset))
    if text is None:
        text = bpy.data.texts.new(text_name(asset))
        created.append(text)
    text.clear()
    text.write(source)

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

    out = nt.nodes.new("ShaderNodeOutputMaterial")
    out.location = (900, 0)
    out.target = "ALL"
    uv = nt.nodes.new("ShaderNodeUVMap")
    uv.uv_map = uv_name
    uv.location = (-900, 0)
    mapping = nt.nodes.new("ShaderNodeMapping")
    mapping.vector_type = "POINT"
    mapping.inputs["Scale"].default_value = (scale[0], scale[1], 1.0)
    mapping.inputs["Rotation"].default_value = (0.0, 0.0, float(rotation))
    mapping.location = (-700, 0)
    nt.links.new(uv.outputs["UV"], mapping.inputs["Vector"])
    tangent = nt.nodes.new("ShaderNodeTangent")
    tangent.direction_type = "UV_MAP"
    tangent.uv_map = uv_name
    tangent.location = (-300, -600)

    script = nt.nodes.new("ShaderNodeScript")
    script.name = "NBTF Decoder"
    script.label = f"Neural BTF {asset.name}"
    script.location = (300, 0)
    script.mode = "INTERNAL"
    script.script = text
    bpy_env.compile_script_node(script)

    def tex_node(img, y):
        node = nt.nodes.new("ShaderNodeTexImage")
        node.image = img
        node.interpolation = interpolation
        node.extension = "REPEAT"
        node.location = (-400, y)
        nt.links.new(mapping.outputs["Vector"], node.inputs["Vector"])
        return node

    y = 300
    for g, img in enumerate(latent_images):
        node = tex_node(img, y)
        node.name = f"NBTF Latents{g}"
        y -= 280
        nt.links.new(node.outputs["Color"], script.inputs[f"Latents{g}"])
        if f"Latents{g}Alpha" in script.inputs:
            nt.links.new(node.outputs["Alpha"], script.inputs[f"Latents{g}Alpha"])
    mean_node = tex_node(mean_img, y)
    mean_node.name = "NBTF StatsMean"
    std_node = tex_node(std_img, y - 280)
    std_node.name = "NBTF StatsStd"
    nt.links.new(mean_node.outputs["Color"], script.inputs["StatsMean"])
    nt.links.new(std_node.outputs["Color"], script.inputs["StatsStd"])
    nt.links.new(tangent.outputs["Tangent"], script.inputs["Tangent"])
    script.inputs["Rotation"].default_value = float(rotation)
    script.inputs["AmbientStrength"].default_value = float(ambient_strength)
    if "Shadows" in script.inputs:
        script.inputs["Shadows"].default_value = bool(shadows)
    nt.links.new(script.outputs["BSDF"], out.inputs["Surface"])

    for i, lo in enumerate(lights):
        _drive_light(script, i, lo)

    mat["nbtf_asset"] = asset.name
    mat["nbtf_mode"] = mode
    mat["nbtf_lights"] = [lo.name for lo in lights]

    slots = obj.data.materials
    if mat.name not in [m.name for m in slots if m is not None]:
        if len(slots):
            slots[0] = mat
        else:
            slots.append(mat)
    _update_light_linking(scene, obj, lights, mode, created)
    scene.cycles.shading_system = True  # script nodes need OSL; the device is left as it is
    return mat
