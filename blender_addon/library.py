# SPDX-License-Identifier: GPL-3.0-or-later
"""The artist's material library: a folder of .blend files, one Neural BTF material each.

The folder (set in the add-on preferences) is registered as an Asset Browser
library named ``LIBRARY_NAME``. ``save_material`` writes ``<name>.blend`` with
the material marked as an asset, its images packed, OSL script text blocks
internal and a preview image; ``append_material`` brings it into the current
file (the Asset Browser's drag and drop does the same).
"""

from __future__ import annotations

import os
import pathlib

import bpy
import numpy as np

from ..trainer.errors import NBTFError

LIBRARY_NAME = "Neural BTF"
PREVIEW_SIZE = 128
ASSET_TAG = "Neural BTF"


class LibraryError(NBTFError):
    """The library folder or one of its files cannot be used."""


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
    for lib in libraries:
        if lib.path and _same_dir(bpy.path.abspath(lib.path), folder):
            return lib
    return libraries.new(name=name, directory=folder)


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


def _material_images(material) -> list:
    images, seen = [], set()

    def walk(tree):
        if tree is None or tree.name_full in seen:
            return
        seen.add(tree.name_full)
        for node in tree.nodes:
            if getattr(node, "image", None) is not None and node.image not in images:
                images.append(node.image)
            if node.type == "GROUP":
                walk(node.node_tree)
    walk(material.node_tree)
    return images


def _material_script_nodes(material) -> list:
    nodes, seen = [], set()

    def walk(tree):
        if tree is None or tree.name_full in seen:
            return
        seen.add(tree.name_full)
        for node in tree.nodes:
            if node.type == "SCRIPT":
                nodes.append(node)
            if node.type == "GROUP":
                walk(node.node_tree)
    walk(material.node_tree)
    return nodes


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


def set_preview(material, rgb: np.ndarray | None = None) -> None:
    """Give the material a custom preview from ``rgb`` (or from its own images: a 'mean' map first)."""
    if rgb is None:
        images = _material_images(material)
        images.sort(key=lambda im: 0 if "mean" in im.name.lower() else 1)
        for image in images:
            rgb = image_pixels(image)
            if rgb is not None:
                break
    pixels = preview_pixels(rgb if rgb is not None else np.full((1, 1, 3), 0.5, np.float32))
    preview = material.preview_ensure()
    preview.image_size = (PREVIEW_SIZE, PREVIEW_SIZE)
    preview.image_pixels_float.foreach_set(pixels.ravel())


# -- save and append ----------------------------------------------------------------------------
def library_file(folder: str, material) -> pathlib.Path:
    return pathlib.Path(folder) / f"{bpy.path.clean_name(material.name)}.blend"


def save_material(material, folder: str, preview_rgb: np.ndarray | None = None, overwrite: bool = True,
                  description: str = "") -> pathlib.Path:
    """Write ``folder/<material>.blend`` holding ``material`` as an asset; return its path.

    What is written is a copy of the material without its light drivers: the light sockets keep
    the values they had (so it renders the same under the same lights) and the file holds no
    objects of this scene (drivers and light pointers would drag the lights, and through light
    linking the object, along). Update Lights binds the lights of the file it is used in.
    Images are packed, script nodes that point at external .osl files are made internal, and
    the asset gets a preview. The current file keeps the packed images; its material is unchanged.
    """
    if material is None:
        raise LibraryError("no material to save")
    ensure_asset_library(folder)
    path = library_file(folder, material)
    if path.exists() and not overwrite:
        raise LibraryError(f"{path}: already in the library")
    for image in _material_images(material):
        if image.packed_file is None and image.source in {"FILE", "GENERATED", "TILED"}:
            try:
                image.pack()
            except RuntimeError as exc:
                raise LibraryError(f"image {image.name!r} cannot be packed: {exc}") from None
    bpy.context.view_layer.update()  # driver values are current in the sockets' defaults
    name = material.name
    copy = material.copy()
    try:
        material.name = name + " (saving)"
        copy.name = name
        _detach_scene_references(copy)
        copy.asset_mark()
        copy.asset_data.description = description or f"Neural BTF material {name}"
        copy.asset_data.tags.new(ASSET_TAG, skip_if_exists=True)
        set_preview(copy, preview_rgb)
        tmp = path.with_suffix(".blend.tmp")
        bpy.data.libraries.write(str(tmp), {copy}, path_remap="RELATIVE_ALL", fake_user=True, compress=True)
        os.replace(tmp, path)
    except (RuntimeError, OSError) as exc:
        raise LibraryError(f"{path}: cannot write: {exc}") from None
    finally:
        bpy.data.materials.remove(copy)
        material.name = name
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
