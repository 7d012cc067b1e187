# SPDX-License-Identifier: GPL-3.0-or-later
"""Render cost of closure mode against a Principled BSDF and the exact key-light (emission) mode, by light count.

    python benchmarks/bench_closure_render.py [--resolution 64] [--samples 4 36] [--rounds 3] [--lights 1 4 16]
    blender -b --python benchmarks/bench_closure_render.py -- [same options]

Method: benchmarks/render_cost.py (a plane filling an orthographic frame,
random latents from float image textures, so OSL cannot fold them; process
CPU time at two sample counts, interleaved rounds, the minimum over them).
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

import bench_output  # noqa: E402
import bpy_scene as bs  # noqa: E402
import render_cost as rc  # noqa: E402
from lobe_assets import with_lobes  # noqa: E402


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    rc.add_arguments(p)
    p.add_argument("--lights", type=int, nargs="+", default=(1, 4, 16))
    p.add_argument("--latents", type=int, default=8)
    p.add_argument("--lobe-hidden", type=int, nargs="+", default=(32, 32),
                   help="closure mode's lobe decoder (default: fit's and the Balanced preset's)")
    p.add_argument("--ramps", type=int, default=1)
    p.add_argument("--key-hidden", type=int, nargs="+", default=(64, 64, 64),
                   help="the exact key-light decoder (default: the Balanced preset, 3 x 64)")
    p.add_argument("--markdown")
    return p


def closure_asset(lobes_mod, resolution: int, name: str = "bench closure", latents: int = 8,
                  key_hidden=(64, 64, 64), lobe_hidden=(32, 32), ramps: int = 1):
    """The benchmark's closure-mode asset: random latents and decoder (seed 1) with a lobe decoder (seed 1)."""
    return with_lobes(bs.random_asset(resolution, latent_dim=latents, hidden=tuple(key_hidden), seed=1, name=name),
                      lobes_mod, seed=1, hidden=tuple(lobe_hidden), ramps=ramps)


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
    table = []   # (lights, {variant: render_cost.Cost})
    for n in args.lights:
        scene, plane = _scene(r, n, args.threads)
        base_plane = rc.plane_copy(scene, plane, "principled")
        rc.principled(base_plane)
        closure_plane = rc.plane_copy(scene, plane, "closure")
        asset = closure_asset(lobes_mod, r, latents=args.latents, key_hidden=args.key_hidden,
                              lobe_hidden=args.lobe_hidden, ramps=args.ramps)
        material.build_material(asset, closure_plane, mode="closure")
        key_plane = rc.plane_copy(scene, plane, "key lights")
        asset = bs.random_asset(r, latent_dim=args.latents, hidden=tuple(args.key_hidden), seed=1,
                                name="bench key")
        material.build_material(asset, key_plane, mode="key_lights")
        variants = {"principled": rc.Variant(base_plane, True), "closure": rc.Variant(closure_plane, True),
                    "key": rc.Variant(key_plane, True),
                    "principled svm": rc.Variant(base_plane, False),
                    "node group": rc.Variant(closure_plane, False)}   # the same material: its node group (SVM)
        c = rc.measure(scene, variants, tuple(args.samples), args.rounds)
        table.append((n, c))
        print(f"{n} lights: principled {c['principled'].us:.3f}, closure {c['closure'].us:.3f}, key lights "
              f"{c['key'].us:.3f}; SVM: principled {c['principled svm'].us:.3f}, node group "
              f"{c['node group'].us:.3f} us/sample", file=sys.stderr)
    s1, s2 = args.samples

    lob = "x".join(str(h) for h in args.lobe_hidden)
    key = "x".join(str(h) for h in args.key_hidden)
    lines = [f"Render cost per camera sample (CPU us), {r} x {r} px, samples {s1} -> {s2}, {args.threads} threads, "
             f"OSL; closure mode: lobe decoder {lob}, {args.ramps} ramps + GGX; exact key lights: decoder {key}",
             "", "| lights | Principled | closure mode | x Principled | exact key lights | x Principled | "
             "Principled (SVM) | closure node group (SVM) | x Principled (SVM) |",
             "|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for n, c in table:
        base, svm = c["principled"], c["principled svm"]
        lines.append(f"| {n} | {base.us:.3f} | {c['closure'].us:.3f} | {c['closure'].ratio(base):.2f} | "
                     f"{c['key'].us:.3f} | {c['key'].ratio(base):.2f} | {svm.us:.3f} | {c['node group'].us:.3f} | "
                     f"{c['node group'].ratio(svm):.2f} |")
    (n0, first), (n1, last) = table[0], table[-1]
    growth = {k: last[k].ratio(first[k]) for k in ("closure", "key", "principled")}
    lines.append("")
    lines.append(f"Growth from {n0} to {n1} lights: closure mode x{growth['closure']:.2f}, "
                 f"exact key lights x{growth['key']:.2f}, Principled x{growth['principled']:.2f}")
    lines.append(rc.spread_note({f"{n} {k}": v for n, c in table for k, v in c.items()}, args.rounds))
    return bench_output.report("\n".join(lines), args.markdown)


if __name__ == "__main__":
    sys.exit(run(sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:]))
