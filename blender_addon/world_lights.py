# SPDX-License-Identifier: GPL-3.0-or-later
"""The world as suns for the exact key-light modes (``world_directions``), and whether it changed since a build."""

from __future__ import annotations

import numpy as np

from ..osl import world as world_model
from . import world_capture
from .material_common import MaterialError
from .world_capture import world_fingerprint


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
        rgb, strength = world_capture.capture_world(world), 1.0
    dirs, weights, radiance = world_model.world_directions_image(rgb, count)
    return [(d, r * strength * w) for d, w, r in zip(dirs, weights, radiance)]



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
