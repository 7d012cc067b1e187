# SPDX-License-Identifier: GPL-3.0-or-later
"""The artist's material library: a folder of .blend files, one Neural BTF material each.

The folder (set in the add-on preferences) is registered as an Asset Browser library named
``LIBRARY_NAME`` with the Append import method, so a drop gives an editable local copy.
``save_material`` writes ``<name>.blend`` holding a self-contained copy of the material:

* its images packed, OSL script text blocks internal, no drivers and no scene objects;
* the asset folder(s) it was built from, zipped into the material (``EMBED_PROPS``), so Update Lights and
  the adaptation below need no ``.nbtf`` folder (:func:`embedded_asset`);
* tags and a catalog (``blender_assets.cats.txt`` in the library folder) from the lighting mode and the
  artist's tags; a rendered shader-ball preview (:func:`render_preview`);
* the mark ``PENDING_PROP``: the first time the appended copy sits on an object (Apply from Library, or an
  Asset Browser drop seen by the depsgraph handler, ``workflow.adapt_pending``), ``workflow.adapt_material``
  fits it to that object (tile size) and scene (exact key-light modes rebuild for this scene's lights).

A file of the same name is never replaced silently: ``if_exists`` is ``"ASK"`` (refuse), ``"RENAME"``
(``NAME 2``) or ``"REPLACE"``.
"""

from __future__ import annotations

import os
import pathlib
import tempfile

import bpy
import numpy as np

from ..trainer.core.atomic import atomic_path, atomic_write_text
from . import bpy_env, tile_mapping
from .library_files import (  # noqa: F401 (also library's interface)
    ASSET_TAG,
    CATALOG_FILE,
    EMBED_PROPS,
    LIBRARY_NAME,
    MAX_EMBEDDED_BYTES,
    MODE_TAGS,
    LibraryError,
    catalog_path,
    catalog_update,
    embed_assets,
    embedded_asset,
    material_tags,
    parse_tags,
    read_catalogs,
)

PREVIEW_SIZE = 128
PREVIEW_SAMPLES = 8
PENDING_PROP = "nbtf_library_pending"      # set on the library copy; cleared once adapted to an object
IF_EXISTS = ("ASK", "RENAME", "REPLACE")


# -- the Asset Browser library ------------------------------------------------------------------
def _same_dir(a: str, b: str) -> bool:
    return os.path.normcase(os.path.normpath(os.path.abspath(a))) == os.path.normcase(
        os.path.normpath(os.path.abspath(b)))


def ensure_asset_library(folder: str, name: str = LIBRARY_NAME):
    """Create ``folder`` if needed and register it as an asset library (once); return the entry."""
    if not folder:
        raise LibraryError("no material library folder set (Preferences > Add-ons > Neural BTF)")
    os.makedirs(folder, exist_ok=True)
    libraries = bpy.context.preferences.filepaths.asset_libraries
    found = next((lib for lib in libraries if lib.path and _same_dir(bpy.path.abspath(lib.path), folder)), None)
    if found is None:
        found = libraries.new(name=name, directory=folder)
    # a drop gives a local, editable copy (Blender 5's default, Pack, would give a read-only one)
    found.import_method = "APPEND"
    return found


# -- preview ------------------------------------------------------------------------------------
def preview_pixels(rgb: np.ndarray, size: int = PREVIEW_SIZE) -> np.ndarray:
    """(size, size, 4) float RGBA in [0, 1] from an (H, W, >=1) map: robust per-channel scaling, tiled.

    Rows are flipped because Blender previews start at the bottom row.
    """
    a = np.asarray(rgb, dtype=np.float32)
    if a.ndim == 2:
        a = a[..., None]
    a = a[..., :3]
    if a.shape[-1] < 3:
        a = np.repeat(a[..., :1], 3, axis=-1)
    a = np.where(np.isfinite(a), a, 0.0)
    lo = np.percentile(a, 1, axis=(0, 1))
    hi = np.percentile(a, 99, axis=(0, 1))
    a = np.clip((a - lo) / np.maximum(hi - lo, 1e-8), 0.0, 1.0)
    h, w = a.shape[:2]
    ys = (np.arange(size) * h // size) % h
    xs = (np.arange(size) * w // size) % w
    img = a[ys][:, xs]
    out = np.ones((size, size, 4), dtype=np.float32)
    out[..., :3] = img[::-1]
    return out


def _material_nodes(material) -> list:
    """Every node of ``material``'s tree and of the node groups in it (each group once), in tree order."""
    seen = set()

    def walk(tree):
        if tree is None or tree.name_full in seen:
            return
        seen.add(tree.name_full)
        for node in tree.nodes:
            yield node
            if node.type == "GROUP":
                yield from walk(node.node_tree)
    return list(walk(material.node_tree))


def _material_images(material) -> list:
    images = []
    for node in _material_nodes(material):
        if getattr(node, "image", None) is not None and node.image not in images:
            images.append(node.image)
    return images


def _material_script_nodes(material) -> list:
    return [node for node in _material_nodes(material) if node.type == "SCRIPT"]


def image_pixels(image) -> np.ndarray | None:
    """An image's pixels as (H, W, 4) float32, or None if it holds none."""
    w, h = image.size
    if w == 0 or h == 0:
        return None
    buf = np.empty(w * h * image.channels, dtype=np.float32)
    try:
        image.pixels.foreach_get(buf)
    except (RuntimeError, ValueError):
        return None
    return buf.reshape(h, w, image.channels)[::-1]


def set_preview(material, pixels: np.ndarray | None = None) -> None:
    """Give the material a custom preview: ``pixels`` (size, size, 4) RGBA (rows from the bottom), else a
    contrast-stretched tile of its own images (the fallback when no preview can be rendered)."""
    if pixels is None:
        rgb = None
        images = _material_images(material)
        images.sort(key=lambda im: 0 if "mean" in im.name.lower() else 1)
        for image in images:
            rgb = image_pixels(image)
            if rgb is not None:
                break
        pixels = preview_pixels(rgb if rgb is not None else np.full((1, 1, 3), 0.5, np.float32))
    size = pixels.shape[0]
    preview = material.preview_ensure()
    preview.image_size = (size, size)
    preview.image_pixels_float.foreach_set(np.ascontiguousarray(pixels, dtype=np.float32).ravel())


def _uv_sphere(name: str):
    import bmesh  # noqa: PLC0415

    mesh = bpy.data.meshes.new(name)
    bm = bmesh.new()
    try:
        bm.loops.layers.uv.new("UVMap")   # calc_uvs fills an existing layer only
        bmesh.ops.create_uvsphere(bm, u_segments=48, v_segments=24, radius=1.0, calc_uvs=True)
        for face in bm.faces:
            face.smooth = True
        bm.to_mesh(mesh)
    finally:
        bm.free()
    return mesh


def render_preview(material, size: int = PREVIEW_SIZE, samples: int = PREVIEW_SAMPLES) -> np.ndarray:
    """A small Cycles render of a shader ball wearing ``material``: (size, size, 4) RGBA, rows from the bottom.

    The ball's radius is 1.2 tiles (a few repeats of the texture show across it), lit by a sun and a dark
    world, in a scene of its own that is removed again; the material's mapping is restored."""
    settings = getattr(material, "nbtf", None)
    tile = float(settings.tile_size) if settings is not None else 0.0
    tile = tile or float(material.get(tile_mapping.AUTO_TILE_PROP, 0.0))
    radius = 1.2 * tile if tile > 0 else 1.0
    saved_scales = tile_mapping.mapping_scales(material)
    saved_length = material.get(tile_mapping.UV_LENGTH_PROP)
    made: list = []
    scene = bpy.data.scenes.new("NBTF Preview")
    tmp = tempfile.mkdtemp(prefix="nbtf_preview_")
    out = os.path.join(tmp, "preview.png")
    try:
        scene.render.engine = "CYCLES"
        scene.cycles.device = "CPU"
        scene.cycles.shading_system = bpy_env.osl_available()
        scene.cycles.samples = int(samples)
        scene.cycles.use_adaptive_sampling = False
        scene.cycles.use_denoising = False
        scene.cycles.seed = 0
        scene.render.resolution_x = scene.render.resolution_y = int(size)
        scene.render.resolution_percentage = 100
        scene.render.film_transparent = False
        scene.render.image_settings.file_format = "PNG"
        scene.render.image_settings.color_mode = "RGBA"
        scene.render.filepath = out
        world = bpy.data.worlds.new("NBTF Preview World")
        made.append(world)
        world.color = (0.05, 0.05, 0.05)
        if world.node_tree is not None:
            bg = world.node_tree.nodes.get("Background")
            if bg is not None:
                bg.inputs["Color"].default_value = (0.05, 0.05, 0.05, 1.0)
        scene.world = world
        mesh = _uv_sphere("NBTF Preview Ball")
        made.append(mesh)
        mesh.materials.append(material)
        ball = bpy.data.objects.new("NBTF Preview Ball", mesh)
        made.append(ball)
        ball.scale = (radius, radius, radius)
        scene.collection.objects.link(ball)
        sun_data = bpy.data.lights.new("NBTF Preview Sun", "SUN")
        made.append(sun_data)
        sun_data.energy = 3.0
        sun = bpy.data.objects.new("NBTF Preview Sun", sun_data)
        made.append(sun)
        sun.rotation_euler = (0.8, 0.0, -0.6)
        scene.collection.objects.link(sun)
        cam_data = bpy.data.cameras.new("NBTF Preview Camera")
        made.append(cam_data)
        cam_data.type = "ORTHO"
        cam_data.ortho_scale = 2.2 * radius
        cam = bpy.data.objects.new("NBTF Preview Camera", cam_data)
        made.append(cam)
        cam.location = (0.0, -4.0 * radius, 0.0)
        cam.rotation_euler = (1.5707963, 0.0, 0.0)
        cam_data.clip_start, cam_data.clip_end = 0.01 * radius, 10.0 * radius
        scene.collection.objects.link(cam)
        scene.camera = cam
        scene.view_layers[0].update()   # the ball's matrix_world, for its UV density
        tile_mapping.apply_tile_size(material, tile or None, ball)
        bpy.ops.render.render(write_still=True, scene=scene.name)
        image = bpy.data.images.load(out)
        try:
            w, h = image.size
            px = np.empty(w * h * image.channels, np.float32)
            image.pixels.foreach_get(px)
            px = px.reshape(h, w, image.channels)
        finally:
            bpy.data.images.remove(image)
        if px.shape[2] == 3:
            px = np.concatenate([px, np.ones_like(px[..., :1])], axis=2)
        px[..., 3] = 1.0
        return px
    finally:
        if saved_scales:
            tile_mapping.set_mapping_scale(material, *saved_scales[0])
        if saved_length is not None:
            material[tile_mapping.UV_LENGTH_PROP] = saved_length
        bpy.data.scenes.remove(scene)
        for block in reversed(made):
            _remove_block(block)
        for leftover in (out, tmp):
            try:
                os.remove(leftover) if leftover == out else os.rmdir(leftover)
            except OSError:
                pass


def _remove_block(block) -> None:
    for coll in (bpy.data.objects, bpy.data.meshes, bpy.data.lights, bpy.data.cameras, bpy.data.worlds):
        try:
            if block.name in coll and coll[block.name] == block:
                coll.remove(block)
                return
        except ReferenceError:
            return




# -- save and append ----------------------------------------------------------------------------
def library_file(folder: str, material_or_name) -> pathlib.Path:
    name = material_or_name if isinstance(material_or_name, str) else material_or_name.name
    return pathlib.Path(folder) / f"{bpy.path.clean_name(name)}.blend"


def free_name(folder: str, name: str) -> str:
    """``name``, else ``name 2``, ``name 3`` ... : the first whose library file does not exist yet."""
    if not library_file(folder, name).exists():
        return name
    n = 2
    while library_file(folder, f"{name} {n}").exists():
        n += 1
    return f"{name} {n}"


def save_material(material, folder: str, *, name: str = "", tags=(), catalog: str = "", if_exists: str = "ASK",
                  preview: bool = True, description: str = "") -> pathlib.Path:
    """Write ``folder/<name>.blend`` holding a self-contained copy of ``material`` as an asset; return its path.

    What is written is a copy of the material without its light drivers: the light sockets keep
    the values they had (so it renders the same under the same lights) and the file holds no
    objects of this scene (drivers and light pointers would drag the lights, and through light
    linking the object, along). It carries the asset folder(s) it was built from (zipped), so it
    needs no ``.nbtf`` folder. Images are packed, script nodes that point at external .osl files
    are made internal, the asset gets tags, a catalog and a rendered preview (``preview=False``: a
    tile of its maps). ``if_exists``: "ASK" refuses a name already in the library (LibraryError),
    "RENAME" saves as ``NAME 2`` ..., "REPLACE" replaces it. Nothing is written on any error.
    The current file keeps the packed images; its material is unchanged.
    """
    if material is None:
        raise LibraryError("no material to save")
    if if_exists not in IF_EXISTS:
        raise LibraryError(f"if_exists must be one of {', '.join(IF_EXISTS)}, got {if_exists!r}")
    ensure_asset_library(folder)
    name = (name or material.name).strip()
    if not name:
        raise LibraryError("the asset needs a name")
    path = library_file(folder, name)
    if path.exists():
        if if_exists == "ASK":
            raise LibraryError(f"{path}: already in the library: replace it (Replace), or save under a new name "
                               "(Save as New)")
        if if_exists == "RENAME":
            name = free_name(folder, name)
            path = library_file(folder, name)
    user_tags = [t for t in tags if t]
    cat_path = catalog_path(material, user_tags, catalog)
    cat_id, cat_lines = catalog_update(folder, cat_path)   # a bad catalog file fails before anything is written
    for image in _material_images(material):
        if image.packed_file is None and image.source in {"FILE", "GENERATED", "TILED"}:
            try:
                image.pack()
            except RuntimeError as exc:
                raise LibraryError(f"image {image.name!r} cannot be packed: {exc}") from None
    bpy.context.view_layer.update()  # driver values are current in the sockets' defaults
    own_name = material.name
    copy = material.copy()
    cat_file = pathlib.Path(folder) / CATALOG_FILE
    try:
        material.name = own_name + " (saving)"
        copy.name = name
        _detach_scene_references(copy)
        settings = getattr(material, "nbtf", None)
        if settings is not None:
            embed_assets(copy, settings)
        copy.asset_mark()
        copy.asset_data.description = description or f"Neural BTF material {name}"
        for tag in material_tags(copy, user_tags):
            copy.asset_data.tags.new(tag, skip_if_exists=True)
        copy.asset_data.catalog_id = cat_id
        pixels = None
        if preview:
            try:
                pixels = render_preview(copy)
            except (RuntimeError, OSError) as exc:   # e.g. no Cycles: a tile of the maps instead
                print(f"Neural BTF: the preview of {name!r} could not be rendered ({exc}); using its maps")
        set_preview(copy, pixels)
        copy[PENDING_PROP] = 1    # after the preview: its ball must not count as the object to adapt to
        with atomic_path(path, suffix=".blend") as tmp:   # a kill leaves the old library file or the new one
            bpy.data.libraries.write(str(tmp), {copy}, path_remap="RELATIVE_ALL", fake_user=True, compress=True)
        if cat_lines is not None:
            atomic_write_text(cat_file, "\n".join(cat_lines) + "\n")
    except (RuntimeError, OSError) as exc:
        raise LibraryError(f"{path}: cannot write: {exc}") from None
    finally:
        bpy.data.materials.remove(copy)
        material.name = own_name
    return path


def _detach_scene_references(material) -> None:
    """Drop what points from the material into the scene: drivers, light pointers; embed external scripts."""
    tree = material.node_tree
    if tree is not None and tree.animation_data is not None:
        tree.animation_data_clear()
    if material.animation_data is not None:
        material.animation_data_clear()
    settings = getattr(material, "nbtf", None)
    if settings is not None:
        settings.key_light = None
        settings.light_collection = None
    for node in _material_script_nodes(material):
        if node.mode == "EXTERNAL":
            src = bpy.path.abspath(node.filepath)
            try:
                with open(src, encoding="utf-8") as f:
                    text = bpy.data.texts.new(os.path.basename(src))
                    text.write(f.read())
            except OSError as exc:
                raise LibraryError(f"{src}: cannot embed the OSL script: {exc}") from None
            node.mode = "INTERNAL"
            node.script = text


def list_entries(folder: str) -> list[tuple[str, str]]:
    """(blend path, material name) of every material asset in the library folder, sorted."""
    if not folder or not os.path.isdir(folder):
        return []
    entries = []
    for name in sorted(os.listdir(folder)):
        if not name.endswith(".blend"):
            continue
        path = os.path.join(folder, name)
        try:
            with bpy.data.libraries.load(path, assets_only=True) as (data_from, _data_to):
                materials = list(data_from.materials)
        except (OSError, RuntimeError):
            continue
        entries += [(path, m) for m in materials]
    return entries


def append_material(path: str, name: str | None = None):
    """Append the material asset ``name`` (default: the file's first) from ``path``; return it."""
    if not os.path.isfile(path):
        raise LibraryError(f"{path}: no such library file")
    try:
        with bpy.data.libraries.load(path, link=False, assets_only=True) as (data_from, data_to):
            available = list(data_from.materials)
            if not available:
                raise LibraryError(f"{path}: holds no material asset")
            if name is None:
                name = available[0]
            if name not in available:
                raise LibraryError(f"{path}: no material asset {name!r} (has {', '.join(available)})")
            data_to.materials = [name]
    except OSError as exc:
        raise LibraryError(f"{path}: cannot read: {exc}") from None
    material = data_to.materials[0]
    if material is None:
        raise LibraryError(f"{path}: appending {name!r} failed")
    # a local copy, as the Asset Browser's Append makes: not an asset of this file, no fake user
    if material.asset_data is not None:
        material.asset_clear()
    material.use_fake_user = False
    return material


def _is_library_file(path: str) -> bool:
    """Whether ``path`` (a .blend) lies in a registered asset library folder: the library's own file."""
    if not path:
        return False
    folder = os.path.dirname(os.path.abspath(path))
    return any(lib.path and _same_dir(bpy.path.abspath(lib.path), folder)
               for lib in bpy.context.preferences.filepaths.asset_libraries)


def pending_materials() -> list:
    """Local library copies not yet fitted to an object (Apply from Library and Asset Browser drops).

    Not the asset itself while its library file is open (it stays an asset, unchanged)."""
    own = _is_library_file(bpy.data.filepath)
    return [m for m in bpy.data.materials if m.library is None and PENDING_PROP in m
            and not (own and m.asset_data is not None)]
