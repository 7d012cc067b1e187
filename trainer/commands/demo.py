"""``python -m trainer demo``: the whole job on the embedded default, end to end.

Synthesize a sample BTF (woven fabric, closed-form ground truth), fit PCA and a
neural BTF on 80 % of its configurations, evaluate each on all of them in every
mode it renders in (the neural asset: exact key lights, closure mode and the
closure node group; the held-out ones test interpolation) with one ``compare``,
which tabulates and plots, then build the Blender
material and render the comparison with ``render_cmp.py`` (bpy module), and
print where the report is. Each step runs the same command a user would type,
as a subprocess, so the demo exercises the real CLI.

Progress: every stage's output streams to the terminal as it comes (and to
``demo.log``); the fits run with ``--progress-jsonl``, shown as one line per
validation check and at least every ``PROGRESS_EVERY_S``; a stage silent for
``HEARTBEAT_S`` gets a "still running" line. The neural budget is in steps
(``--steps``, ``--lobe-steps``), so the figures reproduce on any machine with
the same thread count; ``--minutes`` is only a safety cap.
"""

from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys
import threading
import time

from ..core.errors import UsageError
from ..core.progress import parse_event, say

ROOT = pathlib.Path(__file__).resolve().parents[2]   # the repository root (this file is trainer/commands/demo.py)
PROGRESS_EVERY_S = 5.0   # a training progress line at least this often (and at every validation check)
HEARTBEAT_S = 10.0       # a silent stage says it is still running after this long
DEMO_STEPS, DEMO_LOBE_STEPS = 500, 2000   # about 2.5 + 1 min on 2 cores (README "What make demo shows")


def format_progress(event: dict) -> str:
    """One terminal line of a ``--progress-jsonl`` progress event."""
    parts = [f"{100.0 * float(event.get('fraction') or 0.0):3.0f} %", str(event.get("message") or "training")]
    if event.get("step") is not None:
        parts.append(f"step {event['step']:,}" + (f"/{event['total']:,}" if event.get("total") else ""))
    if event.get("psnr_db") is not None:
        parts.append(f"PSNR {float(event['psnr_db']):.1f} dB ({event.get('psnr_split') or 'validation'})")
    if event.get("eta_s") is not None:
        parts.append(f"~{float(event['eta_s']):.0f} s left")
    return "  " + ", ".join(parts)


_json_event = parse_event


def stream(cmd: list[str], log: pathlib.Path, show=say, cwd=ROOT, progress_every_s: float = PROGRESS_EVERY_S,
           heartbeat_s: float = HEARTBEAT_S, clock=time.monotonic) -> str:
    """Run ``cmd``; every stderr line goes to ``log`` and, as it arrives, to ``show`` (progress events
    compacted by ``format_progress``); returns stdout. UsageError on a non-zero exit."""
    show("$ " + " ".join(cmd))
    t0 = clock()
    with open(log, "a", encoding="utf-8") as lf:
        lf.write("$ " + " ".join(cmd) + "\n")
        lf.flush()
        proc = subprocess.Popen(cmd, cwd=cwd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True, encoding="utf-8", errors="replace", bufsize=1)
        out: list[str] = []
        reader = threading.Thread(target=lambda: out.append(proc.stdout.read()), daemon=True)
        reader.start()
        last_shown = [clock()]
        lock = threading.Lock()
        done = threading.Event()

        def emit(text: str) -> None:
            with lock:
                show(text)
                last_shown[0] = clock()

        def heartbeat() -> None:   # a long silent stage (evaluation, rendering) still says it is alive
            while not done.wait(min(1.0, heartbeat_s)):
                if clock() - last_shown[0] >= heartbeat_s:
                    emit(f"  ... still running ({clock() - t0:.0f} s)")
        beat = threading.Thread(target=heartbeat, daemon=True)
        beat.start()
        last_progress = -float("inf")
        try:
            for raw in proc.stderr:
                lf.write(raw)
                lf.flush()
                line = raw.rstrip("\r\n").rsplit("\r", 1)[-1]   # a progress bar's last state
                event = _json_event(line)
                if event is None:
                    if line.strip():
                        emit("  " + line)
                elif event.get("event") == "progress":
                    if event.get("message") == "validating" or clock() - last_progress >= progress_every_s:
                        last_progress = clock()
                        emit(format_progress(event))
                elif event.get("event") == "stage" and event.get("message"):
                    emit(f"  {event['message']}")
            proc.wait()
        finally:
            done.set()
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        reader.join()
    if proc.returncode != 0:
        raise UsageError(f"demo step failed (exit {proc.returncode}): {' '.join(cmd)}; see {log}")
    show(f"  done in {clock() - t0:.1f} s")
    return out[0] if out else ""


_run = stream


def run_demo(out: pathlib.Path, size: int, sampling: str, minutes: float, render: bool, samples: int,
             resolution: str = "256x192", steps: int = DEMO_STEPS, lobe_steps: int = DEMO_LOBE_STEPS,
             show=say) -> dict:
    if steps < 1 or lobe_steps < 1:
        raise UsageError(f"demo: --steps and --lobe-steps must be positive, got {steps} and {lobe_steps}")
    out.mkdir(parents=True, exist_ok=True)
    log = out / "demo.log"
    log.write_text("")
    py = sys.executable
    src = out / "fabric_btf"
    fits = (("pca8", ["--method", "pca", "--latent", "8"]),
            ("pca16", ["--method", "pca", "--latent", "16"]),
            ("neural8", ["--method", "neural", "--latent", "8", "--max-steps", str(steps),
                         "--lobe-steps", str(lobe_steps), "--max-minutes", f"{minutes:g}"]))
    n_stages = 1 + len(fits) + 1 + (1 if render else 0)
    stage = iter(range(1, n_stages + 1))

    def run(title: str, cmd: list[str]) -> str:
        show(f"[{next(stage)}/{n_stages}] {title}")
        return stream(cmd, log, show=show)

    run("synthesizing the fabric", [py, "-m", "trainer", "synth", str(src), "--material", "fabric", "--size",
                                    str(size), "--sampling", sampling, "--seed", "0", "--overwrite", "--json"])
    assets = {}
    for label, extra in fits:
        path = out / f"{label}.nbtf"
        run(f"fitting {label}", [py, "-m", "trainer", "fit", str(src), str(path), *extra, "--holdout", "0.2",
                                 "--seed", "0", "--overwrite", "--json", "--progress-jsonl"])
        assets[label] = path
    rows = json.loads(run("evaluating every asset in every mode on every configuration",
                          [py, "-m", "trainer", "compare", *map(str, assets.values()), "--src", str(src),
                           "--markdown", str(out / "table.md"), "--plot", str(out / "error_vs_compression.png"),
                           "--json"]))["rows"]
    evals = {}   # per asset: its own mode's metrics, closure mode's and the node group's under their names
    for label, path in assets.items():
        for row in (r for r in rows if r["asset"] == path.name):
            entry = {**row["metrics"], "coefficients": {k: row[k] for k in ("decoder", "maps", "total")},
                     "compression_ratio": row["compression_ratio"], "bytes_on_disk": row["bytes_on_disk"]}
            if row["mode"] == "asset":   # compare gives an asset's own row first
                evals[label] = entry
            else:
                evals[label][row["mode"]] = entry
    report = {"source": str(src), "assets": {k: str(v) for k, v in assets.items()}, "eval": evals,
              "table": str(out / "table.md"), "plot": str(out / "error_vs_compression.png"),
              "neural_steps": [steps, lobe_steps]}
    if render:
        render_dir = out / "render"
        run("rendering the comparison (Blender)",
            [py, str(ROOT / "render_cmp.py"), "--", "--src", str(src),
             *[a for p in assets.values() for a in ("--asset", str(p))],
             "--samples", str(samples), "--resolution", resolution, "--out", str(render_dir)])
        report["render_report"] = str(render_dir / "report.md")
    (out / "demo.json").write_text(json.dumps(report, indent=2))
    return report


def cmd_demo(args) -> int:
    render = not args.no_render
    if render and not (ROOT / "render_cmp.py").exists():
        say("render_cmp.py not found: skipping the render comparison")
        render = False
    from ..training.threads import thread_count
    t0 = time.perf_counter()
    say(f"demo: neural budget {args.steps:,} + {args.lobe_steps:,} lobe steps (cap {args.minutes:g} min), "
        f"{thread_count()} torch threads")
    report = run_demo(pathlib.Path(args.out).resolve(), args.size, args.sampling, args.minutes, render,
                      args.samples, args.resolution, steps=args.steps, lobe_steps=args.lobe_steps)
    elapsed = time.perf_counter() - t0
    say(f"demo done in {int(elapsed // 60)} min {elapsed % 60:.0f} s")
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
    d.add_argument("--steps", type=int, default=DEMO_STEPS, help="neural fit: step budget (reproducible)")
    d.add_argument("--lobe-steps", type=int, default=DEMO_LOBE_STEPS, help="closure mode's lobe fit: step budget")
    d.add_argument("--minutes", type=float, default=30.0,
                   help="safety cap on the neural training time (the budget is --steps)")
    d.add_argument("--samples", type=int, default=16, help="render samples per pixel")
    d.add_argument("--resolution", default="256x192", help="render size WxH")
    d.add_argument("--no-render", action="store_true", help="skip the Blender render comparison")
    d.set_defaults(func=cmd_demo)
