# SPDX-License-Identifier: GPL-3.0-or-later
"""Any world as an equirectangular image: Cycles renders it once through a panoramic camera at build time.

The Exact Key Lights mode models the world through K suns importance-sampled from an equirectangular
image (``osl.world.world_directions_image``). A constant colour and a plain Environment Texture are
read directly; anything else (Sky Texture, a Mapping rotation, mixes, gradients) is rendered here, so
whatever the world's node tree does, Cycles itself evaluates it.

The capture uses a temporary scene holding only a camera, so no object of the artist's scene shows or
casts anything; it is removed again, whatever happens. The camera is an equirectangular panorama
rotated (90, 0, -90) degrees: then its image maps like an Environment Texture (measured: pixel
directions match ``osl.world.equirect_directions`` to the pixel jitter).
"""

from __future__ import annotations

import hashlib
import math
import os
import tempfile

import bpy
import numpy as np

CAPTURE_HEIGHT = 32     # 64 x 32 pixels: about 5.6 degrees each, enough for K <= 64 suns
CAPTURE_SAMPLES = 16    # pixel-area average of the radiance


def capture_world(world, height: int = CAPTURE_HEIGHT, samples: int = CAPTURE_SAMPLES) -> np.ndarray:
    """(height, 2 height, 3) float64 linear radiance of ``world``, row 0 = bottom (Blender pixel order)."""
    scene = bpy.data.scenes.new("NBTF world capture")
    cam_data = bpy.data.cameras.new("NBTF world capture")
    cam = bpy.data.objects.new("NBTF world capture", cam_data)
    image = None
    fd, path = tempfile.mkstemp(suffix=".exr", prefix="nbtf_world_")
    os.close(fd)
    try:
        scene.world = world
        scene.collection.objects.link(cam)
        scene.camera = cam
        cam_data.type = "PANO"
        cam_data.panorama_type = "EQUIRECTANGULAR"
        cam.rotation_euler = (math.pi / 2, 0.0, -math.pi / 2)
        scene.render.engine = "CYCLES"
        scene.cycles.device = "CPU"
        scene.cycles.samples = int(samples)
        scene.cycles.use_denoising = False
        scene.cycles.use_adaptive_sampling = False
        scene.render.film_transparent = False
        scene.render.resolution_x, scene.render.resolution_y = 2 * int(height), int(height)
        scene.render.resolution_percentage = 100
        scene.render.use_compositing = False
        scene.render.use_sequencer = False
        scene.view_settings.view_transform = "Standard"
        scene.view_settings.look = "None"
        scene.view_settings.exposure = 0.0
        scene.view_settings.gamma = 1.0
        settings = scene.render.image_settings
        settings.file_format = "OPEN_EXR"
        settings.color_depth = "32"
        settings.color_mode = "RGB"
        scene.render.filepath = path
        bpy.ops.render.render(write_still=True, scene=scene.name)
        image = bpy.data.images.load(path, check_existing=False)
        w, h = image.size
        px = np.empty(w * h * image.channels, np.float32)
        image.pixels.foreach_get(px)
        rgb = px.reshape(h, w, image.channels)[..., :3].astype(np.float64)
        return np.nan_to_num(np.maximum(rgb, 0.0), nan=0.0, posinf=0.0)
    finally:
        if image is not None:
            bpy.data.images.remove(image)
        bpy.data.objects.remove(cam)
        bpy.data.cameras.remove(cam_data)
        bpy.data.scenes.remove(scene)
        try:
            os.remove(path)
        except OSError:
            pass


def _value(v):
    if isinstance(v, (bool, int, float, str)) or v is None:
        return v
    if hasattr(v, "name_full"):     # an ID (image, object, ...)
        return v.name_full
    try:
        return tuple(_value(x) for x in v)
    except TypeError:
        return repr(v)


def world_fingerprint(world) -> str:
    """A digest of everything in ``world`` that changes its light (nodes, their settings, inputs, links).

    Stored at build time; the panel compares it to flag a world changed since the build (Update Lights)."""
    if world is None:
        return ""
    parts = [world.name_full]
    nt = world.node_tree
    if nt is not None:
        for node in sorted(nt.nodes, key=lambda n: n.name):
            parts.append((node.name, node.bl_idname, node.mute))
            for prop in node.bl_rna.properties:
                if prop.is_readonly or prop.identifier in {"location", "width", "height", "select", "name",
                                                           "label", "color", "hide", "show_options",
                                                           "show_preview", "show_texture", "use_custom_color",
                                                           "location_absolute", "warning_propagation"}:
                    continue
                parts.append((prop.identifier, _value(getattr(node, prop.identifier, None))))
            for sock in node.inputs:
                if hasattr(sock, "default_value") and not sock.is_linked:
                    parts.append((sock.identifier, _value(sock.default_value)))
        for link in nt.links:
            parts.append((link.from_node.name, link.from_socket.identifier, link.to_node.name,
                          link.to_socket.identifier, link.is_muted))
    else:
        parts.append(_value(world.color))
    return hashlib.sha1(repr(parts).encode()).hexdigest()[:16]
