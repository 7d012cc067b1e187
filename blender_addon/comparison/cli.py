# SPDX-License-Identifier: GPL-3.0-or-later
"""The comparison's command line and its run: arguments, checks, the AOV pass and reference, one render per plan
item, the report after each (``render_cmp.py`` hands its arguments to :func:`run`)."""

from __future__ import annotations

import argparse
import pathlib
import sys

import bpy
import numpy as np

from ...trainer.core import exr
from .. import bpy_env, material
from .assets import ensure_assets
from .config import ENTRY, METHODS, MODE_NAMES, CmpError
from .plan import plan
from .reference import environment_lights, reference_image
from .render import read_aov, read_rgba, render_to_exr
from .report import contact_sheet, error_png, pareto_plot, report_table, rmse, srgb_png, write_report
from .scene import (
    aov_material,
    assign,
    build_default_scene,
    configure_render,
    find_scene_objects,
    key_light,
    lambert_material,
    mean_albedo,
)
from .validation import validate


def script_args(argv: list[str]) -> list[str]:
    """The arguments after ``--``; without one, those after the script when Python runs it (``python
    render_cmp.py --samples 4``), none inside Blender (its own options come first: ``blender -b --python ...``)."""
    if "--" in argv:
        return argv[argv.index("--") + 1:]
    if argv and pathlib.Path(argv[0]).name == ENTRY:
        return argv[1:]
    return []


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=ENTRY, description="render one scene with each BTF representation")
    p.add_argument("--src", help="BTF source (image folder, .btf, .zip, .binary); default: the embedded fabric")
    p.add_argument("--orientation", default=None,
                   help="Bonn texel order of --src (btflib, btfhh, transpose, flipud, fliplr), as the trainer's")
    p.add_argument("--asset", action="append", default=[], help="a .nbtf asset (repeatable)")
    p.add_argument("--methods", default="reference,closure,closure_nodes,neural,pca,lambert",
                   help=f"comma-separated subset of {', '.join(METHODS)}")
    p.add_argument("--samples", type=int, default=16)
    p.add_argument("--resolution", default="256x192", help="WxH pixels")
    p.add_argument("--out", default="render_out")
    p.add_argument("--blend", help="open this .blend first (when run as python with the bpy module)")
    p.add_argument("--light-theta", type=float, default=50.0, help="key light elevation from zenith (deg)")
    p.add_argument("--light-phi", type=float, default=30.0)
    p.add_argument("--strength", type=float, default=3.0, help="sun strength (irradiance)")
    p.add_argument("--tiles", type=float, default=3.0, help="texture repeats across the cloth")
    p.add_argument("--env", type=float, default=0.0, metavar="STRENGTH",
                   help="a constant white environment of this radiance (0: none)")
    p.add_argument("--env-directions", type=int, default=16, metavar="K",
                   help="directions the BTF materials model the environment with (the reference uses 512)")
    f = p.add_argument_group("first-use fits (without --asset)")
    f.add_argument("--cache", default="render_cmp_cache",
                   help="folder of the fitted assets, keyed by source fingerprint and fit arguments "
                        "(default: render_cmp_cache in the current folder)")
    f.add_argument("--no-fit", action="store_true", help="skip the asset modes instead of fitting assets")
    f.add_argument("--fit-latent", type=int, default=8, metavar="K", help="latents / PCA components (default 8)")
    f.add_argument("--fit-steps", type=int, default=200, metavar="N", help="neural fit: step budget (default 200)")
    f.add_argument("--fit-lobe-steps", type=int, default=600, metavar="N",
                   help="closure mode's lobe fit: step budget (default 600)")
    f.add_argument("--fit-minutes", type=float, default=4.0, metavar="M",
                   help="safety cap on the neural fit's time (default 4; the budget is the steps)")
    f.add_argument("--trainer-python", metavar="PYTHON",
                   help="interpreter with torch for the fits (default: this one if it has torch, else the "
                        "checkout's .venv, else python3 on PATH)")
    return p


def _render_item(it, scene, obj, light, out: pathlib.Path, args, ds) -> tuple[np.ndarray, dict]:
    """Render one plan item (not the reference) with its material: (RGBA image, timings and sizes)."""
    exr_path = out / f"{it['file']}.exr"
    if it["method"] == "lambert":
        mat = lambert_material(mean_albedo(ds))
        # the BTF materials exclude the cloth from the key light (they add it themselves);
        # the diffuse BSDF needs Cycles to light it
        light.light_linking.receiver_collection = None
    elif it["method"] in ("closure", "closure_nodes"):
        # Cycles lights it (the key light, the world); the builder drops our key-light linking.
        # closure_nodes: the same material switched to Representation PCA (its node group)
        representation = "pca" if it["method"] == "closure_nodes" else "neural"
        mat = material.build_material(it["asset"], obj, mode="closure", representation=representation, uv_scale=1.0)
    else:
        # the cloth's UVs already carry the tiling, so the material uses them as they are
        mat = material.build_material(it["asset"], obj, lights=[light], mode="key_lights",
                                      representation=it["method"], uv_scale=1.0,
                                      world_directions=args.env_directions if args.env > 0 else 0)
    assign(obj, mat)
    osl = scene.cycles.shading_system
    if it["method"] == "closure_nodes":
        scene.cycles.shading_system = False   # SVM, as GPU Cycles renders it
    try:
        info = render_to_exr(scene, exr_path, args.samples)
    finally:
        scene.cycles.shading_system = osl
    if it.get("asset") is not None:
        counts = it["asset"].manifest.get("coefficients", {})
        info["coefficients"] = counts.get("total")
        info["bytes_on_disk"] = it["asset"].manifest.get("bytes_on_disk") or sum(
            f.stat().st_size for f in pathlib.Path(it["asset"].path).iterdir() if f.is_file())
    return read_rgba(exr_path), info


def _scene(args, res):
    """(object, key light, whether it is the default scene): a user's .blend or the default cloth."""
    if args.blend:
        bpy.ops.wm.open_mainfile(filepath=args.blend)
    if args.blend or len(bpy.data.objects) > 0 and bpy.data.filepath:
        obj, light = find_scene_objects()
        configure_render(bpy.context.scene, res, args.env)
        return obj, light, False
    return (*build_default_scene(args, res), True)


def run(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    try:
        cfg = validate(args)
        fits = ensure_assets(cfg, args)
        bpy_env.ensure_oslquery()
        obj, light, default_scene = _scene(args, cfg["resolution"])
    except CmpError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted while fitting: nothing of it is left in the cache", file=sys.stderr)
        return 130
    out, res = cfg["out"], cfg["resolution"]
    scene = bpy.context.scene
    items = plan(cfg)
    # matrix_world is stale until the view layer is evaluated (a sun's direction read (0, 0, 1) before this)
    bpy.context.view_layer.update()
    kind, params = key_light(light)
    report = {"source": cfg["source"]["label"], "resolution": list(res), "samples": args.samples,
              "light": {"kind": kind, "name": light.name, "default_scene": default_scene,
                        "theta_deg": args.light_theta, "phi_deg": args.light_phi, "strength": light.data.energy},
              "env": {"strength": args.env, "directions": args.env_directions} if args.env > 0 else None,
              "modes": [MODE_NAMES[m] for m in cfg["methods"]],
              "fits": fits, "cache": str(cfg["cache_folder"]) if fits else None,
              "renders": [{"method": i["method"], "mode": i["mode"], "label": i["label"],
                           **({"status": "skipped", "reason": i["skip"]} if i.get("skip") else {"status": "missing"})}
                          for i in items]}
    write_report(out, report)
    ds = cfg["source"]["dataset"]

    print("rendering the geometry (AOV) pass", file=sys.stderr)
    assign(obj, aov_material(scene))
    scene.cycles.shading_system = False  # Cycles writes no AOVs from OSL shading (measured: all zero)
    aov_info = render_to_exr(scene, out / "aov_pass.exr", 1, multilayer=True)
    scene.cycles.shading_system = True
    aov = read_aov(out / "aov_pass.exr")
    lights = [(kind, params)]
    if args.env > 0:
        lights += environment_lights(args.env, 256)  # 512 directions over the sphere
    reference = reference_image(aov, lights, cfg["source"]["ground_truth"], ds)
    mask = reference[..., 3] > 0.5
    report["reference_pixels"] = int(mask.sum())
    report["excluded_pixels"] = int(((aov["uv"][..., 3] > 0.5) & ~mask).sum())
    peak = float(np.percentile(reference[..., :3][mask], 99)) if mask.any() else 1.0

    try:
        for entry, it in zip(report["renders"], items):
            if it.get("skip"):
                print(f"skipping {it['mode']}: {it['skip']}", file=sys.stderr)
                continue
            print(f"rendering {it['label']} ({it['mode']})", file=sys.stderr)
            exr_path = out / f"{it['file']}.exr"
            if it["method"] == "reference":
                exr.write_rgba(exr_path, reference[..., :3])
                img, info = reference, {"seconds": aov_info["seconds"], "seconds_per_sample": None,
                                        "note": "AOV pass render time + numpy evaluation"}
            else:
                img, info = _render_item(it, scene, obj, light, out, args, ds)
            entry.update(info)
            entry["exr"] = exr_path.name
            entry["png"] = f"{it['file']}.png"
            alpha = img[..., 3] if img.shape[-1] > 3 else None
            srgb_png(out / entry["png"], img[..., :3] / max(peak, 1e-6) * 0.8, alpha)
            if it["method"] != "reference":
                err = img[..., :3] - reference[..., :3]
                exr.write_rgba(out / f"{it['file']}_error.exr", err)
                error_png(out / f"{it['file']}_error.png", err * mask[..., None], scale=0.25 * peak)
                entry["error_exr"] = f"{it['file']}_error.exr"
                entry["error_png"] = f"{it['file']}_error.png"
                entry["rmse"] = rmse(img, reference, mask)
                entry["finite"] = bool(np.isfinite(img).all())
            entry["status"] = "done"
            write_report(out, report)
    except KeyboardInterrupt:
        print("interrupted: the report lists what is missing", file=sys.stderr)
        write_report(out, report)
        return 130
    report["contact_sheet"] = contact_sheet(out, report["renders"])
    report["pareto"] = pareto_plot(out, report["renders"])
    write_report(out, report)
    print("\n".join(report_table(report)))
    print(f"Report: {out / 'report.md'}")
    return 0
