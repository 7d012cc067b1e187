# SPDX-License-Identifier: GPL-3.0-or-later
"""The closure node group in EEVEE against EEVEE's own Principled BSDF, in the scene test's sun scene.

    .venv/bin/python benchmarks/check_eevee_closure.py ASSET [--albedo-size 8 --albedo-seed 0]
        [--texel-mm 100] [--samples 16] [--tolerance 0.15]

ASSET: a closure-mode asset fitted from the Principled capture of
tests/blender/test_scene_closure.py (``fit_principled_asset``; its albedo is
``distinct_albedo(size, seed)`` and its Principled parameters ``PRINCIPLED``).
Builds the scene harness's ``sun`` scene (tests/scene_harness.py), applies the
material through the add-on's operators (Load Asset, Build Material, default
settings), switches the engine to EEVEE (the material's script node drops
out there, and the closure node group renders), renders, then renders the
Principled material with the same texture mapping in EEVEE, and prints the
relative RMSE over the sphere. Exits 1 above ``--tolerance`` or on a
non-finite or black render.

A check script run by tests/blender/test_scene_closure.py in a subprocess: EEVEE
makes its own GPU context (here a software one, slow), kept out of the test
process.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "tests"))
sys.path.insert(0, os.path.join(ROOT, "tests", "blender"))
sys.path.insert(0, ROOT)


def _eevee(scene, samples: int) -> None:
    scene.render.engine = "BLENDER_EEVEE"
    scene.eevee.taa_render_samples = int(samples)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("asset")
    p.add_argument("--albedo-size", type=int, default=8)
    p.add_argument("--albedo-seed", type=int, default=0)
    p.add_argument("--samples", type=int, default=16, help="EEVEE render samples")
    p.add_argument("--resolution", type=int, default=64)
    p.add_argument("--tolerance", type=float, default=0.15, help="relative RMSE over the sphere")
    args = p.parse_args(argv)

    import scene_harness as sh  # noqa: PLC0415
    import test_scene_closure as tsc  # noqa: PLC0415

    albedo = tsc.distinct_albedo(args.albedo_size, args.albedo_seed)
    found: dict = {}
    build = tsc._closure_via_operators(os.path.abspath(args.asset), found)

    def closure(obj):
        build(obj)
        _eevee(obj.users_scene[0], args.samples)

    mask = sh.object_mask("sun", args.resolution)
    t0 = time.perf_counter()
    btf, _ = sh.render_scene("sun", closure, resolution=args.resolution)
    t_btf = time.perf_counter() - t0
    principled = tsc._reference("principled", albedo, found["uv_scale"], tsc.PRINCIPLED)

    def reference(obj):
        principled(obj)
        _eevee(obj.users_scene[0], args.samples)

    t0 = time.perf_counter()
    ref, _ = sh.render_scene("sun", reference, resolution=args.resolution)
    t_ref = time.perf_counter() - t0
    finite = bool(np.isfinite(btf).all())
    rel = float(np.sqrt(sh._mse(btf, ref, mask)) / max(sh.rms(ref, mask), 1e-12))
    mean_ratio = float(np.mean(btf[mask]) / max(float(np.mean(ref[mask])), 1e-12))
    print(f"EEVEE sun scene, {int(mask.sum())} sphere pixels, {args.samples} samples: node group {t_btf:.1f} s, "
          f"Principled {t_ref:.1f} s")
    print(f"relative RMSE node group vs EEVEE Principled: {rel:.4f} (tolerance {args.tolerance:g}); "
          f"mean ratio {mean_ratio:.3f}; EEVEE finite: {finite}")
    return 0 if finite and rel <= args.tolerance and mean_ratio > 0.2 else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else None))
