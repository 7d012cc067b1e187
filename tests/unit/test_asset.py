"""The asset folder (trainer.core.asset) and the numpy reference reconstruction (trainer.core.reconstruct)."""

from __future__ import annotations

import json
import os
import pathlib

import numpy as np
import pytest

from trainer.core import asset_files
from trainer.core.asset import ASSET_VERSION, Asset, coefficient_counts, read_asset, write_asset
from trainer.core.dataset import DatasetInfo, DenseDataset
from trainer.core.decoder import DecoderWeights, evaluate
from trainer.core.errors import AssetError
from trainer.core.preprocess import Whitening
from trainer.core.reconstruct import reconstruct
from trainer.core.sampling import AngularSampling, directions_from_angles, parse_spec
from trainer.fitting.pca import fit_pca
from trainer.fitting.prepare import prepare


def random_decoder(rng, k, hidden=(16, 16), act="relu"):
    sizes = [k + 4, *hidden, 3]
    ws = [(rng.standard_normal((o, i)) / np.sqrt(i)).astype(np.float32) for i, o in zip(sizes[:-1], sizes[1:])]
    bs = [(0.1 * rng.standard_normal(o)).astype(np.float32) for o in sizes[1:]]
    return DecoderWeights(k, ws, bs, act)


def neural_asset(rng, h=5, w=7, k=6, spec="grid:6,5"):
    s = parse_spec(spec)
    wh = Whitening(rng.normal(-2, 1, (h, w, 3)).astype(np.float32), rng.uniform(0.2, 1.5, (h, w, 3)).astype(np.float32))
    return Asset(name="n", method="neural", height=h, width=w, sampling=s, cosine_included=True, texel_size_mm=0.1,
                 whitening=wh, latents=rng.normal(0, 1, (h, w, k)).astype(np.float32),
                 decoder=random_decoder(rng, k), manifest={"training": {"note": "test"}})


def pca_dataset(rng, h=6, w=5, spec="grid:6,5"):
    s = parse_spec(spec)
    base = rng.uniform(0.05, 0.8, (h, w, 1, 3))
    lobe = np.exp(rng.normal(0, 0.3, (1, 1, s.n_configs, 1)))
    v = (base * lobe * rng.uniform(0.9, 1.1, (h, w, s.n_configs, 3))).astype(np.float32)
    return DenseDataset(v, s, DatasetInfo(source="pca test"))


def pca_asset(rng, k=5, **kw):
    ds = pca_dataset(rng, **kw)
    p = prepare(ds)
    m = fit_pca(p, k)
    a = Asset(name="p", method="pca", height=ds.height, width=ds.width, sampling=ds.sampling, cosine_included=False,
              texel_size_mm=None, whitening=p.whitening, pca_coeffs=m.coeffs, pca_basis=m.basis, pca_mean=m.mean)
    return a, ds, p, m


def test_neural_round_trip(tmp_path, rng):
    a = neural_asset(rng)
    path = write_asset(a, tmp_path / "n.nbtf")
    assert path == tmp_path / "n.nbtf"
    names = sorted(p.name for p in path.iterdir())
    assert names == ["decoder.npz", "latents_0.exr", "latents_1.exr", "manifest.json", "stats_mean.exr",
                     "stats_std.exr"]
    b = read_asset(path)
    man = b.manifest
    assert man["asset_version"] == ASSET_VERSION and man["method"] == "neural" and man["k"] == 6
    assert man["preprocessing"]["LOG_EPS"] == 1e-3
    assert man["coefficients"] == coefficient_counts(a)
    assert man["training"] == {"note": "test"}
    assert b.sampling == a.sampling and b.cosine_included and b.texel_size_mm == 0.1
    for entry in man["files"]["latents"]:
        tol = entry["tolerance"]
        idx = [i for i in entry["maps"] if i is not None]
        err = np.abs(b.latents[:, :, idx] - a.latents[:, :, idx]).max()
        assert err <= (tol if entry["pixel_type"] == "half" else 1e-7)
    assert man["files"]["latents"][1]["maps"] == [4, 5, None, None]
    np.testing.assert_allclose(b.whitening.mean, a.whitening.mean, atol=1e-3)
    np.testing.assert_allclose(b.whitening.std, a.whitening.std, rtol=1e-3)
    for wa, wb in zip(a.decoder.weights, b.decoder.weights):
        np.testing.assert_array_equal(wa, wb)
    # reconstructions agree within the storage tolerance
    ty, tx = np.array([0, 4, 2]), np.array([0, 6, 3])
    wi = directions_from_angles([0.2, 0.5, 1.0], [0.0, 1.0, -2.0])
    wo = directions_from_angles([0.4, 0.1, 0.7], [3.0, 0.2, 1.0])
    np.testing.assert_allclose(reconstruct(b, ty, tx, wi, wo), reconstruct(a, ty, tx, wi, wo), rtol=2e-2, atol=1e-5)


def test_manifest_writes_each_list_of_numbers_on_one_line_and_leaves_strings_alone(tmp_path, rng):
    a = neural_asset(rng)
    a.sampling = AngularSampling.explicit_degrees(parse_spec("grid:4,3").degrees(), name="twelve")
    a.manifest = {"training": {"note": "[3,4] and [1,\n2]", "steps": [10, -2.5e-07, 3]}}
    path = write_asset(a, tmp_path / "n.nbtf")
    text = (path / "manifest.json").read_text()
    configs = read_asset(path).manifest["sampling"]["configs_deg"]
    assert len(configs) == 12 and read_asset(path).sampling == a.sampling
    lines = {line.strip().rstrip(",") for line in text.splitlines()}
    assert all("[" + ", ".join(json.dumps(v) for v in row) + "]" in lines for row in configs)   # one a line
    assert '"steps": [10, -2.5e-07, 3]' in text
    assert read_asset(path).manifest["training"]["note"] == "[3,4] and [1,\n2]"


def test_float_storage_when_half_would_lose_precision(tmp_path, rng):
    a = neural_asset(rng)
    a.latents[:, :, 0] += 3000.0           # half spacing at 3000 is 2: far above 1e-3 of the range
    a.latents[0, 0, 0] = 1e5               # beyond half range
    b = read_asset(write_asset(a, tmp_path / "f.nbtf"))
    entries = b.manifest["files"]["latents"]
    assert entries[0]["pixel_type"] == "float"
    np.testing.assert_array_equal(b.latents[:, :, :4], a.latents[:, :, :4])
    c = read_asset(write_asset(a, tmp_path / "g.nbtf", half=False))
    assert all(e["pixel_type"] == "float" for e in c.manifest["files"]["latents"])


def test_pca_round_trip_and_reconstruction_at_measured_configs(tmp_path, rng):
    a, ds, p, m = pca_asset(rng, k=5)
    b = read_asset(write_asset(a, tmp_path / "p.nbtf"))
    assert sorted(f.name for f in b.path.iterdir()) == ["manifest.json", "pca_basis.npz", "pca_coeffs_0.exr",
                                                       "pca_coeffs_1.exr", "stats_mean.exr", "stats_std.exr"]
    np.testing.assert_array_equal(b.pca_basis, a.pca_basis)
    np.testing.assert_array_equal(b.pca_mean, a.pca_mean)
    assert b.manifest["coefficients"]["decoder"] == 5 * ds.n_configs * 3 + ds.n_configs * 3
    # at measured configurations the reconstruction is the PCA reconstruction, un-whitened
    ty, tx, c = np.meshgrid(np.arange(ds.height), np.arange(ds.width), np.arange(ds.n_configs), indexing="ij")
    got = reconstruct(a, ty.ravel(), tx.ravel(), ds.sampling.light_dirs[c.ravel()], ds.sampling.view_dirs[c.ravel()])
    want = p.whitening.inverse(m.reconstruct()).reshape(-1, 3)
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-6)


def test_reconstruct_finite_nonnegative_and_zero_below_horizon(rng):
    for a in (neural_asset(rng), pca_asset(rng)[0]):
        n = 400
        wi = directions_from_angles(rng.uniform(0, np.pi, n), rng.uniform(-np.pi, np.pi, n))
        wo = directions_from_angles(rng.uniform(0, np.pi, n), rng.uniform(-np.pi, np.pi, n))
        wi[:5] = [1.0, 0.0, 0.0]                # exactly grazing
        ty, tx = rng.integers(0, a.height, n), rng.integers(0, a.width, n)
        out = reconstruct(a, ty, tx, wi, wo)
        assert out.shape == (n, 3) and np.all(np.isfinite(out)) and np.all(out >= 0)
        below = (wi[:, 2] <= 0) | (wo[:, 2] <= 0)
        assert below.any() and np.all(out[below] == 0)


def test_reconstruct_neural_is_decoder_then_inverse_whitening(rng):
    a = neural_asset(rng)
    wi = directions_from_angles([0.3], [0.5])
    wo = directions_from_angles([0.6], [-1.0])
    y = evaluate(a.decoder, a.latents[2:3, 3], wi, wo)
    want = np.exp(np.clip(y * a.whitening.std[2, 3] + a.whitening.mean[2, 3], np.log(1e-3), np.log(1e6))) - 1e-3
    np.testing.assert_allclose(reconstruct(a, 2, 3, wi, wo)[0], np.maximum(want[0], 0), rtol=1e-5)


# -- atomic writing ---------------------------------------------------------------------------------
def leftovers(parent: pathlib.Path, name: str):
    return [p.name for p in parent.iterdir() if p.name.startswith(f".{name}.")]


def test_refuses_to_overwrite_and_overwrites_atomically(tmp_path, rng):
    a = neural_asset(rng)
    dest = tmp_path / "a.nbtf"
    write_asset(a, dest)
    with pytest.raises(AssetError, match="already exists"):
        write_asset(a, dest)
    b = pca_asset(rng)[0]
    write_asset(b, dest, overwrite=True)
    assert read_asset(dest).method == "pca"
    assert leftovers(tmp_path, "a.nbtf") == []
    other = tmp_path / "notes"
    other.mkdir()
    (other / "keep.txt").write_text("x")
    with pytest.raises(AssetError, match="not an asset folder"):
        write_asset(a, other, overwrite=True)
    assert (other / "keep.txt").exists()


def test_interrupted_write_leaves_nothing(tmp_path, rng, monkeypatch):
    a = neural_asset(rng)
    calls = []

    def boom(path, arrays):
        calls.append(sorted(p.name for p in pathlib.Path(path).parent.iterdir()))
        raise KeyboardInterrupt("killed")

    monkeypatch.setattr(asset_files, "_write_npz", boom)
    with pytest.raises(KeyboardInterrupt):
        write_asset(a, tmp_path / "x.nbtf")
    assert calls and "latents_0.exr" in calls[0]       # some files had been written
    assert not (tmp_path / "x.nbtf").exists()
    assert leftovers(tmp_path, "x.nbtf") == []
    # an interrupted overwrite keeps the previous asset
    monkeypatch.undo()
    write_asset(pca_asset(rng)[0], tmp_path / "x.nbtf")
    monkeypatch.setattr(asset_files, "_write_npz", boom)
    with pytest.raises(KeyboardInterrupt):
        write_asset(a, tmp_path / "x.nbtf", overwrite=True)
    assert read_asset(tmp_path / "x.nbtf").method == "pca"
    assert leftovers(tmp_path, "x.nbtf") == []


# -- validation on read ----------------------------------------------------------------------------
@pytest.fixture
def written(tmp_path, rng):
    return write_asset(neural_asset(rng), tmp_path / "v.nbtf")


def edit_manifest(path, fn):
    m = json.loads((path / "manifest.json").read_text())
    fn(m)
    (path / "manifest.json").write_text(json.dumps(m))


def test_unsupported_version(written):
    edit_manifest(written, lambda m: m.update(asset_version=99))
    with pytest.raises(AssetError, match="unsupported asset version 99"):
        read_asset(written)


@pytest.mark.parametrize("name", ["../evil.exr", "/etc/passwd", "sub/latents_0.exr", ".hidden", ""])
def test_file_names_confined_to_the_folder(written, name):
    edit_manifest(written, lambda m: m["files"]["latents"][0].update(file=name))
    with pytest.raises(AssetError, match="file name"):
        read_asset(written)


def test_symlink_out_of_the_folder_refused(written, tmp_path):
    outside = tmp_path / "outside.exr"
    os.replace(written / "latents_0.exr", outside)
    os.symlink(outside, written / "latents_0.exr")
    with pytest.raises(AssetError, match="symbolic link"):
        read_asset(written)


def test_map_size_mismatch_names_the_file(written, rng):
    from trainer.core.exr import write_exr
    write_exr(written / "latents_1.exr", {c: np.zeros((4, 4), np.float32) for c in "RGBA"})
    with pytest.raises(AssetError, match=r"latents_1.exr.*expected 7 x 5"):
        read_asset(written)


def test_decoder_shape_mismatch_names_the_file(written, rng):
    with np.load(written / "decoder.npz") as z:
        arrays = {k: z[k] for k in z.files}
    arrays["W1"] = arrays["W1"][:, :10]
    np.savez(written / "decoder.npz", **arrays)
    with pytest.raises(AssetError, match="decoder.npz"):
        read_asset(written)
    np.savez(written / "decoder.npz", W0=np.zeros((3, 7)), b0=np.zeros(3))    # 3 latents, manifest says 6
    with pytest.raises(AssetError, match="decoder.npz"):
        read_asset(written)


def test_pickled_npz_refused(written):
    np.savez(written / "decoder.npz", W0=np.array([{"a": 1}], dtype=object))
    with pytest.raises(AssetError, match="decoder.npz"):
        read_asset(written)


def test_nan_in_map_refused(written):
    from trainer.core.exr import write_exr
    bad = np.zeros((5, 7), np.float32)
    bad[1, 1] = np.nan
    write_exr(written / "latents_0.exr", {c: bad for c in "RGBA"})
    with pytest.raises(AssetError, match="NaN"):
        read_asset(written)


@pytest.mark.parametrize("edit, match", [
    (lambda m: m.update(method="svd"), "unknown method"),
    (lambda m: m.update(k="8"), "k has type str"),
    (lambda m: m.update(height=0), "out of range"),
    (lambda m: m.update(texel_size_mm=-1), "texel_size_mm"),
    (lambda m: m["preprocessing"].update(LOG_EPS=1e-4), "LOG_EPS"),
    (lambda m: m["architecture"].update(hidden=[16, 17]), "hidden"),
    (lambda m: m.pop("sampling"), "sampling"),
])
def test_manifest_values_checked(written, edit, match):
    edit_manifest(written, edit)
    with pytest.raises(AssetError, match=match):
        read_asset(written)


def test_missing_and_malformed(tmp_path, written):
    with pytest.raises(AssetError, match="no such asset"):
        read_asset(tmp_path / "nope.nbtf")
    (written / "manifest.json").write_text("{not json")
    with pytest.raises(AssetError, match="not valid JSON"):
        read_asset(written)
    (written / "manifest.json").unlink()
    with pytest.raises(AssetError, match="missing"):
        read_asset(written)


def test_written_folder_has_ordinary_permissions(tmp_path, rng):
    old = os.umask(0o022)
    try:
        p = write_asset(neural_asset(rng), tmp_path / "perm.nbtf")
    finally:
        os.umask(old)
    assert (p.stat().st_mode & 0o777) == 0o755


def test_leftovers_of_a_killed_writer_are_recovered(tmp_path):
    """A kill between 'old asset aside' and 'new asset in' must not lose the old asset."""
    import os
    import time as _time

    from trainer.core.asset import STALE_TMP_SECONDS, read_asset, recover_leftovers, write_asset
    src = _small_asset_for_leftovers()
    dest = tmp_path / "a.nbtf"
    write_asset(src, dest)
    os.replace(dest, tmp_path / ".a.nbtf.old-xyz")          # what the kill leaves behind
    stale = tmp_path / ".a.nbtf.tmp-dead"
    stale.mkdir()
    (stale / "half.exr").write_bytes(b"partial")
    past = _time.time() - STALE_TMP_SECONDS - 5
    os.utime(stale, (past, past))
    fresh = tmp_path / ".a.nbtf.tmp-running"                # a writer still at work: left alone
    fresh.mkdir()
    recover_leftovers(dest)
    assert read_asset(dest).name == src.name
    assert not (tmp_path / ".a.nbtf.old-xyz").exists() and not stale.exists() and fresh.exists()


def _small_asset_for_leftovers():
    import numpy as np

    from trainer.core.asset import Asset
    from trainer.core.preprocess import Whitening
    from trainer.core.sampling import AngularSampling
    s = AngularSampling.product([0.1, 0.5], [0.0, 1.0], [0.2], [0.3])
    rng = np.random.default_rng(0)
    return Asset(name="a", method="pca", height=2, width=3, sampling=s, cosine_included=True, texel_size_mm=0.1,
                 whitening=Whitening(np.zeros((2, 3, 3), np.float32), np.ones((2, 3, 3), np.float32)),
                 latents=None, decoder=None, pca_coeffs=rng.normal(size=(2, 3, 2)).astype(np.float32),
                 pca_basis=rng.normal(size=(2, 2, 3)).astype(np.float32),
                 pca_mean=np.zeros((2, 3), np.float32), manifest={}, path=None)


def test_a_killed_overwrite_is_recovered_before_the_next_write_checks(tmp_path):
    """The next writer puts the old asset back first: without overwrite it refuses, and nothing is lost."""
    import os

    src = _small_asset_for_leftovers()
    dest = tmp_path / "a.nbtf"
    write_asset(src, dest)
    os.replace(dest, tmp_path / ".a.nbtf.old-xyz")          # a kill between the two renames
    with pytest.raises(AssetError, match="already exists"):
        write_asset(_small_asset_for_leftovers(), dest)
    assert read_asset(dest).name == src.name and sorted(p.name for p in tmp_path.iterdir()) == ["a.nbtf"]
