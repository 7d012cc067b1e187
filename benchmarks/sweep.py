# SPDX-License-Identifier: GPL-3.0-or-later
"""Speed / accuracy sweep: decoder sizes, latent counts and PCA ranks on the default fabric.

    .venv/bin/python benchmarks/sweep.py [--size 32] [--sampling ubo2014:every=3] [--steps 1500]
                                         [--lobe-steps 1500] [--out sweep_out] [--quick]

For every representation it measures, in one run on this machine:
storage (stored coefficients as the paper's Table 1 counts them, bytes on
disk), training time, held-out RMSE (20 % of the configurations never seen by
the fit: the interpolation test), and the OSL / SVM render cost per camera
sample on a plane with the real asset's maps (see benchmarks/bench_render.py
for the method), relative to a Principled BSDF measured in the same run.
Neural entries are fitted as ``fit`` fits them by default, the paper's
decoder and then closure mode's lobe decoder on its latents (the preset's
lobe size, LOBES), in step budgets (``--steps``, ``--lobe-steps``; the
training times are measured, the accuracies reproduce on any machine with the
same torch thread count); each gets a closure-mode row beside it (closure
mode's held-out RMSE, ``trainer eval``'s ``closure`` keys, and the render cost
of its closure material under OSL) and a node-group row (the closure node
group's held-out RMSE, ``nodes`` keys, and the same material's cost under SVM,
as GPU Cycles and EEVEE render it; its coefficients are its tables').
It prints a markdown table, marks the Pareto front (no other entry is both
cheaper to render and more accurate), writes sweep.json, sweep.md and
sweep.png, and prints the preset dict the add-on's presets.py is built from.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))
sys.path.insert(0, str(ROOT / "benchmarks"))

NEURAL = [  # (label, latent, layers, width)
    ("N(4) 2x32", 4, 2, 32),
    ("N(8) 2x32", 8, 2, 32),
    ("N(8) 3x64", 8, 3, 64),
    ("N(16) 3x64", 16, 3, 64),
    ("N(8) 4x106", 8, 4, 106),
]
PCA = [4, 8, 16, 32]
PRESET_OF = {"N(8) 2x32": "FAST", "N(8) 3x64": "BALANCED", "N(8) 4x106": "ACCURATE"}
LOBES = {32: (2, 16, 1), 64: (2, 32, 1), 106: (2, 64, 3)}   # decoder width -> lobe (layers, width, ramps): presets.py


MODE_NAMES = {"neural": "neural, exact key lights (OSL)", "closure": "closure mode (OSL)",
              "nodes": "closure node group (SVM: GPU, EEVEE)", "pca": "PCA (SVM)"}


def torch_threads() -> int:
    import torch
    return torch.get_num_threads()


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--size", type=int, default=32)
    p.add_argument("--sampling", default="ubo2014:every=3")
    p.add_argument("--steps", type=int, default=1500, help="the paper's decoder: step budget per neural entry")
    p.add_argument("--lobe-steps", type=int, default=1500, help="closure mode's lobe decoder: step budget")
    p.add_argument("--minutes", type=float, default=10.0, help="safety cap per neural entry (minutes)")
    p.add_argument("--holdout", type=float, default=0.2)
    p.add_argument("--render-res", type=int, default=64, help="benchmark plane pixels per side")
    p.add_argument("--samples", type=int, nargs=2, default=(4, 36))
    p.add_argument("--rounds", type=int, default=3, help="render cost: interleaved rounds (render_cost.py)")
    p.add_argument("--out", default="sweep_out")
    p.add_argument("--quick", action="store_true", help="two neural entries, two PCA ranks, short budgets")
    p.add_argument("--no-render", action="store_true")
    return p


def fit_all(args, out: pathlib.Path) -> list[dict]:
    from trainer.commands.cli_fit import FitOptions, fit_asset
    from trainer.commands.compare import mode_coefficients
    from trainer.core.asset import bytes_on_disk, write_asset
    from trainer.core.sampling import parse_spec
    from trainer.synth import make_synthetic

    ds = make_synthetic("fabric", args.size, parse_spec(args.sampling), seed=0)
    neural = NEURAL[1:3] if args.quick else NEURAL
    pca = PCA[1:3] if args.quick else PCA
    steps, lobe_steps = (min(args.steps, 100), min(args.lobe_steps, 100)) if args.quick else \
        (args.steps, args.lobe_steps)
    rows = []
    jobs = [("pca", f"PCA({k})", k, None, None) for k in pca] + [("neural", *n) for n in neural]
    for method, label, k, layers, width in jobs:
        opts = FitOptions(latent=k, holdout=args.holdout, seed=0, max_minutes=args.minutes, quiet=True,
                          name=label.replace(" ", "_").replace("(", "").replace(")", ""))
        if method == "neural":
            opts.layers, opts.width = layers, width
            opts.lobe_layers, opts.lobe_width, opts.lobe_ramps = LOBES[width]
            opts.max_steps, opts.lobe_steps = steps, lobe_steps
            opts.neural = {"progress": False}
        print(f"fitting {label}", file=sys.stderr, flush=True)
        t0 = time.perf_counter()
        asset = fit_asset(ds, method, opts)
        seconds = time.perf_counter() - t0
        path = write_asset(asset, out / f"{opts.name}.nbtf", overwrite=True)
        hold = asset.manifest["training"]["holdout"]
        counts = asset.manifest["coefficients"]
        rows.append({"label": label, "method": method, "k": k, "layers": layers, "width": width,
                     "asset": str(path), "train_seconds": seconds, "holdout_rmse": hold["rmse"],
                     "holdout_psnr": hold["psnr"], "coefficients": counts["total"],
                     "decoder_coefficients": counts["decoder"], "bytes_on_disk": bytes_on_disk(path),
                     "input_coefficients": ds.n_texels * ds.n_configs * 3})
        training = asset.manifest["training"]
        closure, nodes = training.get("holdout_closure"), training.get("holdout_nodes")
        if closure is not None:
            lob = asset.lobe_decoder
            c = mode_coefficients(asset, "closure", counts)
            rows.append({**rows[-1], "label": f"closure {label} (lobes {'x'.join(map(str, lob.hidden_widths))})",
                         "method": "closure", "holdout_rmse": closure["rmse"], "holdout_psnr": closure["psnr"],
                         "coefficients": c["total"], "decoder_coefficients": c["decoder"]})
            rows[-2]["coefficients"] -= lob.n_parameters   # each row counts the decoder its mode renders
            rows[-2]["decoder_coefficients"] -= lob.n_parameters
        if nodes is not None:   # the tables alone: the node group reads neither latents nor decoders
            tab = asset.closure_tables
            c = mode_coefficients(asset, "nodes", counts)
            rows.append({**rows[-1], "label": f"node group {label} ({tab.n_clusters} x {tab.rank}, "
                                              f"{tab.views}x{tab.views} views)",
                         "method": "nodes", "holdout_rmse": nodes["rmse"], "holdout_psnr": nodes["psnr"],
                         "coefficients": c["total"], "decoder_coefficients": c["decoder"]})
    return rows


def render_costs(args, rows: list[dict]) -> dict:
    """Per-sample render cost of each asset's real material, and of Principled in OSL and SVM, measured as
    every benchmark measures it (render_cost.py: interleaved rounds, the minimum over them, its spread)."""
    import bench_render as br
    import bpy_scene as bs
    import render_cost as rc

    material = bs.load("blender_addon.material")
    asset_mod = bs.load("trainer.core.asset")
    scene, plane = br.bench_scene(args.render_res, 2)
    variants = {}
    obj = rc.plane_copy(scene, plane, "principled")
    rc.principled(obj)
    variants["OSL"], variants["SVM"] = rc.Variant(obj, True), rc.Variant(obj, False)
    for row in rows:
        obj = rc.plane_copy(scene, plane, row["label"])
        asset = asset_mod.read_asset(row["asset"])
        # the asset's own maps, tiled over the plane: the inputs vary per pixel, as in a real render
        if row["method"] in ("closure", "nodes"):   # one material: OSL renders its closures, SVM its node group
            material.build_material(asset, obj, uv_scale=1.0, mode="closure")
        else:
            material.build_material(asset, obj, representation=row["method"], uv_scale=1.0, mode="key_lights")
        row["shading"] = "OSL" if row["method"] in ("neural", "closure") else "SVM"
        variants[row["label"]] = rc.Variant(obj, row["shading"] == "OSL")
    costs = rc.measure(scene, variants, tuple(args.samples), args.rounds)
    for row in rows:
        c = costs[row["label"]]
        row["render_us_per_sample"] = c.us
        row["render_vs_principled"] = c.ratio(costs[row["shading"]])
        row["render_spread"] = c.spread
        print(f"rendered {row['label']}: {c.us:.2f} us/sample", file=sys.stderr, flush=True)
    return {"OSL": costs["OSL"].us, "SVM": costs["SVM"].us,
            "note": rc.spread_note(costs, args.rounds)}


def pareto(rows: list[dict], cost_key: str) -> None:
    for r in rows:
        r[f"pareto_{cost_key}"] = not any(
            o is not r and o[cost_key] <= r[cost_key] and o["holdout_rmse"] <= r["holdout_rmse"]
            and (o[cost_key] < r[cost_key] or o["holdout_rmse"] < r["holdout_rmse"]) for o in rows)


def table(rows: list[dict], base: dict | None, args) -> str:
    lines = [f"Sweep on the synthetic fabric, {args.size} x {args.size} texels, sampling {args.sampling}, "
             f"{int(args.holdout * 100)} % of configurations held out; neural budget {args.steps:,} + "
             f"{args.lobe_steps:,} steps (the paper's decoder + closure mode's lobe decoder) each; "
             f"{torch_threads()} torch threads.", ""]
    if base:
        lines.append(f"Principled BSDF: {base['OSL']:.3f} us/sample (OSL), {base['SVM']:.3f} us/sample (SVM), "
                     f"{args.render_res} x {args.render_res} px, samples {args.samples[0]} -> {args.samples[1]}. "
                     + base["note"])
        lines.append("")
    lines += ["| representation | coefficients | bytes on disk | compression | train s | held-out RMSE | PSNR dB "
              "| render us/sample | x Principled | Pareto (render) | Pareto (storage) |",
              "|---|---:|---:|---:|---:|---:|---:|---:|---:|:-:|:-:|"]
    for r in rows:
        ratio = r["input_coefficients"] / r["coefficients"]
        rend = f"{r['render_us_per_sample']:.2f}" if "render_us_per_sample" in r else "-"
        rel = f"{r['render_vs_principled']:.2f}" if "render_vs_principled" in r else "-"
        lines.append(f"| {r['label']} | {r['coefficients']:,} | {r['bytes_on_disk']:,} | {ratio:,.0f} | "
                     f"{r['train_seconds']:.0f} | {r['holdout_rmse']:.5f} | {r['holdout_psnr']:.2f} | {rend} | {rel} | "
                     f"{'yes' if r.get('pareto_render_us_per_sample') else ''} | "
                     f"{'yes' if r.get('pareto_coefficients') else ''} |")
    return "\n".join(lines)


def plot(rows: list[dict], path: pathlib.Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    has_render = all("render_us_per_sample" in r for r in rows)
    fig, axes = plt.subplots(1, 2 if has_render else 1, figsize=(11 if has_render else 6, 4.2), squeeze=False)
    keys = [("coefficients", "stored coefficients (log)")]
    if has_render:
        keys.insert(0, ("render_us_per_sample", "render cost per sample (us, CPU)"))
    fits: dict = {}
    for r in rows:
        fits.setdefault(r["asset"], []).append(r)
    for ax, (key, xlabel) in zip(axes[0], keys):
        for same in fits.values():   # one fit's three renderings, joined; only the fit is labelled
            if len(same) > 1:
                ax.plot([r[key] for r in same], [r["holdout_rmse"] for r in same], color="0.75", lw=0.8, zorder=0)
        for method, marker in (("neural", "o"), ("closure", "^"), ("nodes", "v"), ("pca", "s")):
            sel = [r for r in rows if r["method"] == method]
            ax.scatter([r[key] for r in sel], [r["holdout_rmse"] for r in sel], marker=marker,
                       label=MODE_NAMES[method])
            for r in sel if method in ("neural", "pca") else ():
                ax.annotate(r["label"], (r[key], r["holdout_rmse"]), fontsize=7, xytext=(3, 3),
                            textcoords="offset points")
        front = sorted((r for r in rows if r.get(f"pareto_{key}")), key=lambda r: r[key])
        ax.plot([r[key] for r in front], [r["holdout_rmse"] for r in front], "k--", lw=0.8, label="Pareto front")
        ax.set_xlabel(xlabel)
        ax.set_ylabel("held-out RMSE (linear)")
        if key == "coefficients":
            ax.set_xscale("log")
        ax.grid(alpha=0.3)
    fig.suptitle("Speed / accuracy / storage on the default fabric")
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=len(labels), fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 0.07, 1, 1))
    fig.savefig(path, dpi=110)
    plt.close(fig)


def presets(rows: list[dict]) -> dict:
    out = {}
    for r in rows:
        key = PRESET_OF.get(r["label"])
        if r["method"] in ("closure", "nodes"):
            base = r["label"].split(" (")[0].replace("closure ", "").replace("node group ", "")
            if PRESET_OF.get(base) in out:
                m = r["method"]
                out[PRESET_OF[base]].update({f"{m}_psnr_db": round(r["holdout_psnr"], 2),
                                             f"{m}_holdout_rmse": round(r["holdout_rmse"], 5),
                                             f"{m}_render_us_per_sample": round(
                                                 r.get("render_us_per_sample", float("nan")), 2)})
            continue
        if key:
            out[key] = {"latent": r["k"], "layers": r["layers"], "width": r["width"],
                        "psnr_db": round(r["holdout_psnr"], 2), "holdout_rmse": round(r["holdout_rmse"], 5),
                        "train_minutes": round(r["train_seconds"] / 60, 2),
                        "render_us_per_sample": round(r.get("render_us_per_sample", float("nan")), 2),
                        "pareto": bool(r.get("pareto_render_us_per_sample"))}
    return out


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    out = pathlib.Path(args.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    from trainer.training.threads import configure_torch_threads
    configure_torch_threads(None)
    rows = fit_all(args, out)
    base = None if args.no_render else render_costs(args, rows)
    if base:
        pareto(rows, "render_us_per_sample")
    pareto(rows, "coefficients")
    text = table(rows, base, args)
    print(text)
    (out / "sweep.md").write_text(text + "\n")
    (out / "sweep.json").write_text(json.dumps({"rows": rows, "principled": base, "args": vars(args)}, indent=2))
    plot(rows, out / "sweep.png")
    print("\npresets (blender_addon/presets.py):")
    print(json.dumps(presets(rows), indent=2))
    print(f"\nwrote {out / 'sweep.md'}, {out / 'sweep.png'}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else None))
