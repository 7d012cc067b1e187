# SPDX-License-Identifier: GPL-3.0-or-later
"""Render cost of closure mode against a Principled BSDF and the exact key-light (emission) mode, by light count.

    python benchmarks/bench_closure_render.py [--resolution 64] [--samples 2 6] [--lights 1 4 16]
    blender -b --python benchmarks/bench_closure_render.py -- [same options]

Method as benchmarks/bench_render.py: a plane filling an orthographic frame,
random latents from float image textures (OSL cannot fold them), the process
CPU time at two sample counts, ``(t(S2) - t(S1)) / ((S2 - S1) * pixels)``.
The OSL columns render under OSL; the SVM columns render the same closure
material with OSL off (its closure node group: what GPU Cycles runs) against
a Principled BSDF under SVM. At each light count (suns in distinct
directions, total strength fixed). Closure mode runs the lobe decoder once per
shading point whatever the number of lights; the exact key-light mode runs the
paper's decoder once per modeled light. Ratios are against the Principled BSDF
with the same lights, in the same run.
"""

from __future__ import annotations

import argparse
import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "tests"))
sys.path.insert(0, os.path.join(ROOT, "benchmarks"))

import bench_render as br  # noqa: E402
import bpy_scene as bs  # noqa: E402
from lobe_assets import with_lobes  # noqa: E402


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--resolution", type=int, default=64)
    p.add_argument("--samples", type=int, nargs=2, default=(2, 6), metavar=("S1", "S2"))
    p.add_argument("--lights", type=int, nargs="+", default=(1, 4, 16))
    p.add_argument("--latents", type=int, default=8)
    p.add_argument("--lobe-hidden", type=int, nargs="+", default=(32, 32),
                   help="closure mode's lobe decoder (default: fit's and the Balanced preset's)")
    p.add_argument("--ramps", type=int, default=1)
    p.add_argument("--key-hidden", type=int, nargs="+", default=(64, 64, 64),
                   help="the exact key-light decoder (default: the Balanced preset, 3 x 64)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--repeats", type=int, default=1)
    p.add_argument("--markdown")
    return p


def _ratio(a: float, b: float) -> float:
    """a / b, NaN when b is 0 (a render too short for the CPU clock)."""
    return a / b if b > 0 else float("nan")


def _scene(r: int, n_lights: int, threads: int):
    scene, plane, _ = bs.reset_scene(r)
    scene.render.threads = threads
    scene.cycles.shading_system = True
    scene.cycles.filter_width = 1.5
    for i in range(n_lights):
        theta = 15.0 + 60.0 * (i % 4) / 3.0
        bs.add_sun(scene, bs.direction(theta, 360.0 * i / max(n_lights, 1)), strength=2.0 / n_lights,
                   name=f"Sun{i}")
    return scene, plane


def run(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    material = bs.load("blender_addon.material")
    lobes_mod = bs.load("trainer.core.lobes")
    r = args.resolution
    s1, s2 = args.samples
    pixels = r * r
    table = []
    for n in args.lights:
        scene, plane = _scene(r, n, args.threads)
        br._principled(plane)
        base = br._per_sample(scene, s1, s2, args.repeats, pixels) * 1e6

        scene, plane = _scene(r, n, args.threads)
        asset = with_lobes(bs.random_asset(r, latent_dim=args.latents, hidden=tuple(args.key_hidden), seed=1,
                                           name="bench closure"), lobes_mod, seed=1,
                           hidden=tuple(args.lobe_hidden), ramps=args.ramps)
        material.build_material(asset, plane, mode="closure")
        closure = br._per_sample(scene, s1, s2, args.repeats, pixels) * 1e6
        scene.cycles.shading_system = False          # the same material: its closure node group (SVM)
        nodes = br._per_sample(scene, s1, s2, args.repeats, pixels) * 1e6

        scene, plane = _scene(r, n, args.threads)
        scene.cycles.shading_system = False
        br._principled(plane)
        base_svm = br._per_sample(scene, s1, s2, args.repeats, pixels) * 1e6

        scene, plane = _scene(r, n, args.threads)
        asset = bs.random_asset(r, latent_dim=args.latents, hidden=tuple(args.key_hidden), seed=1,
                                name="bench key")
        material.build_material(asset, plane, mode="key_lights")
        key = br._per_sample(scene, s1, s2, args.repeats, pixels) * 1e6
        table.append((n, base, closure, key, base_svm, nodes))
        print(f"{n} lights: principled {base:.3f}, closure {closure:.3f}, key lights {key:.3f}; SVM: principled "
              f"{base_svm:.3f}, node group {nodes:.3f} us/sample", file=sys.stderr)

    lob = "x".join(str(h) for h in args.lobe_hidden)
    key = "x".join(str(h) for h in args.key_hidden)
    lines = [f"Render cost per camera sample (CPU us), {r} x {r} px, samples {s1} -> {s2}, {args.threads} threads, "
             f"OSL; closure mode: lobe decoder {lob}, {args.ramps} ramps + GGX; exact key lights: decoder {key}",
             "", "| lights | Principled | closure mode | x Principled | exact key lights | x Principled | "
             "Principled (SVM) | closure node group (SVM) | x Principled (SVM) |",
             "|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for n, base, closure, key_cost, base_svm, nodes in table:
        lines.append(f"| {n} | {base:.3f} | {closure:.3f} | {_ratio(closure, base):.2f} | {key_cost:.3f} | "
                     f"{_ratio(key_cost, base):.2f} | {base_svm:.3f} | {nodes:.3f} | {_ratio(nodes, base_svm):.2f} |")
    first, last = table[0], table[-1]
    lines.append("")
    lines.append(f"Growth from {first[0]} to {last[0]} lights: closure mode x{_ratio(last[2], first[2]):.2f}, "
                 f"exact key lights x{_ratio(last[3], first[3]):.2f}, Principled x{_ratio(last[1], first[1]):.2f}")
    text = "\n".join(lines)
    return br.print_table(text, args.markdown)


if __name__ == "__main__":
    sys.exit(run(sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:]))
