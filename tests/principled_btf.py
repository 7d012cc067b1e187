"""A BTF captured from a Cycles Principled BSDF, and the matching reference materials (bpy module).

Capture (``capture_principled``, ``capture_values``, ``principled_values``)
---------------------------------------------------------------------------
A dielectric Principled BSDF (metallic, transmission and subsurface 0) is
linear in its base colour: the diffuse lobe is ``base_color`` times factors
that do not depend on it (the specular, coat and sheen layers' albedo), the
other lobes do not see it. So only two uniform materials are rendered per
(wi, wo) configuration, base colour white and black, and

    BTF(texel x, configuration c) = black(c) + albedo(x) * (white(c) - black(c))

per RGB channel (``albedo`` linear, in [0, 1]).

Values are cosine-included reflectance ``f * cos(theta_l)`` (``cosine_included
= True``): the radiance Cycles renders towards ``wo`` under a sun from ``wi``,
divided by the sun's irradiance normal to the sun. A Cycles sun of strength S
gives irradiance S W/m^2 (measured: a white Diffuse BSDF under a strength-1
sun at normal incidence renders 1/pi), and the capture uses S = 1, so a value
is the pixel value itself.

How it renders: one render holds up to 63 configurations (Cycles allows 63
light-linking receiver sets besides the default one). Each configuration gets
a small quad per base colour and its own sun, light-linked to that
configuration's quads only. An orthographic camera looks straight down
(world wo = +Z), one pixel per quad; each quad is rotated by R with
``R @ wo = +Z`` and its sun points along ``R @ wi``, so the quad sees the
configuration's local (wi, wo). A quad is stretched along its tilt direction
(length 0.9 px / cos(theta_v), at most 60 px) so that it covers its pixel centre even
at grazing views, and casts no shadows (``visible_shadow = False``). Direct
light only (``max_bounces = 0``), black world, sun angle 0, a 0.01 px pixel
filter. The render is then deterministic: 1 sample gives the same value for
every seed (checked over 40 seeds); 16 or 256 samples give the same value
except that Cycles drops one sample of N at a few pixels (the mean is then
low by exactly 1/N), so ``samples=1`` is both the fastest and the exact
setting. Configurations whose light or view is at or below the horizon are
0 and not rendered.

Speed (2 cores, SVM): ~1,200-1,500 configurations/s rendered (UBO2014
every=4, 1,444 configurations: 1.0-1.2 s); ~1,000/s with a 16 x 16 texel EXR folder written (1.4 s).
``python tests/principled_btf.py [SPEC]`` prints the rate. SVM by default:
OSL gives the same values (2e-7 relative) ~6x slower.

``capture_principled`` resets the bpy scene (``read_factory_settings``):
capture first, build scenes afterwards.

Reference materials (``principled_material``, ``diffuse_material``)
-------------------------------------------------------------------
Both map the albedo through the same chain as the add-on's BTF material
(``blender_addon/material.py``): UV Map -> Mapping (POINT, Scale
``(sx, sy, 1)``) -> Image Texture (Closest, REPEAT). Pass the same
``uv_scale`` to ``build_material(..., uv_scale=...)`` and to these.
Texel orientation, as ``material.ensure_image`` writes the latent maps: the
albedo array's row 0 is the top of the texture (high v), so it is flipped
into the Blender image (whose row 0 is the bottom); texel (row r, column c)
of an H x W albedo covers u in [c/W, (c+1)/W], v in [1 - (r+1)/H, 1 - r/H]
of one texture repeat, the same texel (r, c) as the captured dataset's (its
row 0 is the top texel). Checked by a render in
tests/blender/test_principled_capture.py (top view of the bpy_scene plane: pixel
(r, c) shows texel (r, c)).
"""

from __future__ import annotations

import math
import os
import pathlib
import sys
import tempfile
import time

import numpy as np

_HERE = os.path.dirname(os.path.abspath(__file__))
_ROOT = os.path.dirname(_HERE)
for _p in (_HERE, _ROOT):
    if _p not in sys.path:
        sys.path.insert(0, _p)

import bpy_scene as bs  # noqa: E402

# Keyword -> Principled BSDF input. Every one keeps the BSDF linear in its base colour.
PRINCIPLED_INPUTS = {
    "roughness": "Roughness",
    "ior": "IOR",
    "specular_ior_level": "Specular IOR Level",
    "specular_tint": "Specular Tint",
    "sheen_weight": "Sheen Weight",
    "sheen_roughness": "Sheen Roughness",
    "sheen_tint": "Sheen Tint",
    "coat_weight": "Coat Weight",
    "coat_roughness": "Coat Roughness",
    "coat_ior": "Coat IOR",
    "coat_tint": "Coat Tint",
    "diffuse_roughness": "Diffuse Roughness",
}
# The defaults of Blender 5.0's Principled BSDF for those inputs (what an omitted keyword means).
PRINCIPLED_DEFAULTS = {"roughness": 0.5, "ior": 1.5, "specular_ior_level": 0.5, "sheen_weight": 0.0,
                       "sheen_roughness": 0.5}
SLOTS = 63          # configurations per render: Cycles' light-linking receiver sets besides the default
GRID = 8            # slots per row of the capture image
SUN_STRENGTH = 1.0  # W/m^2 normal to the sun: value = pixel / SUN_STRENGTH
QUAD = 0.5          # quad side in pixels (a rotated quad stays inside its pixel)
MAX_STRETCH = 60.0  # quad length cap along the tilt direction, in pixels


# -- Principled BSDF -------------------------------------------------------------------------------

def _check_params(params: dict) -> dict:
    unknown = sorted(set(params) - set(PRINCIPLED_INPUTS))
    if unknown:
        raise TypeError(f"unknown Principled parameter(s) {unknown}; known: {sorted(PRINCIPLED_INPUTS)}")
    return {**PRINCIPLED_DEFAULTS, **params}


def _set_principled(node, params: dict) -> None:
    for key, value in _check_params(params).items():
        sock = node.inputs[PRINCIPLED_INPUTS[key]]
        if np.ndim(value) == 0:
            if sock.type == "RGBA":
                sock.default_value = (float(value),) * 3 + (1.0,)
            else:
                sock.default_value = float(value)
        else:
            v = [float(x) for x in value]
            sock.default_value = (v + [1.0])[:4] if sock.type == "RGBA" else v


def _fresh_tree(name: str):
    import bpy  # noqa: PLC0415

    mat = bpy.data.materials.get(name) or bpy.data.materials.new(name)
    nt = mat.node_tree
    for node in list(nt.nodes):
        nt.nodes.remove(node)
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    out.target = "ALL"
    return mat, nt, out


def _uniform_principled(name: str, base_color, params: dict):
    mat, nt, out = _fresh_tree(name)
    node = nt.nodes.new("ShaderNodeBsdfPrincipled")
    node.inputs["Base Color"].default_value = tuple(float(c) for c in base_color) + (1.0,)
    _set_principled(node, params)
    nt.links.new(node.outputs["BSDF"], out.inputs["Surface"])
    return mat


# -- capture -----------------------------------------------------------------------------------------

def _rotation_to_z(wo: np.ndarray) -> np.ndarray:
    """The proper rotation R (3 x 3) with R @ wo = +Z that turns about the axis wo x Z."""
    z = np.array([0.0, 0.0, 1.0])
    axis = np.cross(wo, z)
    s, c = float(np.linalg.norm(axis)), float(wo @ z)
    if s < 1e-12:
        return np.eye(3)
    k = axis / s
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + s * K + (1.0 - c) * (K @ K)


def _quad_matrix(wo: np.ndarray, centre_xy) -> np.ndarray:
    """Object matrix (4 x 4) of a unit quad: stretched along wo's azimuth, tilted so that wo -> +Z, at centre.

    Rotation @ axis-aligned scale (Blender stores an object matrix as location, rotation and
    scale: a sheared matrix would not survive ``matrix_world = ...``). The in-plane turn by
    phi_v does not matter to an isotropic BSDF.
    """
    cos_v = max(float(wo[2]), 1e-6)
    length = min(max(0.9 / cos_v, QUAD), MAX_STRETCH)
    phi = math.atan2(float(wo[1]), float(wo[0]))
    turn = np.array([[math.cos(phi), -math.sin(phi), 0.0], [math.sin(phi), math.cos(phi), 0.0], [0.0, 0.0, 1.0]])
    M = np.eye(4)
    M[:3, :3] = _rotation_to_z(wo) @ turn @ np.diag([length, QUAD, 1.0])
    M[0, 3], M[1, 3] = centre_xy
    return M


def principled_values(sampling, base_colors=((1.0, 1.0, 1.0), (0.0, 0.0, 0.0)), *, samples: int = 1,
                      seed: int = 0, osl: bool = False, workdir=None, **params) -> np.ndarray:
    """f_cos of uniform Principled materials at every configuration: float64 (n_configs, n_colors, 3).

    ``sampling``: a ``trainer.core.sampling.AngularSampling`` (tangent-space directions);
    ``base_colors``: linear RGB triples (or greys); ``params``: ``PRINCIPLED_INPUTS`` keywords.
    Light or view at or below the horizon: 0. Resets the bpy scene. ``osl``: render with OSL
    instead of SVM (the same values to 2e-7 relative, measured; SVM is ~6x faster here).
    """
    import bpy  # noqa: PLC0415
    from mathutils import Matrix  # noqa: PLC0415

    colors = [(float(c),) * 3 if np.ndim(c) == 0 else tuple(float(x) for x in c) for c in base_colors]
    _check_params(params)
    wi_all = np.asarray(sampling.light_dirs, dtype=np.float64).reshape(-1, 3)
    wo_all = np.asarray(sampling.view_dirs, dtype=np.float64).reshape(-1, 3)
    n_cfg = wi_all.shape[0]
    out = np.zeros((n_cfg, len(colors), 3))
    todo = np.nonzero((wi_all[:, 2] > 0.0) & (wo_all[:, 2] > 0.0))[0]
    if todo.size == 0:
        return out

    ncol = len(colors)
    width, height = GRID * ncol, int(math.ceil(SLOTS / GRID))
    scene, plane, cam = bs.reset_scene(GRID)
    bpy.data.objects.remove(plane)
    scene.render.resolution_x, scene.render.resolution_y = width, height
    scene.cycles.samples = int(samples)
    scene.cycles.seed = int(seed)
    scene.cycles.shading_system = bool(osl)
    cam.data.ortho_scale = float(max(width, height))
    cam.data.clip_start = 1.0
    cam.data.clip_end = 4.0 * MAX_STRETCH + 100.0
    cam.location = (0.0, 0.0, 2.0 * MAX_STRETCH + 10.0)

    meshes = []
    for k, color in enumerate(colors):
        mesh = bpy.data.meshes.new(f"CaptureQuad{k}")
        h = 0.5
        mesh.from_pydata([(-h, -h, 0.0), (h, -h, 0.0), (h, h, 0.0), (-h, h, 0.0)], [], [(0, 1, 2, 3)])
        mesh.materials.append(_uniform_principled(f"CapturePrincipled{k}", color, params))
        meshes.append(mesh)
    slots = []
    for s in range(SLOTS):
        coll = bpy.data.collections.new(f"CaptureReceivers{s}")
        quads = []
        for k in range(ncol):
            obj = bpy.data.objects.new(f"CaptureQuad{s}_{k}", meshes[k])
            scene.collection.objects.link(obj)
            coll.objects.link(obj)
            obj.visible_shadow = False
            quads.append(obj)
        sun = bs.add_sun(scene, (0.0, 0.0, -1.0), strength=SUN_STRENGTH, name=f"CaptureSun{s}")
        sun.light_linking.receiver_collection = coll
        slots.append((sun, quads))

    tmp = tempfile.TemporaryDirectory(prefix="nbtf_capture_") if workdir is None else None
    folder = tmp.name if tmp is not None else os.fspath(workdir)
    try:
        for start in range(0, todo.size, SLOTS):
            batch = todo[start:start + SLOTS]
            for s, (sun, quads) in enumerate(slots):
                r, c = divmod(s, GRID)
                if s < batch.size:
                    wi, wo = wi_all[batch[s]], wo_all[batch[s]]
                else:  # idle slot: flat quad, sun from below (renders 0, ignored)
                    wi, wo = np.array([0.0, 0.0, -1.0]), np.array([0.0, 0.0, 1.0])
                R = _rotation_to_z(wo)
                bs.point_sun(sun, R @ wi)
                for k, obj in enumerate(quads):
                    x = c + GRID * k + 0.5 - width / 2.0
                    y = height / 2.0 - r - 0.5
                    obj.matrix_world = Matrix(_quad_matrix(wo, (x, y)).tolist())
            img = bs.render_rgb(scene, folder, "capture")
            for s in range(batch.size):
                r, c = divmod(s, GRID)
                for k in range(ncol):
                    out[batch[s], k] = img[r, c + GRID * k] / SUN_STRENGTH
    finally:
        if tmp is not None:
            tmp.cleanup()
    return out


def combine(albedo: np.ndarray, white: np.ndarray, black: np.ndarray) -> np.ndarray:
    """BTF values (H, W, n_configs, 3) = black + albedo * (white - black); white/black (n_configs, 3)."""
    a = np.asarray(albedo, dtype=np.float64)[:, :, None, :]
    return black[None, None] + a * (white - black)[None, None]


def capture_values(albedo: np.ndarray, sampling, *, samples: int = 1, **params) -> np.ndarray:
    """The captured BTF as an array: float32 (H, W, n_configs, 3), f_cos. Resets the bpy scene."""
    albedo = _check_albedo(albedo)
    v = principled_values(sampling, ((1.0, 1.0, 1.0), (0.0, 0.0, 0.0)), samples=samples, **params)
    return combine(albedo, v[:, 0], v[:, 1]).astype(np.float32)


def _check_albedo(albedo) -> np.ndarray:
    a = np.asarray(albedo, dtype=np.float64)
    if a.ndim != 3 or a.shape[2] != 3:
        raise ValueError(f"albedo must be (H, W, 3) linear RGB, got shape {a.shape}")
    if not np.all(np.isfinite(a)) or a.min() < 0.0 or a.max() > 1.0:
        raise ValueError("albedo must be finite and within [0, 1] (Cycles clamps a base colour there)")
    return a


def capture_principled(out_dir, albedo: np.ndarray, sampling, *, roughness: float = 0.5,
                       sheen_weight: float = 0.0, sheen_roughness: float = 0.5, specular_ior_level: float = 0.5,
                       ior: float = 1.5, texel_size_mm: float | None = None, samples: int = 1,
                       overwrite: bool = False, **params) -> pathlib.Path:
    """Capture a Principled BSDF with the base-colour texture ``albedo`` as an image-folder BTF.

    ``albedo``: (H, W, 3) linear in [0, 1], row 0 = top texel; ``sampling``: an
    ``AngularSampling`` with every theta below 90 degrees (what the image folder stores);
    extra ``params``: other ``PRINCIPLED_INPUTS`` keywords. Writes ``out_dir`` (btf.json + one
    float EXR per configuration, ``cosine_included = True``) and returns its path; read it
    with ``trainer.formats.open_btf(out_dir)``. Resets the bpy scene.
    """
    from trainer.core.dataset import DatasetInfo, DenseDataset  # noqa: PLC0415
    from trainer.formats.images import write_image_folder  # noqa: PLC0415

    params = {"roughness": roughness, "sheen_weight": sheen_weight, "sheen_roughness": sheen_roughness,
              "specular_ior_level": specular_ior_level, "ior": ior, **params}
    values = capture_values(albedo, sampling, samples=samples, **params)
    desc = ", ".join(f"{k}={v}" for k, v in sorted(params.items()))
    info = DatasetInfo(cosine_included=True, texel_size_mm=texel_size_mm,
                       source=f"Cycles Principled BSDF capture ({desc})",
                       extra={"principled": {k: (v if np.ndim(v) == 0 else list(v)) for k, v in params.items()}})
    return write_image_folder(DenseDataset(values, sampling, info), out_dir, fmt="exr", overwrite=overwrite)


# -- reference materials -------------------------------------------------------------------------------

def albedo_image(albedo: np.ndarray, name: str = "NBTF albedo"):
    """A float, Non-Color, packed Blender image holding ``albedo`` (H, W, 3), row 0 = top: written by the
    add-on's own image writer (``material.ensure_image``), so texels land where the BTF material's do."""
    a = _check_albedo(albedo).astype(np.float32)
    rgba = np.ones(a.shape[:2] + (4,), np.float32)
    rgba[..., :3] = a
    return bs.load("blender_addon.material").ensure_image(name, rgba, [])


def _albedo_chain(nt, image, uv_scale, uv_map: str = ""):
    """UV Map -> Mapping (POINT, Scale) -> Image Texture (Closest, REPEAT); returns the texture node."""
    sx, sy = (float(uv_scale),) * 2 if np.ndim(uv_scale) == 0 else (float(v) for v in uv_scale)
    if isinstance(image, np.ndarray):
        image = albedo_image(image)
    uv = nt.nodes.new("ShaderNodeUVMap")
    uv.uv_map = uv_map
    mapping = nt.nodes.new("ShaderNodeMapping")
    mapping.vector_type = "POINT"
    mapping.inputs["Scale"].default_value = (sx, sy, 1.0)
    tex = nt.nodes.new("ShaderNodeTexImage")
    tex.image = image
    tex.interpolation = "Closest"
    tex.extension = "REPEAT"
    nt.links.new(uv.outputs["UV"], mapping.inputs["Vector"])
    nt.links.new(mapping.outputs["Vector"], tex.inputs["Vector"])
    return tex


def principled_material(albedo_image, *, uv_scale=(1.0, 1.0), uv_map: str = "", name: str = "Reference Principled",
                        **params):
    """Principled BSDF with base colour = the albedo texture (bpy Image or (H, W, 3) array), ``params`` as
    in ``capture_principled`` (defaults: ``PRINCIPLED_DEFAULTS``). Returns the material (not assigned)."""
    mat, nt, out = _fresh_tree(name)
    tex = _albedo_chain(nt, albedo_image, uv_scale, uv_map)
    node = nt.nodes.new("ShaderNodeBsdfPrincipled")
    _set_principled(node, params)
    nt.links.new(tex.outputs["Color"], node.inputs["Base Color"])
    nt.links.new(node.outputs["BSDF"], out.inputs["Surface"])
    return mat


def diffuse_material(albedo_image, *, uv_scale=(1.0, 1.0), uv_map: str = "", name: str = "Reference Diffuse"):
    """Diffuse BSDF (Lambert) with colour = the albedo texture: the baseline. Returns the material."""
    mat, nt, out = _fresh_tree(name)
    tex = _albedo_chain(nt, albedo_image, uv_scale, uv_map)
    node = nt.nodes.new("ShaderNodeBsdfDiffuse")
    node.inputs["Roughness"].default_value = 0.0
    nt.links.new(tex.outputs["Color"], node.inputs["Color"])
    nt.links.new(node.outputs["BSDF"], out.inputs["Surface"])
    return mat


def assign(obj, mat) -> None:
    """Make ``mat`` the object's only material."""
    obj.data.materials.clear()
    obj.data.materials.append(mat)


if __name__ == "__main__":  # capture speed: python tests/principled_btf.py [SPEC]
    from trainer.core.sampling import parse_spec  # noqa: PLC0415

    spec = sys.argv[1] if len(sys.argv) > 1 else "ubo2014:every=6"
    smp = parse_spec(spec)
    rng = np.random.default_rng(0)
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as d:
        capture_principled(os.path.join(d, "btf"), rng.uniform(0.05, 0.95, (16, 16, 3)), smp, roughness=0.4)
    dt = time.perf_counter() - t0
    print(f"{spec}: {smp.n_configs} configurations in {dt:.2f} s ({smp.n_configs / dt:.0f} configs/s, "
          "16 x 16 texels, EXR folder written)")
