# SPDX-License-Identifier: GPL-3.0-or-later
"""The scene of a comparison: the default cloth, a user's .blend, render settings, the AOV probe and Lambert
materials, and the key light's parameters for the light model."""

from __future__ import annotations

import math

import bpy
import numpy as np

from .. import bpy_env
from .config import AOVS, CmpError

KEY_LIGHT_TYPES = {"SUN": "sun", "POINT": "point", "SPOT": "spot"}


def build_default_scene(args, resolution):
    """A cloth draped over a sphere, a key sun, a camera. Returns (cloth object, sun object)."""
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    mesh = bpy.data.meshes.new("Cloth")
    n = 96
    xs = np.linspace(-1.6, 1.6, n)
    verts, faces, uvs = [], [], []
    for y in xs:
        for x in xs:
            # a cloth draped over a ball: a smooth dome, a skirt, and radial folds growing outwards
            r = math.hypot(x, y)
            dome = 0.95 / (1.0 + (r / 0.8) ** 4)
            folds = 0.06 * math.sin(7.0 * math.atan2(y, x)) * min(1.0, max(0.0, r - 0.7) / 0.6)
            z = dome + folds * (1.0 - dome)
            verts.append((x, y, z))
    for j in range(n - 1):
        for i in range(n - 1):
            a = j * n + i
            faces.append((a, a + 1, a + n + 1, a + n))
    mesh.from_pydata(verts, [], faces)
    uv = mesh.uv_layers.new(name="UVMap")
    for poly in mesh.polygons:
        for li in poly.loop_indices:
            vi = mesh.loops[li].vertex_index
            uvs.append(((vi % n) / (n - 1) * args.tiles, (vi // n) / (n - 1) * args.tiles))
    uv.data.foreach_set("uv", np.asarray(uvs, dtype=np.float32).ravel())
    for poly in mesh.polygons:
        poly.use_smooth = True
    cloth = bpy.data.objects.new("Cloth", mesh)
    scene.collection.objects.link(cloth)

    sun_data = bpy.data.lights.new("Key", "SUN")
    sun_data.energy = args.strength
    sun_data.angle = 0.0
    sun = bpy.data.objects.new("Key", sun_data)
    th, ph = math.radians(args.light_theta), math.radians(args.light_phi)
    sun.rotation_euler = (th, 0.0, ph + math.pi / 2)
    scene.collection.objects.link(sun)

    cam = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
    cam.location = (0.0, -4.2, 3.4)
    cam.rotation_euler = (math.radians(52), 0.0, 0.0)
    scene.collection.objects.link(cam)
    scene.camera = cam
    configure_render(scene, resolution, args.env)
    return cloth, sun


def configure_render(scene, resolution, env: float = 0.0):
    bpy_env.measurement_render(scene, resolution, film_transparent=True)
    if scene.world is None:
        scene.world = bpy.data.worlds.new("World")
    scene.world.color = (0.0, 0.0, 0.0)
    # a new world is node-based with a grey background: black, or the constant white --env
    for node in scene.world.node_tree.nodes if scene.world.node_tree else ():
        if node.type == "BACKGROUND":
            node.inputs["Color"].default_value = (1.0, 1.0, 1.0, 1.0)
            node.inputs["Strength"].default_value = float(env)


def find_scene_objects():
    """In a user's .blend: the active (or first) mesh object and the first sun/point/spot light."""
    scene = bpy.context.scene
    obj = bpy.context.view_layer.objects.active
    if obj is None or obj.type != "MESH":
        obj = next((o for o in scene.objects if o.type == "MESH"), None)
    light = next((o for o in scene.objects if o.type == "LIGHT" and o.data.type in KEY_LIGHT_TYPES), None)
    if obj is None or light is None or scene.camera is None:
        raise CmpError("the scene needs a mesh object, a sun/point/spot light and a camera")
    if not obj.data.uv_layers:
        raise CmpError(f"object {obj.name!r} has no UV map")
    return obj, light


def key_light(light_obj) -> tuple[str, dict]:
    """(kind, socket values by role) of the key light for ``osl.lights.light_entries``, as the key-light
    material's drivers read it (``material_common.drive_light``, ``light_power_driver``): colour x energy x
    2^exposure (x the blackbody colour with use_temperature, 0 when hidden from render), a sun's direction
    towards it (local +Z) and angle, a point's or spot's position, radius and soft falloff, a spot's cone.
    ``matrix_world`` must be current (``view_layer.update()``)."""
    d = light_obj.data
    kind = KEY_LIGHT_TYPES[d.type]
    m = np.array(light_obj.matrix_world, dtype=np.float64)
    color = np.array(tuple(d.color)[:3], np.float64) * d.energy * 2.0 ** getattr(d, "exposure", 0.0)
    if getattr(d, "use_temperature", False):
        color = color * np.array(tuple(d.temperature_color)[:3], np.float64)
    params = {"color": color * (0.0 if light_obj.hide_render else 1.0)}
    if kind == "sun":
        params.update(direction=m[:3, 2], angle=float(d.angle))
    else:
        params.update(position=m[:3, 3], radius=float(d.shadow_soft_size), soft_falloff=float(d.use_soft_falloff))
        if kind == "spot":
            params.update(spot_direction=-m[:3, 2], spot_size=float(d.spot_size), spot_blend=float(d.spot_blend))
    return kind, params


def aov_material(scene):
    """Writes the shading point's UV, normal, tangent, view vector and position into AOV passes."""
    for name in AOVS:
        if name not in scene.view_layers[0].aovs:
            aov = scene.view_layers[0].aovs.add()
            aov.name, aov.type = name, "COLOR"
    mat = bpy.data.materials.new("NBTF_AOV_probe")
    nt = mat.node_tree
    nt.nodes.clear()
    geo = nt.nodes.new("ShaderNodeNewGeometry")
    tc = nt.nodes.new("ShaderNodeTexCoord")
    tan = nt.nodes.new("ShaderNodeTangent")
    tan.direction_type = "UV_MAP"
    tan.uv_map = "UVMap"
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    em = nt.nodes.new("ShaderNodeEmission")
    em.inputs["Strength"].default_value = 0.0
    nt.links.new(em.outputs[0], out.inputs["Surface"])
    sockets = {"uv": tc.outputs["UV"], "normal": geo.outputs["Normal"], "tangent": tan.outputs["Tangent"],
               "incoming": geo.outputs["Incoming"], "position": geo.outputs["Position"]}
    for name in AOVS:
        node = nt.nodes.new("ShaderNodeOutputAOV")
        node.aov_name = name
        nt.links.new(sockets[name], node.inputs["Color"])
    return mat


def lambert_material(albedo: np.ndarray):
    """Diffuse BSDF whose colour is the per-texel mean albedo (Closest filtering, tiled by the UVs)."""
    h, w, _ = albedo.shape
    img = bpy.data.images.new("NBTF_lambert_albedo", w, h, alpha=True, float_buffer=True)
    img.colorspace_settings.name = "Non-Color"
    rgba = np.concatenate([albedo, np.ones((h, w, 1), np.float32)], axis=-1)
    img.pixels.foreach_set(np.ascontiguousarray(rgba[::-1]).ravel())  # Blender stores rows bottom-up
    img.pack()
    mat = bpy.data.materials.new("NBTF_lambert")
    nt = mat.node_tree
    nt.nodes.clear()
    tex = nt.nodes.new("ShaderNodeTexImage")
    tex.image, tex.interpolation, tex.extension = img, "Closest", "REPEAT"
    dif = nt.nodes.new("ShaderNodeBsdfDiffuse")
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    nt.links.new(tex.outputs["Color"], dif.inputs["Color"])
    nt.links.new(dif.outputs[0], out.inputs["Surface"])
    return mat


def mean_albedo(ds, max_configs: int = 400) -> np.ndarray:
    """Per-texel albedo of the best Lambertian fit: pi * mean of f over (a subset of) configurations."""
    idx = np.linspace(0, ds.n_configs - 1, min(max_configs, ds.n_configs)).astype(int)
    vals = ds.block(0, 0, ds.height, ds.width, idx).astype(np.float64)
    if ds.cosine_included:
        cos_l = np.maximum(np.cos(ds.sampling.light_theta[idx]), 1e-3)
        vals = vals / cos_l[None, None, :, None]
    return (np.pi * vals.mean(axis=2)).astype(np.float32)


def assign(obj, mat):
    obj.data.materials.clear()
    obj.data.materials.append(mat)
