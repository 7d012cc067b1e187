# SPDX-License-Identifier: GPL-3.0-or-later
"""An artist's first render: Blender's factory startup scene, the cube, Load Asset, Build Material (defaults).

    .venv/bin/python benchmarks/check_factory_cube.py ASSET [--resolution 32]

Opens the factory startup file (the default cube, its point light and camera;
the engine EEVEE), selects the cube, loads ASSET (a neural ``.nbtf`` with a
lobe decoder and closure tables) and builds the material through the add-on's
operators with the panel's defaults, then renders the frame in each engine
setting an artist meets: EEVEE (as the file opens), Cycles with OSL off (GPU
Cycles renders the same way), Cycles with OSL on. Prints the cube's mean
value in each and exits 1 if any render is black or not finite.

A check script run by tests/blender/test_first_render.py in a subprocess (EEVEE
makes its own GPU context; here a software one).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "tests"))

SETTINGS = (("EEVEE", "BLENDER_EEVEE", None), ("Cycles, OSL off", "CYCLES", False), ("Cycles, OSL on", "CYCLES", True))
BLACK = 1e-3   # the cube's mean linear value under which a render counts as black


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("asset")
    p.add_argument("--resolution", type=int, default=32)
    args = p.parse_args(argv)

    import addon_env  # noqa: PLC0415
    import bpy  # noqa: PLC0415
    import bpy_scene as bs  # noqa: PLC0415

    bpy.ops.wm.read_factory_settings(use_empty=False)
    scene = bpy.context.scene
    engine_at_start = scene.render.engine
    addon_env.register()
    addon_env.enable_preferences()
    cube = bpy.data.objects["Cube"]
    for o in scene.objects:
        o.select_set(o == cube)
    bpy.context.view_layer.objects.active = cube
    assert bpy.ops.nbtf.load_asset(filepath=os.path.join(os.path.abspath(args.asset), "manifest.json")) == {"FINISHED"}
    assert bpy.ops.nbtf.build_material() == {"FINISHED"}
    mat = cube.active_material
    print(f"factory file: engine {engine_at_start}; built {mat.name!r}, mode {mat.get('nbtf_mode')}; "
          f"engine after the build {scene.render.engine}")
    scene.render.resolution_x = scene.render.resolution_y = int(args.resolution)
    scene.render.resolution_percentage = 100
    scene.cycles.samples = 4
    scene.eevee.taa_render_samples = 4
    scene.render.film_transparent = True   # the cube's pixels: alpha 1
    ok = True
    with tempfile.TemporaryDirectory() as tmp:
        for label, engine, osl in SETTINGS:
            scene.render.engine = engine
            if osl is not None:
                scene.cycles.shading_system = osl
            img = bs.render(scene, os.path.join(tmp, f"{engine}_{osl}.exr"))
            rgb = np.stack([img["R"], img["G"], img["B"]], axis=-1)
            cover = img["A"] > 0.999
            mean = float(rgb[cover].mean()) if cover.any() else 0.0
            good = bool(np.isfinite(rgb).all()) and mean > BLACK
            ok &= good
            print(f"{label}: cube pixels {int(cover.sum())}, mean {mean:.4f}: {'ok' if good else 'BLACK'}", flush=True)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else None))
