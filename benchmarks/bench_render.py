# SPDX-License-Identifier: GPL-3.0-or-later
"""Render cost per camera sample: OSL neural decoder and PCA node group vs a plain Principled BSDF.

    python benchmarks/bench_render.py [--resolution 64] [--samples 4 36] [--rounds 3] [--markdown out.md]
    blender -b --python benchmarks/bench_render.py -- [same options]

Scene: a plane filling an orthographic frame (one texel per pixel, random
latents / coefficients from float image textures, so OSL cannot fold the
inputs into constants), one sun light, CPU. The cost per camera sample is
measured as every render cost in the benchmarks is (``render_cost.py``:
process CPU time at two sample counts, interleaved rounds, the minimum over
them, with its spread); divide by the thread count for wall time on idle
cores. Every row is also given relative to the Principled BSDF baseline under
the same shading system, in the same rounds (OSL rows against Principled with
OSL on, PCA rows against Principled in SVM).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "tests"))
sys.path.insert(0, os.path.join(ROOT, "benchmarks"))

import bench_output  # noqa: E402
import bpy_scene as bs  # noqa: E402  (test helpers: scene set-up and random assets)
import render_cost as rc  # noqa: E402

NEURAL = [("2 x 32", (32, 32)), ("3 x 64", (64, 64, 64)), ("4 x 106", (106, 106, 106, 106))]
PCA_K = (8, 16, 32)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    rc.add_arguments(p)
    p.add_argument("--latents", type=int, default=8, help="latent dimension of the neural decoders")
    p.add_argument("--skip-pca", action="store_true")
    p.add_argument("--markdown", help="also write the table to this Markdown file")
    return p


def bench_scene(resolution: int, threads: int):
    """The benchmark's scene: the plane, one sun (40 degrees from the normal), CPU: (scene, plane)."""
    scene, plane, _ = bs.reset_scene(resolution)
    scene.render.threads = threads
    scene.cycles.filter_width = 1.5
    bs.add_sun(scene, bs.direction(40.0, 30.0), strength=2.0)
    return scene, plane


def run(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    material = bs.load("blender_addon.material")
    r = args.resolution
    scene, plane = bench_scene(r, args.threads)
    variants, rows = {}, []   # rows: (name, shading, baseline name)
    for osl in (True, False):
        name = f"Principled BSDF ({'OSL' if osl else 'SVM'})"
        obj = rc.plane_copy(scene, plane, name)
        rc.principled(obj)
        variants[name] = rc.Variant(obj, osl)
        rows.append((name, "OSL" if osl else "SVM", name))
    for label, hidden in NEURAL:
        asset = bs.random_asset(r, latent_dim=args.latents, hidden=hidden, seed=1, name=f"bench {label}")
        name = f"OSL decoder {label} ({asset.decoder.n_parameters} weights)"
        obj = rc.plane_copy(scene, plane, name)
        material.build_material(asset, obj, mode="key_lights")
        variants[name] = rc.Variant(obj, True)
        rows.append((name, "OSL", "Principled BSDF (OSL)"))
    if not args.skip_pca:
        for k in PCA_K:
            asset = bs.random_pca_asset(r, k=k, seed=k, name=f"bench pca {k}")
            name = f"PCA node group k = {k}"
            obj = rc.plane_copy(scene, plane, name)
            material.build_material(asset, obj, representation="pca", mode="key_lights")
            variants[name] = rc.Variant(obj, False)
            rows.append((name, "SVM", "Principled BSDF (SVM)"))
    costs = rc.measure(scene, variants, tuple(args.samples), args.rounds)

    s1, s2 = args.samples
    header = (f"Render cost per camera sample, {r} x {r} px, samples {s1} -> {s2}, {args.threads} threads, "
              f"one sun, CPU")
    lines = [header, "", "| material | shading | CPU us / sample | x Principled (same shading) | spread |",
             "|---|---|---:|---:|---:|"]
    for name, shading, base in rows:
        c = costs[name]
        lines.append(f"| {name} | {shading} | {c.us:.3f} | {c.ratio(costs[base]):.2f} | {c.spread:.2f} |")
    lines += ["", rc.spread_note(costs, args.rounds)]
    return bench_output.report("\n".join(lines), args.markdown)


def main() -> None:
    argv = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:]
    with tempfile.TemporaryDirectory():
        sys.exit(run(argv))


if __name__ == "__main__":
    main()
