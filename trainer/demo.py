"""``python -m trainer demo``: the whole job on the embedded default, end to end.

Synthesize a sample BTF (woven fabric, closed-form ground truth), fit PCA and a
neural BTF on 80 % of its configurations, evaluate both on all of them (the
held-out ones test interpolation), tabulate and plot, then build the Blender
material and render the comparison with ``render_cmp.py`` (bpy module), and
print where the report is. Each step runs the same command a user would type,
as a subprocess, so the demo exercises the real CLI.
"""

from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys
import time

from .errors import UsageError
from .progress import say

ROOT = pathlib.Path(__file__).resolve().parent.parent


def _run(cmd: list[str], log: pathlib.Path) -> str:
    say("$ " + " ".join(cmd))
    t0 = time.perf_counter()
    with open(log, "a", encoding="utf-8") as lf:
        lf.write("$ " + " ".join(cmd) + "\n")
        lf.flush()
        proc = subprocess.run(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=lf, text=True)
    if proc.returncode != 0:
        raise UsageError(f"demo step failed (exit {proc.returncode}): {' '.join(cmd)}; see {log}")
    say(f"  done in {time.perf_counter() - t0:.1f} s")
    return proc.stdout


def run_demo(out: pathlib.Path, size: int, sampling: str, minutes: float, render: bool, samples: int,
             resolution: str = "256x192") -> dict:
    out.mkdir(parents=True, exist_ok=True)
    log = out / "demo.log"
    log.write_text("")
    py = sys.executable
    src = out / "fabric_btf"
    _run([py, "-m", "trainer", "synth", str(src), "--material", "fabric", "--size", str(size),
          "--sampling", sampling, "--seed", "0", "--overwrite", "--json"], log)
    assets = {}
    for label, extra in (("pca8", ["--method", "pca", "--latent", "8"]),
                         ("pca16", ["--method", "pca", "--latent", "16"]),
                         ("neural8", ["--method", "neural", "--latent", "8", "--max-minutes", str(minutes)])):
        path = out / f"{label}.nbtf"
        _run([py, "-m", "trainer", "fit", str(src), str(path), *extra, "--holdout", "0.2", "--seed", "0",
              "--overwrite", "--json"], log)
        assets[label] = path
    evals = {}
    for label, path in assets.items():
        evals[label] = json.loads(_run([py, "-m", "trainer", "eval", str(path), str(src), "--json"], log))
    _run([py, "-m", "trainer", "compare", *map(str, assets.values()), "--src", str(src),
          "--markdown", str(out / "table.md"), "--plot", str(out / "error_vs_compression.png")], log)
    report = {"source": str(src), "assets": {k: str(v) for k, v in assets.items()}, "eval": evals,
              "table": str(out / "table.md"), "plot": str(out / "error_vs_compression.png")}
    if render:
        render_dir = out / "render"
        _run([py, str(ROOT / "render_cmp.py"), "--", "--src", str(src),
              *[a for p in assets.values() for a in ("--asset", str(p))],
              "--samples", str(samples), "--resolution", resolution, "--out", str(render_dir)], log)
        report["render_report"] = str(render_dir / "report.md")
    (out / "demo.json").write_text(json.dumps(report, indent=2))
    return report


def cmd_demo(args) -> int:
    render = not args.no_render
    if render and not (ROOT / "render_cmp.py").exists():
        say("render_cmp.py not found: skipping the render comparison")
        render = False
    report = run_demo(pathlib.Path(args.out).resolve(), args.size, args.sampling, args.minutes, render,
                      args.samples, args.resolution)
    say("")
    say(open(report["table"], encoding="utf-8").read())
    where = report.get("render_report", report["table"])
    print(f"Report: {where}")
    return 0


def add_subcommand(sub) -> None:
    d = sub.add_parser("demo", help="synthesize, fit neural and PCA, render the comparison, print the report")
    d.add_argument("--out", default=os.path.join(os.getcwd(), "demo_out"))
    d.add_argument("--size", type=int, default=32, help="texels per side of the synthetic fabric")
    d.add_argument("--sampling", default="ubo2014:every=3", help="angular sampling spec of the synthetic BTF")
    d.add_argument("--minutes", type=float, default=3.0, help="neural training budget")
    d.add_argument("--samples", type=int, default=16, help="render samples per pixel")
    d.add_argument("--resolution", default="256x192", help="render size WxH")
    d.add_argument("--no-render", action="store_true", help="skip the Blender render comparison")
    d.set_defaults(func=cmd_demo)
