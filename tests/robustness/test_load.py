"""Load: many materials from a few assets in one bpy session, rebuilt repeatedly; nothing accumulates.

The long version is benchmarks/bench_load.py (10 assets -> 50 materials, several rebuilds, renders),
which imports ``LoadScene`` from here. Here: 3 assets (2 neural, 1 PCA) -> 6 materials, 3 rebuilds.

A "material" is an asset loaded from disk (``read_asset``) under its own name (as the add-on names
materials after their asset) on its own object. After every rebuild the counts of bpy.data images,
texts, node groups, materials, collections, lights, objects, the drivers of all node trees and the
orphan data blocks (0 users) must equal those after the first build, and the process RSS must not grow
(bounded: < 16 MB per rebuild in the test, where allocator noise dominates; the benchmark reports the
slope).
"""

from __future__ import annotations

import gc
import os
import pathlib
import time

import bpy_scene as bs
import numpy as np
import pytest

pytestmark = [pytest.mark.bpy, pytest.mark.skipif(not bs.have_bpy_osl(), reason="needs bpy with Cycles OSL")]

COUNTED = ("images", "texts", "node_groups", "materials", "collections", "lights", "objects", "meshes")


def rss_bytes() -> int:
    with open("/proc/self/status", encoding="ascii") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    return 0


def make_assets(folder: pathlib.Path, n: int, texels: int = 8) -> list[pathlib.Path]:
    """``n`` tiny assets on disk: two thirds neural (various widths), one third PCA."""
    asset_mod = bs.load("trainer.core.asset")
    paths = []
    for i in range(n):
        if i % 3 == 2:
            a = bs.random_pca_asset(texels, k=3 + i % 4, seed=i, name=f"pca{i}")
        else:
            a = bs.random_asset(texels, latent_dim=4 + i % 5, hidden=(8 + 4 * (i % 3),) * (1 + i % 2), seed=i,
                                name=f"neural{i}")
        paths.append(asset_mod.write_asset(a, folder / f"a{i}.nbtf"))
    return paths


class LoadScene:
    """``n_materials`` materials from the assets at ``paths`` (round robin), each on its own small plane."""

    def __init__(self, paths, n_materials: int, resolution: int = 16):
        import bpy

        self.material = bs.load("blender_addon.material")
        self.asset_mod = bs.load("trainer.core.asset")
        self.scene, self.plane, _ = bs.reset_scene(resolution)
        bs.add_sun(self.scene, bs.direction(35.0, 20.0), strength=2.0)
        self.paths = list(paths)
        self.objects = []
        side = int(np.ceil(np.sqrt(n_materials)))
        for j in range(n_materials):
            if j == 0:
                obj = self.plane
            else:
                bpy.ops.mesh.primitive_plane_add(size=2.0 / side, location=(0.0, 0.0, 0.0))
                obj = bpy.context.active_object
            r, c = divmod(j, side)
            obj.location = (-1 + (c + 0.5) * 2 / side, 1 - (r + 0.5) * 2 / side, 0.0)
            obj.scale = (1.0 / side, 1.0 / side, 1.0) if j == 0 else (1.0, 1.0, 1.0)
            obj.name = f"LoadPlane{j:03d}"
            self.objects.append(obj)
        self.n = n_materials

    def build_all(self) -> list:
        """Read every asset from disk again and (re)build all materials; returns them."""
        mats = []
        for j, obj in enumerate(self.objects):
            path = self.paths[j % len(self.paths)]
            asset = self.asset_mod.read_asset(path)
            asset.name = f"{asset.name} m{j // len(self.paths)}"   # one material per (asset, slot)
            rep = "pca" if asset.method == "pca" else "neural"
            mats.append(self.material.build_material(asset, obj, representation=rep, mode="key_lights"))
        return mats

    def counts(self) -> dict:
        import bpy

        out = {name: len(getattr(bpy.data, name)) for name in COUNTED}
        drivers = 0
        for coll in (bpy.data.materials, bpy.data.node_groups):
            for block in coll:
                tree = block.node_tree if hasattr(block, "node_tree") else block
                if tree is not None and tree.animation_data is not None:
                    drivers += len(tree.animation_data.drivers)
        out["drivers"] = drivers
        out["orphans"] = sum(1 for name in COUNTED for b in getattr(bpy.data, name)
                             if b.users == 0 and not getattr(b, "use_fake_user", False))
        return out

    def render(self, path) -> np.ndarray:
        return bs.rgb(bs.render(self.scene, os.fspath(path)))


def run_load(tmp: pathlib.Path, n_assets: int, n_materials: int, rebuilds: int, render_every: int = 0,
             resolution: int = 16, log=None) -> dict:
    paths = make_assets(tmp, n_assets)
    t0 = time.perf_counter()
    ls = LoadScene(paths, n_materials, resolution)
    mats = ls.build_all()
    t_build = time.perf_counter() - t0
    assert len({m.name for m in mats}) == n_materials
    t0 = time.perf_counter()
    img = ls.render(tmp / "r0.exr")
    t_render = time.perf_counter() - t0
    first = ls.counts()     # after the first render, which adds the "Render Result" image
    gc.collect()
    rss = [rss_bytes()]
    counts = [first]
    rebuild_s = []
    for i in range(rebuilds):
        t0 = time.perf_counter()
        ls.build_all()
        rebuild_s.append(time.perf_counter() - t0)
        if render_every and (i + 1) % render_every == 0:
            img = ls.render(tmp / f"r{i + 1}.exr")
        gc.collect()
        rss.append(rss_bytes())
        counts.append(ls.counts())
        if log:
            log(f"rebuild {i + 1}: {rebuild_s[-1]:.2f} s, RSS {rss[-1] / 2 ** 20:.1f} MB, {counts[-1]}")
    final = ls.render(tmp / "final.exr")
    x = np.arange(len(rss), dtype=np.float64)
    slope = float(np.polyfit(x[1:], np.asarray(rss[1:], np.float64), 1)[0]) if len(rss) > 2 else float(
        rss[-1] - rss[0])
    return {"first_counts": first, "counts": counts, "rss": rss, "rss_slope_per_rebuild": slope,
            "build_s": t_build, "first_render_s": t_render, "rebuild_s": rebuild_s, "final_image": final,
            "first_image": img}


def test_rebuilds_accumulate_nothing(tmp_path):
    res = run_load(tmp_path, n_assets=3, n_materials=6, rebuilds=3, resolution=12)
    first = res["first_counts"]
    assert first["materials"] == 6 and first["orphans"] == 0
    for c in res["counts"][1:]:
        assert c == first, (c, first)
    img = res["final_image"]
    assert np.all(np.isfinite(img)) and np.all(img >= 0) and np.count_nonzero(img.sum(-1) > 0) > 20
    np.testing.assert_array_equal(res["final_image"], res["first_image"])  # rebuilding changes nothing
    growth = res["rss"][-1] - res["rss"][1]
    assert growth < 16 * 2 ** 20 * 2, f"RSS grew {growth / 2 ** 20:.1f} MB over 2 rebuilds"
