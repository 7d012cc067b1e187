# SPDX-License-Identifier: GPL-3.0-or-later
"""The add-on's "Set Up Trainer", for real, end to end (not a test: it installs torch, minutes).

Into a temporary folder (or ``--folder``): the same plan the button runs (``blender_addon/trainer_setup.py``:
``BASE -m venv``, ``pip install`` of trainer/requirements.txt with torch==2.13.0), with the panel's progress
printed as lines; then the check the panel shows, and a tiny ``python -m trainer synth`` + ``fit --method
neural`` with the new interpreter. Prints the time of each stage and the size of the virtual environment.

    .venv/bin/python benchmarks/run_trainer_setup.py [--base-python python3] [--keep]

pip takes its packages from its configured indexes (on the project's build machine torch 2.13.0 lies on
local disk; elsewhere it is downloaded from PyPI).
"""

from __future__ import annotations

import argparse
import os
import pathlib
import shutil
import subprocess
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))


def folder_size(path: pathlib.Path) -> int:
    total = 0
    for dirpath, _dirs, files in os.walk(path):
        for name in files:
            p = os.path.join(dirpath, name)
            if not os.path.islink(p):
                total += os.path.getsize(p)
    return total


def run_trainer(python: str, *args: str) -> float:
    t0 = time.monotonic()
    env = dict(os.environ, PYTHONPATH=str(ROOT), OMP_NUM_THREADS=os.environ.get("OMP_NUM_THREADS", "2"))
    r = subprocess.run([python, "-m", "trainer", *args], cwd=ROOT, env=env, capture_output=True, text=True,
                       timeout=900)
    if r.returncode != 0:
        print(r.stdout[-2000:], r.stderr[-4000:], sep="\n")
        raise SystemExit(f"python -m trainer {args[0]} failed with the set-up interpreter (exit {r.returncode})")
    return time.monotonic() - t0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--folder", help="where to create the venv (default: a temporary folder, removed after)")
    ap.add_argument("--base-python", default=sys.executable, help="the interpreter the venv is made from")
    ap.add_argument("--keep", action="store_true", help="keep the temporary folder")
    ap.add_argument("--upgrade-pip", action="store_true")
    args = ap.parse_args(argv)

    import bpy_scene  # noqa: PLC0415 (the extension as a package; trainer_setup needs no bpy)
    ts = bpy_scene.load("blender_addon.trainer_setup")

    tmp = None
    if args.folder:
        folder = pathlib.Path(args.folder)
    else:
        tmp = pathlib.Path(tempfile.mkdtemp(prefix="nbtf_setup_"))
        folder = tmp / ts.VENV_NAME
    plan = ts.plan_setup(folder, base_python=args.base_python, upgrade_pip=args.upgrade_pip)
    print(f"base python {plan.base_python}; venv {plan.folder}")
    for step in plan.steps:
        print(f"  step {step.name}: {' '.join(step.argv)}")
    problem = ts.preflight(plan)
    if problem:
        raise SystemExit(f"preflight: {problem}")

    t0 = time.monotonic()
    runner = ts.SetupRunner(plan).start()
    last = ("", "")
    while True:
        st = runner.wait(2.0)
        if (st.step, st.message) != last:
            print(f"  [{st.elapsed_s:6.1f} s] {st.fraction * 100:5.1f} %  {st.step}: {st.message}", flush=True)
            last = (st.step, st.message)
        if st.finished:
            break
    setup_s = time.monotonic() - t0
    if st.state != ts.DONE:
        print("\n".join(st.tail[-15:]))
        raise SystemExit(f"set-up {st.state}: {st.error}")
    size = folder_size(plan.folder)

    t1 = time.monotonic()
    check = ts.check_interpreter(st.python)
    check_s = time.monotonic() - t1
    print(f"check: {check.one_line()} ({check_s:.1f} s)")
    if not check.ok:
        raise SystemExit("the check after the set-up is not ok")

    work = pathlib.Path(tempfile.mkdtemp(prefix="nbtf_setup_fit_"))
    synth_s = run_trainer(st.python, "synth", str(work / "fabric"), "--size", "8", "--sampling", "ubo2014:every=8")
    fit_s = run_trainer(st.python, "fit", str(work / "fabric"), str(work / "fabric.nbtf"), "--method", "neural",
                        "--latent", "4", "--layers", "1", "--width", "8", "--max-minutes", "0.1", "--seed", "0")
    ok = (work / "fabric.nbtf" / "manifest.json").is_file() or any((work / "fabric.nbtf").glob("*.json"))
    shutil.rmtree(work, ignore_errors=True)

    print(f"set-up {setup_s:.1f} s (venv + pip install), venv size {size / 1e6:.0f} MB, check {check_s:.1f} s, "
          f"synth {synth_s:.1f} s, fit --method neural --max-minutes 0.1 {fit_s:.1f} s: "
          f"{'asset written' if ok else 'NO ASSET'}")
    if tmp is not None and not args.keep:
        shutil.rmtree(tmp, ignore_errors=True)
    elif tmp is not None:
        print(f"kept {tmp}")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
