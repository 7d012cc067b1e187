# SPDX-License-Identifier: GPL-3.0-or-later
"""Render cost per camera sample: OSL neural decoder and PCA node group vs a plain Principled BSDF.

    python benchmarks/bench_render.py [--resolution 64] [--samples 2 6] [--markdown out.md]
    blender -b --python benchmarks/bench_render.py -- [same options]

Scene: a plane filling an orthographic frame (one texel per pixel, random
latents / coefficients from float image textures, so OSL cannot fold the
inputs into constants), one sun light, CPU. Each material renders at two
sample counts S1 < S2; the cost per camera sample is
``(t(S2) - t(S1)) / ((S2 - S1) * pixels)``, which removes scene sync,
shader compilation and the OSL JIT from the figure. ``t`` is the process
CPU time (all render threads together), not wall time, so the figures hold
on a shared machine; divide by the thread count for wall time on idle cores. Every row is also given
relative to the Principled BSDF baseline under the same shading system, in
the same run (OSL rows against Principled with OSL on, PCA rows against
Principled in SVM).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "tests"))
sys.path.insert(0, os.path.join(ROOT, "benchmarks"))

import bench_output  # noqa: E402
import bpy_scene as bs  # noqa: E402  (test helpers: scene set-up and random assets)

NEURAL = [("2 x 32", (32, 32)), ("3 x 64", (64, 64, 64)), ("4 x 106", (106, 106, 106, 106))]
PCA_K = (8, 16, 32)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--resolution", type=int, default=64, help="pixels (and texels) per side")
    p.add_argument("--samples", type=int, nargs=2, default=(2, 6), metavar=("S1", "S2"))
    p.add_argument("--latents", type=int, default=8, help="latent dimension of the neural decoders")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--repeats", type=int, default=1, help="repeat each timing, keep the fastest")
    p.add_argument("--skip-pca", action="store_true")
    p.add_argument("--markdown", help="also write the table to this Markdown file")
    return p


def _principled(plane):
    import bpy

    mat = bpy.data.materials.get("bench principled") or bpy.data.materials.new("bench principled")
    if mat.node_tree is None:
        mat.use_nodes = True
    plane.data.materials.clear()
    plane.data.materials.append(mat)
    return mat


def _time_render(scene, samples: int, repeats: int) -> float:
    import bpy

    scene.cycles.samples = samples
    best = float("inf")
    for _ in range(repeats):
        t0 = time.process_time()
        bpy.ops.render.render(write_still=False)
        best = min(best, time.process_time() - t0)
    return best


def _per_sample(scene, s1: int, s2: int, repeats: int, pixels: int) -> float:
    _time_render(scene, 1, 1)  # warm-up: sync, compile, JIT
    t1 = _time_render(scene, s1, repeats)
    t2 = _time_render(scene, s2, repeats)
    return max(t2 - t1, 0.0) / ((s2 - s1) * pixels)


def run(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    material = bs.load("blender_addon.material")
    r = args.resolution
    s1, s2 = args.samples
    pixels = r * r
    rows = []  # (name, shading, cost_us, baseline_us)

    def scene_with(shading_osl: bool):
        scene, plane, _ = bs.reset_scene(r)
        scene.render.threads = args.threads
        scene.cycles.shading_system = shading_osl
        scene.cycles.filter_width = 1.5
        bs.add_sun(scene, bs.direction(40.0, 30.0), strength=2.0)
        return scene, plane

    baselines = {}
    for osl in (True, False):
        scene, plane = scene_with(osl)
        _principled(plane)
        baselines[osl] = _per_sample(scene, s1, s2, args.repeats, pixels) * 1e6
        rows.append((f"Principled BSDF ({'OSL' if osl else 'SVM'})", "OSL" if osl else "SVM", baselines[osl],
                     baselines[osl]))
    for label, hidden in NEURAL:
        scene, plane = scene_with(True)
        asset = bs.random_asset(r, latent_dim=args.latents, hidden=hidden, seed=1, name=f"bench {label}")
        material.build_material(asset, plane, mode="key_lights")
        n_par = asset.decoder.n_parameters
        cost = _per_sample(scene, s1, s2, args.repeats, pixels) * 1e6
        rows.append((f"OSL decoder {label} ({n_par} weights)", "OSL", cost, baselines[True]))
    if not args.skip_pca:
        for k in PCA_K:
            scene, plane = scene_with(False)
            asset = bs.random_pca_asset(r, k=k, seed=k, name=f"bench pca {k}")
            material.build_material(asset, plane, representation="pca", mode="key_lights")
            cost = _per_sample(scene, s1, s2, args.repeats, pixels) * 1e6
            rows.append((f"PCA node group k = {k}", "SVM", cost, baselines[False]))

    header = (f"Render cost per camera sample, {r} x {r} px, samples {s1} -> {s2}, {args.threads} threads, "
              f"one sun, CPU")
    lines = [header, "", "| material | shading | CPU us / sample | x Principled (same shading) |",
             "|---|---|---|---|"]
    for name, shading, cost, base in rows:
        rel = cost / base if base > 0 else float("nan")
        lines.append(f"| {name} | {shading} | {cost:.3f} | {rel:.2f} |")
    return bench_output.report("\n".join(lines), args.markdown)


def main() -> None:
    argv = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:]
    with tempfile.TemporaryDirectory():
        sys.exit(run(argv))


if __name__ == "__main__":
    main()
