"""The PCA grid atlas: computed by the fit (fit_asset), stored by write_asset as it is given, read back,
and used by the Blender fallback without scipy (Blender ships none)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import bpy_scene as bs
import numpy as np
import pytest

TESTS = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))   # the helpers (bpy_scene)


def _asset_mod():
    return bs.load("trainer.core.asset")


def _write_pca(tmp_path, name="atlas", seed=60, k=5):
    asset_mod = _asset_mod()
    asset = bs.random_pca_asset(8, k=k, seed=seed, name=name)
    asset.pca_grid = asset_mod.compute_pca_grid(asset)  # what the fit does
    path = asset_mod.write_asset(asset, tmp_path / f"{name}.nbtf")
    return asset, path


def _strip_grid(path):
    """Make ``path`` look like an asset exported before the atlas existed."""
    npz = path / "pca_basis.npz"
    with np.load(npz) as z:
        arrays = {k: z[k] for k in z.files if k != "grid"}
    with open(npz, "wb") as f:
        np.savez_compressed(f, **arrays)
    man = json.loads((path / "manifest.json").read_text())
    entry = man["files"]["pca_basis"]
    entry.pop("grid")
    entry["arrays"] = ["basis", "mean"]
    (path / "manifest.json").write_text(json.dumps(man, indent=2))


def test_write_asset_stores_the_grid_and_read_asset_loads_it(tmp_path):
    asset_mod = _asset_mod()
    asset, path = _write_pca(tmp_path)
    n = asset_mod.PCA_GRID_N
    assert sorted(p.name for p in path.iterdir()) == ["manifest.json", "pca_basis.npz", "pca_coeffs_0.exr",
                                                     "pca_coeffs_1.exr", "stats_mean.exr", "stats_std.exr"]
    entry = asset_mod.read_asset(path).manifest["files"]["pca_basis"]
    assert entry["arrays"] == ["basis", "mean", "grid"] and entry["grid"]["n"] == n
    assert entry["grid"]["shape"] == [6, n * n, n * n, 3]
    back = asset_mod.read_asset(path)
    want = asset_mod.compute_pca_grid(asset, n)
    np.testing.assert_array_equal(back.pca_grid, want)
    np.testing.assert_array_equal(asset.pca_grid, want)  # the written asset carries it too
    # the grid is the interpolated PCA mean and basis at the grid directions
    recon = bs.load("trainer.core.reconstruct")
    dirs = asset_mod.pca_grid_directions(n)
    mean, basis = recon.pca_at_directions(asset, dirs[[40]], dirs[[12]])
    np.testing.assert_allclose(want[0, 40, 12], mean[0], rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(want[1:, 40, 12], basis[:, 0], rtol=1e-6, atol=1e-7)
    assert np.allclose(dirs[n * n // 2], [0.0, 0.0, 1.0])  # the centre grid point is the normal


def test_the_writer_computes_nothing_and_the_fit_computes_the_grid(tmp_path):
    asset_mod = _asset_mod()
    asset = bs.random_pca_asset(8, k=3, seed=64, name="bare")
    path = asset_mod.write_asset(asset, tmp_path / "bare.nbtf")   # no grid given: none written, still valid
    assert asset.pca_grid is None
    back = asset_mod.read_asset(path)
    assert back.pca_grid is None and back.manifest["files"]["pca_basis"]["arrays"] == ["basis", "mean"]
    dataset = bs.load("trainer.core.dataset")
    cli_fit = bs.load("trainer.commands.cli_fit")
    rng = np.random.default_rng(65)
    values = rng.uniform(0.1, 1.0, (4, 4, asset.sampling.n_configs, 3)).astype(np.float32)
    ds = dataset.DenseDataset(values, asset.sampling, dataset.DatasetInfo(source="test", cosine_included=True))
    fitted = cli_fit.fit_asset(ds, "pca", cli_fit.FitOptions(latent=2, quiet=True))
    np.testing.assert_array_equal(fitted.pca_grid, asset_mod.compute_pca_grid(fitted))
    written = asset_mod.read_asset(asset_mod.write_asset(fitted, tmp_path / "fitted.nbtf"))
    np.testing.assert_array_equal(written.pca_grid, fitted.pca_grid)


def test_grid_is_optional_on_read_and_validated(tmp_path):
    asset_mod = _asset_mod()
    _, path = _write_pca(tmp_path)
    _strip_grid(path)
    old = asset_mod.read_asset(path)
    assert old.pca_grid is None
    old.pca_grid = np.zeros((6, 80, 80, 3), np.float32)  # not n*n
    with pytest.raises(asset_mod.AssetError):
        old.validate()
    old.pca_grid = np.full((6, 81, 81, 3), np.nan, np.float32)
    with pytest.raises(asset_mod.AssetError):
        old.validate()
    old.pca_grid = np.zeros((5, 81, 81, 3), np.float32)  # k + 1 = 6 components expected
    with pytest.raises(asset_mod.AssetError):
        old.validate()
    # a neural asset never has one
    neural = bs.random_asset(8, latent_dim=4, hidden=(16,), seed=61)
    neural.pca_grid = np.zeros((5, 81, 81, 3), np.float32)
    with pytest.raises(asset_mod.AssetError):
        neural.validate()


def test_corrupt_grid_on_disk_is_refused(tmp_path):
    asset_mod = _asset_mod()
    _, path = _write_pca(tmp_path)
    npz = path / "pca_basis.npz"
    with np.load(npz) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["grid"] = arrays["grid"][:, :80]
    with open(npz, "wb") as f:
        np.savez_compressed(f, **arrays)
    with pytest.raises(asset_mod.AssetError, match="grid"):
        asset_mod.read_asset(path)


def test_pca_nodes_basis_grid_prefers_the_stored_atlas(tmp_path):
    pca_nodes = bs.load("blender_addon.pca_nodes")
    asset_mod = _asset_mod()
    _, path = _write_pca(tmp_path)
    asset = asset_mod.read_asset(path)
    asset.pca_grid = asset.pca_grid + 1.0  # marked: must come back unchanged, not resampled
    grid, n = pca_nodes.basis_grid(asset)
    assert n == asset_mod.PCA_GRID_N
    np.testing.assert_array_equal(grid, asset.pca_grid)
    # another size is resampled (scipy is available here)
    grid5, n5 = pca_nodes.basis_grid(asset, 5)
    assert n5 == 5 and grid5.shape == (6, 25, 25, 3)


def test_basis_grid_reports_a_sampling_it_cannot_interpolate_and_lets_a_bug_through(tmp_path, monkeypatch):
    pca_nodes = bs.load("blender_addon.pca_nodes")
    asset = bs.random_pca_asset(8, k=3, seed=61, name="no atlas")
    asset.pca_grid = None

    def refuse(_asset, _n):
        raise bs.load("trainer.core.errors").UsageError("interpolation needs at least one configuration")
    monkeypatch.setattr(pca_nodes, "resample_basis", refuse)
    with pytest.raises(pca_nodes.common.MaterialError, match="cannot resample the PCA basis: interpolation needs"):
        pca_nodes.basis_grid(asset)

    def bug(_asset, _n):
        raise TypeError("a bug in the resampler")
    monkeypatch.setattr(pca_nodes, "resample_basis", bug)
    with pytest.raises(TypeError, match="a bug in the resampler"):   # not dressed up as a user error
        pca_nodes.basis_grid(asset)


_CHILD = textwrap.dedent("""
    import sys
    sys.modules["scipy"] = None  # Blender ships no scipy: any `import scipy...` raises ImportError
    sys.path.insert(0, {tests!r})
    import json
    import numpy as np
    import bpy_scene as bs
    try:
        import scipy.spatial  # noqa: F401
        raise SystemExit("scipy still importable")
    except ImportError:
        pass
    asset_mod = bs.load("trainer.core.asset")
    material = bs.load("blender_addon.material")
    result = {{}}
    scene, plane, _ = bs.reset_scene(8)
    scene.cycles.shading_system = False
    bs.add_sun(scene, bs.inverse_stereographic(0.5, -0.25), strength=2.0)
    asset = asset_mod.read_asset({with_grid!r})
    material.build_material(asset, plane, representation="pca")
    img = bs.rgb(bs.render(scene, {out!r} + "/r.exr"))
    np.save({out!r} + "/img.npy", img)
    old = asset_mod.read_asset({without_grid!r})
    try:
        material.build_material(old, plane, representation="pca")
        result["error"] = None
    except material.MaterialError as exc:
        result["error"] = str(exc)
    result["scipy_loaded"] = any(m.startswith("scipy.") for m in sys.modules)
    json.dump(result, open({out!r} + "/result.json", "w"))
""")


@pytest.mark.bpy
@pytest.mark.skipif(not bs.have_bpy_osl(), reason="needs bpy")
def test_pca_material_builds_without_scipy_from_the_stored_atlas(tmp_path):
    pca_nodes = bs.load("blender_addon.pca_nodes")
    asset_mod = _asset_mod()
    asset, with_grid = _write_pca(tmp_path, "with_grid", seed=62)
    _, without_grid = _write_pca(tmp_path, "without_grid", seed=63)
    _strip_grid(without_grid)
    out = tmp_path / "out"
    out.mkdir()
    script = tmp_path / "child.py"
    script.write_text(_CHILD.format(tests=TESTS, with_grid=str(with_grid), without_grid=str(without_grid),
                                    out=str(out)))
    proc = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]
    result = json.loads((out / "result.json").read_text())
    assert not result["scipy_loaded"]
    assert result["error"] and "re-export the asset" in result["error"]
    img = np.load(out / "img.npy")
    back = asset_mod.read_asset(with_grid)
    n = asset_mod.PCA_GRID_N
    wi = bs.inverse_stereographic(0.5, -0.25)
    ref = pca_nodes.grid_reference(back, back.pca_grid, n, wi, np.array([0.0, 0.0, 1.0])) * 2.0
    assert np.all(ref[..., 0] > 0)
    np.testing.assert_allclose(img, ref, rtol=1e-3, atol=1e-5)
