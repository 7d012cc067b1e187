"""Four small Cycles scenes around one UV sphere, for comparing a material with a reference (bpy module).

``render_scene(name, assign_material, samples, seed)`` resets the bpy scene,
builds scene ``name``, calls ``assign_material(obj)`` on the sphere (create
the material inside the callable: the reset removes every datablock made
before), renders and returns ``(image (H, W, 3) float32, mask (H, W) bool)``.

The object: a smooth UV sphere, radius 1 m at the origin, 48 x 24 segments,
its default UV map (u around the equator, v from pole to pole: one UV unit
is 2 pi m along u and pi m along v, so ``uv_scale = (2 s, s)`` gives square
texels at the equator). A perspective camera (50 mm, 36 mm sensor) 4.5 m
away looks at it from the front, slightly above; 64 x 64 pixels, 1.5 px
Blackman-Harris filter, Standard view transform, no denoising, fixed seed,
CPU, 2 threads, samples per scene (``SCENES[name]["samples"]``: 32, 64,
128, 128, each render 0.15-0.7 s on 2 cores), OSL on (``shading_system = True``: the BTF material is an
OSL script, so every material of a comparison renders with OSL).

Scenes (``SCENES``):

- ``sun``: one sun (strength 3, angle 0) from the front right, black world;
  direct light only.
- ``sun_sky``: a sun (strength 2) plus a constant world colour
  (0.25, 0.35, 0.5); direct light only.
- ``hdr``: an equirectangular float EXR environment (``make_hdr``: a sky
  gradient, dark ground and a bright Gaussian blob, 64 x 32) through an
  Environment Texture node, nothing else; direct light only.
- ``bounce``: a sun (strength 3) from the right plus a white (0.8) diffuse
  wall 1.6 m to the sphere's left facing it, lit by the sun; the sphere's
  left side is lit mostly by the wall. ``max_bounces = 2``.

The mask: pixels fully covered by the sphere (alpha > 0.999 in an SVM render
where the sphere is the only non-holdout object and the film is
transparent). It depends only on the geometry, so it is cached per scene and
resolution. (A second SVM render because Cycles writes no AOVs under OSL
shading; alpha from a holdout render works under both.)

Comparisons: ``relative_rmse_beyond_noise(img, ref, ref_seed2, mask)``
subtracts the Monte Carlo noise (estimated from two seeds of the reference)
in quadrature; ``img`` must be rendered with the same samples as ``ref``
(a less noisy ``img`` makes the estimate low).
"""

from __future__ import annotations

import math
import os
import sys
import tempfile

import numpy as np

_HERE = os.path.dirname(os.path.abspath(__file__))
_ROOT = os.path.dirname(_HERE)
for _p in (_HERE, _ROOT):
    if _p not in sys.path:
        sys.path.insert(0, _p)

import bpy_scene as bs  # noqa: E402

RESOLUTION = 64
CAMERA_DIRECTION = (0.0, -1.0, 0.33)  # from the object towards the camera
CAMERA_DISTANCE = 4.5
SCENES = {
    "sun": {"suns": [((0.55, -0.6, 0.58), 3.0)], "world": None, "max_bounces": 0, "samples": 32},
    "sun_sky": {"suns": [((-0.5, -0.45, 0.74), 2.0)], "world": (0.25, 0.35, 0.5), "max_bounces": 0,
                "samples": 64},
    "hdr": {"suns": [], "world": "hdr", "max_bounces": 0, "samples": 128},
    "bounce": {"suns": [((0.75, -0.3, 0.6), 3.0)], "world": None, "max_bounces": 2, "wall": True, "samples": 128},
}
HDR_SIZE = (32, 64)  # rows, columns of the synthetic environment
_MASKS: dict = {}


# -- environment -------------------------------------------------------------------------------------

def hdr_pixels(height: int = HDR_SIZE[0], width: int = HDR_SIZE[1]) -> np.ndarray:
    """The synthetic environment (H, W, 3) float32, row 0 = top (zenith), Blender's equirectangular mapping.

    Pixel (r, c): elevation ``el = pi (0.5 - (r + 0.5) / H)``, azimuth ``az = 2 pi (0.5 - (c + 0.5) / W)``,
    direction ``(cos(el) cos(az), cos(el) sin(az), sin(el))`` (Cycles: u = 0.5 - atan2(y, x) / 2 pi,
    v = 0.5 + el / pi). A blue sky gradient brightening towards the zenith, a dark brown ground and a
    bright Gaussian blob (peak 40, sigma 8 degrees) at elevation 35 degrees, front right of the camera.
    """
    el = np.pi * (0.5 - (np.arange(height) + 0.5) / height)
    az = 2 * np.pi * (0.5 - (np.arange(width) + 0.5) / width)
    EL, AZ = np.meshgrid(el, az, indexing="ij")
    d = np.stack([np.cos(EL) * np.cos(AZ), np.cos(EL) * np.sin(AZ), np.sin(EL)], axis=-1)
    sky = np.array([0.25, 0.4, 0.8]) * (0.4 + 0.6 * np.clip(np.sin(EL), 0.0, 1.0))[..., None]
    ground = np.array([0.12, 0.09, 0.06]) * np.ones_like(sky)
    img = np.where((EL >= 0)[..., None], sky, ground)
    blob_dir = np.array([0.6, -0.55, 0.0])
    blob_dir[2] = math.tan(math.radians(35.0)) * np.linalg.norm(blob_dir[:2])
    blob_dir /= np.linalg.norm(blob_dir)
    ang = np.arccos(np.clip(d @ blob_dir, -1.0, 1.0))
    img = img + 40.0 * np.exp(-0.5 * (ang / math.radians(8.0)) ** 2)[..., None] * np.array([1.0, 0.9, 0.75])
    return img.astype(np.float32)


def make_hdr(path) -> str:
    """Write ``hdr_pixels()`` as a float RGBA EXR at ``path``; returns the path."""
    from trainer.core import exr  # noqa: PLC0415

    exr.write_rgba(path, hdr_pixels())
    return os.fspath(path)


def _hdr_path() -> str:
    path = os.path.join(tempfile.gettempdir(), f"nbtf_harness_env_{os.getpid()}.exr")
    if not os.path.exists(path):
        make_hdr(path)
    return path


# -- scenes ----------------------------------------------------------------------------------------------

def _diffuse(name: str, color):
    import bpy  # noqa: PLC0415

    mat = bpy.data.materials.new(name)
    nt = mat.node_tree
    for node in list(nt.nodes):
        nt.nodes.remove(node)
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    d = nt.nodes.new("ShaderNodeBsdfDiffuse")
    d.inputs["Color"].default_value = tuple(color) + (1.0,)
    nt.links.new(d.outputs["BSDF"], out.inputs["Surface"])
    return mat


def _set_world(scene, world) -> None:
    import bpy  # noqa: PLC0415

    nt = scene.world.node_tree
    bg = nt.nodes["Background"]
    if world is None:
        bg.inputs["Strength"].default_value = 0.0
        return
    bg.inputs["Strength"].default_value = 1.0
    if world == "hdr":
        env = nt.nodes.new("ShaderNodeTexEnvironment")
        env.image = bpy.data.images.load(_hdr_path(), check_existing=False)
        env.image.colorspace_settings.name = "Linear Rec.709"
        env.interpolation = "Linear"
        env.projection = "EQUIRECTANGULAR"
        nt.links.new(env.outputs["Color"], bg.inputs["Color"])
        # importance map at the image's resolution (AUTOMATIC costs ~2 s per render here)
        scene.world.cycles.sampling_method = "MANUAL"
        scene.world.cycles.sample_map_resolution = HDR_SIZE[1]
    else:
        bg.inputs["Color"].default_value = tuple(float(c) for c in world) + (1.0,)


def build_scene(name: str, resolution: int = RESOLUTION):
    """Reset bpy and build scene ``name``: returns (scene, sphere). No material on the sphere yet."""
    import bpy  # noqa: PLC0415
    from mathutils import Vector  # noqa: PLC0415

    if name not in SCENES:
        raise ValueError(f"unknown scene {name!r}; known: {sorted(SCENES)}")
    spec = SCENES[name]
    scene, plane, cam = bs.reset_scene(resolution)
    bs.use_cycles_device(scene)   # the CPU unless $NBTF_CYCLES_DEVICE names a GPU back end
    bpy.data.objects.remove(plane)
    scene.cycles.filter_width = 1.5
    scene.cycles.max_bounces = spec["max_bounces"]
    for attr in ("diffuse_bounces", "glossy_bounces"):
        setattr(scene.cycles, attr, spec["max_bounces"])
    scene.cycles.transmission_bounces = 0
    scene.cycles.volume_bounces = 0
    scene.cycles.transparent_max_bounces = 8
    scene.cycles.caustics_reflective = True
    scene.cycles.caustics_refractive = True
    scene.cycles.blur_glossy = 0.0

    cam.data.type = "PERSP"
    cam.data.lens = 50.0
    cam.data.sensor_width = 36.0
    cam.data.sensor_fit = "AUTO"
    d = np.asarray(CAMERA_DIRECTION, dtype=np.float64)
    d /= np.linalg.norm(d)
    cam.location = Vector(tuple(CAMERA_DISTANCE * d))
    cam.rotation_euler = Vector(tuple(-d)).to_track_quat("-Z", "Y").to_euler()

    bpy.ops.mesh.primitive_uv_sphere_add(segments=48, ring_count=24, radius=1.0, location=(0.0, 0.0, 0.0))
    obj = bpy.context.active_object
    obj.name = "HarnessSphere"
    bpy.ops.object.shade_smooth()
    obj.pass_index = 1

    for i, (direction, strength) in enumerate(spec["suns"]):
        bs.add_sun(scene, direction, strength=strength, name=f"Sun{i}")
    if spec.get("wall"):
        bpy.ops.mesh.primitive_plane_add(size=4.0, location=(-1.6, 0.0, 0.5))
        wall = bpy.context.active_object
        wall.name = "HarnessWall"
        wall.rotation_euler = (0.0, math.pi / 2, 0.0)  # normal +X, towards the sphere
        wall.data.materials.append(_diffuse("HarnessWallWhite", (0.8, 0.8, 0.8)))
    _set_world(scene, spec["world"])
    bpy.context.view_layer.objects.active = obj
    return scene, obj


def _render(scene, name: str):
    with tempfile.TemporaryDirectory(prefix="nbtf_harness_") as d:
        return bs.render(scene, os.path.join(d, f"{name}.exr"))


def object_mask(name: str, resolution: int = RESOLUTION) -> np.ndarray:
    """Pixels fully covered by the sphere in scene ``name``: (H, W) bool (cached; resets the bpy scene)."""
    key = (name, resolution)
    if key not in _MASKS:
        scene, obj = build_scene(name, resolution)
        scene.cycles.shading_system = False
        scene.cycles.samples = 16
        scene.render.film_transparent = True
        for other in scene.objects:
            if other.type == "MESH" and other != obj:
                other.is_holdout = True
        obj.data.materials.clear()
        obj.data.materials.append(_diffuse("HarnessMask", (1.0, 1.0, 1.0)))
        _MASKS[key] = _render(scene, "mask")["A"] > 0.999
    return _MASKS[key].copy()


def render_scene(name: str, assign_material, samples: int | None = None, seed: int = 0,
                 resolution: int = RESOLUTION) -> tuple[np.ndarray, np.ndarray]:
    """Render scene ``name`` with ``assign_material(sphere)`` applied: (image (H, W, 3) float32, mask (H, W) bool).

    ``samples``: default the scene's ``SCENES[name]["samples"]``. Resets the bpy scene first
    (create materials inside ``assign_material``).
    """
    mask = object_mask(name, resolution)
    scene, obj = build_scene(name, resolution)
    scene.cycles.samples = int(samples if samples is not None else SCENES[name]["samples"])
    scene.cycles.seed = int(seed)
    assign_material(obj)
    return bs.rgb(_render(scene, "render")), mask


# -- comparison -----------------------------------------------------------------------------------------

def _mse(a, b, mask) -> float:
    return float(np.mean((np.asarray(a, np.float64)[mask] - np.asarray(b, np.float64)[mask]) ** 2))


def rms(img, mask) -> float:
    return float(np.sqrt(np.mean(np.asarray(img, np.float64)[mask] ** 2)))


def relative_rmse_beyond_noise(img, ref, ref_seed2, mask) -> float:
    """sqrt(max(rmse(img, ref)^2 - rmse(ref, ref_seed2)^2, 0)) / rms(ref), all over ``mask`` (RGB pooled)."""
    mask = np.asarray(mask, dtype=bool)
    if not mask.any():
        raise ValueError("empty mask")
    excess = _mse(img, ref, mask) - _mse(ref, ref_seed2, mask)
    return math.sqrt(max(excess, 0.0)) / rms(ref, mask)


def relative_noise(ref, ref_seed2, mask) -> float:
    """The noise of one render relative to its level: rmse(ref, ref_seed2) / sqrt(2) / rms(ref)."""
    mask = np.asarray(mask, dtype=bool)
    return math.sqrt(_mse(ref, ref_seed2, mask) / 2.0) / rms(ref, mask)
