"""The Principled-BSDF BTF capture (tests/principled_btf.py) and the four-scene harness (tests/scene_harness.py).

Capture: its values equal a direct render of one plane under one sun (the
bpy_scene plane, a tilted orthographic camera: a different code path, OSL
where the capture renders SVM), the Principled BSDF is linear in its base
colour, configurations below the horizon are 0, and the image folder it
writes reads back through ``open_btf``. Reference materials: texel (r, c) of
the albedo lands where the add-on puts texel (r, c) of its maps.

Harness: in each scene the Principled material against itself (another
seed) differs by nothing beyond noise, the Diffuse baseline clearly does.
``pytest -s`` prints the values.
"""

from __future__ import annotations

import bpy_scene as bs
import numpy as np
import pytest

pytestmark = [pytest.mark.bpy, pytest.mark.skipif(not bs.have_bpy_osl(), reason="needs bpy with Cycles OSL")]

REL = 1e-3
ABS = 1e-6
PARAMS = {"roughness": 0.3, "sheen_weight": 0.4, "sheen_roughness": 0.3}
# (theta_l, phi_l, theta_v, phi_v) in degrees
CONFIGS = [(0.0, 0.0, 0.0, 0.0), (30.0, 20.0, 45.0, 200.0), (60.0, -120.0, 70.0, 10.0),
           (75.0, 90.0, 20.0, -60.0), (40.0, 0.0, 40.0, 180.0)]
SELF_MAX = 0.03       # Principled vs itself: observed 0 .. 0.019 over 5 seed triples per scene
DIFFUSE_MIN = 0.06    # Diffuse baseline: observed 0.11 .. 0.23


@pytest.fixture(scope="module")
def pb():
    import principled_btf  # noqa: PLC0415

    return principled_btf


@pytest.fixture(scope="module")
def sh():
    import scene_harness  # noqa: PLC0415

    return scene_harness


def _sampling(rows):
    from trainer.core.sampling import AngularSampling  # noqa: PLC0415

    return AngularSampling.explicit_degrees(rows)


def _single_render(pb, tmp, config, base_color, strength=2.0, **params):
    """f_cos of one uniform plane: sun from wi, orthographic camera along wo (world = tangent frame)."""
    scene, plane, cam = bs.reset_scene(4)
    bs.tilt_camera(cam, config[2], config[3])
    cam.data.ortho_scale = 0.2
    plane.scale = (50.0, 50.0, 1.0)
    pb.assign(plane, pb._uniform_principled("single", base_color, params))
    bs.add_sun(scene, bs.direction(config[0], config[1]), strength=strength)
    img = bs.render_rgb(scene, tmp, "single") / strength
    assert np.ptp(img.reshape(-1, 3), axis=0).max() <= 1e-6 * img.max()  # every pixel sees the plane
    return img[0, 0].astype(np.float64)


def _close(a, b, rel=REL, abs_=ABS):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return np.all(np.abs(a - b) <= rel * np.abs(b) + abs_), np.max(np.abs(a - b) / (np.abs(b) + 1e-12))


def test_capture_equals_single_plane_renders(pb, tmp_path):
    albedo = np.array([[[0.8, 0.45, 0.1], [0.05, 0.3, 0.9]]])  # 1 x 2 texels
    values = pb.capture_values(albedo, _sampling(CONFIGS), **PARAMS)
    assert values.shape == (1, 2, len(CONFIGS), 3) and values.dtype == np.float32
    for x in range(2):
        for c, config in enumerate(CONFIGS):
            ref = _single_render(pb, tmp_path, config, albedo[0, x], **PARAMS)
            assert ref.min() > 1e-3  # not vacuous
            ok, worst = _close(values[0, x, c], ref)
            assert ok, f"texel {x}, config {config}: capture {values[0, x, c]} render {ref} (rel {worst:.2g})"


def test_principled_is_linear_in_base_colour(pb):
    from trainer.core.sampling import parse_spec  # noqa: PLC0415

    smp = parse_spec("grid:7,6")
    for params in ({"roughness": 0.5}, PARAMS):
        v = pb.principled_values(smp, [1.0, 0.0, 0.3, (0.9, 0.2, 0.55)], **params)
        white, black = v[:, 0], v[:, 1]
        assert np.all(white > black) and black.max() > 0.01  # specular (and sheen) independent of the colour
        for k, color in ((2, np.full(3, 0.3)), (3, np.array([0.9, 0.2, 0.55]))):
            ok, worst = _close(v[:, k], pb.combine(color[None, None], white, black)[0, 0])
            assert ok, f"{params}: base colour {color} is not black + colour (white - black): rel {worst:.2g}"


def test_below_horizon_is_zero(pb, tmp_path):
    rows = [(95.0, 0.0, 30.0, 0.0), (30.0, 0.0, 95.0, 90.0), (90.0, 10.0, 20.0, 0.0), (120.0, 0.0, 130.0, 0.0),
            (30.0, 0.0, 30.0, 180.0)]
    values = pb.capture_values(np.full((2, 2, 3), 0.7), _sampling(rows), roughness=0.4)
    assert np.all(values[:, :, :4] == 0.0)
    assert np.all(values[:, :, 4] > 0.01)
    # Cycles agrees for a light below the horizon (a view from below would see the back face shaded as front)
    scene, plane, _ = bs.reset_scene(4)
    pb.assign(plane, pb._uniform_principled("below", (1.0, 1.0, 1.0), {"roughness": 0.4}))
    bs.add_sun(scene, bs.direction(95.0, 0.0), strength=5.0)
    assert np.all(bs.render_rgb(scene, tmp_path, "below") == 0.0)


def test_image_folder_round_trip(pb, tmp_path):
    from trainer.core.sampling import parse_spec  # noqa: PLC0415
    from trainer.formats import open_btf  # noqa: PLC0415

    rng = np.random.default_rng(5)
    albedo = rng.uniform(0.0, 1.0, (4, 5, 3))
    smp = parse_spec("grid:5,3")
    path = pb.capture_principled(tmp_path / "btf", albedo, smp, roughness=0.35, sheen_weight=0.2,
                                 texel_size_mm=0.7)
    ds = open_btf(path)
    assert (ds.height, ds.width, ds.n_configs) == (4, 5, 15)
    assert ds.sampling == smp and ds.sampling.is_product
    assert ds.cosine_included is True
    assert ds.texel_size_mm == pytest.approx(0.7)
    expect = pb.capture_values(albedo, smp, roughness=0.35, sheen_weight=0.2)
    np.testing.assert_array_equal(ds.to_array(), expect)
    assert not np.allclose(expect[0, 0], expect[1, 2])  # texels differ


def test_reference_texel_orientation_and_scale(pb, tmp_path):
    material = bs.load("blender_addon.material")
    rng = np.random.default_rng(6)
    albedo = rng.uniform(0.05, 0.95, (4, 4, 3))
    # the albedo image holds the same pixels as an add-on map written from the same array
    scene, plane, _ = bs.reset_scene(8)
    ours = pb.albedo_image(albedo, "ours")
    rgba = np.concatenate([albedo, np.ones((4, 4, 1))], axis=-1)
    theirs = material.ensure_image("theirs", rgba, [])
    np.testing.assert_array_equal(np.array(ours.pixels[:]), np.array(theirs.pixels[:]))
    # top view of the 2 m plane (UV 0..1), uv_scale 2: pixel (r, c) shows texel (r mod 4, c mod 4)
    rows, cols = np.meshgrid(np.arange(8), np.arange(8), indexing="ij")
    expect_albedo = albedo[rows % 4, cols % 4]
    bs.add_sun(scene, (0.0, 0.0, 1.0), strength=1.0)
    pb.assign(plane, pb.diffuse_material(albedo, uv_scale=2.0))
    ok, worst = _close(bs.render_rgb(scene, tmp_path, "diffuse"), expect_albedo / np.pi)
    assert ok, f"Diffuse reference: texel layout differs (rel {worst:.2g})"
    pb.assign(plane, pb.principled_material(albedo, uv_scale=(2.0, 2.0), roughness=0.4))
    img = bs.render_rgb(scene, tmp_path, "principled")
    v = pb.principled_values(_sampling([(0.0, 0.0, 0.0, 0.0)]), [1.0, 0.0], roughness=0.4)
    ok, worst = _close(img, pb.combine(expect_albedo, v[:, 0], v[:, 1])[:, :, 0])
    assert ok, f"Principled reference: texel layout or parameters differ (rel {worst:.2g})"


@pytest.mark.parametrize("scene_name", ["sun", "sun_sky", "hdr", "bounce"])
def test_harness_self_vs_diffuse_baseline(pb, sh, scene_name):
    rng = np.random.default_rng(3)
    albedo = rng.uniform(0.05, 0.8, (8, 8, 3))
    uv = (8.0, 4.0)  # square texels at the sphere's equator

    def principled(obj):
        pb.assign(obj, pb.principled_material(albedo, uv_scale=uv, roughness=0.35))

    def diffuse(obj):
        pb.assign(obj, pb.diffuse_material(albedo, uv_scale=uv))

    ref, mask = sh.render_scene(scene_name, principled, seed=0)
    ref2, _ = sh.render_scene(scene_name, principled, seed=1)
    again, _ = sh.render_scene(scene_name, principled, seed=2)
    base, mask2 = sh.render_scene(scene_name, diffuse, seed=2)
    assert ref.shape == (sh.RESOLUTION, sh.RESOLUTION, 3) and np.array_equal(mask, mask2)
    assert 800 < mask.sum() < 2000 and not mask[0, 0]  # the sphere, inside the frame
    assert np.all(np.isfinite(ref)) and sh.rms(ref, mask) > 0.05
    noise = sh.relative_noise(ref, ref2, mask)
    same = sh.relative_rmse_beyond_noise(again, ref, ref2, mask)
    baseline = sh.relative_rmse_beyond_noise(base, ref, ref2, mask)
    print(f"\n[harness] {scene_name}: noise {noise:.4f}, Principled vs itself {same:.4f}, "
          f"Diffuse baseline {baseline:.4f}")
    assert same < SELF_MAX
    assert baseline > DIFFUSE_MIN and baseline > 3 * same


def test_harness_renders_on_the_device_named_and_never_falls_back_unnoticed(sh, monkeypatch):
    """$NBTF_CYCLES_DEVICE moves the harness scenes to a GPU back end (the OptiX run of docs/rendering.md);
    a back end Cycles does not find here is an error naming the variable, not a CPU render."""
    monkeypatch.delenv(bs.DEVICE_ENV, raising=False)
    scene, _ = sh.build_scene("sun", 8)
    assert scene.cycles.device == "CPU"
    import bpy  # noqa: PLC0415

    prefs = bpy.context.preferences.addons["cycles"].preferences
    prefs.refresh_devices()
    if any(d.type == "OPTIX" for d in prefs.devices):
        pytest.skip("this machine has an OptiX device: the missing-device error cannot be provoked")
    monkeypatch.setenv(bs.DEVICE_ENV, "optix")
    with pytest.raises(RuntimeError, match=r"NBTF_CYCLES_DEVICE=OPTIX: Cycles finds no OPTIX device"):
        sh.build_scene("sun", 8)
    monkeypatch.setenv(bs.DEVICE_ENV, "VULKAN")
    with pytest.raises(RuntimeError, match="not a Cycles device; use CPU or one of OPTIX"):
        sh.build_scene("sun", 8)
    monkeypatch.setenv(bs.DEVICE_ENV, "cpu")
    assert sh.build_scene("sun", 8)[0].cycles.device == "CPU"
