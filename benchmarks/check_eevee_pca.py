# SPDX-License-Identifier: GPL-3.0-or-later
"""Does the PCA fallback node group render the same in EEVEE as in Cycles (SVM)?

    .venv/bin/python benchmarks/check_eevee_pca.py [--resolution 8]

A check script, not a test: EEVEE needs a GPU context, and on a machine
without a GPU the bpy module falls back to a slow software context (about a
minute for an 8 x 8 frame here), so it does not belong in the test suite.
Prints the largest relative difference between the two renders of the same
PCA material under one sun, and exits 1 if it exceeds the tolerance.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "tests"))

import bpy_scene as bs  # noqa: E402


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--resolution", type=int, default=8)
    p.add_argument("--tolerance", type=float, default=2e-2, help="relative, of the brightest pixel")
    args = p.parse_args(argv)
    material = bs.load("blender_addon.material")
    scene, plane, _ = bs.reset_scene(args.resolution)
    scene.cycles.shading_system = False
    bs.add_sun(scene, bs.direction(35.0, 20.0), strength=2.0)
    asset = bs.random_pca_asset(args.resolution, k=8, seed=3)
    material.build_material(asset, plane, representation="pca", mode="key_lights")
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        for engine in ("CYCLES", "BLENDER_EEVEE"):
            scene.render.engine = engine
            if engine == "BLENDER_EEVEE":  # one unjittered sample at the pixel centre, like Cycles here
                scene.eevee.taa_render_samples = 1
                scene.render.filter_size = 0.0
            t0 = time.perf_counter()
            out[engine] = bs.rgb(bs.render(scene, os.path.join(tmp, f"{engine}.exr")))
            print(f"{engine}: {time.perf_counter() - t0:.1f} s, mean {out[engine].mean():.5f}", flush=True)
    a, b = out["CYCLES"], out["BLENDER_EEVEE"]
    rel = float(np.max(np.abs(a - b)) / max(float(np.max(np.abs(a))), 1e-12))
    finite = bool(np.isfinite(b).all())
    print(f"max |Cycles - EEVEE| / max |Cycles| = {rel:.3e} (tolerance {args.tolerance:g}); EEVEE finite: {finite}")
    return 0 if finite and rel <= args.tolerance else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else None))
