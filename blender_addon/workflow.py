# SPDX-License-Identifier: GPL-3.0-or-later
"""The add-on's workflow, without operator state: paths, sources, assets, the lights a material models, where
training writes, Build Material's inputs (``build_for``), and fitting an appended library copy
(``adapt_material``, ``adapt_pending``). ``operators.py`` holds the thin operator classes that call these.

Errors a user can cause are raised as the project's family ``NBTFError`` (or ``OSError``): :data:`USER_ERRORS`,
what the operators report; anything else is a bug and propagates.
"""

from __future__ import annotations

import os
import pathlib

import bpy

from ..trainer.core.errors import NBTFError
from . import bpy_env, build_notes, library, paths, preferences, properties
from . import material as material_mod
from .material_common import MaterialError

USER_ERRORS = (NBTFError, OSError)   # what a user can get wrong (MaterialError, PathError, AssetError, ...)


# -- helpers (no operator state) ----------------------------------------------------------------
def abspath(path: str, what: str = "path") -> str:
    """``path`` made absolute against the saved .blend (``paths.resolve``: a ``//`` path in an unsaved file is
    refused with a clear message, where ``bpy.path.abspath`` would make it relative to the working directory)."""
    return paths.resolve(path, bpy.data.filepath, what)


def settings_material(context):
    """The material the Neural BTF panel edits: the Properties editor's, else the active object's."""
    material = getattr(context, "material", None)
    if material is None:
        obj = context.object
        material = obj.active_material if obj is not None else None
    return material


def mesh_object(context):
    obj = context.object
    return obj if obj is not None and obj.type == "MESH" else None


def fail(op, message: str, settings=None) -> set[str]:
    """An operator's failure: reported (and shown in the panel's status line); returns {'CANCELLED'}."""
    op.report({"ERROR"}, message)
    if settings is not None:
        settings.set_status(message, "ERROR")
    return {"CANCELLED"}


def source_file(settings) -> str:
    """The settings' BTF source as an absolute path; raises PathError where it is not set or does not exist."""
    src = abspath(settings.source_path, "BTF source")
    if not os.path.exists(src):
        raise paths.PathError(f"{src}: BTF source not found")
    return src


def describe_source(path: str) -> dict:
    """Metadata of a BTF source via the trainer's numpy readers; raises the reader's NBTFError."""
    from ..trainer.core.summary import human_bytes  # noqa: PLC0415
    from ..trainer.formats import detect_format, open_btf  # noqa: PLC0415
    fmt = detect_format(path)
    ds = open_btf(path)
    s = ds.sampling
    return {
        "format": fmt, "width": int(ds.width), "height": int(ds.height), "configurations": int(ds.n_configs),
        "sampling": s.name, "memory": human_bytes(ds.nbytes_expanded), "texel_size_mm": ds.texel_size_mm,
        "summary": (f"{ds.width} x {ds.height} texels, {s.name}, {ds.n_configs:,} configurations, "
                    f"{human_bytes(ds.nbytes_expanded)} as float32"),
    }


SYNTHETIC_ITEMS = [
    ("NONE", "File...", "Import a measured BTF file or image folder"),
    ("fabric", "Synthetic Fabric", "The embedded default: a 32 x 32 woven fabric with closed-form ground truth"),
    ("leather", "Synthetic Leather", "A 32 x 32 synthetic leather with closed-form ground truth"),
    ("satin", "Synthetic Satin", "A 32 x 32 anisotropic satin with closed-form ground truth"),
    ("lambert", "Synthetic Lambert", "A 32 x 32 Lambertian texture (the simplest check)"),
]
SYNTHETIC_SIZE, SYNTHETIC_SAMPLING = 32, "ubo2014:every=3"
SYNTHETIC_TEXEL_MM = 2.0   # trainer.synth.SAMPLE_TEXEL_MM: one 32-texel tile is 6.4 cm, the weave shows on a 2 m cube


def synthetic_folder(context) -> str:
    """Where synthetic sources are written: ``synthetic`` in the visible work folder (``preferences.work_folder``:
    the preference, else next to the saved .blend, else in the home folder), so the artist can find them and
    the assets trained next to them."""
    return os.path.join(preferences.work_folder(context), "synthetic")


def synthetic_source(material: str, folder: str) -> str:
    """A synthetic BTF as a Bonn DFMF file (numpy only, ~1 s), written once and reused."""
    from ..trainer.core.sampling import parse_spec  # noqa: PLC0415
    from ..trainer.formats import write_btf  # noqa: PLC0415
    from ..trainer.synth import make_synthetic  # noqa: PLC0415
    path = os.path.join(folder, f"synthetic_{material}_{SYNTHETIC_SIZE}.btf")
    if os.path.isfile(path) and _texel_size_of(path) != SYNTHETIC_TEXEL_MM:
        os.remove(path)   # written by an earlier version (0.1 mm texels): write it again
    if not os.path.isfile(path):
        os.makedirs(folder, exist_ok=True)
        ds = make_synthetic(material, SYNTHETIC_SIZE, parse_spec(SYNTHETIC_SAMPLING), seed=0,
                            texel_size_mm=SYNTHETIC_TEXEL_MM)
        write_btf(ds, path, "dfmf")   # atomic (trainer.core.atomic): a kill never leaves a half sample
    return path


def _texel_size_of(path: str):
    from ..trainer.formats import open_btf  # noqa: PLC0415
    try:
        return open_btf(path).texel_size_mm
    except USER_ERRORS:
        return None


def read_asset(path: str):
    from ..trainer.core.asset import read_asset as _read  # noqa: PLC0415
    return _read(asset_folder(path))


def settings_asset(settings, fallback: bool = False):
    """The settings' asset (or PCA fallback asset): its folder, else the copy a library material carries
    (``library.embedded_asset``: Save to Library embeds it, so the material needs no ``.nbtf`` folder)."""
    path = settings.fallback_asset_path if fallback else settings.asset_path
    if os.path.isdir(asset_folder(path)) or settings.id_data is None:
        return read_asset(path)
    asset = library.embedded_asset(settings.id_data, fallback=fallback)
    return asset if asset is not None else read_asset(path)   # the folder's own error


def asset_folder(path: str) -> str:
    """The asset folder for a path the user picked (the folder itself or a file inside it, e.g. manifest.json)."""
    p = pathlib.Path(abspath(path, "asset"))
    if p.is_file():
        p = p.parent
    return str(p)


def describe_asset_into(settings, path: str):
    asset = read_asset(path)
    k = asset.latents.shape[2] if asset.latents is not None else asset.pca_coeffs.shape[2]
    settings.asset_path = asset_folder(path)
    settings.asset_summary = f"{asset.method}, k = {k}, {asset.width} x {asset.height} texels"
    if asset.method == "neural":
        settings.asset_summary += ", closures" if asset.lobe_decoder is not None else ", no closures"
    from ..trainer.core.asset import summary_line  # noqa: PLC0415
    settings.asset_numbers = summary_line(asset)   # "1.2 MiB stored, 38 x smaller, held-out 31.2 dB"
    if asset.texel_size_mm:
        settings.texel_size_mm = asset.texel_size_mm
    settings.tile_size = material_mod.physical_tile_size(asset)   # 0 (unknown): Build picks one repeat per UV unit
    settings.representation = "NEURAL" if asset.method == "neural" else "PCA"
    return asset


def modeled_lights(scene, settings, lighting_mode: str | None = None) -> list:
    """The lights the material models: the collection's (else the scene's), key light first, at most max.

    ``lighting_mode`` (default: the settings') CLOSURE models none: Cycles lights the closures."""
    lighting_mode = lighting_mode or settings.lighting_mode
    if settings.light_collection is not None:
        lights = sorted((o for o in settings.light_collection.all_objects if o.type == "LIGHT" and not o.hide_render),
                        key=lambda o: o.name)
    else:
        lights = material_mod.scene_lights(scene)
    key = settings.key_light
    if key is None and lights:
        key = max(lights, key=lambda o: o.data.energy)
    if key is not None:
        lights = [key] + [o for o in lights if o != key]
    if lighting_mode == "CLOSURE":   # Cycles lights it: nothing is modeled
        return []
    if lighting_mode == "KEY_CLOSURE":
        return lights[:1]
    return lights[:settings.max_lights]


def training_output(settings, context, method: str | None = None, preset: str | None = None,
                    suffix: str = "") -> str:
    """Where Train writes the asset: next to the source, else in the work folder (``preferences.work_folder``).

    The name carries the method and the preset (``fabric_neural_balanced.nbtf``), so training the PCA
    fallback never overwrites the neural asset of the same source; ``suffix`` (Train for This Scene: the scene
    and camera) keeps a focused asset beside the uniform one."""
    src = pathlib.Path(abspath(settings.source_path, "BTF source"))
    if src.name == "btf.json":
        src = src.parent
    method = method or properties.REPRESENTATION_ARGUMENT[settings.representation]
    name = f"{bpy.path.clean_name(src.stem)}_{method}_{(preset or settings.preset).lower()}{suffix}.nbtf"
    if os.path.isdir(src.parent) and os.access(src.parent, os.W_OK):
        return str(src.parent / name)
    folder = preferences.work_folder(context)
    if not paths.writable_dir(folder):
        raise paths.PathError(f"{src.parent} and the work folder {folder} are not writable: choose a Work Folder "
                              "in the add-on preferences")
    return str(pathlib.Path(folder) / name)


def _uv_scale(asset, obj, scale: float, tile: float = 0.0):
    """The Mapping scale of a build: ``tile`` scene units per repeat on ``obj`` if set, else the asset's physical
    size times ``scale`` (None: the builder's default)."""
    length = material_mod.uv_length(obj) if tile > 0 else 0.0
    if length:
        return (length / tile, length / (tile * asset.height / asset.width))
    if abs(scale - 1.0) < 1e-9:
        return None
    base = material_mod.uv_scale_of(asset, obj, None)
    return (base[0] / scale, base[1] / scale)


def describe_fallback_into(settings, path: str):
    """Read the PCA asset at ``path`` and record it as the settings' fallback (GPU / EEVEE) asset."""
    asset = read_asset(path)
    if asset.method != "pca":
        raise MaterialError(f"asset {asset.name!r} is a {asset.method} asset; the fallback must be a PCA asset "
                         "(load a neural asset with Load Asset, and its PCA twin with Load PCA Fallback)")
    settings.fallback_asset_path = asset_folder(path)
    settings.fallback_asset_summary = f"{asset.method}, k = {asset.k}, {asset.width} x {asset.height} texels"
    return asset


def resolve_assets(settings, primary=None):
    """(asset, fallback_asset or None, representation argument) that Build Material passes on (``primary``:
    the main asset if the caller has read it already).

    * a neural asset and a PCA fallback: both (the live switch), whatever Representation says;
    * one asset: Representation picks it; PCA with no PCA asset (or Neural with no neural asset) is
      refused with a clear message (MaterialError).
    A PCA asset loaded as the main asset is used as is; a neural representation of it is refused by
    material.build_material ("is a pca asset").
    """
    if primary is None and settings.asset_path:
        primary = settings_asset(settings)
    fallback = None
    if settings.fallback_asset_path:
        fallback = settings_asset(settings, fallback=True)
        if fallback.method != "pca":
            raise MaterialError(f"the fallback asset {fallback.name!r} is a {fallback.method} asset; the fallback "
                             "must be a PCA asset")
    representation = properties.REPRESENTATION_ARGUMENT[settings.representation]
    if primary is None and fallback is None:
        raise MaterialError("no asset: train one, or load one with Load Asset")
    if primary is not None and primary.method == "neural" and fallback is not None:
        return primary, fallback, "both"
    if representation == "pca":
        if primary is not None and primary.method == "pca":
            return primary, None, "pca"
        if fallback is not None:  # only the fallback was loaded
            return fallback, None, "pca"
        raise MaterialError("the PCA representation needs a PCA asset: load one as the fallback (Load PCA Fallback), "
                         "load or train a PCA asset, or set Representation to Neural OSL")
    if primary is None:
        raise MaterialError("the neural representation needs a neural asset (only a PCA fallback is loaded): load one "
                         "with Load Asset, or set Representation to PCA Fallback")
    return primary, None, representation


def build_for(context, obj, settings, slot: int | None = None):
    """Read the settings' asset(s) and build the material on ``obj``; return the material.

    With a neural asset and a PCA fallback the material holds both, and its switch (``nbtf_pca``) is set
    from ``settings.representation``.
    """
    mode = properties.MODE_ARGUMENT[settings.lighting_mode]
    primary = settings_asset(settings) if settings.asset_path else None
    if mode == material_mod.CLOSURE_MODE and primary is not None and primary.method == "neural":
        # one material, OSL closures and the closure node group; Representation PCA shows the node group
        asset, fallback, lights, world = primary, None, None, 0
        representation = "pca" if settings.representation == "PCA" else "neural"
    else:
        asset, fallback, representation = resolve_assets(settings, primary)   # read once
        if mode == material_mod.CLOSURE_MODE:   # a PCA asset alone: its emission group needs modeled lights
            mode = "key_lights"
        lights = modeled_lights(context.scene, settings, "KEY_LIGHTS" if mode == "key_lights" else None)
        world = settings.world_directions if settings.lighting_mode == "KEY_LIGHTS" else 0
    mat = material_mod.build_material(asset, obj, lights=lights, mode=mode, representation=representation, slot=slot,
                                      scene=context.scene, fallback_asset=fallback,
                                      area_samples=settings.area_samples, world_directions=world,
                                      other_slots="exclude" if settings.exclude_whole_object else "refuse",
                                      uv_scale=_uv_scale(asset, obj, settings.mapping_scale,
                                                         settings.tile_size))
    if settings.id_data != mat and mat.nbtf.tile_size > 0:   # the settings show the tile size that was built
        settings.tile_size = mat.nbtf.tile_size
    properties.apply_representation(mat, settings.representation)
    return mat


def scene_state(scene) -> build_notes.SceneState:
    return build_notes.SceneState(scene.render.engine, bool(scene.cycles.shading_system),
                                  material_mod.osl_runs_on(scene))


def describe_build(material) -> str:
    """'neural', 'pca' or 'neural + PCA fallback, showing PCA' for the status line."""
    s = material.nbtf
    if properties.has_switch(material):
        shown = "PCA" if s.representation == "PCA" else "neural"
        return f"neural + PCA fallback, showing {shown}"
    return str(material.get("nbtf_representation", s.representation.lower()))


def _rebuild_in_place(context, obj, material, slot: int):
    """Rebuild ``material`` (a library copy) on ``obj``'s ``slot`` from the asset it carries, under its own name.

    The builder writes the material named after the asset (``NBTF <asset>``); a copy renamed on append
    (``NBTF velvet.001``) takes that name for the build while the other material of that name steps aside."""
    target = f"NBTF {material.get('nbtf_asset', '')}"
    own = material.name
    other = bpy.data.materials.get(target) if own != target else None
    if other is not None:
        other.name = target + " (aside)"
    material.name = target
    try:
        built = build_for(context, obj, material.nbtf, slot=slot)
    finally:
        material.name = own
        if other is not None:
            other.name = target
    return built


def adapt_material(context, obj, material, scene=None) -> tuple[str, str]:
    """Fit a library copy on ``obj`` to that object and scene; return (status line, level).

    The tile size is kept and the mapping rescaled to ``obj``'s UV density. Closure mode needs nothing
    else (Cycles lights it); the exact key-light modes rebuild from the asset the material carries, so
    their drivers and light linking bind this scene's lights (with no light in the scene, the saved
    values stay until Update Lights). Never raises: a failure is the returned warning."""
    scene = scene or context.scene
    material.pop(library.PENDING_PROP, None)
    if material.asset_data is not None:   # a local copy: not an asset of this file
        material.asset_clear()
    material.use_fake_user = False
    s = material.nbtf
    mode = material.get("nbtf_mode")
    slot = next((i for i, sl in enumerate(obj.material_slots) if sl.material == material), None)
    level = "INFO"
    try:
        kind = "KEY_CLOSURE" if mode == "key_closure" else "KEY_LIGHTS"
        if mode in (None, material_mod.CLOSURE_MODE) or not modeled_lights(scene, s, kind):
            material_mod.apply_tile_size(material, None, obj)
            if mode == material_mod.CLOSURE_MODE:
                if bpy_env.osl_available() and material_mod.osl_runs_on(scene):
                    scene.cycles.shading_system = True   # as Build: the closure script where OSL runs
                text = f"Applied {material.name} to {obj.name}: lit by this scene's lights"
            else:
                text = (f"Applied {material.name} to {obj.name}: no light to model in this scene, the saved light "
                        "values stay until Update Lights")
                level = "WARNING" if mode else "INFO"
        else:
            built = _rebuild_in_place(context, obj, material, slot)
            names = ", ".join(o.name for o in modeled_lights(scene, built.nbtf))
            text = f"Applied {built.name} to {obj.name}: lights bound ({names})"
    except USER_ERRORS as exc:
        text, level = f"Applied {material.name} to {obj.name}, but it could not adapt: {exc}", "WARNING"
    tile = material.nbtf.tile_size
    if tile > 0:
        shown = tile * scene.unit_settings.scale_length
        text += f"; tile {bpy.utils.units.to_string(scene.unit_settings.system, 'LENGTH', shown, precision=3)}"
    material.nbtf.set_status(text, level)
    return text, level


# -- adapting an appended copy ------------------------------------------------------------------
_adapting = False   # adapting edits data, which triggers another depsgraph update: do not re-enter


def adapt_pending(scene=None) -> list[str]:
    """Fit every pending library copy that sits on a mesh of ``scene`` to that object and scene
    (``operators.adapt_material``); return the status lines. The depsgraph handler calls this: an Asset
    Browser drop (Append) assigns the material, and the next update adapts it."""
    global _adapting
    if _adapting:
        return []
    pending = library.pending_materials()
    if not pending:
        return []
    scene = scene or bpy.context.scene

    lines = []
    _adapting = True
    try:
        for mat in pending:
            obj = next((o for o in scene.objects if o.type == "MESH"
                        and any(slot.material == mat for slot in o.material_slots)), None)
            if obj is None:
                continue
            text, _level = adapt_material(bpy.context, obj, mat, scene)
            print(f"Neural BTF: {text}")
            lines.append(text)
    finally:
        _adapting = False
    return lines
