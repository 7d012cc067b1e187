"""Test helpers for Cycles renders with the bpy module (tiny, deterministic, OSL on).

Import scheme: the add-on's modules use relative imports (``from .. import
trainer``), so they must be imported as sub-modules of the extension package.
:func:`package` registers the repository root as a package named
``neural_btf`` (its ``id`` in blender_manifest.toml) and tests import
``neural_btf.blender_addon.material`` etc. ``neural_btf.trainer`` and
``neural_btf.osl`` are the top-level ``trainer`` and ``osl`` packages themselves
(trainer/identity.py), so objects from either import are the same classes.

The scene: a 2 x 2 m plane at the origin (UV 0..1), an orthographic camera
straight above it whose frame is exactly the plane, so an N x N texel map
renders to N x N pixels with pixel centres on texel centres; 1 sample, a
0.01 px pixel filter, Standard view transform, no denoiser, black world.
"""

from __future__ import annotations

import importlib
import importlib.util
import math
import os

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PACKAGE = "neural_btf"
WO_TOP = np.array([0.0, 0.0, 1.0])   # the view of every pixel: the orthographic camera looks straight down


def package():
    """The repository root as the package ``neural_btf`` (idempotent), its ``trainer`` and ``osl`` the
    top-level packages themselves (trainer/identity.py: one Asset class, not two)."""
    from trainer.identity import extension_package  # noqa: PLC0415
    return extension_package(PACKAGE, ROOT)


def load(name: str):
    """Import ``neural_btf.<name>`` (e.g. ``blender_addon.material``)."""
    package()
    return importlib.import_module(f"{PACKAGE}.{name}")


def have_bpy_osl() -> bool:
    try:
        import bpy  # noqa: PLC0415
    except ImportError:
        return False
    return bool(getattr(bpy.app.build_options, "cycles_osl", False))


DEVICE_ENV = "NBTF_CYCLES_DEVICE"   # e.g. OPTIX: the scene test's renders on that GPU back end (docs/rendering.md)
GPU_BACKENDS = ("OPTIX", "CUDA", "HIP", "ONEAPI", "METAL")


def use_cycles_device(scene, backend: str | None = None) -> str:
    """Render ``scene`` on the GPUs of ``backend`` (default ``$NBTF_CYCLES_DEVICE``; unset or ``CPU``: the CPU,
    as every test does). Returns what renders, e.g. ``"OPTIX: NVIDIA H100"``. Raises RuntimeError naming the
    variable where the back end is unknown or Cycles finds no device of it (a GPU run never falls back to the
    CPU unnoticed). Call it after each factory reset: the reset restores the preferences too."""
    import bpy  # noqa: PLC0415

    backend = (os.environ.get(DEVICE_ENV, "") if backend is None else backend).strip().upper() or "CPU"
    if backend == "CPU":
        scene.cycles.device = "CPU"
        return "CPU"
    if backend not in GPU_BACKENDS:
        raise RuntimeError(f"{DEVICE_ENV}={backend}: not a Cycles device; use CPU or one of {', '.join(GPU_BACKENDS)}")
    prefs = bpy.context.preferences.addons["cycles"].preferences
    prefs.compute_device_type = backend
    prefs.refresh_devices()
    gpus = [d for d in prefs.devices if d.type == backend]
    if not gpus:
        found = ", ".join(f"{d.name} ({d.type})" for d in prefs.devices) or "none"
        raise RuntimeError(f"{DEVICE_ENV}={backend}: Cycles finds no {backend} device on this machine "
                           f"(devices: {found})")
    for d in prefs.devices:
        d.use = d.type == backend
    scene.cycles.device = "GPU"
    return f"{backend}: {', '.join(d.name for d in gpus)}"


def reset_scene(resolution: int = 8, plane_size: float = 2.0):
    """Empty factory scene with the plane and the camera; returns (scene, plane, camera)."""
    import bpy  # noqa: PLC0415

    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    load("blender_addon.bpy_env").measurement_render(scene, (resolution, resolution), film_transparent=False)
    scene.cycles.samples = 1
    scene.cycles.seed = 0
    scene.cycles.sample_clamp_direct = 0.0
    scene.cycles.sample_clamp_indirect = 0.0
    scene.render.threads_mode = "FIXED"
    scene.render.threads = 2
    scene.render.use_simplify = False
    scene.display_settings.display_device = "sRGB"
    world = bpy.data.worlds.new("black")
    if world.node_tree is None:
        world.use_nodes = True
    world.node_tree.nodes["Background"].inputs["Strength"].default_value = 0.0
    scene.world = world

    bpy.ops.mesh.primitive_plane_add(size=plane_size, location=(0.0, 0.0, 0.0))
    plane = bpy.context.active_object
    plane.name = "BTFPlane"

    cam_data = bpy.data.cameras.new("OrthoCam")
    cam_data.type = "ORTHO"
    cam_data.ortho_scale = plane_size
    cam_data.clip_start = 0.01
    cam_data.clip_end = 100.0
    cam = bpy.data.objects.new("OrthoCam", cam_data)
    scene.collection.objects.link(cam)
    cam.location = (0.0, 0.0, 5.0)
    cam.rotation_euler = (0.0, 0.0, 0.0)
    scene.camera = cam
    return scene, plane, cam


def mapped_material(plane, scale=(1.0, 1.0), rotation: float = 0.0, name: str = "NBTF test"):
    """A material on ``plane`` whose tree holds only the add-on's UV Map -> ``NBTF Mapping`` (Point: scale,
    rotation about the normal): what scene analysis reads of a Neural BTF material's mapping."""
    import bpy  # noqa: PLC0415

    mat = bpy.data.materials.new(name)
    if mat.node_tree is None:
        mat.use_nodes = True
    nt = mat.node_tree
    uv = nt.nodes.new("ShaderNodeUVMap")
    uv.uv_map = plane.data.uv_layers.active.name
    mapping = nt.nodes.new("ShaderNodeMapping")
    mapping.name = "NBTF Mapping"
    mapping.vector_type = "POINT"
    mapping.inputs["Scale"].default_value = (scale[0], scale[1], 1.0)
    mapping.inputs["Rotation"].default_value = (0.0, 0.0, rotation)
    nt.links.new(uv.outputs["UV"], mapping.inputs["Vector"])
    plane.data.materials.append(mat)
    return mat


def diffuse_material(obj, color_or_image, name: str = "reference diffuse"):
    """A Cycles Diffuse BSDF material, the only one of ``obj``: ``color_or_image`` an (r, g, b) colour or an
    image (sampled Closest); returns the material."""
    import bpy  # noqa: PLC0415

    mat = bpy.data.materials.new(name)
    nt = mat.node_tree
    nt.nodes.clear()
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    diff = nt.nodes.new("ShaderNodeBsdfDiffuse")
    if isinstance(color_or_image, bpy.types.Image):
        tex = nt.nodes.new("ShaderNodeTexImage")
        tex.image, tex.interpolation = color_or_image, "Closest"
        nt.links.new(tex.outputs["Color"], diff.inputs["Color"])
    else:
        diff.inputs["Color"].default_value = (*color_or_image, 1.0)
    nt.links.new(diff.outputs[0], out.inputs[0])
    obj.data.materials.clear()
    obj.data.materials.append(mat)
    return mat


def tilt_camera(cam, theta_deg: float, phi_deg: float = 0.0, distance: float = 5.0) -> np.ndarray:
    """Put the camera on the sphere at (theta, phi) looking at the origin; returns wo (unit, world)."""
    from mathutils import Vector  # noqa: PLC0415

    th, ph = math.radians(theta_deg), math.radians(phi_deg)
    wo = np.array([math.sin(th) * math.cos(ph), math.sin(th) * math.sin(ph), math.cos(th)])
    cam.location = Vector(tuple(distance * wo))
    cam.rotation_euler = Vector(tuple(-wo)).to_track_quat("-Z", "Y").to_euler()
    return wo


def tilted_view_scene(theta_deg: float, phi_deg: float, size: int = 8):
    """``reset_scene(size)`` seen by the camera tilted to (theta, phi), the plane scaled 20 x so that it fills
    the frame and the texels, uniform or not, are seen at one view: returns (scene, plane, wo)."""
    scene, plane, cam = reset_scene(size)
    wo = tilt_camera(cam, theta_deg, phi_deg)
    cam.data.ortho_scale = 0.5
    plane.scale = (20.0, 20.0, 1.0)
    return scene, plane, wo


def add_light(scene, kind: str, name: str, location=(0.0, 0.0, 0.0), rotation=None, **settings):
    """A ``kind`` light ("SUN", "POINT", "SPOT", "AREA") linked to ``scene`` at ``location`` (and ``rotation``,
    where given); ``settings``: its light data's attributes (energy, color, ...), set in their order."""
    import bpy  # noqa: PLC0415

    data = bpy.data.lights.new(name, kind)
    for key, value in settings.items():
        setattr(data, key, value)
    obj = bpy.data.objects.new(name, data)
    scene.collection.objects.link(obj)
    obj.location = location
    if rotation is not None:
        obj.rotation_euler = rotation
    return obj


def add_sun(scene, direction, strength: float = 1.0, color=(1.0, 1.0, 1.0), name: str = "Sun"):
    """A sun whose light arrives from ``direction`` (world, towards the light)."""
    obj = add_light(scene, "SUN", name, energy=strength, color=color, angle=0.0)
    point_sun(obj, direction)
    return obj


def build_under_sun(material_mod, asset, scene, plane, theta_deg: float, phi_deg: float, strength: float = 1.0,
                    **options):
    """``asset``'s material built on ``plane`` (``options``: build_material's), lit by one sun from (theta, phi)
    degrees: (material, wi)."""
    wi = direction(theta_deg, phi_deg)
    add_sun(scene, wi, strength=strength)
    return material_mod.build_material(asset, plane, **options), wi


def point_sun(obj, direction) -> None:
    from mathutils import Vector  # noqa: PLC0415

    d = Vector(tuple(float(v) for v in direction)).normalized()
    # A sun shines along its local -Z: its +Z axis must point towards the light.
    obj.rotation_euler = d.to_track_quat("Z", "Y").to_euler()


def add_point(scene, location, power: float = 100.0, color=(1.0, 1.0, 1.0), name: str = "Point"):
    return add_light(scene, "POINT", name, location, energy=power, color=color, shadow_soft_size=0.0)


LIGHT_KINDS = {"SUN": "sun", "POINT": "point", "SPOT": "spot", "AREA": "area"}


def light_params(obj) -> tuple[str, dict]:
    """(kind, socket values by role (``osl.lights.light_sockets``)) of a light object, as the material's drivers
    compute them (``material.drive_light``): colour x energy (no exposure, temperature or hiding), the
    position, the local Z (a sun's direction towards it; minus: the way a spot or an area light shines), an
    area light's local X / Y axes times its size; for ``osl.lights.light_entries``."""
    m = np.array(obj.matrix_world)
    d = obj.data
    kind = LIGHT_KINDS[d.type]
    params = {"color": np.array(tuple(d.color)) * d.energy}
    if kind == "sun":
        params.update(direction=m[:3, 2], angle=d.angle)
    elif kind in ("point", "spot"):
        params.update(position=m[:3, 3], radius=d.shadow_soft_size, soft_falloff=float(d.use_soft_falloff))
        if kind == "spot":
            params.update(spot_direction=-m[:3, 2], spot_size=d.spot_size, spot_blend=d.spot_blend)
    else:
        size_y = d.size_y if d.shape in ("RECTANGLE", "ELLIPSE") else d.size
        params.update(position=m[:3, 3], axis_u=m[:3, 0] * d.size, axis_v=m[:3, 1] * size_y, area_normal=-m[:3, 2])
    return kind, params


def render(scene, path: str) -> dict[str, np.ndarray]:
    """Render to a 32-bit float EXR and read it back: channel -> (H, W) float32, row 0 = top."""
    import bpy  # noqa: PLC0415

    scene.render.filepath = path
    settings = scene.render.image_settings
    settings.file_format = "OPEN_EXR"
    settings.color_depth = "32"
    settings.exr_codec = "ZIP"
    settings.color_mode = "RGBA"
    bpy.ops.render.render(write_still=True)
    from trainer.core import exr  # noqa: PLC0415 (as package() imports trainer: once the root is on sys.path)
    return exr.read_exr(path)


def rgb(channels: dict[str, np.ndarray]) -> np.ndarray:
    return np.stack([channels["R"], channels["G"], channels["B"]], axis=-1)


def render_rgb(scene, tmp_path, name: str = "r") -> np.ndarray:
    """Render ``scene`` to ``tmp_path/name.exr``: float32 (H, W, 3)."""
    return rgb(render(scene, os.path.join(str(tmp_path), f"{name}.exr")))


def assert_close(img, ref, rel: float, abs_: float) -> None:
    """Every pixel within ``rel * |ref| + abs_``; NBTF_PRINT_ERRORS=1 prints the errors reached."""
    err = np.abs(img - ref)
    bound = rel * np.abs(ref) + abs_
    worst = np.unravel_index(np.argmax(err - bound), err.shape)
    if os.environ.get("NBTF_PRINT_ERRORS"):
        print(f"\n[parity] max |ref| {np.max(np.abs(ref)):.4g}, max rel err "
              f"{np.max(err / (np.abs(ref) + 1e-12)):.3g}, max abs err {np.max(err):.3g}")
    assert np.all(err <= bound), (f"max excess at {worst}: render {img[worst]} ref {ref[worst]}; "
                                  f"max rel {np.max(err / (np.abs(ref) + 1e-12)):.3g}")


def random_decoder(latent_dim: int, hidden: list[int], activation: str = "relu", seed: int = 0,
                   weight_scale: float = 1.0, cls=None):
    """A random DecoderWeights (He-like scale), from ``neural_btf.trainer.core.decoder`` unless ``cls`` is given."""
    if cls is None:
        cls = load("trainer.core.decoder").DecoderWeights
    rng = np.random.default_rng(seed)
    dims = [latent_dim + 4] + list(hidden) + [3]
    ws = [(weight_scale * rng.normal(0.0, 1.0 / np.sqrt(dims[i]), (dims[i + 1], dims[i]))).astype(np.float32)
          for i in range(len(dims) - 1)]
    bs = [rng.normal(0.0, 0.1, dims[i + 1]).astype(np.float32) for i in range(len(dims) - 1)]
    return cls(latent_dim, ws, bs, activation)


def random_asset(height: int = 8, width: int | None = None, latent_dim: int = 6, hidden=(32, 32),
                 activation: str = "relu", seed: int = 0, cosine_included: bool = True, name: str = "test asset",
                 uniform: bool = False, texel_size_mm: float | None = None, weight_scale: float = 1.0):
    """A neural ``Asset`` with random decoder, latents and whitening (uniform: the same for every texel)."""
    width = width or height
    asset_mod = load("trainer.core.asset")
    Whitening = load("trainer.core.preprocess").Whitening
    AngularSampling = load("trainer.core.sampling").AngularSampling
    rng = np.random.default_rng(seed + 1000)
    shape = (1, 1) if uniform else (height, width)
    lat = rng.normal(0.0, 1.0, shape + (latent_dim,)).astype(np.float32)
    mean = rng.normal(-1.5, 0.5, shape + (3,)).astype(np.float32)
    std = rng.uniform(0.2, 1.0, shape + (3,)).astype(np.float32)
    if uniform:
        lat = np.broadcast_to(lat, (height, width, latent_dim)).copy()
        mean = np.broadcast_to(mean, (height, width, 3)).copy()
        std = np.broadcast_to(std, (height, width, 3)).copy()
    # the normal and a light and view at 89 degrees: the decoder stands for a capture of the whole hemisphere
    # (the key-light modes fade beyond the most grazing sampled direction: trainer.core.decoder.horizon_fade)
    sampling = AngularSampling.explicit_degrees([(0.0, 0.0, 0.0, 0.0), (89.0, 0.0, 89.0, 0.0)])
    dec = random_decoder(latent_dim, list(hidden), activation, seed, weight_scale)
    return asset_mod.Asset(name, "neural", height, width, sampling, cosine_included, texel_size_mm,
                           Whitening(mean, std), latents=lat, decoder=dec)


def reference(asset, wi, wo, irradiance) -> np.ndarray:
    """numpy f_cos * E per texel: (H, W, 3). ``wi``/``wo``: (3,) or (H, W, 3) tangent-space; E scalar or (H, W[, 3])."""
    dec_mod = load("trainer.core.decoder")
    pre = load("trainer.core.preprocess")
    H, W, k = asset.latents.shape
    wi = np.broadcast_to(np.asarray(wi, dtype=np.float64), (H, W, 3)).reshape(-1, 3)
    wo = np.broadcast_to(np.asarray(wo, dtype=np.float64), (H, W, 3)).reshape(-1, 3)
    wi = dec_mod.normalize(wi)
    wo = dec_mod.normalize(wo)
    y = dec_mod.evaluate(asset.decoder, asset.latents.reshape(-1, k), wi, wo)
    value = pre.inverse_log(y * asset.whitening.std.reshape(-1, 3) + asset.whitening.mean.reshape(-1, 3))
    value = value * dec_mod.horizon_mask(wi, wo)[:, None]
    if not asset.cosine_included:
        value = value * np.maximum(wi[:, 2:3], 0.0)
    value = value * dec_mod.horizon_fade(wi, wo, dec_mod.fade_limits(asset.sampling))[:, None]
    e = np.asarray(irradiance, dtype=np.float64)
    if e.ndim >= 2:
        e = e.reshape(H * W, -1)
    return (value * e).reshape(H, W, 3)


def texel_centres(height: int, width: int, plane_size: float = 2.0) -> np.ndarray:
    """World positions (H, W, 3) of the texel centres on the plane, row 0 = top (+y)."""
    xs = -plane_size / 2 + (np.arange(width) + 0.5) * plane_size / width
    ys = plane_size / 2 - (np.arange(height) + 0.5) * plane_size / height
    X, Y = np.meshgrid(xs, ys)
    return np.stack([X, Y, np.zeros_like(X)], axis=-1)


def direction(theta_deg: float, phi_deg: float) -> np.ndarray:
    th, ph = math.radians(theta_deg), math.radians(phi_deg)
    return np.array([math.sin(th) * math.cos(ph), math.sin(th) * math.sin(ph), math.cos(th)])


def random_pca_asset(height: int = 8, k: int = 8, seed: int = 0, cosine_included: bool = True,
                     name: str = "pca asset"):
    """A PCA ``Asset`` on a small product sampling with random basis, mean, coefficients and whitening."""
    asset_mod = load("trainer.core.asset")
    Whitening = load("trainer.core.preprocess").Whitening
    AngularSampling = load("trainer.core.sampling").AngularSampling
    rng = np.random.default_rng(seed + 2000)
    lt = np.radians([0.0, 30.0, 30.0, 30.0, 60.0, 60.0, 60.0, 60.0, 80.0, 80.0, 80.0])
    lp = np.radians([0.0, 0.0, 120.0, 240.0, 45.0, 135.0, 225.0, 315.0, 0.0, 120.0, 240.0])
    sampling = AngularSampling.product(lt, lp, lt[:8], lp[:8])
    c = sampling.n_configs
    basis = (rng.normal(0.0, 1.0, (k, c, 3)) / np.sqrt(c)).astype(np.float32)
    mean_cfg = rng.normal(0.0, 0.3, (c, 3)).astype(np.float32)
    coeffs = rng.normal(0.0, 2.0, (height, height, k)).astype(np.float32)
    mean = rng.normal(-1.5, 0.5, (height, height, 3)).astype(np.float32)
    std = rng.uniform(0.2, 1.0, (height, height, 3)).astype(np.float32)
    return asset_mod.Asset(name, "pca", height, height, sampling, cosine_included, None, Whitening(mean, std),
                           pca_coeffs=coeffs, pca_basis=basis, pca_mean=mean_cfg)


def inverse_stereographic(sx: float, sy: float) -> np.ndarray:
    r2 = sx * sx + sy * sy
    return np.array([2 * sx, 2 * sy, 1.0 - r2]) / (1.0 + r2)
