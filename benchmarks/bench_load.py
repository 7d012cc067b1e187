# SPDX-License-Identifier: GPL-3.0-or-later
"""50 materials from 10 assets in one bpy session, rendered, rebuilt repeatedly: memory and data counts.

    python benchmarks/bench_load.py [--assets 10] [--materials 50] [--rebuilds 8] [--render-every 2]
                                    [--resolution 32]

Builds ``--materials`` materials (each asset read from disk again and built under its own name on its own
plane; two thirds neural OSL, one third the PCA node group), renders them (Cycles CPU, 1 sample, tiny),
then rebuilds all of them ``--rebuilds`` times (rendering every ``--render-every`` rebuilds). Reports the
build and rebuild times, the bpy.data counts (images, texts, node groups, materials, collections, lights,
objects, meshes, drivers, orphans) after every rebuild, and the RSS after each rebuild with its
least-squares slope (bytes per rebuild, from the first rebuild on; ~0 means bounded). Uses
tests/robustness/test_load.py (``run_load``).
"""

from __future__ import annotations

import argparse
import os
import pathlib
import sys
import tempfile

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "tests"))
sys.path.insert(0, os.path.join(ROOT, "tests", "robustness"))
sys.path.insert(0, ROOT)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--assets", type=int, default=10)
    ap.add_argument("--materials", type=int, default=50)
    ap.add_argument("--rebuilds", type=int, default=8)
    ap.add_argument("--render-every", type=int, default=2)
    ap.add_argument("--resolution", type=int, default=32)
    ap.add_argument("--renders-only", type=int, default=0, metavar="N",
                    help="instead: build once, then render N times without rebuilding (RSS per render)")
    args = ap.parse_args(argv)
    if args.renders_only:
        return renders_only(args)
    import test_load as tl

    tmp = pathlib.Path(tempfile.mkdtemp(prefix="nbtf_load_"))
    res = tl.run_load(tmp, args.assets, args.materials, args.rebuilds, render_every=args.render_every,
                      resolution=args.resolution, log=lambda m: print("  " + m, flush=True))
    first = res["first_counts"]
    stable = all(c == first for c in res["counts"][1:])
    mb = [r / 2 ** 20 for r in res["rss"]]
    print(f"\n{args.materials} materials from {args.assets} assets, {args.rebuilds} rebuilds, "
          f"{args.resolution} x {args.resolution} px renders\n")
    print("| first build (s) | first render (s) | rebuild mean (s) | RSS after build (MB) | RSS after last "
          "rebuild (MB) | RSS slope (MB/rebuild) | counts stable |")
    print("|---|---|---|---|---|---|---|")
    print(f"| {res['build_s']:.1f} | {res['first_render_s']:.1f} | "
          f"{sum(res['rebuild_s']) / max(len(res['rebuild_s']), 1):.1f} | {mb[0]:.0f} | {mb[-1]:.0f} | "
          f"{res['rss_slope_per_rebuild'] / 2 ** 20:.2f} | {stable} |")
    print(f"\ncounts after the first build and render: {first}")
    print(f"RSS per step (MB): {[round(m, 1) for m in mb]}")
    img = res["final_image"]
    import numpy as np
    print(f"final render: finite {bool(np.all(np.isfinite(img)))}, min {float(img.min()):.3g}, "
          f"lit pixels {int(np.count_nonzero(img.sum(-1) > 0))} of {img.shape[0] * img.shape[1]}, "
          f"equal to the first render: {bool(np.array_equal(img, res['first_image']))}")
    return 0 if stable else 1


def renders_only(args) -> int:
    """Separates the renderer's own growth from the rebuilds': same scene, renders without rebuilds."""
    import gc

    import test_load as tl
    tmp = pathlib.Path(tempfile.mkdtemp(prefix="nbtf_load_"))
    ls = tl.LoadScene(tl.make_assets(tmp, args.assets), args.materials, args.resolution)
    ls.build_all()
    rss = []
    for i in range(args.renders_only):
        ls.render(tmp / f"r{i}.exr")
        gc.collect()
        rss.append(tl.rss_bytes())
        print(f"  render {i + 1}: RSS {rss[-1] / 2 ** 20:.1f} MB, {ls.counts()}", flush=True)
    import numpy as np
    slope = float(np.polyfit(np.arange(len(rss) - 1), np.asarray(rss[1:], np.float64), 1)[0]) if len(rss) > 2 else 0
    print(f"\nrenders without rebuilds: RSS {rss[0] / 2 ** 20:.0f} -> {rss[-1] / 2 ** 20:.0f} MB, "
          f"slope {slope / 2 ** 20:.2f} MB/render (from the 2nd render on)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
