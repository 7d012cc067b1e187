# SPDX-License-Identifier: GPL-3.0-or-later
"""Each training preset with its own budget: held-out PSNR, training time, render cost against Principled.

    .venv/bin/python benchmarks/bench_presets.py [--presets FAST BALANCED ACCURATE] [--no-render] [--markdown OUT]

Training: the preset's own command, built by ``blender_addon.runner.fit_command`` exactly as the panel's
Train builds it (step budgets, the default 5 % validation split, seed 0), on the default fabric (the
panel's embedded Synthetic Fabric: 32 x 32 texels, ubo2014:every=3, seed 0, as a Bonn DFMF file). The
held-out PSNRs (the paper's decoder, closure mode, the closure node group) come from the written asset's
manifest (``summary``); ``train s`` is the command's
wall-clock time, ``stopped`` says whether a stage hit the ``--max-minutes`` cap (then the figures depend
on this machine's speed and are not reproducible).

Render cost: ``benchmarks/bench_closure_render.py --lights 1`` with the preset's lobe decoder and
exact key-light decoder, ratios against a Principled BSDF in the same run (OSL, one sun; the node group
against Principled under SVM).
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import subprocess
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import bench_output  # noqa: E402

FABRIC = ("fabric", 32, "ubo2014:every=3")   # blender_addon.operators SYNTHETIC_SIZE, SYNTHETIC_SAMPLING


def default_fabric(folder: pathlib.Path) -> pathlib.Path:
    """The add-on's embedded fabric (operators.synthetic_source), written once into ``folder``."""
    from trainer.core.sampling import parse_spec
    from trainer.formats import write_btf
    from trainer.synth import make_synthetic

    material, size, spec = FABRIC
    path = folder / f"synthetic_{material}_{size}.btf"
    if not path.is_file():
        write_btf(make_synthetic(material, size, parse_spec(spec), seed=0), str(path), "dfmf")
    return path


def train(key: str, preset: dict, src: pathlib.Path, folder: pathlib.Path, runner, cap_minutes=None) -> dict:
    out = folder / f"{key.lower()}.nbtf"
    options = {"seed": 0, "overwrite": True, "progress": False}
    if cap_minutes:   # a machine busy with other work: let the step budget finish (the figures are the steps')
        options["max_minutes"] = cap_minutes
    cmd = runner.fit_command(sys.executable, src, out, preset, options)
    print("$ " + " ".join(cmd), file=sys.stderr, flush=True)
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    seconds = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"{key}: the fit failed (exit {proc.returncode}):\n{proc.stderr[-3000:]}")
    man = json.loads((out / "manifest.json").read_text())
    summ, fit = man["summary"], man["training"]["fit"]
    stopped = [fit.get("stopped"), (fit.get("lobes") or {}).get("stopped")]
    return {"psnr_db": summ["holdout_psnr_db"], "closure_psnr_db": summ["closure_holdout_psnr_db"],
            "nodes_psnr_db": summ.get("nodes_holdout_psnr_db"),
            "relative_rmse": summ["holdout_relative_rmse"], "stored_bytes": summ["stored_bytes"],
            "compression_ratio": summ["compression_ratio"], "train_s": seconds,
            "steps": [fit.get("steps"), (fit.get("lobes") or {}).get("steps")],
            "stopped": "/".join(str(s) for s in stopped)}


def render_cost(preset: dict, samples, rounds: int) -> dict:
    """closure mode and exact key lights against Principled, one sun (bench_closure_render.py's 1-light row)."""
    with tempfile.TemporaryDirectory() as tmp:
        md = pathlib.Path(tmp) / "render.md"
        w = str(preset["lobe_width"])
        cmd = [sys.executable, str(ROOT / "benchmarks" / "bench_closure_render.py"), "--lights", "1",
               "--samples", *map(str, samples), "--rounds", str(rounds),
               "--lobe-hidden", *[w] * int(preset["lobe_layers"]), "--ramps", str(preset["lobe_ramps"]),
               "--key-hidden", *[str(preset["width"])] * int(preset["layers"]), "--latents", str(preset["latent"]),
               "--markdown", str(md)]
        print("$ " + " ".join(cmd), file=sys.stderr, flush=True)
        subprocess.run(cmd, cwd=ROOT, check=True, stdout=subprocess.DEVNULL)
        row = next(line for line in md.read_text().splitlines() if line.startswith("| 1 |"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    return {"closure_x_principled": float(cells[3]), "key_x_principled": float(cells[5]),
            "node_group_x_principled_svm": float(cells[8])}


def fmt(v, spec: str) -> str:
    return "-" if v is None else format(v, spec)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--presets", nargs="+", default=["FAST", "BALANCED", "ACCURATE"])
    p.add_argument("--out", default=None, help="folder for the source and the assets (default: a temp folder)")
    p.add_argument("--no-train", action="store_true")
    p.add_argument("--no-render", action="store_true")
    p.add_argument("--samples", type=int, nargs=2, default=(4, 36))
    p.add_argument("--rounds", type=int, default=3, help="render cost: interleaved rounds (render_cost.py)")
    p.add_argument("--cap-minutes", type=float, default=None,
                   help="raise the presets' --max-minutes safety cap (a loaded machine); the step budgets stay")
    p.add_argument("--markdown")
    args = p.parse_args(argv)

    from bpy_scene import load
    presets = load("blender_addon.presets")
    runner = load("blender_addon.runner")
    from trainer.training.threads import available_cores

    folder = pathlib.Path(args.out or tempfile.mkdtemp(prefix="bench_presets-"))
    folder.mkdir(parents=True, exist_ok=True)
    src = default_fabric(folder)
    rows = []
    load_before = os.getloadavg()[0]
    for key in args.presets:
        preset = presets.PRESETS[key.upper()]
        row = {"preset": preset["label"]}
        if not args.no_train:
            row.update(train(key.upper(), preset, src, folder, runner, args.cap_minutes))
        if not args.no_render:
            row.update(render_cost(preset, args.samples, args.rounds))
        rows.append(row)
        print(json.dumps(row), file=sys.stderr, flush=True)
    lines = [f"Presets with their own budgets ({available_cores()} cores): default fabric "
             f"({FABRIC[1]} x {FABRIC[1]}, {FABRIC[2]}), {presets.HOLDOUT:.0%} held out, seed 0; render cost: "
             f"bench_closure_render.py, 1 sun, samples {args.samples[0]} -> {args.samples[1]}, "
             f"{args.rounds} interleaved rounds; load average {load_before:.1f} before, {os.getloadavg()[0]:.1f} after"
             + (f"; safety cap raised to {args.cap_minutes:g} min" if args.cap_minutes else ""), "",
             "| preset | steps (neural + lobes) | train s | stopped by | held-out PSNR dB | closure mode dB | "
             "node group dB | relative RMSE | stored bytes | compression | closure x Principled | "
             "key lights x Principled | node group x Principled (SVM) |",
             "|---|---:|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        steps = " + ".join(f"{s:,}" for s in r["steps"] if s is not None) if r.get("steps") else "-"
        lines.append(f"| {r['preset']} | {steps} | {fmt(r.get('train_s'), '.0f')} | {r.get('stopped', '-')} | "
                     f"{fmt(r.get('psnr_db'), '.2f')} | {fmt(r.get('closure_psnr_db'), '.2f')} | "
                     f"{fmt(r.get('nodes_psnr_db'), '.2f')} | "
                     f"{fmt(r.get('relative_rmse'), '.4f')} | {fmt(r.get('stored_bytes'), ',')} | "
                     f"{fmt(r.get('compression_ratio'), '.1f')} | {fmt(r.get('closure_x_principled'), '.2f')} | "
                     f"{fmt(r.get('key_x_principled'), '.2f')} | {fmt(r.get('node_group_x_principled_svm'), '.2f')} |")
    return bench_output.report("\n".join(lines), args.markdown)


if __name__ == "__main__":
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    sys.exit(main())
