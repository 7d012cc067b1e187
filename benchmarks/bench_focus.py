# SPDX-License-Identifier: GPL-3.0-or-later
"""``fit --focus`` against uniform training, at the same step budget, on two BTFs and one shot (issue 13).

    python benchmarks/bench_focus.py [--sources fabric principled] [--size 64] [--sampling ubo2014:every=3]
        [--steps 400] [--lobe-steps 1000] [--floors 0.3 0.1] [--markdown OUT.md] [--json OUT.json]

The shot: a Cycles scene analysed by the add-on's own scene analysis (``blender_addon.scene_analysis``,
what Analyze Scene runs): a 2 x 2 m plane whose Mapping scale 0.5 stretches one tile of the sample over 4 m
(so the plane shows a quarter of the sample), a perspective camera at 55 degrees from the normal looking at
one corner of the plane, a sun 40 degrees from the normal and a small render (``--resolution``, default 24
pixels), so the shot sees part of the sample, from views of about 45-65 degrees, at about 2 texels per pixel
(level 1). The sources, ``--size`` x ``--size`` texels over ``--sampling``:

* ``fabric``: the synthetic fabric (``trainer.synth``, the panel's embedded default material);
* ``principled``: a BTF captured from a Cycles Principled BSDF (roughness 0.4, sheen 0.5, a base-colour
  texture of smooth colour noise; tests/principled_btf.py).

Fits (``trainer.commands.cli_fit.fit_asset``, ``fit``'s defaults: the paper's decoder 4 x 106, k = 8, closure
mode's lobe decoder 2 x 32, 5 % held out), each with step budgets so that the figures do not depend on the
machine's speed or load: uniform (``--steps`` + ``--lobe-steps``), focused (the same budget, each
``--floors`` value), focused with half the budget; PCA (k = 8) uniform and focused.

Errors (``trainer.fitting.focus_fit.shot_metrics``), relative RMSE in linear RGB against the source block-averaged to
the shot's level (the honest filtered appearance at the shot's pixel size), texels weighted by the shot's
screen share, a uniform fit's texels averaged over the same blocks:

* ``shot``: the configurations weighted by the shot's (wi, wo) pairs (each to its nearest configuration);
* ``random``: 512 uniformly random configurations (fixed seed), equal weights, on the same texels.

Acceptance (issue 13), per source, for the paper's decoder and for closure mode, at the first floor:
shot(focus) <= 0.7 x shot(uniform); random(focus) <= 1.5 x random(uniform); shot(focus, half budget) <=
shot(uniform), i.e. a focused fit reaches the uniform fit's final shot error within half the budget; PCA:
random(focus) <= 1.5 x random(uniform). Exit status 0 when all pass.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
for _p in (ROOT, os.path.join(ROOT, "tests"), os.path.join(ROOT, "benchmarks")):
    if _p not in sys.path:
        sys.path.insert(0, _p)

import bench_output  # noqa: E402


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sources", nargs="+", default=["fabric", "principled"], choices=["fabric", "principled"])
    p.add_argument("--size", type=int, default=64, help="texels per side of the sample")
    p.add_argument("--sampling", default="ubo2014:every=3")
    p.add_argument("--steps", type=int, default=400, help="the paper decoder's step budget (uniform and focus)")
    p.add_argument("--lobe-steps", type=int, default=1000, help="closure mode's lobe decoder step budget")
    p.add_argument("--floors", type=float, nargs="+", default=[0.3, 0.1],
                   help="focus weight floors to measure; the first (default: fit's default 0.3) is the one judged")
    p.add_argument("--resolution", type=int, default=16, help="the shot's render width and height (pixels)")
    p.add_argument("--rays", type=int, default=48, help="scene-analysis rays per side")
    p.add_argument("--workdir", default=None)
    p.add_argument("--markdown", default=None)
    p.add_argument("--json", default=None)
    return p


# -- the shot ---------------------------------------------------------------------------------------
DISTANCE = 4.5     # metres from the aimed point: about 2 texels per pixel at 16 pixels


def make_shot(path: str, height: int, width: int, n_configs: int, resolution: int, rays: int):
    """The shot's requirements file, written by the add-on's scene analysis of a Cycles scene."""
    import bpy  # noqa: PLC0415
    import bpy_scene as bs  # noqa: PLC0415
    from mathutils import Vector  # noqa: PLC0415

    sa = bs.load("blender_addon.scene_analysis")
    focus = bs.load("trainer.core.focus")
    scene, plane, _ortho = bs.reset_scene(resolution)
    mat = bs.mapped_material(plane, (0.5, 0.5), name="NBTF focus shot")
    cam_data = bpy.data.cameras.new("ShotCam")
    cam_data.lens = 50.0
    cam = bpy.data.objects.new("ShotCam", cam_data)
    scene.collection.objects.link(cam)
    target = np.array([0.45, 0.45, 0.0])
    wo = bs.direction(55.0, 200.0)
    cam.location = Vector(tuple(target + DISTANCE * wo))
    cam.rotation_euler = Vector(tuple(-wo)).to_track_quat("-Z", "Y").to_euler()
    scene.camera = cam
    sun = bs.add_sun(scene, bs.direction(40.0, 120.0))
    req = sa.analyze_scene(scene, mat, grid=(height, width), rays=rays, lights=[sun],
                           asset_info={"name": None, "source_shape": [height, width, n_configs, 3]})
    focus.write_requirements(req, path)
    from trainer.core.focus import read_requirements  # noqa: PLC0415  (the trainer's own Requirements class)
    return read_requirements(path)


# -- the sources -------------------------------------------------------------------------------------
def make_source(kind: str, size: int, spec: str):
    """The source as a Dataset in memory (no files)."""
    from trainer.core.sampling import parse_spec  # noqa: PLC0415

    if kind == "fabric":
        from trainer.core.dataset import DenseDataset  # noqa: PLC0415
        from trainer.synth import make_synthetic  # noqa: PLC0415
        syn = make_synthetic("fabric", size, parse_spec(spec), seed=0)
        return DenseDataset(syn.to_array(), syn.sampling, syn.info)    # evaluated once, not at every read
    import principled_btf as pb  # noqa: PLC0415

    from trainer.core.dataset import DatasetInfo, DenseDataset  # noqa: PLC0415
    rng = np.random.default_rng(3)
    albedo = 0.1 + 0.8 * np.kron(rng.random((size // 8, size // 8, 3)), np.ones((8, 8, 1)))  # 8 x 8 patches
    sampling = parse_spec(spec)
    values = pb.capture_values(albedo, sampling, roughness=0.4, sheen_weight=0.5)
    return DenseDataset(values, sampling, DatasetInfo(cosine_included=True, source="Principled capture"))


# -- the fits ----------------------------------------------------------------------------------------
def fit(dataset, method: str, steps: int, lobe_steps: int, focus_file: str | None = None, floor: float | None = None):
    from trainer.commands.cli_fit import FitOptions, fit_asset  # noqa: PLC0415

    opts = FitOptions(max_minutes=600.0, max_steps=steps, lobe_steps=lobe_steps, focus=focus_file, focus_floor=floor,
                      neural={"progress": False, "early_stopping_patience": None}, lobe={"progress": False},
                      quiet=True, name="bench")
    t0 = time.perf_counter()
    asset = fit_asset(dataset, method, opts)
    return asset, time.perf_counter() - t0


def measure(asset, dataset, plan, closure=False) -> dict:
    from trainer.fitting.focus_fit import shot_metrics  # noqa: PLC0415
    return shot_metrics(asset, dataset, plan, closure=closure)


def run(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from trainer.fitting.focus_fit import plan_focus  # noqa: PLC0415
    from trainer.training.threads import configure_torch_threads  # noqa: PLC0415

    configure_torch_threads(None)
    tmp = tempfile.TemporaryDirectory(prefix="nbtf_bench_focus_") if args.workdir is None else None
    workdir = tmp.name if tmp is not None else args.workdir
    os.makedirs(workdir, exist_ok=True)
    t_all = time.perf_counter()
    results, lines, ok = [], [], True
    try:
        for kind in args.sources:
            ds = make_source(kind, args.size, args.sampling)
            shot_path = os.path.join(workdir, f"{kind}_shot.focus.json")
            req = make_shot(shot_path, ds.height, ds.width, ds.n_configs, args.resolution, args.rays)
            print(f"{kind}: source ready in {time.perf_counter() - t_all:.0f} s", flush=True)
            plan = plan_focus(req, ds)
            print(f"{kind}: {ds.width} x {ds.height} texels, {ds.n_configs} configurations; shot: {req.summary()}; "
                  f"crop {plan.crop}, level {plan.level}", flush=True)
            runs = [("uniform", "neural", args.steps, args.lobe_steps, None, None)]
            runs += [(f"focus floor {f:g}", "neural", args.steps, args.lobe_steps, shot_path, f) for f in args.floors]
            runs += [("focus, half budget", "neural", args.steps // 2, args.lobe_steps // 2, shot_path, args.floors[0]),
                     ("PCA uniform", "pca", 1, 1, None, None), ("PCA focus", "pca", 1, 1, shot_path, args.floors[0])]
            rows = {}
            for label, method, steps, lsteps, ff, floor in runs:
                asset, seconds = fit(ds, method, steps, lsteps, ff, floor)
                row = {"source": kind, "run": label, "method": method, "steps": steps, "lobe_steps": lsteps,
                       "seconds": round(seconds, 1), **{f"{k}": v for k, v in measure(asset, ds, plan).items()}}
                if asset.lobe_decoder is not None:
                    c = measure(asset, ds, plan, closure=True)
                    row["closure_shot"], row["closure_uniform_configs"] = c["shot"], c["uniform_configs"]
                rows[label] = row
                print(f"  {label:20s} {seconds:7.1f} s  shot {row['shot']:.4f}  random {row['uniform_configs']:.4f}"
                      + (f"  closure shot {row['closure_shot']:.4f} random {row['closure_uniform_configs']:.4f}"
                         if "closure_shot" in row else ""), flush=True)
            u, f0, half = rows["uniform"], rows[f"focus floor {args.floors[0]:g}"], rows["focus, half budget"]
            acc = {"shot_ratio": f0["shot"] / u["shot"], "random_ratio": f0["uniform_configs"] / u["uniform_configs"],
                   "half_budget_ratio": half["shot"] / u["shot"],
                   "closure_shot_ratio": f0["closure_shot"] / u["closure_shot"],
                   "closure_random_ratio": f0["closure_uniform_configs"] / u["closure_uniform_configs"],
                   "closure_half_budget_ratio": half["closure_shot"] / u["closure_shot"],
                   "pca_shot_ratio": rows["PCA focus"]["shot"] / max(rows["PCA uniform"]["shot"], 1e-12),
                   "pca_random_ratio": rows["PCA focus"]["uniform_configs"] / rows["PCA uniform"]["uniform_configs"]}
            # the three criteria for the paper's decoder and closure mode; PCA: never worse elsewhere
            acc["pass"] = all(acc[k] <= 0.7 for k in ("shot_ratio", "closure_shot_ratio")) and \
                all(acc[k] <= 1.5 for k in ("random_ratio", "closure_random_ratio", "pca_random_ratio")) and \
                all(acc[k] <= 1.0 for k in ("half_budget_ratio", "closure_half_budget_ratio"))
            ok &= acc["pass"]
            results.append({"source": kind, "summary": req.summary(), "crop": list(plan.crop), "level": plan.level,
                            "rows": list(rows.values()), "acceptance": acc})
    finally:
        if tmp is not None:
            tmp.cleanup()
    lines += [f"{args.size} x {args.size} texels, {args.sampling}; budgets {args.steps} + {args.lobe_steps} steps "
              f"(half: {args.steps // 2} + {args.lobe_steps // 2}); total {time.perf_counter() - t_all:.0f} s", "",
              "| source | run | seconds | shot | random | closure shot | closure random |",
              "|---|---|---|---|---|---|---|"]
    for res in results:
        for r in res["rows"]:
            cs, cr = r.get("closure_shot"), r.get("closure_uniform_configs")
            lines.append(f"| {r['source']} | {r['run']} | {r['seconds']:.0f} | {r['shot']:.4f} | "
                         f"{r['uniform_configs']:.4f} | {'' if cs is None else f'{cs:.4f}'} | "
                         f"{'' if cr is None else f'{cr:.4f}'} |")
    lines += ["", "Focus / uniform, paper decoder (closure mode) [PCA]: shot <= 0.7, random <= 1.5, "
              "half-budget shot <= 1",
              "", "| source | shot | random | half-budget shot | pass |", "|---|---|---|---|---|"]
    for res in results:
        a = res["acceptance"]
        lines.append(f"| {res['source']} | {a['shot_ratio']:.3f} ({a['closure_shot_ratio']:.3f}) "
                     f"[{a['pca_shot_ratio']:.3f}] | {a['random_ratio']:.3f} ({a['closure_random_ratio']:.3f}) "
                     f"[{a['pca_random_ratio']:.3f}] | {a['half_budget_ratio']:.3f} "
                     f"({a['closure_half_budget_ratio']:.3f}) | {'yes' if a['pass'] else 'NO'} |")
    bench_output.report("\n".join(lines), args.markdown, args.json, {"args": vars(args), "results": results})
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(run())
