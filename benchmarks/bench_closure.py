# SPDX-License-Identifier: GPL-3.0-or-later
"""Closure mode's accuracy on unseen directions, beside the paper's decoder and PCA(8); the lobe-set ablation.

    python benchmarks/bench_closure.py [--size 32] [--sampling ubo2014:every=3] [--minutes 3] [--principled]

For each source (the synthetic fabric, with cast shadows and parallax; with
``--principled`` also a BTF captured from a Cycles Principled BSDF, see
tests/principled_btf.py) and a deterministic 20 % of the configurations held
out:

* Neural(8): the paper's decoder (the Balanced preset, 3 x 64), ``--minutes``;
* closure mode: lobe decoders on the neural fit's latents (frozen: the asset
  keeps one set of maps), ``--lobe-minutes`` each, for each lobe set of
  ``--layouts`` (``R`` ramps, ``g`` with the GGX lobe): the ablation behind
  the default set;
* PCA(8) with barycentric interpolation.

It prints the held-out RMSE (linear RGB and whitened log, the keys of
``trainer eval``) and the ratios the closure-mode issue sets: closure mode at
most 1.5 x the paper's decoder, and below PCA(8).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.join(ROOT, "tests"))
sys.path.insert(0, os.path.join(ROOT, "benchmarks"))

import bench_output  # noqa: E402


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--size", type=int, default=32)
    p.add_argument("--sampling", default="ubo2014:every=3")
    p.add_argument("--minutes", type=float, default=3.0, help="the paper's decoder")
    p.add_argument("--lobe-minutes", type=float, default=1.5, help="each lobe decoder")
    p.add_argument("--layouts", default="3g,1g,0g,3", help="lobe sets: R ramps, 'g' = with the GGX lobe")
    p.add_argument("--latents", default="frozen",
                   help="comma-separated: frozen (the neural fit's, shared), finetune (start there, train), own")
    p.add_argument("--lobe-hidden", default="32x32",
                   help="comma-separated lobe decoder widths, e.g. 16x16,64x64 (default: fit's 2 x 32)")
    p.add_argument("--compile", default="on", help="torch.compile of the lobe fit: on, off or auto")
    p.add_argument("--holdout", type=float, default=0.2)
    p.add_argument("--principled", action="store_true", help="also a BTF captured from a Principled BSDF (bpy)")
    p.add_argument("--principled-sampling", default="ubo2014:every=6")
    p.add_argument("--markdown")
    return p


def _parse_layout(text: str) -> tuple[int, bool]:
    spec = text.endswith("g")
    return int(text[:-1] if spec else text), spec


def _sources(args, tmp):
    from trainer.synth import make_synthetic

    yield "synthetic fabric", make_synthetic("fabric", args.size, args.sampling, 0)
    if args.principled:
        import numpy as np
        import principled_btf as pb

        from trainer.core.sampling import parse_spec
        from trainer.formats import open_btf

        rng = np.random.default_rng(0)
        albedo = rng.uniform(0.05, 0.9, (args.size // 2, args.size // 2, 3))
        path = os.path.join(tmp, "principled")
        pb.capture_principled(path, albedo, parse_spec(args.principled_sampling))
        yield "captured Principled", open_btf(path)


def run(argv=None) -> int:
    args = build_parser().parse_args(argv)
    from trainer.commands.cli_fit import FitOptions, fit_asset
    from trainer.fitting.evaluate import evaluate_asset
    from trainer.fitting.prepare import prepare, split_configs
    from trainer.training.lobes_torch import LobeConfig, fit_lobes

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for label, ds in _sources(args, tmp):
            train_idx, hold_idx = split_configs(ds.n_configs, args.holdout, 0)
            hold_ds = ds.with_sampling_subset(hold_idx)
            t0 = time.perf_counter()
            neural = fit_asset(ds, "neural", FitOptions(latent=8, layers=3, width=64, holdout=args.holdout,
                                                        max_minutes=args.minutes, lobes=False, quiet=True,
                                                        neural={"progress": False}))
            t_neural = time.perf_counter() - t0
            pca = fit_asset(ds, "pca", FitOptions(latent=8, holdout=args.holdout, quiet=True))
            res = {"neural": evaluate_asset(neural, hold_ds), "pca": evaluate_asset(pca, hold_ds)}
            train = prepare(ds, train_idx)
            hold = prepare(ds, hold_idx, whitening=train.whitening)
            for spec, how, hidden in ((sp, h, hd) for sp in args.layouts.split(",") for h in args.latents.split(",")
                                      for hd in args.lobe_hidden.split(",")):
                ramps, ggx = _parse_layout(spec.strip())
                cfg = LobeConfig(latent_dim=8, ramps=ramps, specular=ggx, max_minutes=args.lobe_minutes,
                                 hidden=[int(w) for w in hidden.split("x")], progress=False,
                                 compile=args.compile)
                t1 = time.perf_counter()
                fit = fit_lobes(train.values, train.light_dirs, train.view_dirs, train.whitening.mean,
                                train.whitening.std, cfg, latents=None if how == "own" else neural.latents,
                                train_latents=how != "frozen",
                                val=(hold.values, hold.light_dirs, hold.view_dirs))
                asset = dataclasses.replace(neural, lobe_decoder=fit.decoder, latents=fit.latents)
                r = evaluate_asset(asset, hold_ds, mode="closure")
                r["fit_s"] = time.perf_counter() - t1
                r["steps"] = fit.stats["steps"]
                res[f"closure {spec} {hidden} {how} ({r['steps']} steps)"] = r
            res["neural"]["fit_s"] = t_neural
            rows.append((label, res))
            print(f"{label}: done", file=sys.stderr)

    lines = [f"Held-out configurations ({args.holdout:.0%}), {args.size} x {args.size} texels, {args.sampling}; "
             f"Neural(8) 3 x 64 for {args.minutes:g} min, each lobe decoder {args.lobe_minutes:g} min on its "
             "latents (frozen)", "",
             "| source | model | held-out RMSE (linear) | held-out RMSE (whitened log) | x Neural(8) | x PCA(8) |",
             "|---|---|---:|---:|---:|---:|"]
    for label, res in rows:
        n, p = res["neural"]["rmse"], res["pca"]["rmse"]
        for name, r in res.items():
            lines.append(f"| {label} | {name} | {r['rmse']:.5f} | {r['rmse_preprocessed']:.4f} | "
                         f"{r['rmse'] / n:.2f} | {r['rmse'] / p:.2f} |")
    return bench_output.report("\n".join(lines), args.markdown)


if __name__ == "__main__":
    sys.exit(run(sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:]))
