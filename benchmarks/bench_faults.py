# SPDX-License-Identifier: GPL-3.0-or-later
"""kill -9 the trainer at random points and resume from its checkpoint; kill -9 asset writes.

    python benchmarks/bench_faults.py [--kills 12] [--steps 4000] [--seed 7] [--write-kills 30] [--size 512]

1. Trainer: the fit of tests/robustness/test_faults.py (``run_fit``: the CLI's ``fit_asset`` + ``write_asset``
   with ``--method neural --checkpoint CK --seed S``, a step budget ``max_steps`` and a checkpoint every
   0.25 s, one torch thread) on a tiny image-folder BTF. A reference runs uninterrupted; then the same fit
   is killed with SIGKILL ``--kills`` times at random points (most a random 0..2 s after the new process
   wrote its first checkpoint, a quarter blind, at a random time from the process start: imports, reading
   the source, training, checkpoint writes) and resumed each time. Reported: the checkpoint step at
   each kill, the redone steps, and the max |difference| of latents and decoder weights against the
   reference (tolerance 1e-5; bitwise equality expected with one thread).
2. Assets: a process writing a ``--size`` x ``--size`` texel asset (k = 12, float EXR) is killed at a
   random time during ``write_asset``, ``--write-kills`` times, half with ``overwrite=True`` over a previous
   asset; after each kill the destination must be absent (or the previous asset) or read back completely.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import sys
import tempfile
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "tests"))
sys.path.insert(0, os.path.join(ROOT, "tests", "robustness"))
sys.path.insert(0, ROOT)
os.environ.setdefault("OMP_NUM_THREADS", "1")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--kills", type=int, default=12)
    ap.add_argument("--steps", type=int, default=4000)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--write-kills", type=int, default=30)
    ap.add_argument("--size", type=int, default=512)
    args = ap.parse_args(argv)
    import test_faults as tf

    tmp = pathlib.Path(tempfile.mkdtemp(prefix="nbtf_faults_"))
    src = tf.make_source(tmp / "src")
    driver = tf.write_driver(tmp)
    rng = np.random.default_rng(args.seed)
    ok = True

    print(f"## trainer kill -9 / resume ({args.steps} steps, seed {args.seed})\n")
    t0 = time.perf_counter()
    tf.fit_once(driver, src, tmp / "ref.nbtf", tmp / "ref.ckpt", args.seed, args.steps)
    t_ref = time.perf_counter() - t0
    t0 = time.perf_counter()
    res = tf.fit_with_kills(driver, src, tmp / "killed.nbtf", tmp / "killed.ckpt", args.seed, args.steps,
                            kills=args.kills, rng=rng, max_delay=2.0, blind_fraction=0.25,
                            log=lambda m: print("  " + m, flush=True))
    t_killed = time.perf_counter() - t0
    cmp = tf.compare_assets(tmp / "ref.nbtf", tmp / "killed.nbtf")
    steps = [s for s in res["checkpoint_steps_at_kills"] if s is not None]
    half = sum(1 for s in res["checkpoint_steps_at_kills"] if s == -1)
    ok &= res["kills"] >= args.kills and half == 0
    ok &= cmp["max_abs_latents"] <= tf.RESUME_ATOL and cmp["max_abs_weights"] <= tf.RESUME_ATOL
    ok &= cmp["steps"] == (args.steps, args.steps)
    print("\n| kills | blind kills | unreadable checkpoints | final steps (ref, killed) | max abs diff latents | "
          "max abs diff weights | wall uninterrupted (s) | wall with kills (s) |")
    print("|---|---|---|---|---|---|---|---|")
    print(f"| {res['kills']} | {res['blind_kills']} | {half} | {cmp['steps']} | {cmp['max_abs_latents']:.3g} | "
          f"{cmp['max_abs_weights']:.3g} | {t_ref:.1f} | {t_killed:.1f} |")
    print(f"\ncheckpoint steps at the kills: {steps}")

    print(f"\n## kill -9 during write_asset ({args.size} x {args.size} texels, k = 12, float)\n")
    w1 = tf.kill_during_write(tmp / "w_new", args.write_kills // 2, args.size, rng) if (tmp / "w_new").mkdir() is None \
        else None
    w2 = tf.kill_during_write(tmp / "w_over", args.write_kills - args.write_kills // 2, args.size, rng,
                              overwrite=True) if (tmp / "w_over").mkdir() is None else None
    print("| mode | kills during the write | finished before the kill | destination absent | complete new | "
          "complete old | temp folders left | write time (s) |")
    print("|---|---|---|---|---|---|---|---|")
    for mode, w in (("new destination", w1), ("overwrite", w2)):
        print(f"| {mode} | {w['kills']} | {w['finished']} | {w['absent']} | {w['complete_new']} | "
              f"{w['complete_old']} | {w['leftover_tmp']} | {w['write_seconds']:.2f} |")
    print(f"\nall checks passed: {bool(ok)} (half assets: 0 by construction of the check; any would have "
          "raised)")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
