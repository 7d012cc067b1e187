# SPDX-License-Identifier: GPL-3.0-or-later
"""Asset -> Cycles material: latent images, the generated OSL script node, drivers, light linking.

``build_material(asset, obj, lights=None, mode=None, representation="neural", ...,
fallback_asset=None, area_samples=2, world_directions=0, slot=None)``

* ``mode="closure"`` (:data:`CLOSURE_MODE`; the default for a neural asset without a PCA
  fallback, else ``"key_lights"``): the lobe decoder's
  shader (``osl.closure_shader``) returns closures that Cycles lights like any
  material: every light, the world, emissive meshes and bounce light, with
  its own shadows, passes and light groups. The builder reads no light and
  touches no light linking (it only removes the object from receiver
  collections it made itself in an earlier key-light build), and writes only
  the chosen material slot. The asset needs a lobe decoder.
* ``mode="key_lights"`` ("Exact key lights") and ``"key_closure"``: the
  paper's decoder evaluated per modeled light (``osl.generator``), below.
* ``slot``: the material slot to write; None = the active slot
  (``obj.active_material_index``) of an object with several slots, else slot 0.

* ``representation``: ``"neural"`` (the OSL script node), ``"pca"`` (the PCA
  fallback node group, SVM) or ``"both"``: a neural ``asset`` plus a PCA
  ``fallback_asset`` of the same texel grid (passing ``fallback_asset`` with
  ``"neural"`` means ``"both"``). The material then holds the script node and
  the PCA group, mixed by a Mix Shader whose factor is the Value node
  ``NBTF Representation``, driven by the material's custom property
  ``nbtf_pca`` (0 = Neural OSL, 1 = PCA fallback; :func:`set_representation`).
* Area lights (square, rectangle, disk, ellipse) are modeled as
  ``area_samples**2`` stratified sample points (``osl.lights.area_offsets``),
  each a point emitter with the area light's cosine falloff and an equal
  share of its power; drivers feed the light's position, its local X / Y
  axes times size_x / size_y, and its -Z axis.
* ``world_directions=K`` (key_lights only) adds the world as (at most) K
  suns in fixed world directions with irradiance ``radiance x solid angle``
  (:func:`world_suns`), over the whole sphere: a constant world colour uses
  the Fibonacci sphere of ``osl.world.world_directions_constant`` (K
  rounded up to even); an equirectangular Environment Texture is
  importance-sampled by luminance (``osl.world.world_directions_image``);
  any other world is rendered once by Cycles to a small equirectangular
  image (``world_capture``) and sampled the same way. These are computed at
  build time; ``mat["nbtf_world_fingerprint"]`` lets the panel flag a world
  changed since (Update Lights).

* Validates everything first (asset, object, lights, Simplify, OSL, the OSL
  source compiles) and raises :class:`MaterialError` without touching the
  scene; only then builds.
* Idempotent: the material ``NBTF <asset name>``, its images
  (``NBTF <name> latents<g>``, ``... stats_mean``, ``... stats_std``) and its
  text block (``NBTF <name>.osl``) are reused and overwritten; the node tree
  and its drivers are rebuilt; nothing accumulates.
* Images: float RGBA, Non-Color, ``CHANNEL_PACKED`` alpha, full float
  precision, packed into the .blend (exact, stored as float EXR), or saved
  as 32-bit EXR files in ``image_dir``. Asset maps
  have row 0 at the top (EXR order); Blender images have row 0 at the
  bottom, so rows are flipped. Texel (row r, column c) covers
  u in [c/W, (c+1)/W], v in [1 - (r+1)/H, 1 - r/H] of one texture repeat.
  The tangent frame's x is +u, y is +v.
* Texture coordinates: UV map -> Mapping (scale, rotation about the normal)
  -> Image Texture (Closest, Repeat). The scale is ``uv_scale`` if given,
  else from ``asset.texel_size_mm`` and the mesh's world-space area per UV
  area (real-world size), else 1.
* Drivers feed each modeled light's sockets: world position
  (``LOC_X/Y/Z``), direction (the local Z axis: RNA path ``matrix_world[2][i]``, column-major; a spot shines along
  -Z), colour x energy, spot size and blend. Moving or animating a light
  updates the shader inputs.
* Light linking (key_lights mode): each modeled light excludes the object
  (``light.light_linking.receiver_collection``), so Cycles does not add the
  light again. In key_closure mode the key light stays linked (Cycles
  supplies its sampling and shadows). A light without a receiver collection
  gets ``NBTF receivers <light>``; one that already has the user's collection
  gets the object added to it as EXCLUDE, its earlier state recorded in
  ``obj["nbtf_light_links"]``. A rebuild, a closure build, ``nbtf.remove_material``
  and a slot swapped by hand (``handlers.py``) undo exactly what was added.

A point or spot light's radius (soft falloff on or off) and a sun's angle
reach the shader by drivers: the irradiance of Cycles' uniform cone of
directions, clipped by the horizon; the BTF is looked up at the light's
centre direction (the PCA group ignores radius and angle). The world cannot be light-linked:
with ``world_directions`` keep ``ambient_strength`` at 0, or the ambient
closure sees the world a second time.
"""

from __future__ import annotations

import math
import os

import bpy

from ..osl import closure_shader, generator
from ..osl import lights as light_model
from ..trainer.core.decoder import fade_limits
from ..trainer.core.errors import NBTFError
from . import bpy_env, closure_nodes, pca_nodes
from .material_common import (  # noqa: F401 (also material's interface: the add-on, tests and benchmarks use them)
    BACKEND_NODE,
    KIND,
    LINK_RECORD,
    MAPPING_NODE,
    PREFIX,
    RECEIVER_PREFIX,
    SWITCH_NODE,
    SWITCH_PROP,
    UV_SCALE_INPUT,
    MaterialError,
    albedo_image_name,
    ambient_albedo,
    assign_slot,
    drive_light,
    ensure_image,
    image_names,
    light_kind,
    light_power_driver,
    material_name,
    needs_light_exclusion,
    release_light_linking,
    remove_created,
    text_name,
    update_light_linking,
)
from .material_nodes import build_closure_nodes, build_neural, light_specs, switch_ui
from .tile_mapping import (  # noqa: F401 (also material's interface)
    AUTO_TILE_PROP,
    TILE_ASPECT_PROP,
    UV_LENGTH_PROP,
    apply_tile_size,
    mapping_scales,
    physical_tile_size,
    record_mapping,
    set_mapping_scale,
    uv_length,
    uv_scale_of,
)
from .world_lights import world_changed, world_fingerprint, world_suns  # noqa: F401 (also material's interface)

REPRESENTATIONS = ("neural", "pca", "both")
MAX_WORLD_DIRECTIONS = 64
CLOSURE_MODE = "closure"
MODES = (CLOSURE_MODE, *generator.MODES)


def check_simplify(scene) -> None:
    if scene.render.use_simplify:
        limit = getattr(scene.cycles, "texture_limit_render", "OFF")
        if limit != "OFF":
            raise MaterialError(
                f"Simplify > Texture Limit (render) is set to {limit}: it would downsample the latent and "
                "statistics maps and corrupt the BTF. Set it to 'No Limit' (or turn Simplify off) and build again.")


def _validate_asset(asset, representation: str) -> None:
    if asset is None:
        raise MaterialError("no asset given")
    try:
        asset.validate()
    except (NBTFError, ValueError) as exc:  # AssetError, or a plain ValueError from a test double's validate
        raise MaterialError(f"asset {getattr(asset, 'name', '?')!r} is invalid: {exc}") from exc
    if representation in ("neural", "both") and asset.method != "neural":
        raise MaterialError(f"asset {asset.name!r} is a {asset.method} asset; the neural representation "
                            "needs a neural asset (use representation='pca')")
    if representation == "pca" and asset.method != "pca":
        raise MaterialError(f"asset {asset.name!r} is a {asset.method} asset; the PCA fallback needs a PCA asset")


def scene_lights(scene) -> list:
    """Light objects of the scene that render (visible in renders), in name order."""
    out = []
    for obj in scene.objects:
        if obj.type == "LIGHT" and not obj.hide_render:
            out.append(obj)
    return sorted(out, key=lambda o: o.name)


def _resolve_lights(scene, lights, mode: str, world_directions: int = 0) -> list:
    if lights is None:
        lights = scene_lights(scene)
    lights = list(lights)
    for lo in lights:
        if getattr(lo, "type", None) != "LIGHT":
            raise MaterialError(f"{getattr(lo, 'name', lo)!r} is not a light object")
        if lo.data.type not in KIND:
            raise MaterialError(f"light {lo.name!r} is a {lo.data.type} light; supported: sun, point, spot, area")
        if lo.data.type == "AREA":
            if getattr(lo.data.cycles, "is_portal", False):
                raise MaterialError(f"area light {lo.name!r} is a portal: portals emit nothing to model; "
                                    "hide it from renders or pass lights=[...] without it")
            spread = float(getattr(lo.data, "spread", math.pi))
            if spread < math.pi - 1e-4:
                raise MaterialError(f"area light {lo.name!r} has Spread {math.degrees(spread):.1f} degrees; the "
                                    "sample-point model assumes 180 degrees (a Lambertian emitter)")
        if lo.data.type == "SPOT":
            scale = lo.scale if lo.parent is None else lo.matrix_world.to_scale()   # (a fresh scale: no update yet)
            sx, sy = (float(abs(v)) for v in scale[:2])
            if abs(sx - sy) > 1e-4 * max(sx, sy, 1e-12):
                raise MaterialError(f"spot light {lo.name!r} is scaled {sx:.3g} x {sy:.3g}: Cycles makes its cone "
                                    "elliptic, the exact key-light modes model a round cone; scale it uniformly, "
                                    "or use the lighting mode Closures, which Cycles lights itself")
        if getattr(lo.data, "node_tree", None) is not None and getattr(lo.data, "use_nodes", False):
            raise MaterialError(f"light {lo.name!r} has a light node tree, which the exact key-light modes do not "
                                "model; remove it, or use the lighting mode Closures")
    if len({lo.name for lo in lights}) != len(lights):
        raise MaterialError("the same light is given twice")
    if mode == "key_lights" and not lights and not world_directions:
        raise MaterialError("key-light mode needs at least one sun, point, spot or area light in the scene; "
                            "add a light (or pass lights=[...]) and build again")
    if mode == "key_closure" and len(lights) != 1:
        raise MaterialError(f"key-closure mode models exactly one key light, got {len(lights)}: "
                            "pass lights=[key_light]")
    return lights


def _validate_object(obj, uv_map: str | None) -> str:
    if obj is None or getattr(obj, "type", None) != "MESH":
        raise MaterialError(f"{getattr(obj, 'name', obj)!r} is not a mesh object")
    layers = obj.data.uv_layers
    if not len(layers):
        raise MaterialError(f"mesh {obj.name!r} has no UV map: the BTF needs UVs for its texel coordinates and "
                            "tangent frame")
    if uv_map:
        if uv_map not in layers:
            raise MaterialError(f"mesh {obj.name!r} has no UV map {uv_map!r}")
        return uv_map
    return layers.active.name


def set_representation(mat, value: float) -> None:
    """The material's switch: 0 = Neural OSL, 1 = PCA fallback (materials built with both)."""
    if SWITCH_PROP not in mat.keys():
        raise MaterialError(f"material {mat.name!r} holds one representation only (build it with fallback_asset)")
    mat[SWITCH_PROP] = float(min(max(value, 0.0), 1.0))
    mat.node_tree.nodes[SWITCH_NODE].outputs[0].default_value = mat[SWITCH_PROP]  # also without driver update


def _check_image_dir(image_dir):
    """None (pack the images), or a writable folder as a str; else MaterialError."""
    if image_dir is None:
        return None
    image_dir = os.fspath(image_dir)
    if not os.path.isdir(image_dir) or not os.access(image_dir, os.W_OK):
        raise MaterialError(f"image folder {image_dir!r} does not exist or is not writable")
    return image_dir


def _check_compiles(source: str) -> None:
    """The generated source compiles and the script node can be compiled (oslquery); else MaterialError."""
    ok, messages = bpy_env.compile_osl_source(source)
    if not ok:
        raise MaterialError(f"the generated OSL shader does not compile:\n{messages}")
    try:
        bpy_env.ensure_oslquery()
    except bpy_env.OSLCompileError as exc:
        raise MaterialError(str(exc)) from exc


def _closure_shader_source(asset, uv_name: str) -> str:
    if getattr(asset, "lobe_decoder", None) is None:
        raise MaterialError(f"asset {asset.name!r} has no lobe decoder, which closure mode needs: fit one "
                            "(Fit Closures in the Neural BTF panel, or `python -m trainer lobes ASSET SRC`), or "
                            "choose the lighting mode Exact Key Lights")
    try:
        return closure_shader.generate_closure_shader(
            asset.lobe_decoder, closure_shader.ClosureShaderOptions(shader_name=f"nbtf_{asset.name}_closures",
                                                                    asset_name=asset.name,
                                                                    view_fade=fade_limits(asset.sampling)[1],
                                                                    uv_map=uv_name))
    except ValueError as exc:
        raise MaterialError(f"cannot generate the closure shader: {exc}") from exc


def _check_slot(obj, slot) -> int:
    n = len(obj.data.materials)
    if slot is None:
        return int(obj.active_material_index) if n > 1 else 0
    if isinstance(slot, bool) or not isinstance(slot, int) or slot < 0 or (n and slot >= n) or (not n and slot):
        raise MaterialError(f"material slot {slot!r} does not exist on {obj.name!r} ({n} slots)")
    return slot


def _check_other_slots(asset, obj, slot: int, mode: str, other_slots: str) -> None:
    if other_slots not in ("refuse", "exclude"):
        raise MaterialError(f"other_slots must be 'refuse' or 'exclude', got {other_slots!r}")
    if mode != "key_lights" or other_slots == "exclude":
        return
    others = sorted({m.name for i, m in enumerate(obj.data.materials)
                     if i != slot and m is not None and m.name != material_name(asset)})
    if others:
        raise MaterialError(f"object {obj.name!r} has other material slots ({', '.join(others)}): the exact key-light "
                            "mode excludes the whole object from its modeled lights (light linking), so they would "
                            "lose those lights too. Use the lighting mode Closures (no light linking), or accept it "
                            "(Exclude Whole Object in the panel, other_slots='exclude')")


def build_material(asset, obj, lights=None, mode: str | None = None, representation: str = "neural",
                   image_dir=None, *, scene=None, shadows: bool | None = None, ambient_strength: float = 0.0,
                   rotation: float = 0.0, uv_scale=None, uv_map: str | None = None,
                   interpolation: str = "Closest", fallback_asset=None, area_samples: int = 2,
                   world_directions: int = 0, pca_grid: int | None = None, slot: int | None = None,
                   other_slots: str = "refuse") -> bpy.types.Material:
    """Build (or rebuild) the BTF material of ``asset`` on ``obj`` for ``lights`` (default: the scene's).

    ``image_dir``: None (default) packs the images into the .blend (exact, as
    float EXR); a folder saves them there as 32-bit float EXR files
    (``NBTF_<name>_latents0.exr`` ...) referenced by path instead (neural maps only).
    ``fallback_asset``: a PCA asset of the same texel grid: the material holds both representations
    and the switch (see the module docstring). ``area_samples``: sample points per side of each
    area light (1..4). ``world_directions``: K suns for a constant world (0: none).
    ``pca_grid``: the PCA grid size (None: the asset's stored atlas, else 9).
    ``other_slots`` (key_lights mode): light linking excludes the whole object from the modeled lights, so
    an object whose other slots hold other materials is refused (``"refuse"``) unless ``"exclude"``
    accepts that they lose those lights too.
    ``shadows`` (key_lights, OSL): traced shadows of the modeled lights; None (default): on where the scene
    renders on the CPU (``trace`` needs it). Raises :class:`MaterialError` (scene unchanged) on any invalid input.
    """
    scene = scene or bpy.context.scene
    if shadows is None:
        shadows = scene.cycles.device == "CPU"
    if mode is None:   # closures for a neural asset; the PCA group and the switch are emission-based
        mode = CLOSURE_MODE if representation == "neural" and fallback_asset is None else "key_lights"
    if fallback_asset is not None and representation == "neural":
        representation = "both"
    if representation not in REPRESENTATIONS:
        raise MaterialError(f"unknown representation {representation!r}; known: {', '.join(REPRESENTATIONS)}")
    if mode not in MODES:
        raise MaterialError(f"unknown mode {mode!r}; known: {', '.join(MODES)}")
    if interpolation not in ("Closest", "Linear"):
        raise MaterialError("interpolation must be 'Closest' or 'Linear'")
    if mode == CLOSURE_MODE:
        return _build_closure_material(asset, obj, representation, fallback_asset, scene, rotation, uv_scale,
                                       uv_map, interpolation, image_dir, slot)
    _validate_asset(asset, representation)
    pca_asset = asset if representation == "pca" else None
    if representation == "both":
        if fallback_asset is None:
            raise MaterialError("representation='both' needs fallback_asset (a PCA asset of the same texels)")
        _validate_asset(fallback_asset, "pca")
        if (fallback_asset.height, fallback_asset.width) != (asset.height, asset.width):
            raise MaterialError(f"the fallback asset's texel grid {fallback_asset.width} x {fallback_asset.height} "
                                f"differs from the neural asset's {asset.width} x {asset.height}")
        if bool(fallback_asset.cosine_included) != bool(asset.cosine_included):
            raise MaterialError("the neural and the fallback asset disagree on cosine_included")
        pca_asset = fallback_asset
    elif fallback_asset is not None:
        raise MaterialError("fallback_asset goes with representation='neural' or 'both', not 'pca'")
    uv_name = _validate_object(obj, uv_map)
    slot = _check_slot(obj, slot)
    _check_other_slots(asset, obj, slot, mode, other_slots)
    check_simplify(scene)
    if not (math.isfinite(float(ambient_strength)) and math.isfinite(float(rotation))):
        raise MaterialError("ambient_strength and rotation must be finite")
    if mode == "key_closure" and float(ambient_strength) != 0.0:
        raise MaterialError("key_closure mode has no ambient term: Cycles lights its key closure with the world and "
                            "bounce light itself (an ambient would count the world twice); ambient_strength is for "
                            "mode='key_lights'")
    if not (isinstance(area_samples, int) and 1 <= area_samples <= light_model.MAX_AREA_SAMPLES):
        raise MaterialError(f"area_samples must be an integer 1..{light_model.MAX_AREA_SAMPLES}")
    if not (isinstance(world_directions, int) and 0 <= world_directions <= MAX_WORLD_DIRECTIONS):
        raise MaterialError(f"world_directions must be an integer 0..{MAX_WORLD_DIRECTIONS}")
    if world_directions and mode != "key_lights":
        raise MaterialError("world_directions needs mode='key_lights' (the closure mode models one key light)")
    lights = _resolve_lights(scene, lights, mode, world_directions)
    suns = world_suns(scene, world_directions) if world_directions else []
    if not lights and not suns:
        raise MaterialError("nothing to model: no lights and the world is black (world_directions found no light)")
    scale = uv_scale_of(asset, obj, uv_scale)
    image_dir = _check_image_dir(image_dir)

    pca = None
    if pca_asset is not None:
        pca_nodes.check_lights(lights)
        pca = (pca_asset, pca_nodes.basis_grid(pca_asset, pca_grid))

    if representation == "pca":
        return _built_and_recorded(asset, obj, scale, lambda created: pca_nodes.build_pca_material(
            asset, obj, lights, mode=mode, scene=scene, uv_scale=scale, uv_map=uv_name, rotation=rotation,
            ambient_strength=ambient_strength, basis=pca[1], created=created, area_samples=area_samples,
            world=suns, slot=slot))

    if not bpy_env.osl_available():
        raise MaterialError("this Blender has no OSL support; use representation='pca'")
    specs = light_specs(lights, area_samples) + [generator.LightSpec("sun", f"World {j}") for j in range(len(suns))]
    options = generator.GeneratorOptions(mode=mode, cosine_included=bool(asset.cosine_included),
                                         shader_name=f"nbtf_{asset.name}", asset_name=asset.name,
                                         ambient_strength=float(ambient_strength),
                                         fade_cos=fade_limits(asset.sampling), uv_map=uv_name)
    try:
        source = generator.generate_osl(asset.decoder, specs, options)
    except ValueError as exc:
        raise MaterialError(f"cannot generate the shader: {exc}") from exc
    _check_compiles(source)

    return _built_and_recorded(asset, obj, scale, lambda created: build_neural(
        asset, obj, lights, mode, scene, source, scale, uv_name, shadows, ambient_strength, rotation,
        interpolation, created, image_dir, pca=pca, suns=suns, area_samples=area_samples, slot=slot))


def _built_and_recorded(asset, obj, scale, build) -> bpy.types.Material:
    """``build(created)``'s material with its mapping recorded; where it fails, what it created is removed."""
    created: list = []
    try:
        mat = build(created)
        record_mapping(mat, asset, obj, scale)
        return mat
    except Exception:
        remove_created(created)
        raise


def _build_closure_material(asset, obj, representation, fallback_asset, scene, rotation, uv_scale, uv_map,
                            interpolation, image_dir, slot) -> bpy.types.Material:
    """Closure mode: validate everything, then build (see the module docstring)."""
    if representation not in ("neural", "pca") or fallback_asset is not None:
        raise MaterialError("closure mode renders the neural asset's lobes: representation 'neural' (OSL where the "
                            "scene renders with OSL, else the closure node group) or 'pca' (the node group always); "
                            "a PCA fallback asset goes with the Exact Key Lights mode")
    _validate_asset(asset, "neural")
    with_osl = bpy_env.osl_available()
    uv_name = _validate_object(obj, uv_map)
    source = _closure_shader_source(asset, uv_name)
    closure_nodes.check_tables(asset)
    slot = _check_slot(obj, slot)
    check_simplify(scene)
    if not math.isfinite(float(rotation)):
        raise MaterialError("rotation must be finite")
    scale = uv_scale_of(asset, obj, uv_scale)
    image_dir = _check_image_dir(image_dir)
    if with_osl:
        _check_compiles(source)
    created: list = []
    try:
        mat = build_closure_nodes(asset, source if with_osl else None, scale, uv_name, rotation, interpolation,
                                   created, image_dir)
        mat["nbtf_asset"] = asset.name
        mat["nbtf_mode"] = CLOSURE_MODE
        mat["nbtf_lights"] = []
        mat["nbtf_world_directions"] = 0
        mat["nbtf_representation"] = "both"
        record_mapping(mat, asset, obj, scale)
        mat[SWITCH_PROP] = 0.0     # the key first: set_representation switches only a two-back-end material
        switch_ui(mat)
        set_representation(mat, 1.0 if representation == "pca" else 0.0)
        assign_slot(obj, mat, slot)
        # Our own receiver collections from an earlier key-light build would still exclude the object.
        update_light_linking(scene, obj, [], CLOSURE_MODE, created)
        if with_osl and osl_runs_on(scene):
            scene.cycles.shading_system = True   # the script node where OSL runs; the device is left as it is
        return mat
    except Exception:
        remove_created(created)
        raise


def osl_runs_on(scene) -> bool:
    """Whether Cycles can run OSL on ``scene``'s device: the CPU, or a GPU through OptiX (no other GPU back end)."""
    if scene.cycles.device != "GPU":
        return True
    try:
        prefs = bpy.context.preferences.addons["cycles"].preferences
        return prefs.compute_device_type == "OPTIX"
    except (KeyError, AttributeError):
        return False
