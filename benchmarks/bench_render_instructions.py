# SPDX-License-Identifier: GPL-3.0-or-later
"""Render cost in executed instructions: the closure node group against a Principled BSDF, without timing noise.

    python benchmarks/bench_render_instructions.py [--resolution 64] [--samples 16 48] [--lights 1] [--jobs 2]
    blender -b --python benchmarks/bench_render_instructions.py -- [same options]

bench_closure_render times renders, and on a shared machine one round can be 1.3 x another, which is the size
of the changes one wants to see in the node group. This benchmark counts instructions instead, which are the
same on every run of the same Blender build: a change to the group shows as its exact effect.

Method: bench_closure_render's scene (a plane filling an orthographic frame, suns, the same random asset) is
saved as one .blend a variant: a default Principled BSDF, and the closure material with OSL off (its node
group, what GPU Cycles runs). Each file renders in a child process under valgrind's callgrind, which counts
only the instructions of Cycles' CPU megakernel (``--toggle-collect``: path tracing and shading, no scene
sync), at S1 and S2 samples; per camera sample and pixel, ``(I(S2) - I(S1)) / ((S2 - S1) pixels)``. Render
threads 1 (the count does not depend on them; valgrind runs threads one at a time anyway).

Instructions are not time: per instruction, Principled's lookup tables and divisions cost more than the
group's node arithmetic, so the instruction ratio is above the time ratio (2026-12-24: 1.60 against about
1.4). Use it to compare versions of the group, and bench_closure_render for the cost itself.

Needs valgrind (Debian: ``apt install valgrind``); without it, it says so and exits with status 2.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import os
import re
import shutil
import subprocess
import sys
import tempfile

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "tests"))
sys.path.insert(0, os.path.join(ROOT, "benchmarks"))

import bench_output  # noqa: E402

KERNEL = "ccl::kernel_cpu_*_integrator_megakernel*"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--resolution", type=int, default=64, help="pixels (and texels) per side")
    p.add_argument("--samples", type=int, nargs=2, default=(16, 48), metavar=("S1", "S2"))
    p.add_argument("--lights", type=int, default=1, help="suns (bench_closure_render's directions)")
    p.add_argument("--jobs", type=int, default=2, help="callgrind runs at once")
    p.add_argument("--markdown")
    p.add_argument("--render", help=argparse.SUPPRESS)    # child: render this .blend at --samples' first count
    return p


def _child_command(blend: str, samples: int) -> list[str]:
    import bpy  # noqa: PLC0415

    script = os.path.abspath(__file__)
    args = ["--render", blend, "--samples", str(samples), str(samples + 1)]
    if bpy.app.binary_path and os.path.basename(bpy.app.binary_path).startswith("blender"):
        return [bpy.app.binary_path, "-b", "--factory-startup", "--python", script, "--", *args]
    return [sys.executable, script, *args]


def _render_child(blend: str, samples: int) -> int:
    import bpy  # noqa: PLC0415

    bpy.ops.wm.open_mainfile(filepath=blend)
    bpy.context.scene.cycles.samples = samples
    bpy.ops.render.render(write_still=False)
    return 0


def _count(blend: str, samples: int, workdir: str) -> int:
    """Instructions callgrind counted in the megakernel for one render of ``blend`` at ``samples``."""
    out = os.path.join(workdir, f"{os.path.basename(blend)}.{samples}.out")
    cmd = ["valgrind", "--tool=callgrind", "--collect-atstart=no", f"--toggle-collect={KERNEL}",
           f"--callgrind-out-file={out}", *_child_command(blend, samples)]
    r = subprocess.run(cmd, capture_output=True, text=True)
    found = re.search(r"Collected : ([\d,]+)", r.stderr)
    if r.returncode != 0 or not found:
        raise RuntimeError(f"callgrind run of {blend} at {samples} samples failed (status {r.returncode}):\n"
                           + r.stderr[-2000:])
    return int(found.group(1).replace(",", ""))


def _save_variants(args, workdir: str) -> dict[str, str]:
    """One .blend a variant (bench_closure_render's scene), OSL off: variant -> path."""
    import bench_closure_render as bcr  # noqa: PLC0415
    import bpy  # noqa: PLC0415
    import bpy_scene as bs  # noqa: PLC0415
    import render_cost as rc  # noqa: PLC0415

    material = bs.load("blender_addon.material")
    lobes_mod = bs.load("trainer.core.lobes")
    paths = {}
    for name in ("principled", "node group"):
        scene, plane = bcr._scene(args.resolution, args.lights, 1)
        obj = rc.plane_copy(scene, plane, name)
        if name == "principled":
            rc.principled(obj)
        else:
            material.build_material(bcr.closure_asset(lobes_mod, args.resolution), obj, mode="closure")
        scene.cycles.shading_system = False   # the node group, as GPU Cycles renders it
        for img in bpy.data.images:
            if img.has_data and not img.packed_file and img.source in ("GENERATED", "FILE"):
                img.pack()
        paths[name] = os.path.join(workdir, name.replace(" ", "_") + ".blend")
        bpy.ops.wm.save_as_mainfile(filepath=paths[name], copy=True)
    return paths


def run(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    s1, s2 = args.samples
    if args.render:
        return _render_child(args.render, s1)
    if not 0 < s1 < s2:
        raise SystemExit(f"--samples must be 0 < S1 < S2, got {s1}, {s2}")
    if shutil.which("valgrind") is None:
        print("bench_render_instructions: valgrind is not installed (Debian: apt install valgrind); it counts "
              "the instructions this benchmark reports.", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory(prefix="nbtf-instr-") as workdir:
        paths = _save_variants(args, workdir)
        runs = [(name, s) for name in paths for s in (s1, s2)]
        print(f"callgrind: {len(runs)} renders, {args.jobs} at a time (about a minute each)", file=sys.stderr)
        with concurrent.futures.ThreadPoolExecutor(max_workers=args.jobs) as pool:
            counts = dict(zip(runs, pool.map(lambda r: _count(paths[r[0]], r[1], workdir), runs)))
    pixels = args.resolution * args.resolution
    per = {name: (counts[name, s2] - counts[name, s1]) / ((s2 - s1) * pixels) for name in paths}
    base = per["principled"]
    lines = [f"Instructions per camera sample and pixel (callgrind, Cycles' CPU megakernel), {args.resolution} x "
             f"{args.resolution} px, samples {s1} -> {s2}, {args.lights} sun(s), SVM; closure node group: 1 ramp + "
             f"GGX, bench_closure_render's asset", "", "| variant | instructions | x Principled |", "|---|---:|---:|"]
    lines += [f"| {name} | {v:.0f} | {v / base:.3f} |" for name, v in per.items()]
    return bench_output.report("\n".join(lines), args.markdown)


if __name__ == "__main__":
    sys.exit(run(sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:]))
