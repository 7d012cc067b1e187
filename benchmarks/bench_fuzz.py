# SPDX-License-Identifier: GPL-3.0-or-later
"""Fuzz every BTF reader: seeded mutations of small valid files, 10,000 cases per format by default.

    python benchmarks/bench_fuzz.py [--cases 10000] [--seed 0] [--formats dfmf bdi ...] [--json out.json]

The corpus, the mutators and the per-case contract are in tests/robustness/test_fuzz_readers.py (the tests run a
200-case subset of the same generator): only BTFFormatError may escape ``open_btf`` + reading,
within 2 s per case and a tracemalloc peak below 64 MB (MERL: 4 x its 35 MB file size). Each format runs
in its own child process, so a crash in a native decoder (OpenEXR, zlib, Pillow) is reported as such
instead of ending the run. Prints a table: format, cases, outcomes by type, max time, max memory.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "tests"))
sys.path.insert(0, os.path.join(ROOT, "tests", "robustness"))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.join(ROOT, "benchmarks"))

import bench_output  # noqa: E402


def child(fmt: str, cases: int, seed: int, workdir: str) -> None:
    import warnings

    warnings.simplefilter("ignore", RuntimeWarning)
    import test_fuzz_readers as fz
    t0 = time.perf_counter()
    res = fz.fuzz_format(fmt, cases, workdir, seed=seed)
    res["wall_s"] = time.perf_counter() - t0
    print(json.dumps(res))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", type=int, default=10000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--formats", nargs="*", default=None)
    ap.add_argument("--json", default=None, help="write all results (with the first failures) here")
    ap.add_argument("--child", nargs=3, metavar=("FMT", "CASES", "WORKDIR"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        child(args.child[0], int(args.child[1]), args.seed, args.child[2])
        return 0
    import test_fuzz_readers as fz
    formats = args.formats or list(fz.FORMATS)
    rows = []
    keep = tempfile.mkdtemp(prefix="nbtf_fuzz_")
    print(f"fuzzing {len(formats)} formats x {args.cases} cases (seed {args.seed}); failing inputs kept in {keep}",
          file=sys.stderr)
    for fmt in formats:
        t0 = time.perf_counter()
        proc = subprocess.run([sys.executable, os.path.abspath(__file__), "--seed", str(args.seed), "--child", fmt,
                               str(args.cases), keep], capture_output=True, text=True, cwd=ROOT,
                              env=dict(os.environ, OMP_NUM_THREADS="1"))
        if proc.returncode != 0:
            res = {"format": fmt, "cases": args.cases, "counts": {f"CRASH rc={proc.returncode}": 1},
                   "max_seconds": float("nan"), "max_peak_bytes": 0, "memory_bound": 0,
                   "failures": [{"stderr": proc.stderr[-2000:]}], "wall_s": time.perf_counter() - t0}
        else:
            res = json.loads(proc.stdout.strip().splitlines()[-1])
        rows.append(res)
        print(f"  {fmt}: {res['counts']} in {res['wall_s']:.1f} s", file=sys.stderr, flush=True)

    print("\n| format | cases | ok | BTFFormatError (assets: AssetError) | non-finite -> prepare error | known bugs | "
          "other | max time (ms) | max peak (MB) | bound (MB) |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    total_bad = 0
    for r in rows:
        c = dict(r["counts"])
        ok = c.pop("ok", 0)
        fe = c.pop("BTFFormatError", 0) + c.pop("AssetError", 0)
        nf = c.pop("nonfinite->prepare:BTFFormatError", 0)
        known = {k: v for k, v in c.items() if k.startswith("known:")}
        other = {k: v for k, v in c.items() if not k.startswith("known:")}
        bad = [f for f in r["failures"] if not str(f.get("outcome", "")).startswith("known:")]
        total_bad += len(bad) + sum(other.values())
        print(f"| {r['format']} | {r['cases']} | {ok} | {fe} | {nf} | "
              f"{', '.join(f'{k[6:]} {v}' for k, v in known.items()) or 0} | "
              f"{', '.join(f'{k} {v}' for k, v in other.items()) or 0} | {1000 * r['max_seconds']:.1f} | "
              f"{r['max_peak_bytes'] / 2 ** 20:.2f} | {r['memory_bound'] / 2 ** 20:.0f} |")
    if args.json:
        bench_output.write_json(args.json, rows, indent=1)
    print(f"\nunexpected failures (other exceptions, time or memory bound): {total_bad}")
    return 1 if total_bad else 0


if __name__ == "__main__":
    sys.exit(main())
