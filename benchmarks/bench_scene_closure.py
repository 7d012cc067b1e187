# SPDX-License-Identifier: GPL-3.0-or-later
"""Closure mode against the Principled BSDF it was captured from, in four Cycles scenes, at benchmark size.

    python benchmarks/bench_scene_closure.py [--size 16] [--sampling ubo2014:every=3] [--minutes 10]
        [--texel-mm 100] [--resolution 64] [--workdir DIR] [--markdown OUT.md] [--json OUT.json]

The benchmark twin of tests/blender/test_scene_closure.py (read its docstring for the
method): a BTF captured from a Cycles Principled BSDF (roughness 0.4, sheen
0.5, an ``--size`` x ``--size`` base-colour texture of distinct colours) over
``--sampling``, fitted by ``trainer.commands.cli_fit.fit_asset`` with the ``fit``
command's defaults (the paper's decoder 4 x 106, k = 8, then the lobe decoder
with ``lobe_share`` 0.3 of ``--minutes``; 10 % of the configurations held out
for the held-out RMSEs), loaded and built through the add-on's operators
(default settings: closure mode, the texel size's mapping) on the harness's UV
sphere, and rendered next to the Principled material and a Diffuse BSDF with
the same albedo texture in the scenes sun, sun_sky, hdr and bounce.

Prints the held-out RMSEs (paper decoder, closure mode), the timings and the
table: relative RMSE over the sphere beyond render noise, closure mode vs
Principled and Diffuse vs Principled, and the issue's acceptance (closure at
most 0.10 and at most half the Diffuse baseline in each scene). The column
``grazing share`` is the share of closure mode's excess squared error on
pixels where the sun's light is beyond the sampling's largest light theta
(extrapolated directions; empty for the hdr scene, which has no sun).
Exit status 0 when every scene passes, 1 otherwise.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
for _p in (ROOT, os.path.join(ROOT, "tests"), os.path.join(ROOT, "tests", "blender"), os.path.join(ROOT, "benchmarks")):
    if _p not in sys.path:
        sys.path.insert(0, _p)

import bench_output  # noqa: E402


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--size", type=int, default=16, help="texels per side of the albedo texture")
    p.add_argument("--sampling", default="ubo2014:every=3", help="direction set of the capture (parse_spec)")
    p.add_argument("--texel-mm", type=float, default=100.0, help="texel size recorded in the capture")
    p.add_argument("--minutes", type=float, default=10.0, help="fit budget (fit's --max-minutes; default its default)")
    p.add_argument("--lobe-share", type=float, default=0.3)
    p.add_argument("--latent", type=int, default=8)
    p.add_argument("--layers", type=int, default=4)
    p.add_argument("--width", type=int, default=106)
    p.add_argument("--holdout", type=float, default=0.1)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--resolution", type=int, default=64, help="render resolution (the harness's default 64)")
    p.add_argument("--scenes", nargs="+", default=None, help="a subset of sun sun_sky hdr bounce")
    p.add_argument("--workdir", default=None, help="keep the capture and the asset here (default: a temp folder)")
    p.add_argument("--markdown", default=None)
    p.add_argument("--json", default=None)
    return p


def run(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    import test_scene_closure as tsc  # noqa: PLC0415

    scenes = args.scenes or list(tsc.SCENE_NAMES)
    fit = {"latent": args.latent, "layers": args.layers, "width": args.width, "holdout": args.holdout,
           "max_minutes": args.minutes, "lobe_share": args.lobe_share, "seed": args.seed,
           "neural": {"progress": False}, "lobe": {"progress": False}}
    tmp = tempfile.TemporaryDirectory(prefix="nbtf_bench_scene_") if args.workdir is None else None
    workdir = tmp.name if tmp is not None else args.workdir
    t0 = time.perf_counter()
    try:
        info = tsc.fit_principled_asset(workdir, size=args.size, spec=args.sampling, texel_size_mm=args.texel_mm,
                                        fit=fit)
        rows = [tsc.scene_errors(name, info, resolution=args.resolution) for name in scenes]
    finally:
        if tmp is not None:
            tmp.cleanup()
    total = time.perf_counter() - t0
    head = (f"{args.size} x {args.size} texels, {args.sampling} ({info['n_configs']} configurations, lights up to "
            f"{info['max_light_theta_deg']:.0f} deg), fit {args.minutes:g} min ({args.layers} x {args.width}, k = "
            f"{args.latent}, lobe share {args.lobe_share:g}), {args.resolution} px renders")
    hold, closure, nan = info["holdout"] or {}, info["holdout_closure"] or {}, float("nan")
    lines = [head, "",
             f"held-out configurations: paper decoder rmse {hold.get('rmse', nan):.5g}, closure mode "
             f"rmse {closure.get('rmse', nan):.5g} (relative {closure.get('relative_rmse', nan):.3g})",
             f"capture {info['seconds_capture']:.1f} s, fit {info['seconds_fit']:.1f} s, renders "
             f"{sum(r['seconds'] for r in rows):.1f} s, total {total:.1f} s", "",
             tsc.format_table(rows)]
    doc = {"args": vars(args), "rows": rows, "seconds_total": total,
           **{k: info[k] for k in ("n_configs", "seconds_capture", "seconds_fit", "holdout", "holdout_closure",
                                   "max_light_theta_deg")}}
    bench_output.report("\n".join(lines), args.markdown, args.json, doc)
    return 0 if all(tsc.accepted(r) for r in rows) else 1


if __name__ == "__main__":
    sys.exit(run())
