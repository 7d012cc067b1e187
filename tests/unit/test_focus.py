"""The requirements file (trainer/core/focus.py, docs/focus.md): derived quantities, the file, and its bad input."""

from __future__ import annotations

import json

import numpy as np
import pytest

from trainer.core import focus
from trainer.core.focus import FocusError


def _direction(theta_deg, phi_deg=0.0):
    th, ph = np.radians(theta_deg), np.radians(phi_deg)
    return np.array([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)])


def _shot(x0=8.0, x1=24.0, y0=4.0, y1=12.0, step=1.0, scale=1.0, height=32, width=32, theta_o=40.0, theta_i=30.0):
    """Points on a regular grid of texel centres over [x0, x1) x [y0, y1), one per screen cell of ``step``
    pixels, each pixel covering ``scale`` texels; one view and one light direction everywhere."""
    xs = np.arange(x0, x1, step * scale) + 0.5 * step * scale
    ys = np.arange(y0, y1, step * scale) + 0.5 * step * scale
    gx, gy = np.meshgrid(xs, ys)
    texels = np.stack([gx.ravel(), gy.ravel()], axis=1)
    n = len(texels)
    jac = np.broadcast_to(np.eye(2) * scale, (n, 2, 2))
    views = np.broadcast_to(_direction(theta_o), (n, 3))
    lights = np.broadcast_to(_direction(theta_i, 90.0), (n, 1, 3))
    return focus.build_requirements(height, width, texels, jac, views, lights, np.ones((n, 1)),
                                    [{"name": "Sun", "kind": "sun"}], cell=(step, step), margin=2,
                                    asset={"name": "fabric", "source_shape": [height, width, 16, 3]})


# -- crop -------------------------------------------------------------------------------------------
def test_cyclic_crop_interval_margin_and_seam():
    used = np.zeros(32, bool)
    used[8:24] = True
    assert focus.cyclic_crop(used, 0) == (8, 16, False)
    assert focus.cyclic_crop(used, 2) == (6, 20, False)
    # seen across the seam (texture coordinates repeat): 28..31 and 0..3 is one interval of 8
    used = np.zeros(32, bool)
    used[28:] = True
    used[:4] = True
    assert focus.cyclic_crop(used, 0) == (28, 8, True)
    assert focus.cyclic_crop(used, 1) == (27, 10, True)
    assert focus.crop_indices(28, 8, 32).tolist() == [28, 29, 30, 31, 0, 1, 2, 3]
    assert focus.nowrap_interval(used, 1) == (0, 32)       # no seam there: the whole axis
    # everything used, or a margin that closes the gap: the whole axis, not wrapping
    assert focus.cyclic_crop(np.ones(16, bool), 2) == (0, 16, False)
    used = np.ones(16, bool)
    used[5:7] = False
    assert focus.cyclic_crop(used, 1) == (0, 16, False)
    with pytest.raises(FocusError, match="no texel is used"):
        focus.cyclic_crop(np.zeros(8, bool))


def test_requirements_of_a_known_shot():
    req = _shot()
    used = req.used
    expected = np.zeros((32, 32), bool)
    expected[4:12, 8:24] = True
    assert np.array_equal(used, expected)
    assert req.coverage == pytest.approx(16 * 8 / 1024)
    assert req.crop == (6, 2, 20, 12) and req.wraps == (False, False)
    assert req.crop_nowrap == (6, 2, 20, 12)
    assert np.isclose(req.texel_weights.sum(), 1.0)
    assert req.views["theta_deg_min"] == pytest.approx(40.0) and req.views["theta_deg_max"] == pytest.approx(40.0)
    assert req.lights[0]["theta_deg_min"] == pytest.approx(30.0) and req.lights[0]["weight"] == pytest.approx(1.0)
    assert req.level == 0
    assert req.summary() == "uses 12 % of the texels, views 40 degrees, full resolution (level 0) needed"


@pytest.mark.parametrize("scale, level", [(1.0, 0), (1.9, 0), (2.0, 1), (3.99, 1), (4.0, 2), (4.2, 2), (9.0, 3),
                                          (1e4, 5)])
def test_level_is_floor_log2_of_the_footprint_clamped(scale, level):
    req = _shot(0.0, 32.0, 0.0, 32.0, scale=scale)
    assert req.level == level
    assert req.level_max == 5


def test_level_resolves_the_narrow_direction_and_the_quantile():
    # a grazing view: 8 texels per pixel along x, 2 along y -> the narrow direction decides: level 1
    jac = np.array([[[8.0, 0.0], [0.0, 2.0]]])
    assert focus.jacobian_footprint(jac)[0] == pytest.approx(2.0)
    # 5 % of the pixels at footprint 1 (a near part of the shot), the rest at 8: the 10 % quantile ignores
    # them (level 3), the 4 % quantile does not (level 0)
    fp = np.r_[np.full(5, 1.0), np.full(95, 8.0)]
    assert focus.footprint_level(fp, 0.1) == 3
    assert focus.footprint_level(fp, 0.04) == 0
    assert focus.footprint_level(fp, 0.1, level_max=2) == 2
    # the quantile is a measured footprint, never one between two (10 % at 1, 90 % at 8: 1, not 7.3)
    assert focus.footprint_level(np.r_[np.full(10, 1.0), np.full(90, 8.0)], 0.1) == 0
    # a footprint a rounding error below 2^L (the geometry's float32 arithmetic) still counts as 2^L
    assert focus.footprint_level(np.full(3, 4.0 * (1 - 1e-6)), 0.1) == 2
    assert focus.footprint_level(np.full(3, 3.9), 0.1) == 1
    assert focus.footprint_level(np.full(4, 100.0), 0.1, level_max=2) == 2


def test_texels_across_the_seam_and_a_wrapping_crop():
    req = _shot(28.0, 36.0, 0.0, 32.0)     # texel x 28..35: 28..31, then the next repeat's 0..3
    assert req.used[:, 28:].all() and req.used[:, :4].all() and not req.used[:, 4:28].any()
    assert req.crop[0] == 26 and req.crop[2] == 12 and req.wraps[0]
    assert req.crop_nowrap[0] == 0 and req.crop_nowrap[2] == 32


def test_aligned_crop_and_block_average():
    assert focus.aligned_crop((6, 2, 20, 12), 2, 32, 32) == (4, 0, 24, 16)
    assert focus.aligned_crop((30, 0, 6, 4), 2, 32, 32) == (28, 0, 8, 4)        # wraps: stays wrapping
    assert focus.aligned_crop((1, 1, 30, 30), 3, 32, 32) == (0, 0, 32, 32)
    v = np.arange(16.0).reshape(4, 4)
    assert np.allclose(focus.block_average(v, 1), [[2.5, 4.5], [10.5, 12.5]])
    assert focus.block_average(v, 0) is v
    with pytest.raises(FocusError):
        focus.block_average(v, 3)


# -- (wi, wo) weighting ----------------------------------------------------------------------------
def test_histograms_and_config_weights():
    req = _shot()
    hv = focus.view_histogram(req)
    assert hv.sum() == pytest.approx(1.0) and np.count_nonzero(hv) == 1
    s = 0.5 * np.sin(np.radians(40)) / (1 + np.cos(np.radians(40)))   # stereographic x of 40 degrees
    iy, ix = np.unravel_index(np.argmax(hv), hv.shape)
    assert ix == int((s * 2 + 1) / 2 * 16) and iy == 8
    assert focus.light_histogram(req).sum() == pytest.approx(1.0)
    # three configurations: the shot's own (wi, wo), a near one, a far one
    lights = np.array([_direction(30, 90), _direction(35, 90), _direction(80, 270)])
    views = np.array([_direction(40), _direction(40), _direction(10, 180)])
    w = focus.config_weights(req, lights, views, floor=0.1)
    assert w.mean() == pytest.approx(1.0)
    assert w[0] == pytest.approx(0.1 + 0.9 * 3) and w[1] == pytest.approx(0.1) and w[2] == pytest.approx(0.1)
    assert np.allclose(focus.config_weights(req, lights, views, floor=1.0), 1.0)
    with pytest.raises(FocusError, match="floor"):
        focus.config_weights(req, lights, views, floor=1.5)


def test_unlit_shot_weights_by_view_alone():
    req = _shot()
    req.light_weights = np.zeros_like(req.light_weights)
    lights = np.array([_direction(0), _direction(60), _direction(20)])
    views = np.array([_direction(40), _direction(40), _direction(80)])
    w = focus.config_weights(req, lights, views, floor=0.0)
    assert w[0] == pytest.approx(1.5) and w[1] == pytest.approx(1.5) and w[2] == 0.0


# -- the file ----------------------------------------------------------------------------------------
def test_round_trip(tmp_path):
    req = _shot(28.0, 36.0)
    path = focus.write_requirements(req, tmp_path / "fabric_Scene_Camera.focus.json")
    assert (tmp_path / "fabric_Scene_Camera.focus.npz").is_file()
    doc = json.loads(path.read_text())
    assert doc["format"] == "nbtf-focus" and doc["focus_version"] == 1
    assert doc["texels"]["crop"] == list(req.crop) and doc["level"] == req.level
    assert doc["summary"] == req.summary() and doc["arrays"]["file"] == "fabric_Scene_Camera.focus.npz"
    back = focus.read_requirements(path)
    assert (back.height, back.width, back.crop, back.crop_nowrap, back.wraps, back.level) == \
        (req.height, req.width, req.crop, req.crop_nowrap, req.wraps, req.level)
    assert back.summary() == req.summary()
    for name in focus.ARRAYS:
        assert np.array_equal(getattr(back, name), getattr(req, name)), name
    assert not list(tmp_path.glob(".*tmp*"))          # nothing left of the atomic writes


def test_json_without_arrays_still_gives_crop_and_level(tmp_path):
    path = focus.write_requirements(_shot(), tmp_path / "a.focus.json")
    doc = json.loads(path.read_text())
    del doc["arrays"]
    path.write_text(json.dumps(doc))
    back = focus.read_requirements(path)
    assert back.crop == (6, 2, 20, 12) and not back.has_arrays
    with pytest.raises(FocusError, match="needs the arrays file"):
        focus.config_weights(back, np.array([_direction(0)]), np.array([_direction(0)]))


def _written(tmp_path, edit=None, npz_edit=None):
    path = focus.write_requirements(_shot(), tmp_path / "a.focus.json")
    if edit is not None:
        doc = json.loads(path.read_text())
        edit(doc)
        path.write_text(json.dumps(doc))
    if npz_edit is not None:
        npz = tmp_path / "a.focus.npz"
        with np.load(npz) as d:
            arrays = dict(d)
        npz_edit(arrays)
        np.savez(npz, **arrays)
    return path


@pytest.mark.parametrize("edit, message", [
    (lambda d: d.update(focus_version=2), "unsupported focus version 2"),
    (lambda d: d.update(format="nbtf"), "not a requirements file"),
    (lambda d: d.pop("level"), "missing field 'level'"),
    (lambda d: d["texels"].pop("crop"), "missing field texels.'crop'"),
    (lambda d: d.update(height=0), "texel grid must be positive"),
    (lambda d: d["texels"].update(crop=[40, 0, 4, 4]), "does not fit the 32 x 32"),
    (lambda d: d["texels"].update(crop_nowrap=[30, 0, 4, 4]), "crosses the grid's edge"),
    (lambda d: d["texels"].update(wraps=[True, False]), "disagrees with the crop"),
    (lambda d: d.update(level=6), "level 6"),
    (lambda d: d.update(hits=0), "no seen point"),
    (lambda d: d.update(height=64), "texel grid of the JSON"),
    (lambda d: d["arrays"].update(file="../x.npz"), "plain file name"),
])
def test_bad_files_are_refused_naming_the_file(tmp_path, edit, message):
    path = _written(tmp_path, edit)
    with pytest.raises(FocusError, match=message) as err:
        focus.read_requirements(path)
    assert str(tmp_path) in str(err.value)


@pytest.mark.parametrize("npz_edit, message", [
    (lambda a: a.update(view_dirs=a["view_dirs"][:-1]), "array 'view_dirs' has shape"),
    (lambda a: a.pop("footprints"), "missing arrays footprints"),
    (lambda a: a.update(texel_weights=a["texel_weights"] * np.nan), "NaN"),
    (lambda a: a.update(texel_weights=np.zeros_like(a["texel_weights"])), "all zero"),
    (lambda a: a.update(light_weights=-a["light_weights"]), "negative"),
    (lambda a: a.update(texel_coords=a["texel_coords"] + 32.0), "leaves the 32 x 32 tile"),
])
def test_bad_arrays_are_refused_naming_the_npz(tmp_path, npz_edit, message):
    path = _written(tmp_path, npz_edit=npz_edit)
    with pytest.raises(FocusError, match=message) as err:
        focus.read_requirements(path)
    assert "a.focus.npz" in str(err.value)


def test_missing_files(tmp_path):
    with pytest.raises(FocusError, match="no such requirements file"):
        focus.read_requirements(tmp_path / "none.focus.json")
    path = _written(tmp_path)
    (tmp_path / "a.focus.npz").unlink()
    with pytest.raises(FocusError, match="arrays file named by a.focus.json is missing"):
        focus.read_requirements(path)
    (tmp_path / "b.focus.json").write_text("{not json")
    with pytest.raises(FocusError, match="invalid JSON"):
        focus.read_requirements(tmp_path / "b.focus.json")
    with pytest.raises(FocusError, match="ends in .focus.json"):
        focus.write_requirements(_shot(), tmp_path / "c.json")


def test_no_seen_point_is_refused_never_an_empty_file(tmp_path):
    with pytest.raises(FocusError, match="sees none"):
        focus.build_requirements(8, 8, np.zeros((0, 2)), np.zeros((0, 2, 2)), np.zeros((0, 3)))
    assert not list(tmp_path.iterdir())


def test_checks_against_asset_and_source(tmp_path):
    req = focus.read_requirements(focus.write_requirements(_shot(), tmp_path / "a.focus.json"))
    focus.check_asset(req, {"name": "fabric", "height": 32, "width": 32})
    with pytest.raises(FocusError, match="for asset 'fabric', not 'leather'") as err:
        focus.check_asset(req, {"name": "leather", "height": 32, "width": 32})
    assert "a.focus.json" in str(err.value)
    with pytest.raises(FocusError, match="32 x 32 texel grid, the asset 'fabric' has 64 x 32"):
        focus.check_asset(req, {"name": "fabric", "height": 32, "width": 64})
    assert focus.check_source(req, 32, 32, 16) == (0, 0)
    with pytest.raises(FocusError, match="source has 64 x 64: another sample size"):
        focus.check_source(req, 64, 64)
    with pytest.raises(FocusError, match="source of 16 configurations, this one has 81"):
        focus.check_source(req, 32, 32, 81)
    # an asset fitted on a crop of a larger source: the offset of its grid there
    req.asset.update(source_crop=[10, 20, 32, 32], source_uncropped_shape=[128, 96, 16, 3])
    assert focus.check_source(req, 128, 96) == (10, 20)
