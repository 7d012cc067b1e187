"""Benchmark of the neural BTF fit against PCA(8) on held-out configurations (issue 3's targets).

    .venv/bin/python benchmarks/bench_neural.py [--minutes 10] [--size 64] [--sampling ubo2014]
        [--holdout 0.2] [--material fabric] [--compare-modes] [--batch-sweep 4096,16384,65536]

Setting (the issue's target): synthetic fabric (``trainer.synth``), 64 x 64
texels, UBO2014 151 x 151 sampling, 20 % of the configurations held out
(``trainer.fitting.prepare.split_configs``), whitened with the training statistics.
Falls back to smooth random data if ``trainer.synth``/``trainer.fitting.prepare`` are missing.

Printed (a table, and ``--json`` for one JSON document on stdout):
- fp32 GEMM rate of this machine in the same run: ``torch.mm`` of 2048 x 2048
  matrices, best of a few, GFLOP/s = 2 n^3 / t;
- training throughput: GFLOP/s = 6 * decoder parameters * samples/s (forward
  2 flops per weight and sample, backward 4), and its ratio to the GEMM rate
  (target >= 0.5); latent gathers, activations and Adam are not counted;
- held-out RMSE (whitened log space, and linear RGB) of Neural(8) over time
  (from the validation history, a fixed subset of held-out samples) and at the
  end (on a fixed subset of ``--eval-samples`` held-out samples), against PCA(8)
  with barycentric interpolation of the basis over the training configurations
  (``trainer.core.interpolate``), on the same samples;
- peak memory (``ru_maxrss``) against the dataset's float32 size (target <= 2x);
- compression ratio of Neural(8) and PCA(8) (input H*W*C*3 over stored
  coefficients, counted as ``trainer.core.asset.coefficient_counts``: shared part
  plus k + 6 values per texel).

``--compare-modes`` trains the auto-decoder and the encoder for the same time
on the same data and prints both curves (how the default mode was chosen).
``--batch-sweep`` measures samples/s per batch size (a few seconds each).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import sys
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

import torch  # noqa: E402

from trainer.training.models import Decoder  # noqa: E402
from trainer.training.neural import NeuralConfig, fit_neural  # noqa: E402
from trainer.training.threads import configure_torch_threads  # noqa: E402


def gemm_gflops(n: int = 2048, repeats: int = 4, precision: str = "fp32") -> float:
    """torch.mm rate (GFLOP/s) in the precision training uses: fp32, or bf16 under CPU autocast (fp32 inputs,
    bf16 matmuls, as the fit's autocast runs them), so that the training/GEMM ratio compares like with like."""
    a = torch.randn(n, n)
    b = torch.randn(n, n)

    def mm():
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=precision == "bf16"):
            return torch.mm(a, b)

    mm()
    best = math.inf
    for _ in range(repeats):
        t = time.perf_counter()
        mm()
        best = min(best, time.perf_counter() - t)
    return 2.0 * n ** 3 / best / 1e9


def peak_rss_bytes() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # KiB on Linux


def rss_bytes() -> int:
    """Current resident set size (Linux /proc), 0 where unavailable."""
    try:
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return 0


# -- data ----------------------------------------------------------------------------------------
class Data:
    """Whitened train / held-out arrays, their directions, and a way back to linear RGB."""

    def __init__(self, args):
        self.kind = "synthetic"
        self.cached = False
        try:
            from trainer.core.sampling import parse_spec
            from trainer.fitting.prepare import prepare, split_configs
            from trainer.synth import make_synthetic
        except ImportError:
            self._fallback(args)
            return
        sampling = parse_spec(args.sampling)
        ds = make_synthetic(args.material, args.size, sampling, seed=0)
        self.dataset = ds
        self.dataset_bytes = ds.nbytes_expanded
        tr, ho = split_configs(ds.n_configs, args.holdout, seed=0)
        self.train_idx, self.hold_idx = tr, ho
        from trainer.core.preprocess import Whitening
        t = time.perf_counter()
        key = f"{args.material}_{args.size}_{args.sampling.replace(':', '_').replace('=', '')}_{args.holdout:g}"
        cache = os.path.join(args.cache, key + ".npz") if args.cache else None
        if cache and os.path.exists(cache):
            with np.load(cache) as z:
                self.train, self.hold = z["train"], z["hold"]
                self.whitening = Whitening(z["mean"], z["std"])
            self.cached = True
        else:
            train = prepare(ds, tr)
            hold = prepare(ds, ho, whitening=train.whitening)
            self.train, self.hold, self.whitening = train.values, hold.values, train.whitening
            del train, hold
            if cache:
                os.makedirs(args.cache, exist_ok=True)
                np.savez(cache + ".tmp.npz", train=self.train, hold=self.hold, mean=self.whitening.mean,
                         std=self.whitening.std)
                os.replace(cache + ".tmp.npz", cache)
        self.prepare_s = time.perf_counter() - t
        self.train_sampling = sampling.subset(tr)
        hold_sampling = sampling.subset(ho)
        self.light_train, self.view_train = self.train_sampling.light_dirs, self.train_sampling.view_dirs
        self.light_hold, self.view_hold = hold_sampling.light_dirs, hold_sampling.view_dirs
        self.description = f"synthetic {args.material} {args.size}x{args.size}, {args.sampling}"

    def _fallback(self, args):
        from trainer.core.sampling import parse_spec
        self.kind = "random-smooth"
        s = parse_spec(args.sampling)
        rng = np.random.default_rng(0)
        perm = rng.permutation(s.n_configs)
        n_hold = int(round(args.holdout * s.n_configs))
        self.hold_idx, self.train_idx = np.sort(perm[:n_hold]), np.sort(perm[n_hold:])
        L, V = s.light_dirs, s.view_dirs
        feats = np.concatenate([L, V, L * V, (L + V) ** 2], 1)
        coef = rng.normal(size=(args.size * args.size, feats.shape[1], 3)).astype(np.float32)
        vals = np.tanh(np.einsum("tfk,cf->tck", coef, feats.astype(np.float32)))
        vals = (vals - vals.mean(1, keepdims=True)) / (vals.std(1, keepdims=True) + 1e-6)
        vals = vals.reshape(args.size, args.size, -1, 3).astype(np.float32)
        self.train = np.ascontiguousarray(vals[:, :, self.train_idx])
        self.hold = np.ascontiguousarray(vals[:, :, self.hold_idx])
        self.dataset_bytes = vals.nbytes
        del vals
        self.train_sampling = s.subset(self.train_idx)
        self.light_train, self.view_train = L[self.train_idx], V[self.train_idx]
        self.light_hold, self.view_hold = L[self.hold_idx], V[self.hold_idx]
        self.whitening = None
        self.dataset = None
        self.prepare_s = 0.0
        self.description = f"random smooth {args.size}x{args.size}, {args.sampling}"


class HeldOutSubset:
    """A fixed random subset of held-out samples with whitened and linear ground truth."""

    def __init__(self, data: Data, n: int, seed: int = 7):
        H, W, Cv, _ = data.hold.shape
        rng = np.random.default_rng(seed)
        n = min(n, H * W * Cv)
        self.t = rng.integers(0, H * W, size=n)
        self.c = rng.integers(0, Cv, size=n)
        self.whitened = data.hold.reshape(H * W, Cv, 3)[self.t, self.c].astype(np.float64)
        self.linear = None
        if data.dataset is not None:
            self.linear = data.dataset.values(self.t, data.hold_idx[self.c]).astype(np.float64)
        self.data = data

    def rmse(self, pred_whitened: np.ndarray) -> dict:
        out = {"rmse_whitened": float(np.sqrt(np.mean((pred_whitened - self.whitened) ** 2)))}
        if self.linear is not None and self.data.whitening is not None:
            from trainer.core.preprocess import Whitening
            W = self.data.train.shape[1]
            ty, tx = self.t // W, self.t % W
            wh = Whitening(self.data.whitening.mean[ty, tx], self.data.whitening.std[ty, tx])
            lin = wh.inverse(pred_whitened[:, None, :])[:, 0, :].astype(np.float64)
            out["rmse_linear"] = float(np.sqrt(np.mean((lin - self.linear) ** 2)))
        return out


def pca_baseline(data: Data, sub: HeldOutSubset, k: int) -> dict:
    from trainer.core.interpolate import Interpolator
    from trainer.fitting.pca import fit_pca
    t = time.perf_counter()
    model = fit_pca(data.train, k, seed=0)
    fit_s = time.perf_counter() - t
    interp = Interpolator(data.train_sampling)
    idx, w = interp.weights(data.light_hold, data.view_hold)            # (Cv, 9)
    mean_h = np.einsum("nm,nmc->nc", w, model.mean.astype(np.float64)[idx])
    basis_h = np.einsum("nm,knmc->knc", w, model.basis.astype(np.float64)[:, idx])
    coeffs = model.coeffs.reshape(-1, k).astype(np.float64)
    pred = mean_h[sub.c] + np.einsum("nk,knc->nc", coeffs[sub.t], basis_h[:, sub.c])
    res = sub.rmse(pred)
    H, W, C, _ = data.train.shape
    C_all = C + data.hold.shape[2]
    shared = k * C * 3 + C * 3
    res.update(fit_s=fit_s, coefficients=shared + H * W * (k + 6), input=H * W * C_all * 3)
    return res


def neural_eval(result, data: Data, sub: HeldOutSubset) -> dict:
    from trainer.training.models import direction_features
    dec = Decoder.from_weights(result.decoder)
    H, W, k = result.latents.shape
    lat = torch.from_numpy(result.latents.reshape(-1, k))
    dirs = direction_features(data.light_hold, data.view_hold)
    preds = []
    with torch.no_grad():
        for s in range(0, sub.t.size, 65536):
            t = torch.from_numpy(sub.t[s:s + 65536])
            c = torch.from_numpy(sub.c[s:s + 65536])
            preds.append(dec(torch.cat([lat[t], dirs[c]], 1)).double().numpy())
    res = sub.rmse(np.concatenate(preds))
    C_all = data.train.shape[2] + data.hold.shape[2]
    res.update(coefficients=result.decoder.n_parameters + H * W * (k + 6), input=H * W * C_all * 3)
    return res


def first_time_below(history, target_mse):
    for seconds, step, _train, val in history:
        if val is not None and val <= target_mse:
            return seconds, step
    return None


# -- runs ----------------------------------------------------------------------------------------
def batch_sweep(data: Data, sizes, seconds: float, threads) -> list[dict]:
    rows = []
    for b in sizes:
        cfg = NeuralConfig(batch_size=b, max_minutes=seconds / 60.0, progress=False, threads=threads,
                           val_every=10 ** 9)
        r = fit_neural(data.train, data.light_train, data.view_train, cfg)
        sps = r.stats["samples_per_s"]
        rows.append({"batch_size": b, "samples_per_s": sps,
                     "gflops": 6 * r.stats["decoder_parameters"] * sps / 1e9, "steps": r.stats["steps"]})
    return rows


def run_mode(data: Data, args, mode: str, minutes: float, progress: bool):
    cfg = NeuralConfig(mode=mode, max_minutes=minutes, progress=progress, threads=args.threads,
                       val_every=args.val_every, val_samples=args.val_samples,
                       early_stopping_patience=None, seed=args.seed)
    if args.batch_size:
        cfg.batch_size = args.batch_size
    if args.lr:
        cfg.lr = args.lr
    if args.precision:
        cfg.precision = args.precision
    t = time.perf_counter()
    r = fit_neural(data.train, data.light_train, data.view_train, cfg,
                   val=(data.hold, data.light_hold, data.view_hold))
    return r, time.perf_counter() - t


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--minutes", type=float, default=10.0, help="training time budget per run")
    p.add_argument("--size", type=int, default=64, help="texels per side")
    p.add_argument("--sampling", default="ubo2014", help="sampling spec (trainer.core.sampling.parse_spec)")
    p.add_argument("--material", default="fabric")
    p.add_argument("--holdout", type=float, default=0.2)
    p.add_argument("--k", type=int, default=8)
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--batch-size", type=int, default=None)
    p.add_argument("--lr", type=float, default=None)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--precision", default=None, choices=["auto", "fp32", "bf16"])
    p.add_argument("--val-every", type=int, default=100)
    p.add_argument("--val-samples", type=int, default=65536)
    p.add_argument("--eval-samples", type=int, default=1_000_000)
    p.add_argument("--compare-modes", action="store_true", help="also train the encoder mode, same budget")
    p.add_argument("--batch-sweep", default="", help="comma-separated batch sizes to time (e.g. 4096,16384)")
    p.add_argument("--sweep-seconds", type=float, default=8.0)
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--cache", default="", help="folder to cache the prepared arrays in (skips preparation)")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)

    threads = configure_torch_threads(args.threads)
    report: dict = {"threads": threads, "torch": torch.__version__, "minutes": args.minutes}
    report["gemm_gflops_before"] = gemm_gflops()
    report["gemm_bf16_gflops_before"] = gemm_gflops(precision="bf16")
    data = Data(args)
    report["data"] = {"kind": data.kind, "description": data.description, "train_shape": list(data.train.shape),
                      "holdout_shape": list(data.hold.shape), "dataset_float32_bytes": data.dataset_bytes,
                      "prepare_s": round(data.prepare_s, 1), "cached": data.cached}
    report["memory"] = {"after_data": (rss_bytes(), peak_rss_bytes())}
    sub = HeldOutSubset(data, args.eval_samples)
    try:
        report["pca"] = pca_baseline(data, sub, args.k)
    except ImportError as exc:
        report["pca"] = {"error": f"PCA baseline unavailable: {exc}"}
    report["memory"]["after_pca"] = (rss_bytes(), peak_rss_bytes())
    if args.batch_sweep:
        report["batch_sweep"] = batch_sweep(data, [int(b) for b in args.batch_sweep.split(",")],
                                            args.sweep_seconds, args.threads)
    modes = ["autodecoder", "encoder"] if args.compare_modes else [NeuralConfig().mode]
    report["runs"] = {}
    for mode in modes:
        result, wall = run_mode(data, args, mode, args.minutes, not args.no_progress)
        st = result.stats
        ev = neural_eval(result, data, sub)
        sps = st["samples_per_s"]
        gflops = 6 * st["decoder_parameters"] * sps / 1e9
        run = {"precision": st["precision"], "steps": st["steps"], "epochs": st["epochs"],
               "seconds": st["seconds"], "wall_s": wall,
               "samples_per_s": sps, "train_gflops": gflops, "batch_size": st["batch_size"],
               "best_val_mse": st["best_val_loss"], "history": st["history"], **ev}
        pca = report.get("pca", {})
        if "rmse_whitened" in pca:
            target = pca["rmse_whitened"] ** 2
            run["reach_pca"] = first_time_below(st["history"], target)
            run["reach_0.8_pca"] = first_time_below(st["history"], (0.8 ** 2) * target)
        report["runs"][mode] = run
        report["memory"][f"after_{mode}"] = (rss_bytes(), peak_rss_bytes())
    report["gemm_gflops_after"] = gemm_gflops()
    report["gemm_bf16_gflops_after"] = gemm_gflops(precision="bf16")
    report["peak_rss_bytes"] = peak_rss_bytes()
    print_table(report)
    if args.json:
        print(json.dumps(report, default=float))
    return 0


def print_table(r: dict) -> None:
    out = sys.stderr if "--json" in sys.argv else sys.stdout
    gemm_rate = {"fp32": max(r["gemm_gflops_before"], r["gemm_gflops_after"]),
                 "bf16": max(r.get("gemm_bf16_gflops_before", 0.0), r.get("gemm_bf16_gflops_after", 0.0))}
    gemm = gemm_rate["fp32"]
    d = r["data"]
    w = lambda s="": print(s, file=out)  # noqa: E731
    w(f"# bench_neural: {d['description']} ({d['kind']}), train {d['train_shape']}, held out {d['holdout_shape']}")
    w(f"torch {r['torch']}, {r['threads']} threads, budget {r['minutes']:g} min per run, prepare {d['prepare_s']} s")
    w(f"fp32 GEMM (torch.mm 2048^2): {r['gemm_gflops_before']:.1f} GFLOP/s before, "
      f"{r['gemm_gflops_after']:.1f} after; bf16 (autocast): {r.get('gemm_bf16_gflops_before', 0):.1f} before, "
      f"{r.get('gemm_bf16_gflops_after', 0):.1f} after. '/ GEMM' divides by the GEMM rate of the run's own precision")
    w()
    pca = r.get("pca", {})
    w("| method | steps | samples/s | train GFLOP/s | / GEMM | held-out RMSE (whitened) | RMSE (linear) "
      "| coefficients | compression | t to PCA RMSE | t to 0.8 PCA |")
    w("|---|---|---|---|---|---|---|---|---|---|---|")
    if "rmse_whitened" in pca:
        w(f"| PCA({8}) + barycentric | - | - | - | - | {pca['rmse_whitened']:.4f} | "
          f"{pca.get('rmse_linear', float('nan')):.5f} | {pca['coefficients']:,} | "
          f"{pca['input'] / pca['coefficients']:.1f} | - | - |")
    for mode, run in r["runs"].items():
        reach = run.get("reach_pca")
        reach8 = run.get("reach_0.8_pca")
        lin = run.get("rmse_linear", float("nan"))
        w(f"| Neural(8) {mode} {run['precision']} | {run['steps']:,} | {run['samples_per_s']:,.0f} | "
          f"{run['train_gflops']:.1f} | "
          f"{run['train_gflops'] / (gemm_rate.get(run['precision']) or gemm):.2f} | {run['rmse_whitened']:.4f} | "
          f"{lin:.5f} | "
          f"{run['coefficients']:,} | {run['input'] / run['coefficients']:.1f} | "
          f"{f'{reach[0]:.0f} s' if reach else 'no'} | {f'{reach8[0]:.0f} s' if reach8 else 'no'} |")
    for row in r.get("batch_sweep", []):
        w(f"batch {row['batch_size']:>6}: {row['samples_per_s']:>10,.0f} samples/s, {row['gflops']:.1f} GFLOP/s "
          f"({row['gflops'] / gemm:.2f} of GEMM)")
    w()
    for mode, run in r["runs"].items():
        pts = [(h[0], math.sqrt(h[3])) for h in run["history"] if h[3] is not None]
        stride = max(1, len(pts) // 12)
        shown = pts[::stride] + ([pts[-1]] if pts and (len(pts) - 1) % stride else [])
        w(f"{mode} held-out RMSE (whitened, val subset) over time: " + ", ".join(f"{s:.0f}s {e:.4f}" for s, e in shown))
    if "rmse_whitened" in pca and r["runs"]:
        neural = next(iter(r["runs"].values()))
        w(f"Neural/PCA held-out RMSE (whitened): {neural['rmse_whitened'] / pca['rmse_whitened']:.3f}; "
          f"compression Neural/PCA: {(pca['coefficients'] / neural['coefficients']):.1f} x")
    w(f"peak memory {r['peak_rss_bytes'] / 2**20:,.0f} MiB = {r['peak_rss_bytes'] / d['dataset_float32_bytes']:.2f} x "
      f"the dataset's float32 size ({d['dataset_float32_bytes'] / 2**20:,.0f} MiB); "
      + ", ".join(f"{k}: rss {a / 2**20:,.0f} / peak {b / 2**20:,.0f} MiB" for k, (a, b) in r["memory"].items()))


if __name__ == "__main__":
    raise SystemExit(main())
