"""Closure mode against the Principled BSDF it was captured from, in four Cycles scenes (bpy).

The closure-mode issue's scene test: a BTF captured from a Cycles Principled
BSDF (roughness 0.4, sheen 0.5, an 8 x 8 base-colour texture of distinct
colours; tests/principled_btf.py) is fitted by the trainer
(``trainer.commands.cli_fit.fit_asset``: the paper's decoder, then the lobe decoder on
its latents), written with ``write_asset``, loaded and built through the
add-on's operators (``nbtf.load_asset``, ``nbtf.build_material``, default
settings: closure mode) on the UV sphere of tests/scene_harness.py, and
rendered next to the Principled material itself and a Diffuse BSDF with the
same albedo texture in the scenes ``sun``, ``sun_sky``, ``hdr`` and ``bounce``.

Texel mapping: the capture records ``texel_size_mm`` and the add-on's default
mapping (``mapping_scale`` 1) derives the Mapping node's scale from it and the
sphere's world area per UV area (``tile_mapping.uv_scale_of``). The test reads that
scale back from the built material's Mapping node and gives the same
``uv_scale`` to the reference materials, whose chain (UV Map -> Mapping ->
Image Texture, Closest) is the add-on's, so texel (r, c) lands on the same
spot of the sphere in all three.

Acceptance (the issue): in each scene the relative RMSE over the sphere,
beyond render noise (``scene_harness.relative_rmse_beyond_noise``: two seeds
of the Principled reference), is at most 0.10, and at most half the Diffuse
baseline's. ``pytest -s`` prints the table; benchmarks/bench_scene_closure.py
runs the same at benchmark size.

Helpers here (``fit_principled_asset``, ``scene_errors``, ``format_table``) are
shared with the benchmark.
"""

from __future__ import annotations

import dataclasses
import math
import os
import sys
import time

import numpy as np
import pytest

_HERE = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))   # tests/: the helpers
_ROOT = os.path.dirname(_HERE)
for _p in (_HERE, _ROOT):
    if _p not in sys.path:
        sys.path.insert(0, _p)

import bpy_scene as bs  # noqa: E402

pytestmark = [pytest.mark.bpy, pytest.mark.skipif(not bs.have_bpy_osl(), reason="needs bpy with Cycles OSL")]

SCENE_NAMES = ("sun", "sun_sky", "hdr", "bounce")
MAX_RELATIVE = 0.10       # closure mode vs Principled, beyond noise, per scene
MAX_DIFFUSE_SHARE = 0.5   # ... and at most this share of the Diffuse baseline's error
# The closure node group (SVM), the GPU/EEVEE issue's targets: within 0.12 of Principled and 0.05 of the OSL
# closures in every scene (measured 2026-12-24 on two fits: 0.00-0.06 and 0.00-0.03, docs/rendering.md).
NODES_TARGET_PRINCIPLED = 0.12
NODES_TARGET_CLOSURE = 0.05
EEVEE_MAX_RELATIVE = 0.15   # the node group in EEVEE against EEVEE's Principled, sun scene (the issue's target)
PRINCIPLED = {"roughness": 0.4, "sheen_weight": 0.5, "sheen_roughness": 0.5}

# Test size: 8 x 8 texels, every 6th UBO2014 direction (676 configurations), a step budget.
TEST_SIZE = 8
TEST_SPEC = "ubo2014:every=6"
TEST_TEXEL_MM = 100.0     # 0.8 m per texture repeat: a texel spans ~2-3 pixels on the sphere
# Step budgets (deterministic; ~85 s on 2 quiet cores): the paper's decoder 3 x 64, 3000 steps of 8192
# samples, then the lobe decoder, 4000 steps of 512 views x 8 lights. max_minutes is only a safety cap.
TEST_FIT = {"latent": 8, "layers": 3, "width": 64, "holdout": 0.1, "max_minutes": 10.0, "seed": 0,
            "neural": {"max_steps": 3000, "batch_size": 8192, "progress": False},
            "lobe": {"max_steps": 4000, "batch_views": 512, "progress": False}}


# -- the asset ---------------------------------------------------------------------------------------
def distinct_albedo(size: int, seed: int = 0) -> np.ndarray:
    """(size, size, 3) linear RGB in [0.05, 0.9]: distinct hues and values, shuffled over the texels."""
    rng = np.random.default_rng(seed)
    n = size * size
    hue = (np.arange(n) + 0.5) / n
    value = 0.25 + 0.65 * rng.permutation(np.linspace(0.0, 1.0, n))
    sat = 0.35 + 0.55 * rng.uniform(size=n)
    k = (hue[:, None] * 6.0 + np.array([5.0, 3.0, 1.0])) % 6.0     # HSV -> RGB
    rgb = value[:, None] * (1.0 - sat[:, None] * np.clip(np.minimum(k, 4.0 - k), 0.0, 1.0))
    rgb = np.clip(rgb ** 2.2, 0.05, 0.9)                            # display-ish values -> linear
    return rgb[rng.permutation(n)].reshape(size, size, 3)


def fit_principled_asset(workdir, *, size: int, spec: str, texel_size_mm: float, fit: dict,
                         principled: dict | None = None, albedo_seed: int = 0) -> dict:
    """Capture, fit and write the asset; returns paths, the albedo, timings and held-out RMSEs.

    ``spec``: a ``parse_spec`` string or an ``AngularSampling``; ``fit``: ``FitOptions`` fields
    (``neural``/``lobe`` dicts included). Resets the bpy scene.
    """
    import principled_btf as pb  # noqa: PLC0415

    from trainer.commands.cli_fit import FitOptions, fit_asset  # noqa: PLC0415
    from trainer.core.asset import write_asset  # noqa: PLC0415
    from trainer.core.sampling import parse_spec  # noqa: PLC0415
    from trainer.formats import open_btf  # noqa: PLC0415

    principled = dict(PRINCIPLED if principled is None else principled)
    workdir = os.fspath(workdir)
    os.makedirs(workdir, exist_ok=True)
    albedo = distinct_albedo(size, albedo_seed)
    t0 = time.perf_counter()
    sampling = parse_spec(spec) if isinstance(spec, str) else spec
    src = pb.capture_principled(os.path.join(workdir, "principled_btf"), albedo, sampling,
                                texel_size_mm=texel_size_mm, overwrite=True, **principled)
    t_capture = time.perf_counter() - t0
    dataset = open_btf(src)
    options = FitOptions(name="principled", quiet=True, **{k: (dict(v) if isinstance(v, dict) else v)
                                                            for k, v in fit.items()})
    t0 = time.perf_counter()
    asset = fit_asset(dataset, "neural", options)
    t_fit = time.perf_counter() - t0
    path = write_asset(asset, os.path.join(workdir, "principled.nbtf"), overwrite=True)
    training = asset.manifest["training"]
    max_theta = float(np.degrees(np.arccos(np.clip(np.min(sampling.light_dirs[:, 2]), -1.0, 1.0))))
    return {"max_light_theta_deg": max_theta, "asset_path": str(path), "source": str(src), "albedo": albedo,
            "principled": principled,
            "n_configs": dataset.n_configs, "seconds_capture": t_capture, "seconds_fit": t_fit,
            "holdout": training.get("holdout"), "holdout_closure": training.get("holdout_closure"),
            "options": dataclasses.asdict(options)}


# -- renders -----------------------------------------------------------------------------------------
def _mapping_scale(mat) -> tuple[float, float]:
    nodes = [n for n in mat.node_tree.nodes if n.bl_idname == "ShaderNodeMapping"]
    assert len(nodes) == 1, [n.name for n in mat.node_tree.nodes]
    s = nodes[0].inputs["Scale"].default_value
    return float(s[0]), float(s[1])


def _closure_via_operators(asset_path: str, found: dict):
    """An ``assign_material`` for ``render_scene``: Load Asset + Build Material on the sphere, defaults."""
    import addon_env  # noqa: PLC0415
    import bpy  # noqa: PLC0415

    def assign(obj):
        addon_env.register()
        addon_env.enable_preferences()          # the scene reset dropped the add-on's preferences entry
        bpy.context.view_layer.objects.active = obj
        obj.select_set(True)
        assert bpy.ops.nbtf.load_asset(filepath=os.path.join(asset_path, "manifest.json")) == {"FINISHED"}
        mat = obj.active_material
        assert mat.nbtf.lighting_mode == "CLOSURE" and mat.nbtf.mapping_scale == 1.0   # the defaults
        assert bpy.ops.nbtf.build_material() == {"FINISHED"}
        mat = obj.active_material
        assert mat.get("nbtf_mode") == "closure", dict(mat)
        found["uv_scale"] = _mapping_scale(mat)
        found["material"] = mat.name
    return assign


def _reference(kind: str, albedo, uv_scale, principled: dict):
    import principled_btf as pb  # noqa: PLC0415

    def assign(obj):
        if kind == "principled":
            mat = pb.principled_material(albedo, uv_scale=uv_scale, **principled)
        else:
            mat = pb.diffuse_material(albedo, uv_scale=uv_scale)
        pb.assign(obj, mat)
    return assign


def sphere_cosines(name: str, resolution: int) -> tuple[np.ndarray, np.ndarray]:
    """Per pixel centre: (cos between the sphere's normal and scene ``name``'s first sun or NaN, cos to the view).

    The harness's geometry (unit sphere at the origin, its camera: 50 mm lens, 36 mm sensor, row 0 = top).
    """
    import scene_harness as sh  # noqa: PLC0415

    d = np.asarray(sh.CAMERA_DIRECTION, np.float64)
    d /= np.linalg.norm(d)
    cam = sh.CAMERA_DISTANCE * d
    fwd = -d
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    c = (np.arange(resolution) + 0.5) / resolution * 2.0 - 1.0
    x, y = np.meshgrid(c, -c)
    half = 18.0 / 50.0
    rays = fwd + (x[..., None] * right + y[..., None] * up) * half
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    b = rays @ cam
    t = -b - np.sqrt(np.maximum(b * b - (cam @ cam - 1.0), 0.0))
    normal = cam + t[..., None] * rays
    cos_v = -np.sum(rays * normal, axis=-1)
    suns = sh.SCENES[name]["suns"]
    if not suns:
        return np.full(cos_v.shape, np.nan), cos_v
    sun = np.asarray(suns[0][0], np.float64)
    return normal @ (sun / np.linalg.norm(sun)), cos_v


def grazing_share(name: str, btf, ref, ref2, mask, max_light_theta_deg: float) -> float:
    """Share of the excess squared error (beyond noise) on pixels lit by the sun beyond the sampled light thetas."""
    cos_i, _ = sphere_cosines(name, mask.shape[0])
    if np.all(np.isnan(cos_i)):
        return float("nan")
    excess = np.mean((np.asarray(btf, np.float64) - ref) ** 2 - (np.asarray(ref2, np.float64) - ref) ** 2, axis=-1)
    graze = mask & (cos_i < np.cos(np.radians(max_light_theta_deg)))
    total = float(excess[mask].sum())
    return float(excess[graze].sum()) / total if total > 0 else float("nan")


def _backend(assign, osl: bool):
    """``assign``, then the scene's shading system: the same material renders its OSL closures or its node group."""
    def wrapped(obj):
        assign(obj)
        obj.users_scene[0].cycles.shading_system = osl
    return wrapped


def scene_errors(name: str, fitted: dict, resolution: int | None = None, keep_images: bool = False,
                 nodes: bool = True) -> dict:
    """Render scene ``name`` with closure mode, Principled (seeds 0, 1) and Diffuse; the relative RMSEs.

    ``nodes``: also the same material under SVM (its closure node group) and closure mode at seed 1 (the noise
    of the node group's comparison with the OSL closures)."""
    import scene_harness as sh  # noqa: PLC0415

    res = {} if resolution is None else {"resolution": resolution}
    t0 = time.perf_counter()
    found: dict = {}
    btf, mask = sh.render_scene(name, _closure_via_operators(fitted["asset_path"], found), seed=0, **res)
    t_btf = time.perf_counter() - t0
    uv_scale = found["uv_scale"]
    ref = sh.render_scene(name, _reference("principled", fitted["albedo"], uv_scale, fitted["principled"]),
                          seed=0, **res)[0]
    ref2 = sh.render_scene(name, _reference("principled", fitted["albedo"], uv_scale, fitted["principled"]),
                           seed=1, **res)[0]
    diffuse = sh.render_scene(name, _reference("diffuse", fitted["albedo"], uv_scale, fitted["principled"]),
                              seed=0, **res)[0]
    out = {"scene": name, "btf": sh.relative_rmse_beyond_noise(btf, ref, ref2, mask),
           "diffuse": sh.relative_rmse_beyond_noise(diffuse, ref, ref2, mask),
           "noise": sh.relative_noise(ref, ref2, mask), "uv_scale": uv_scale, "pixels": int(mask.sum()),
           "mean_ratio_btf": float(np.mean(btf[mask]) / np.mean(ref[mask])),
           "grazing_share": grazing_share(name, btf, ref, ref2, mask, fitted["max_light_theta_deg"]),
           "seconds_btf": t_btf, "seconds": time.perf_counter() - t0}
    images = {"btf": btf, "principled": ref, "principled_seed1": ref2, "diffuse": diffuse, "mask": mask}
    if nodes:
        assign = _closure_via_operators(fitted["asset_path"], {})
        t1 = time.perf_counter()
        svm = sh.render_scene(name, _backend(assign, False), seed=0, **res)[0]
        out["seconds_nodes"] = time.perf_counter() - t1
        btf2 = sh.render_scene(name, _backend(assign, True), seed=1, **res)[0]
        out["nodes"] = sh.relative_rmse_beyond_noise(svm, ref, ref2, mask)
        out["nodes_vs_closure"] = sh.relative_rmse_beyond_noise(svm, btf, btf2, mask)
        out["mean_ratio_nodes"] = float(np.mean(svm[mask]) / np.mean(btf[mask]))
        images.update(nodes=svm, btf_seed1=btf2)
    if keep_images:
        out["images"] = images
    return out


def format_table(rows: list[dict]) -> str:
    lines = ["| scene | closure vs Principled | Diffuse vs Principled | closure / Diffuse | noise | "
             "mean closure / Principled | grazing share | pass |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        ratio = r["btf"] / r["diffuse"] if r["diffuse"] > 0 else math.inf
        lines.append(f"| {r['scene']} | {r['btf']:.4f} | {r['diffuse']:.4f} | {ratio:.2f} | {r['noise']:.4f} | "
                     f"{r['mean_ratio_btf']:.3f} | {_share(r.get('grazing_share'))} | "
                     f"{'yes' if accepted(r) else 'NO'} |")
    if all("nodes" in r for r in rows):
        lines += ["", "| scene | node group (SVM) vs Principled | node group vs closure mode (OSL) | "
                      "mean node group / closure | issue target (0.12, 0.05) |", "|---|---|---|---|---|"]
        for r in rows:
            met = r["nodes"] <= NODES_TARGET_PRINCIPLED and r["nodes_vs_closure"] <= NODES_TARGET_CLOSURE
            lines.append(f"| {r['scene']} | {r['nodes']:.4f} | {r['nodes_vs_closure']:.4f} | "
                         f"{r['mean_ratio_nodes']:.3f} | {'met' if met else 'not met'} |")
    return "\n".join(lines)


def _share(v) -> str:
    return "" if v is None or not math.isfinite(v) else f"{v:.2f}"


def accepted(row: dict) -> bool:
    return row["btf"] <= MAX_RELATIVE and row["btf"] <= MAX_DIFFUSE_SHARE * row["diffuse"]


# -- tests -------------------------------------------------------------------------------------------
_ROWS: dict = {}


@pytest.fixture(scope="module")
def fitted(tmp_path_factory):
    import bpy  # noqa: PLC0415

    device = bs.use_cycles_device(bpy.context.scene)   # before the fit: a GPU named but missing fails at once
    info = fit_principled_asset(tmp_path_factory.mktemp("scene_closure"), size=TEST_SIZE, spec=TEST_SPEC,
                                texel_size_mm=TEST_TEXEL_MM, fit=TEST_FIT)
    print(f"\ncapture {info['n_configs']} configurations: {info['seconds_capture']:.1f} s; "
          f"fit: {info['seconds_fit']:.1f} s; held-out rmse: paper decoder {info['holdout']['rmse']:.5g}, "
          f"closure mode {info['holdout_closure']['rmse']:.5g}")
    yield info
    if _ROWS:
        print(f"\nscenes rendered on {device} (${bs.DEVICE_ENV})\n"
              + format_table([_ROWS[n] for n in SCENE_NAMES if n in _ROWS]))


@pytest.mark.parametrize("name", SCENE_NAMES)
def test_closure_mode_matches_principled_in_scene(fitted, name):
    row = scene_errors(name, fitted)
    _ROWS[name] = row
    print(f"\n{name}: closure {row['btf']:.4f}, Diffuse {row['diffuse']:.4f}, noise {row['noise']:.4f}, "
          f"uv_scale {row['uv_scale'][0]:.3f} x {row['uv_scale'][1]:.3f}, {row['seconds']:.1f} s")
    assert row["diffuse"] > 0.02, "the Diffuse baseline does not differ: the comparison would be vacuous"
    assert row["btf"] <= MAX_RELATIVE, f"{name}: closure mode {row['btf']:.4f} > {MAX_RELATIVE}"
    assert row["btf"] <= MAX_DIFFUSE_SHARE * row["diffuse"], (
        f"{name}: closure mode {row['btf']:.4f} > {MAX_DIFFUSE_SHARE} x Diffuse {row['diffuse']:.4f}")


@pytest.mark.parametrize("name", SCENE_NAMES)
def test_closure_node_group_renders_the_scene_without_osl(fitted, name):
    row = _ROWS.get(name) or scene_errors(name, fitted)
    _ROWS[name] = row
    print(f"\n{name}: node group {row['nodes']:.4f} vs Principled, {row['nodes_vs_closure']:.4f} vs closure mode, "
          f"mean ratio {row['mean_ratio_nodes']:.3f}")
    assert 0.8 < row["mean_ratio_nodes"] < 1.2, "the node group is not the same material (black, or far off)"
    assert row["nodes"] <= NODES_TARGET_PRINCIPLED, (
        f"{name}: node group {row['nodes']:.4f} > {NODES_TARGET_PRINCIPLED} against Principled")
    assert row["nodes_vs_closure"] <= NODES_TARGET_CLOSURE, (
        f"{name}: node group {row['nodes_vs_closure']:.4f} > {NODES_TARGET_CLOSURE} against the OSL closures")


def test_closure_node_group_in_eevee_matches_eevees_principled(fitted):
    """EEVEE (software context here, in a subprocess): the script node drops out, the node group renders."""
    import subprocess  # noqa: PLC0415

    r = subprocess.run([sys.executable, os.path.join(_ROOT, "benchmarks", "check_eevee_closure.py"),
                        fitted["asset_path"], "--albedo-size", str(TEST_SIZE), "--tolerance", str(EEVEE_MAX_RELATIVE)],
                       cwd=_ROOT, capture_output=True, text=True, timeout=600)
    print(r.stdout[-600:])
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    assert "EEVEE finite: True" in r.stdout
