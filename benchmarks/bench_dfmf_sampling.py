"""Random (texel, configuration) sampling from a factorised UBO2014-like DFMF file, never expanded.

Synthesizes a 64 x 64 texel DFMF file with the UBO2014 151 x 151 sampling (22,801
configurations), colour model 11 and rank 16 per channel, built directly from factors
(a smooth luminance model plus random detail), reads it lazily and draws 10 M random
samples in batches. Prints file size, factor memory, expanded tensor size, time,
samples/s, peak memory and peak / expanded.

    .venv/bin/python benchmarks/bench_dfmf_sampling.py [--samples N] [--batch N] [--rank K]
"""

from __future__ import annotations

import argparse
import os
import pathlib
import resource
import sys
import tempfile
import time
import tracemalloc

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

from trainer.core.sampling import AngularSampling  # noqa: E402
from trainer.formats.bonn import read_bonn, write_dfmf_factors  # noqa: E402


def synth_factors(sampling: AngularSampling, h: int, w: int, rank: int, seed: int = 0):
    """Colour model 11 factors: c0 = log luminance, c1/c2 = chroma ratios, each of rank ``rank``."""
    rng = np.random.default_rng(seed)
    cos_l = np.cos(sampling.light_theta)
    cos_v = np.cos(sampling.view_theta)
    half = sampling.light_dirs + sampling.view_dirs
    cos_h = half[:, 2] / np.linalg.norm(half, axis=1)
    smooth = np.stack([np.ones_like(cos_l), np.log(cos_l + 0.05), 20.0 * (cos_h - 1.0), cos_v], axis=1)
    factors = []
    for c in range(3):
        u = np.empty((sampling.n_configs, rank))
        u[:, :4] = smooth
        u[:, 4:] = 0.05 * rng.standard_normal((sampling.n_configs, rank - 4))
        sxv = 0.1 * rng.standard_normal((h * w, rank))
        if c == 0:
            sxv[:, 0] += np.log(0.3)             # mean luminance 0.3
            sxv[:, 1] += 1.0
            sxv[:, 2] = 0.3 + 0.2 * rng.random(h * w)   # per-texel specular strength
        else:
            sxv[:, 0] += 0.05 * (1 if c == 1 else -1)
            sxv[:, 1:] *= 0.1
        factors.append((None, u.astype(np.float32), sxv.astype(np.float32)))
    return factors


def fmt_bytes(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if abs(n) < 1024 or unit == "GiB":
            return f"{n:.1f} {unit}" if unit != "B" else f"{int(n)} B"
        n /= 1024
    return f"{n:.1f} GiB"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=10_000_000)
    ap.add_argument("--batch", type=int, default=1_000_000)
    ap.add_argument("--rank", type=int, default=16)
    ap.add_argument("--size", type=int, default=64)
    args = ap.parse_args(argv)

    sampling = AngularSampling.ubo2014()
    h = w = args.size
    with tempfile.TemporaryDirectory() as tmp:
        path = pathlib.Path(tmp) / f"synth_W{w}xH{h}_L151xV151.btf"
        t0 = time.perf_counter()
        write_dfmf_factors(path, sampling, h, w, synth_factors(sampling, h, w, args.rank), color_model=11)
        t_write = time.perf_counter() - t0
        file_size = os.path.getsize(path)

        rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
        tracemalloc.start()
        t0 = time.perf_counter()
        ds = read_bonn(path)
        t_open = time.perf_counter() - t0
        rng = np.random.default_rng(0)
        done, checksum, non_finite = 0, 0.0, 0
        t0 = time.perf_counter()
        while done < args.samples:
            n = min(args.batch, args.samples - done)
            _, _, vals = ds.sample(n, rng)
            checksum += float(vals.sum(dtype=np.float64))
            non_finite += int(vals.size - np.count_nonzero(np.isfinite(vals)))
            done += n
        t_sample = time.perf_counter() - t0
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        rss_delta = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 - rss0

    rows = [
        ("texels x configs", f"{h} x {w} x {ds.n_configs} (rank {args.rank}/channel, colour model 11)"),
        ("file size", fmt_bytes(file_size)),
        ("factor memory", fmt_bytes(ds.factor_nbytes)),
        ("expanded tensor (float32)", fmt_bytes(ds.nbytes_expanded)),
        ("write (factors) / open", f"{t_write:.2f} s / {t_open:.3f} s"),
        ("samples", f"{done:,} in batches of {args.batch:,}"),
        ("sampling time", f"{t_sample:.2f} s"),
        ("samples/s", f"{done / t_sample:,.0f}"),
        ("peak traced memory (tracemalloc)", fmt_bytes(peak)),
        ("max RSS increase (ru_maxrss)", fmt_bytes(rss_delta)),
        ("peak traced / expanded", f"{peak / ds.nbytes_expanded:.4f}"),
        ("mean value / non-finite", f"{checksum / (3 * done):.4f} / {non_finite}"),
    ]
    width = max(len(k) for k, _ in rows)
    print(f"{'quantity':<{width}}  value")
    print(f"{'-' * width}  {'-' * 40}")
    for k, v in rows:
        print(f"{k:<{width}}  {v}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
