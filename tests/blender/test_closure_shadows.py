"""Closure mode is lit and shadowed by Cycles like any material, and mirrors the BTF where the UVs do.

1. A closure-mode asset that is exactly a Lambertian of albedo ``a`` (one ramp on the normal, no
   GGX, knots ``a * i / 7``: ramp(cos) = a cos, diffuse_ramp returns ramp / pi) renders like a
   Diffuse BSDF (and a Principled BSDF with IOR level 0) of colour ``a``: ``E a cos / pi``.
2. The issue's acceptance: "Shadows from a glass pane, a volume and a shadow-invisible object look
   as they do for a Principled BSDF". The occluders sit outside the orthographic camera's view
   (above and beside the plane), so every pixel is the plane; Cycles' default bounces and caustic
   settings, 16 samples. With a delta sun (angle 0) and Cycles' defaults (no MNEE) the glass pane's
   shadow is black plus the diffuse-glossy-diffuse caustics Cycles path-traces; the volume's is
   attenuated by exp(-density * length); the shadow-invisible cube casts none. Closure mode takes
   the same random numbers as the Principled BSDF (one cosine-sampled diffuse lobe), so the same
   seed gives the same paths.
3. Handedness: a plane with a negative X scale (transform not applied; single-user mesh, which
   Cycles bakes into world space, and an instanced mesh, which it does not) and a Mirror modifier
   (UVs not mirrored) mirror the BTF: the frame is (t along +u, b along +v), left-handed there;
   a frame turned by 180 degrees (b = n x t unsigned) renders differently (checked).
"""

from __future__ import annotations

import functools
import math
import os

import bpy_scene as bs
import numpy as np
import pytest
from lobe_assets import attach_tables, with_lobes

pytestmark = [pytest.mark.bpy, pytest.mark.skipif(not bs.have_bpy_osl(), reason="needs bpy with Cycles OSL")]

REL = 2e-3
ABS = 1e-5
_assert_close = functools.partial(bs.assert_close, rel=REL, abs_=ABS)
ALBEDO = (0.8, 0.5, 0.2)
SHADOW_RES = 32
SHADOW_SUN = (30.0, 0.0)          # theta from the zenith, phi (degrees)
SHADOW_E = 2.0
AGREE = 0.02                      # relative RMSE, closure vs Principled, over the plane


def _print(msg: str) -> None:
    if os.environ.get("NBTF_PRINT_ERRORS"):
        print(msg)


# -- helpers ---------------------------------------------------------------------------------------
def lambert_asset(lobes, albedo=ALBEDO, size: int = 8, latent_dim: int = 4, seed: int = 2):
    """A closure-mode asset that is a Lambertian of ``albedo``: one ramp on the normal, no GGX.

    The last (only) layer has zero weights, and biases with ``softplus(b) * exp(mean) = a``: the head
    scales knot i by i / 7, so the ramp is ``a * cos``; the whitening mean is uniform, so one bias set
    serves every texel.
    """
    asset = bs.random_asset(size, latent_dim=latent_dim, hidden=(8,), seed=seed, uniform=True)
    mean = asset.whitening.mean[0, 0].astype(np.float64)
    assert np.all(asset.whitening.mean == asset.whitening.mean[0, 0])
    layout = lobes.LobeLayout(1, False)
    knots = np.broadcast_to(np.asarray(albedo, dtype=np.float64), (lobes.RAMP_KNOTS, 3))
    bias = np.log(np.expm1(knots / np.exp(mean)))
    weight = np.zeros((layout.n_outputs, latent_dim + 2), dtype=np.float32)
    asset.lobe_decoder = lobes.LobeDecoderWeights(latent_dim, layout, [weight], [bias.reshape(-1).astype(np.float32)])
    return attach_tables(asset, lobes)


def node_material(name: str, make):
    """A material whose node tree is ``make(nodes, links, output)`` (output: the Material Output node)."""
    import bpy

    mat = bpy.data.materials.new(name)
    if mat.node_tree is None:
        mat.use_nodes = True
    nt = mat.node_tree
    for node in list(nt.nodes):
        nt.nodes.remove(node)
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    make(nt.nodes, nt.links, out)
    return mat


def surface(kind: str, color):
    """``diffuse``: a Diffuse BSDF; ``principled``: base colour, roughness 1, IOR level 0 (Lambert);
    ``glass``: a Glass BSDF, roughness 0, IOR 1.5."""
    def make(nodes, links, out):
        if kind == "diffuse":
            s = nodes.new("ShaderNodeBsdfDiffuse")
            s.inputs["Color"].default_value = (*color, 1.0)
        elif kind == "principled":
            s = nodes.new("ShaderNodeBsdfPrincipled")
            s.inputs["Base Color"].default_value = (*color, 1.0)
            s.inputs["Roughness"].default_value = 1.0
            s.inputs["Specular IOR Level"].default_value = 0.0
        else:
            s = nodes.new("ShaderNodeBsdfGlass")
            s.inputs["Color"].default_value = (*color, 1.0)
            s.inputs["Roughness"].default_value = 0.0
            s.inputs["IOR"].default_value = 1.5
        links.new(s.outputs["BSDF"], out.inputs["Surface"])
    return node_material(kind, make)


def volume_only(density: float):
    def make(nodes, links, out):
        v = nodes.new("ShaderNodeVolumePrincipled")
        v.inputs["Density"].default_value = density
        links.new(v.outputs["Volume"], out.inputs["Volume"])
    return node_material("volume", make)


def rel_rmse(img, ref) -> float:
    return float(np.sqrt(np.mean((img - ref) ** 2)) / np.sqrt(np.mean(ref ** 2)))


# -- 1. the Lambert asset ---------------------------------------------------------------------------
@pytest.mark.parametrize("theta_i,phi_i", [(0.0, 0.0), (30.0, 45.0), (60.0, 200.0), (85.0, -60.0)])
def test_lambert_closure_asset_renders_like_a_diffuse_bsdf(mods, tmp_path, theta_i, phi_i):
    material, lobes = mods
    asset = lambert_asset(lobes)
    wi = bs.direction(theta_i, phi_i)
    renders = {}
    for kind in ("closure", "diffuse", "principled"):
        scene, plane, _ = bs.reset_scene(8)
        bs.add_sun(scene, wi, strength=2.0)
        if kind == "closure":
            material.build_material(asset, plane, mode="closure")
        else:
            plane.data.materials.append(surface(kind, ALBEDO))
        renders[kind] = bs.render_rgb(scene, tmp_path, kind).astype(np.float64)
    lambert = np.broadcast_to(2.0 * np.asarray(ALBEDO) * wi[2] / math.pi, renders["closure"].shape)
    _print(f"\n[lambert {theta_i}/{phi_i}] closure vs diffuse max rel "
           f"{np.max(np.abs(renders['closure'] / renders['diffuse'] - 1)):.3g}")
    _assert_close(renders["closure"], renders["diffuse"])
    _assert_close(renders["diffuse"], lambert)            # a white diffuse under a sun E renders E cos / pi
    _assert_close(renders["principled"], renders["diffuse"])   # what test 2 compares against is Lambert too


# -- 2. shadows -------------------------------------------------------------------------------------
# Boxes (centre, half extents), outside the camera's view (x > 1), shadowing the middle of the plane.
OCCLUDERS = {
    "glass": ((1.5, 0.0, 2.0), (0.4, 0.5, 0.025)),      # a thin glass pane
    "volume": ((1.5, 0.0, 2.0), (0.4, 0.4, 0.4)),       # a cube, Principled Volume density 1, no surface
    "invisible": ((1.5, 0.0, 2.0), (0.4, 0.4, 0.4)),    # a black opaque cube, visible_shadow off
}


def add_occluder(kind: str, shadow_visible: bool = False):
    """The occluder ``kind``; the cube is black so that its own bounce light changes nothing."""
    import bpy

    centre, half = OCCLUDERS[kind]
    bpy.ops.mesh.primitive_cube_add(size=2.0, location=centre)
    ob = bpy.context.active_object
    ob.scale = half
    if kind == "glass":
        ob.data.materials.append(surface("glass", (1.0, 1.0, 1.0)))
    elif kind == "volume":
        ob.data.materials.append(volume_only(1.0))
    else:
        ob.data.materials.append(surface("diffuse", (0.0, 0.0, 0.0)))
        ob.visible_shadow = shadow_visible
    return ob


def shadow_render(mods, tmp_path, plane_kind: str, occluder: str | None, seed: int = 0,
                  shadow_visible: bool = False) -> np.ndarray:
    material, lobes = mods
    scene, plane, _ = bs.reset_scene(SHADOW_RES)
    scene.cycles.max_bounces = 12          # Cycles' default (bpy_scene sets 0); the others stay default
    scene.cycles.samples = 16
    scene.cycles.seed = seed
    bs.add_sun(scene, bs.direction(*SHADOW_SUN), strength=SHADOW_E)
    if occluder is not None:
        add_occluder(occluder, shadow_visible)
    if plane_kind == "closure":
        material.build_material(lambert_asset(lobes), plane, mode="closure")
    else:
        plane.data.materials.append(surface("principled", ALBEDO))
    name = f"{plane_kind}_{occluder}_{seed}_{int(shadow_visible)}"
    return bs.render_rgb(scene, tmp_path, name).astype(np.float64)


def box_shadow(centre, half, res: int = SHADOW_RES):
    """Per pixel: the sun ray's length inside the box from the pixel centre, and whether the rays
    from all four pixel corners hit it (the shadow's core, away from its edge)."""
    wi = bs.direction(*SHADOW_SUN)
    lo, hi = np.asarray(centre) - np.asarray(half), np.asarray(centre) + np.asarray(half)

    def length(p):
        with np.errstate(divide="ignore", invalid="ignore"):
            t0, t1 = (lo - p) / wi, (hi - p) / wi
        tmin = np.nanmax(np.where(np.isfinite(t0), np.minimum(t0, t1), -np.inf), axis=-1)
        tmax = np.nanmin(np.where(np.isfinite(t0), np.maximum(t0, t1), np.inf), axis=-1)
        inside = np.all(np.isfinite(t0) | ((p >= lo) & (p <= hi)), axis=-1)
        return np.where(inside, np.maximum(tmax - np.maximum(tmin, 0.0), 0.0), 0.0)

    centres = bs.texel_centres(res, res)
    px = 2.0 / res
    corners = [centres + np.array([dx, dy, 0.0]) * px / 2 for dx in (-1, 1) for dy in (-1, 1)]
    core = np.all([length(c) > 0.0 for c in corners], axis=0)
    return length(centres), core


@pytest.mark.parametrize("occluder", ["glass", "volume", "invisible"])
def test_shadows_match_a_principled_bsdf(mods, tmp_path, occluder):
    free = shadow_render(mods, tmp_path, "principled", None)
    p0 = shadow_render(mods, tmp_path, "principled", occluder, seed=0)
    p1 = shadow_render(mods, tmp_path, "principled", occluder, seed=1)
    c0 = shadow_render(mods, tmp_path, "closure", occluder, seed=0)
    c1 = shadow_render(mods, tmp_path, "closure", occluder, seed=1)
    noise = rel_rmse(p1, p0)
    same, cross = rel_rmse(c0, p0), rel_rmse(c1, p0)
    length, core = box_shadow(*OCCLUDERS[occluder])
    ratio = np.mean(p0 / free, axis=-1)
    _print(f"\n[shadow {occluder}] rel RMSE closure vs principled: same seed {same:.3g}, other seed "
           f"{cross:.3g}; noise (principled, two seeds) {noise:.3g}; core {int(core.sum())} px, "
           f"shadow/free there: mean {np.mean(ratio[core]):.3g} median {np.median(ratio[core]):.3g}")
    assert core.sum() >= 40
    assert same < AGREE, (same, noise)
    assert cross < 1.25 * noise + AGREE, (cross, noise)
    if occluder == "glass":     # opaque to Cycles' shadow rays: the core is black up to path-traced caustics
        assert np.median(ratio[core]) < 0.05 and np.mean(ratio[core]) < 0.3
    elif occluder == "volume":  # attenuated, not blocked: exp(-length) is 0.40 .. 0.9 here
        assert 0.2 < np.mean(ratio[core]) < 0.75
        transmittance = np.exp(-1.0 * length)     # density 1: extinction 1 per metre
        _print(f"[shadow volume] max |shadow/free - exp(-length)| in the core "
               f"{np.max(np.abs(ratio - transmittance)[core]):.3g}")
        assert np.max(np.abs(ratio - transmittance)[core]) < 0.05
    else:                       # no shadow at all: exactly the unoccluded render (same seed, same paths)
        free_closure = shadow_render(mods, tmp_path, "closure", None)
        assert rel_rmse(c0, free_closure) < 1e-5
        assert rel_rmse(p0, free) < 1e-5
        # not vacuous: the same cube with its shadow visible does cast one
        seen = shadow_render(mods, tmp_path, "closure", occluder, shadow_visible=True)
        assert np.max(np.mean(seen / free_closure, axis=-1)[core]) < 0.05


# -- 3. handedness ----------------------------------------------------------------------------------
def lobe_asset(lobes, width: int = 8, seed: int = 7):
    """A random anisotropic lobe asset (3 ramps, 2 tilted, and an anisotropic tilted GGX)."""
    asset = bs.random_asset(8, width, latent_dim=6, hidden=(16, 16), seed=seed)
    return with_lobes(asset, lobes, seed=seed)


def lobe_reference(lobes, asset, wi_local, mirror_u: bool = False) -> np.ndarray:
    """numpy radiance (H, W, 3) under a sun of strength 1, the view straight down (local (0, 0, 1)),
    the light ``wi_local`` in the BTF's tangent frame; ``mirror_u``: pixel column c shows texel
    column W-1-c."""
    lat, mean = asset.latents, asset.whitening.mean
    if mirror_u:
        lat, mean = lat[:, ::-1], mean[:, ::-1]
    H, W, k = lat.shape
    f = lobes.evaluate(asset.lobe_decoder, lat.reshape(-1, k), mean.reshape(-1, 3),
                       np.asarray(wi_local, dtype=np.float64), np.array([0.0, 0.0, 1.0]))
    return f.reshape(H, W, 3)


def mirrored_expectations(lobes, asset, wi):
    """(expected, turned): the texel columns mirrored (u runs along world -x) in both; the frame
    t = -x, b = +y (mirrored: local wi = (-wx, wy, wz)) or turned by 180 degrees (t = -x, b = -y)."""
    expected = lobe_reference(lobes, asset, [-wi[0], wi[1], wi[2]], mirror_u=True)
    turned = lobe_reference(lobes, asset, [-wi[0], -wi[1], wi[2]], mirror_u=True)
    return expected, turned


@pytest.mark.parametrize("instanced", [False, True], ids=["single-user", "instanced"])
def test_negative_scale_mirrors_the_btf(mods, tmp_path, instanced):
    """Object scale (-1, 1, 1), not applied: world x = -object x, so the UV tangent (+u) is world -x
    while +v stays +y and the normal +z: a left-handed frame, the BTF mirrored (texel columns
    reversed, local wi = (-wx, wy, wz)), not turned by 180 degrees (local (-wx, -wy, wz))."""
    material, lobes = mods
    asset = lobe_asset(lobes)
    scene, plane, _ = bs.reset_scene(8)
    plane.scale = (-1.0, 1.0, 1.0)
    wi = bs.direction(55.0, 20.0)
    bs.add_sun(scene, wi, strength=1.0)
    material.build_material(asset, plane, mode="closure")
    if instanced:   # a second user of the mesh, out of view: Cycles keeps the object transform
        twin = plane.copy()
        twin.location = (10.0, 0.0, 0.0)
        scene.collection.objects.link(twin)
        assert twin.data == plane.data
    img = bs.render_rgb(scene, tmp_path).astype(np.float64)
    expected, turned = mirrored_expectations(lobes, asset, wi)
    _print(f"\n[negative scale {instanced=}] max rel err {np.max(np.abs(img - expected)) / np.max(expected):.3g}, "
           f"turned frame {np.max(np.abs(img - turned)) / np.max(expected):.3g}")
    _assert_close(img, expected)
    assert np.max(np.abs(turned - expected)) > 10 * REL * np.max(np.abs(expected))


def test_mirror_modifier_mirrors_the_btf(mods, tmp_path):
    """A half plane (x in 0..1, UV 0..1) with a Mirror modifier on X (UVs not mirrored): the right
    half is the BTF as it is, the left half its mirror image (as with the negative scale)."""
    import bpy

    material, lobes = mods
    asset = lobe_asset(lobes, width=4, seed=8)          # 4 texel columns per half: pixel = texel
    scene, plane, _ = bs.reset_scene(8)
    for v in plane.data.vertices:
        v.co.x = (v.co.x + 1.0) / 2.0
    mod = plane.modifiers.new("Mirror", "MIRROR")
    mod.use_axis = (True, False, False)
    mod.use_mirror_u = False
    mod.use_clip = True
    mod.use_mirror_merge = True
    wi = bs.direction(50.0, -35.0)
    bs.add_sun(scene, wi, strength=1.0)
    material.build_material(asset, plane, mode="closure")
    bpy.context.view_layer.update()
    img = bs.render_rgb(scene, tmp_path).astype(np.float64)
    right = lobe_reference(lobes, asset, wi)
    left, left_turned = mirrored_expectations(lobes, asset, wi)
    expected = np.concatenate([left, right], axis=1)
    turned = np.concatenate([left_turned, right], axis=1)
    _print(f"\n[mirror modifier] max rel err {np.max(np.abs(img - expected)) / np.max(expected):.3g}, "
           f"turned frame {np.max(np.abs(img - turned)) / np.max(expected):.3g}")
    _assert_close(img, expected)
    assert np.max(np.abs(turned - expected)) > 10 * REL * np.max(np.abs(expected))
