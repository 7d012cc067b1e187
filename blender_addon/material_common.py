# SPDX-License-Identifier: GPL-3.0-or-later
"""Shared material helpers, a leaf module: names, MaterialError, images, drivers, light linking, slot assignment.

Every material builder (``material``, ``material_nodes``, ``pca_nodes``, ``closure_nodes``) uses these; this module
imports no other module of the add-on, so none of them has to import ``material`` (see ``material``'s docstring
for what the helpers write: image layout, drivers, light linking).
"""

from __future__ import annotations

import os
from typing import Any

import bpy
import numpy as np

from ..osl import generator
from ..osl import lights as light_model
from ..trainer.core.errors import NBTFError

PREFIX = "NBTF"
RECEIVER_PREFIX = "NBTF receivers"
KIND = {"SUN": "sun", "POINT": "point", "SPOT": "spot", "AREA": "area"}
SWITCH_NODE = "NBTF Representation"
SWITCH_PROP = "nbtf_pca"
BACKEND_NODE = "NBTF Backend"


def light_kind(light_obj) -> str:
    """sun | point | spot | area of a light object (KeyError for other types)."""
    return KIND[light_obj.data.type]


class MaterialError(NBTFError):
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
    here (``trainer.core.albedo``, seconds for 32 x 32 texels) when the ambient is on; None when it is off and
    the asset has none (the ambient then adds nothing: rebuild with ambient_strength > 0)."""
    stored = getattr(asset, "albedo", None)
    if stored is not None:
        return np.asarray(stored, np.float32)
    if not float(ambient_strength) > 0.0:
        return None
    cached = asset.__dict__.get("_albedo")
    if cached is None:
        from ..trainer.core.albedo import directional_albedo  # noqa: PLC0415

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


# -- real-world size: the Mapping scale, live ---------------------------------------------------
MAPPING_NODE = "NBTF Mapping"
UV_SCALE_INPUT = "UV Scale"          # the PCA node group's input (its own Mapping node reads it)


# -- building ----------------------------------------------------------------------------------

def ensure_image(name: str, data: np.ndarray, created: list, image_dir=None) -> bpy.types.Image:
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


def rgba(maps: np.ndarray, fill_alpha: float = 1.0) -> np.ndarray:
    h, w, c = maps.shape
    out = np.zeros((h, w, 4), np.float32)
    out[..., 3] = fill_alpha
    out[..., :c] = maps
    return out


def add_driver(target, path: str, index: int, sources: list[tuple[str, Any, str, str]], expression: str | None):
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


def drive_light(node, index: int, light_obj) -> None:
    kind = KIND[light_obj.data.type]
    socks = light_model.light_sockets(index, kind)
    data = light_obj.data
    for role, sock_name in socks.items():
        sock = node.inputs[sock_name]
        if role == "position":
            for i, axis in enumerate("XYZ"):
                add_driver(sock, "default_value", i, [("v", light_obj, "OBJECT", f"LOC_{axis}")], None)
        elif role == "direction":
            for i in range(3):
                add_driver(sock, "default_value", i, [("v", light_obj, "OBJECT", f"matrix_world[2][{i}]")], None)
        elif role == "spot_direction":
            for i in range(3):
                add_driver(sock, "default_value", i, [("v", light_obj, "OBJECT", f"matrix_world[2][{i}]")], "-v")
        elif role == "color":
            for i in range(3):
                sources, expression = light_power_driver(light_obj, i)
                add_driver(sock, "default_value", i, sources, expression)
        elif role in ("axis_u", "axis_v"):
            col = 0 if role == "axis_u" else 1
            size = "size_y" if role == "axis_v" and data.shape in ("RECTANGLE", "ELLIPSE") else "size"
            for i in range(3):
                add_driver(sock, "default_value", i, [("v", light_obj, "OBJECT", f"matrix_world[{col}][{i}]"),
                                                       ("s", data, "LIGHT", size)], "v * s")
        elif role == "area_normal":
            for i in range(3):
                add_driver(sock, "default_value", i, [("v", light_obj, "OBJECT", f"matrix_world[2][{i}]")], "-v")
        elif role == "spot_size":
            add_driver(sock, "default_value", -1, [("v", data, "LIGHT", "spot_size")], None)
        elif role == "spot_blend":
            add_driver(sock, "default_value", -1, [("v", data, "LIGHT", "spot_blend")], None)
        elif role == "radius":
            add_driver(sock, "default_value", -1, [("v", data, "LIGHT", "shadow_soft_size")], None)
        elif role == "angle":
            add_driver(sock, "default_value", -1, [("v", data, "LIGHT", "angle")], None)
        elif role == "soft_falloff":
            add_driver(sock, "default_value", -1, [("v", data, "LIGHT", "use_soft_falloff")], None)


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


def update_light_linking(scene, obj, modeled: list, mode: str, created: list) -> None:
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


def clear_switch(mat) -> None:
    for key in (SWITCH_PROP, "nbtf_fallback_asset", "nbtf_pca_grid"):
        if key in mat.keys():
            del mat[key]


def assign_slot(obj, mat, slot: int) -> None:
    slots = obj.data.materials
    if len(slots):
        if slots[slot] is None or slots[slot].name != mat.name:
            slots[slot] = mat
    else:
        slots.append(mat)


def set_world_sun(node, index: int, direction, color) -> None:
    socks = light_model.light_sockets(index, "sun")
    node.inputs[socks["direction"]].default_value = tuple(float(v) for v in direction)
    sock = node.inputs[socks["color"]]
    value = tuple(float(v) for v in color)
    sock.default_value = value + (1.0,) if len(sock.default_value) == 4 else value


def remove_created(created: list) -> None:
    for block in reversed(created):  # best effort: remove what this call created
        try:
            for coll_name in ("materials", "images", "texts", "collections", "node_groups"):
                coll = getattr(bpy.data, coll_name)
                if block.name in coll and coll[block.name] == block:
                    coll.remove(block)
                    break
        except ReferenceError:
            pass
