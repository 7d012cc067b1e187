# SPDX-License-Identifier: GPL-3.0-or-later
"""The Neural BTF operators (thin: the work is in trainer/, runner.py, material.py, library.py).

idnames are part of the contract: nbtf.import_btf, nbtf.train, nbtf.cancel_training,
nbtf.load_asset, nbtf.build_material, nbtf.update_lights, nbtf.save_to_library,
nbtf.apply_from_library. Every failure is reported with ``self.report({'ERROR'}, ...)``
and returns {'CANCELLED'} before anything in the scene changed.
"""

from __future__ import annotations

import os
import pathlib

import bpy
from bpy_extras.io_utils import ImportHelper

from ..trainer.errors import NBTFError
from . import library, preferences, presets, properties, runner, timers

SUPPORTED_GLOB = "*.btf;*.zip;*.binary;btf.json"
USER_ERRORS = (NBTFError, OSError, ValueError, RuntimeError)  # MaterialError is a RuntimeError


# -- helpers (no operator state) ----------------------------------------------------------------
def settings_material(context):
    """The material the Neural BTF panel edits: the Properties editor's, else the active object's."""
    material = getattr(context, "material", None)
    if material is None:
        obj = context.object
        material = obj.active_material if obj is not None else None
    return material


def _mesh_object(context):
    obj = context.object
    return obj if obj is not None and obj.type == "MESH" else None


def describe_source(path: str) -> dict:
    """Metadata of a BTF source via the trainer's numpy readers; raises the reader's NBTFError."""
    from ..trainer.formats import detect_format, open_btf  # noqa: PLC0415
    from ..trainer.summary import human_bytes  # noqa: PLC0415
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


def synthetic_folder(context) -> str:
    """Where synthetic sources are written: the extension's user folder, else the library, else temp."""
    try:
        return bpy.utils.extension_path_user(preferences.ADDON_PACKAGE, path="synthetic", create=True)
    except ValueError:  # not installed as an extension (scripts, tests)
        pass
    folder = preferences.library_folder(context) or bpy.app.tempdir or os.path.expanduser("~")
    return os.path.join(folder, "synthetic")


def synthetic_source(material: str, folder: str) -> str:
    """A synthetic BTF as a Bonn DFMF file (numpy only, ~1 s), written once and reused."""
    from ..trainer.formats import write_btf  # noqa: PLC0415
    from ..trainer.sampling import parse_spec  # noqa: PLC0415
    from ..trainer.synth import make_synthetic  # noqa: PLC0415
    path = os.path.join(folder, f"synthetic_{material}_{SYNTHETIC_SIZE}.btf")
    if not os.path.isfile(path):
        os.makedirs(folder, exist_ok=True)
        ds = make_synthetic(material, SYNTHETIC_SIZE, parse_spec(SYNTHETIC_SAMPLING), seed=0)
        tmp = path + ".tmp"
        write_btf(ds, tmp, "dfmf")
        os.replace(tmp, path)
    return path


def read_asset(path: str):
    from ..trainer.asset import read_asset as _read  # noqa: PLC0415
    return _read(asset_folder(path))


def asset_folder(path: str) -> str:
    """The asset folder for a path the user picked (the folder itself or a file inside it, e.g. manifest.json)."""
    p = pathlib.Path(bpy.path.abspath(path))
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
    if asset.texel_size_mm:
        settings.texel_size_mm = asset.texel_size_mm
    settings.representation = "NEURAL" if asset.method == "neural" else "PCA"
    return asset


def modeled_lights(scene, settings, lighting_mode: str | None = None) -> list:
    """The lights the material models: the collection's (else the scene's), key light first, at most max.

    ``lighting_mode`` (default: the settings') CLOSURE models none: Cycles lights the closures."""
    lighting_mode = lighting_mode or settings.lighting_mode
    from .material import scene_lights  # noqa: PLC0415
    if settings.light_collection is not None:
        lights = sorted((o for o in settings.light_collection.all_objects if o.type == "LIGHT" and not o.hide_render),
                        key=lambda o: o.name)
    else:
        lights = scene_lights(scene)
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


def training_output(settings, context) -> str:
    """Where Train writes the asset: next to the source, else in the library folder, else in the temp folder.

    The name carries the method and the preset (``fabric_neural_balanced.nbtf``), so training the PCA
    fallback never overwrites the neural asset of the same source."""
    src = pathlib.Path(bpy.path.abspath(settings.source_path))
    if src.name == "btf.json":
        src = src.parent
    method = properties.REPRESENTATION_ARGUMENT[settings.representation]
    name = f"{bpy.path.clean_name(src.stem)}_{method}_{settings.preset.lower()}.nbtf"
    for folder in (src.parent, preferences.library_folder(context), bpy.app.tempdir or ""):
        if folder and os.path.isdir(folder) and os.access(folder, os.W_OK):
            return str(pathlib.Path(folder) / name)
    return str(pathlib.Path(os.path.expanduser("~")) / name)


def _uv_scale(material_mod, asset, obj, scale: float):
    if abs(scale - 1.0) < 1e-9:
        return None
    base = material_mod._uv_scale(asset, obj, None)
    return (base[0] / scale, base[1] / scale)


def describe_fallback_into(settings, path: str):
    """Read the PCA asset at ``path`` and record it as the settings' fallback (GPU / EEVEE) asset."""
    asset = read_asset(path)
    if asset.method != "pca":
        raise ValueError(f"asset {asset.name!r} is a {asset.method} asset; the fallback must be a PCA asset "
                         "(load a neural asset with Load Asset, and its PCA twin with Load PCA Fallback)")
    settings.fallback_asset_path = asset_folder(path)
    settings.fallback_asset_summary = f"{asset.method}, k = {asset.k}, {asset.width} x {asset.height} texels"
    return asset


def resolve_assets(settings, primary=None):
    """(asset, fallback_asset or None, representation argument) that Build Material passes on (``primary``:
    the main asset if the caller has read it already).

    * a neural asset and a PCA fallback: both (the live switch), whatever Representation says;
    * one asset: Representation picks it; PCA with no PCA asset (or Neural with no neural asset) is
      refused with a clear message (ValueError).
    A PCA asset loaded as the main asset is used as is; a neural representation of it is refused by
    material.build_material ("is a pca asset").
    """
    if primary is None and settings.asset_path:
        primary = read_asset(settings.asset_path)
    fallback = None
    if settings.fallback_asset_path:
        fallback = read_asset(settings.fallback_asset_path)
        if fallback.method != "pca":
            raise ValueError(f"the fallback asset {fallback.name!r} is a {fallback.method} asset; the fallback "
                             "must be a PCA asset")
    representation = properties.REPRESENTATION_ARGUMENT[settings.representation]
    if primary is None and fallback is None:
        raise ValueError("no asset: train one, or load one with Load Asset")
    if primary is not None and primary.method == "neural" and fallback is not None:
        return primary, fallback, "both"
    if representation == "pca":
        if primary is not None and primary.method == "pca":
            return primary, None, "pca"
        if fallback is not None:  # only the fallback was loaded
            return fallback, None, "pca"
        raise ValueError("the PCA representation needs a PCA asset: load one as the fallback (Load PCA Fallback), "
                         "load or train a PCA asset, or set Representation to Neural OSL")
    if primary is None:
        raise ValueError("the neural representation needs a neural asset (only a PCA fallback is loaded): load one "
                         "with Load Asset, or set Representation to PCA Fallback")
    return primary, None, representation


def build_for(context, obj, settings, slot: int | None = None):
    """Read the settings' asset(s) and build the material on ``obj``; return the material.

    With a neural asset and a PCA fallback the material holds both, and its switch (``nbtf_pca``) is set
    from ``settings.representation``.
    """
    from . import material as material_mod  # noqa: PLC0415
    mode = properties.MODE_ARGUMENT[settings.lighting_mode]
    primary = read_asset(settings.asset_path) if settings.asset_path else None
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
                                      uv_scale=_uv_scale(material_mod, asset, obj, settings.mapping_scale))
    properties.apply_representation(mat, settings.representation)
    return mat


def describe_build(material) -> str:
    """'neural', 'pca' or 'neural + PCA fallback, showing PCA' for the status line."""
    s = material.nbtf
    if properties.has_switch(material):
        shown = "PCA" if s.representation == "PCA" else "neural"
        return f"neural + PCA fallback, showing {shown}"
    return str(material.get("nbtf_representation", s.representation.lower()))


def _new_settings_material(context, name: str):
    """A new material for the active object (assigned to its active slot, or a new slot)."""
    obj = context.object
    material = bpy.data.materials.new(name)
    if obj.material_slots and obj.active_material is None:
        obj.active_material = material
    else:
        obj.data.materials.append(material)
        obj.active_material_index = len(obj.material_slots) - 1
    return material


def _fail(op, message: str, settings=None) -> set[str]:
    op.report({"ERROR"}, message)
    if settings is not None:
        settings.set_status(message, "ERROR")
    return {"CANCELLED"}


# -- operators ----------------------------------------------------------------------------------
class NBTF_OT_import_btf(bpy.types.Operator, ImportHelper):
    """Import a measured BTF: read its size, sampling and memory (nothing is loaded into memory yet)"""
    bl_idname = "nbtf.import_btf"
    bl_label = "Import BTF"
    bl_options = {"REGISTER", "UNDO"}

    filename_ext = ""
    filter_glob: bpy.props.StringProperty(default=SUPPORTED_GLOB, options={"HIDDEN"})
    synthetic: bpy.props.EnumProperty(name="Source", items=SYNTHETIC_ITEMS, default="NONE", options={"SKIP_SAVE"},
                                      description="A file, or one of the embedded synthetic BTFs")

    @classmethod
    def poll(cls, context):
        if _mesh_object(context) is None:
            cls.poll_message_set("Select a mesh object to hold the BTF material")
            return False
        return True

    def invoke(self, context, event):
        if self.synthetic != "NONE":
            return self.execute(context)
        return super().invoke(context, event)

    def execute(self, context):
        try:
            if self.synthetic != "NONE":
                path = synthetic_source(self.synthetic, synthetic_folder(context))
            else:
                path = bpy.path.abspath(self.filepath)
            meta = describe_source(path)
        except USER_ERRORS as exc:
            return _fail(self, str(exc))
        material = settings_material(context) or _new_settings_material(context, f"NBTF {pathlib.Path(path).stem}")
        s = material.nbtf
        s.source_path = path
        s.source_summary = meta["summary"]
        s.source_width, s.source_height = meta["width"], meta["height"]
        if meta["texel_size_mm"]:
            s.texel_size_mm = meta["texel_size_mm"]
        s.crop_width, s.crop_height = meta["width"], meta["height"]
        s.set_status(f"Imported {meta['format']} source: {meta['summary']}")
        self.report({"INFO"}, f"Neural BTF: {meta['summary']}")
        return {"FINISHED"}


class NBTF_OT_train(bpy.types.Operator):
    """Train the BTF source with the chosen preset in the external trainer (Blender stays responsive)"""
    bl_idname = "nbtf.train"
    bl_label = "Train"
    bl_options = {"REGISTER"}

    @classmethod
    def poll(cls, context):
        material = settings_material(context)
        if material is None or not material.nbtf.source_path:
            cls.poll_message_set("Import a BTF source first")
            return False
        if timers.is_training(material):
            cls.poll_message_set("Training is running")
            return False
        return True

    def execute(self, context):
        material = settings_material(context)
        s = material.nbtf
        src = bpy.path.abspath(s.source_path)
        if not os.path.exists(src):
            return _fail(self, f"{src}: BTF source not found", s)
        crop = s.crop()
        if crop and s.source_width and (crop[0] + crop[2] > s.source_width or crop[1] + crop[3] > s.source_height):
            return _fail(self, f"Crop {crop[0]},{crop[1]} + {crop[2]} x {crop[3]} lies outside the "
                               f"{s.source_width} x {s.source_height} source", s)
        python, _why = preferences.trainer_python(context)
        out = training_output(s, context)
        options = {"method": properties.REPRESENTATION_ARGUMENT[s.representation], "crop": crop,
                   "seed": s.seed, "overwrite": True}
        try:
            cmd = runner.fit_command(python, src, out, presets.PRESETS[s.preset], options)
        except USER_ERRORS as exc:
            return _fail(self, f"Cannot start the trainer: {exc}", s)
        return _start_trainer(self, context, material, cmd, out, f"Training ({presets.PRESETS[s.preset]['label']})")


def _start_trainer(op, context, material, cmd, out, what: str) -> set[str]:
    """Start ``cmd`` (a trainer command writing ``out``) as the material's background job."""
    s = material.nbtf
    prefs = preferences.preferences(context)
    hang = prefs.hang_timeout_s if prefs is not None else runner.DEFAULT_HANG_TIMEOUT_S
    env = dict(os.environ)
    root = str(preferences.EXTENSION_ROOT)
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env.setdefault("PYTHONUNBUFFERED", "1")
    try:
        trainer = runner.TrainerRunner(cmd, cwd=root, env=env, hang_timeout_s=hang, expected_asset=out).start()
    except USER_ERRORS as exc:
        return _fail(op, f"Cannot start the trainer: {exc}", s)
    timers.track(material, trainer)
    s.training_state = "RUNNING"
    s.training_progress = 0.0
    s.training_eta_s = -1.0
    s.training_loss = -1.0
    s.set_status(f"{what} -> {out}")
    op.report({"INFO"}, f"Neural BTF: {what.lower()} started (pid {trainer.pid})")
    return {"FINISHED"}


class NBTF_OT_fit_lobes(bpy.types.Operator):
    """Fit closure mode's lobe decoder onto the loaded neural asset (its latents; the asset is updated in place),
    so that Cycles can light it like any material"""
    bl_idname = "nbtf.fit_lobes"
    bl_label = "Fit Closures"
    bl_options = {"REGISTER"}

    max_minutes: bpy.props.FloatProperty(name="Minutes", default=3.0, min=0.05, max=120.0,
                                         description="Training budget of the lobe decoder")

    @classmethod
    def poll(cls, context):
        material = settings_material(context)
        if material is None or not material.nbtf.asset_path:
            cls.poll_message_set("Load or train a neural asset first")
            return False
        if not material.nbtf.source_path:
            cls.poll_message_set("Import the BTF source the asset was fitted on")
            return False
        if timers.is_training(material):
            cls.poll_message_set("Training is running")
            return False
        return True

    def execute(self, context):
        material = settings_material(context)
        s = material.nbtf
        src = bpy.path.abspath(s.source_path)
        if not os.path.exists(src):
            return _fail(self, f"{src}: BTF source not found", s)
        try:
            asset = read_asset(s.asset_path)
        except USER_ERRORS as exc:
            return _fail(self, str(exc), s)
        if asset.method != "neural":
            return _fail(self, f"asset {asset.name!r} is a {asset.method} asset: closures need a neural asset", s)
        python, _why = preferences.trainer_python(context)
        p = presets.PRESETS[s.preset]
        try:
            cmd = runner.lobes_command(python, s.asset_path, src, self.max_minutes,
                                       p.get("lobe_layers", 2), p.get("lobe_width", 32), p.get("lobe_ramps", 1))
        except USER_ERRORS as exc:
            return _fail(self, f"Cannot start the trainer: {exc}", s)
        return _start_trainer(self, context, material, cmd, s.asset_path, "Fitting closures")


class NBTF_OT_cancel_training(bpy.types.Operator):
    """Stop the running trainer of this material"""
    bl_idname = "nbtf.cancel_training"
    bl_label = "Cancel Training"
    bl_options = {"REGISTER"}

    @classmethod
    def poll(cls, context):
        if not timers.is_training(settings_material(context)):
            cls.poll_message_set("No training is running for this material")
            return False
        return True

    def execute(self, context):
        material = settings_material(context)
        timers.runner_for(material).cancel()
        material.nbtf.set_status("Cancelling training...", "WARNING")
        return {"FINISHED"}


class NBTF_OT_load_asset(bpy.types.Operator, ImportHelper):
    """Load an already trained neural BTF or PCA asset (a NAME.nbtf folder), or a PCA asset as the fallback"""
    bl_idname = "nbtf.load_asset"
    bl_label = "Load Asset"
    bl_options = {"REGISTER", "UNDO"}

    filename_ext = ""
    filter_glob: bpy.props.StringProperty(default="manifest.json;*.nbtf", options={"HIDDEN"})
    directory: bpy.props.StringProperty(subtype="DIR_PATH", options={"HIDDEN", "SKIP_SAVE"})
    as_fallback: bpy.props.BoolProperty(
        name="As PCA Fallback", default=False, options={"SKIP_SAVE"},
        description="Load a PCA asset as the GPU / EEVEE fallback beside the neural asset (the material then holds "
                    "both, and Representation switches between them without a rebuild)")

    @classmethod
    def description(cls, _context, props):
        if props is not None and props.as_fallback:
            return ("Load a PCA asset (a NAME.nbtf folder of the same texels) as the GPU / EEVEE fallback beside the "
                    "neural asset")
        return None  # the docstring

    @classmethod
    def poll(cls, context):
        if _mesh_object(context) is None:
            cls.poll_message_set("Select a mesh object to hold the BTF material")
            return False
        return True

    def execute(self, context):
        path = self.filepath or self.directory
        if os.path.isdir(bpy.path.abspath(self.directory)) and not os.path.exists(bpy.path.abspath(self.filepath)):
            path = self.directory
        try:
            asset = read_asset(path)  # validate before touching anything
            if self.as_fallback:
                self._check_fallback(context, asset)
        except USER_ERRORS as exc:
            return _fail(self, str(exc))
        material = settings_material(context) or _new_settings_material(
            context, f"NBTF {pathlib.Path(asset_folder(path)).stem}")
        s = material.nbtf
        if self.as_fallback:
            describe_fallback_into(s, path)
            s.set_status(f"Loaded PCA fallback {asset.name}: {s.fallback_asset_summary}; Build Material to hold "
                         "both representations")
            return {"FINISHED"}
        asset = describe_asset_into(s, path)
        note = ""
        if s.lighting_mode == "CLOSURE" and (asset.method != "neural" or asset.lobe_decoder is None):
            s.lighting_mode = "KEY_LIGHTS"
            why = "a PCA asset" if asset.method != "neural" else "no lobe decoder (train it again for closures)"
            note = f"; {why}: lighting set to Exact Key Lights"
        s.set_status(f"Loaded asset {asset.name}: {s.asset_summary}{note}")
        return {"FINISHED"}

    @staticmethod
    def _check_fallback(context, asset) -> None:
        """The fallback is a PCA asset of the main asset's texel grid (when that one is readable)."""
        if asset.method != "pca":
            raise ValueError(f"asset {asset.name!r} is a {asset.method} asset; the fallback must be a PCA asset "
                             "(load a neural asset with Load Asset)")
        material = settings_material(context)
        if material is None or not material.nbtf.asset_path:
            return
        try:
            main = read_asset(material.nbtf.asset_path)
        except USER_ERRORS:  # the build reports it
            return
        if (main.height, main.width) != (asset.height, asset.width):
            raise ValueError(f"the PCA fallback's texel grid {asset.width} x {asset.height} differs from the asset's "
                             f"{main.width} x {main.height}")


class NBTF_OT_build_material(bpy.types.Operator):
    """Build (or rebuild) the BTF material on the active object from the asset and the scene's lights"""
    bl_idname = "nbtf.build_material"
    bl_label = "Build Material"
    bl_options = {"REGISTER", "UNDO"}

    slot: bpy.props.IntProperty(
        name="Material Slot", default=-1, min=-1,
        description="The material slot to build into (-1: the active slot); other slots are left as they are")

    @classmethod
    def poll(cls, context):
        material = settings_material(context)
        if _mesh_object(context) is None:
            cls.poll_message_set("Select a mesh object")
            return False
        if material is None or not (material.nbtf.asset_path or material.nbtf.fallback_asset_path):
            cls.poll_message_set("Train or load an asset first")
            return False
        return True

    def execute(self, context):
        obj = context.object
        source = settings_material(context)
        try:
            built = build_for(context, obj, source.nbtf, slot=None if self.slot < 0 else self.slot)
        except USER_ERRORS as exc:
            return _fail(self, f"Cannot build the material: {exc}", source.nbtf)
        if built != source:
            properties.copy_settings(source.nbtf, built.nbtf)
        if built.get("nbtf_mode") == "closure":
            from . import panels  # noqa: PLC0415

            built.nbtf.set_status(f"Built {built.name} (closures, lit like any material; "
                                  f"{panels.backend_line(context.scene)})")
        else:
            n = len(modeled_lights(context.scene, built.nbtf))
            built.nbtf.set_status(f"Built {built.name} ({describe_build(built)}, {n} modeled light"
                                  f"{'s' if n != 1 else ''})")
        self.report({"INFO"}, built.nbtf.status)
        return {"FINISHED"}


class NBTF_OT_update_lights(bpy.types.Operator):
    """Rebuild the material for the scene's current lights (after adding, removing or retyping lights)"""
    bl_idname = "nbtf.update_lights"
    bl_label = "Update Lights"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        return NBTF_OT_build_material.poll(context)

    def execute(self, context):
        material = settings_material(context)
        try:
            built = build_for(context, context.object, material.nbtf)
        except USER_ERRORS as exc:
            return _fail(self, f"Cannot update the lights: {exc}", material.nbtf)
        if built != material:
            properties.copy_settings(material.nbtf, built.nbtf)
        names = ", ".join(o.name for o in modeled_lights(context.scene, built.nbtf))
        built.nbtf.set_status(f"Lights updated: {names}")
        return {"FINISHED"}


class NBTF_OT_save_to_library(bpy.types.Operator):
    """Save this material (images packed, shader internal, with a preview) to the material library"""
    bl_idname = "nbtf.save_to_library"
    bl_label = "Save to Library"
    bl_options = {"REGISTER"}

    @classmethod
    def poll(cls, context):
        if settings_material(context) is None:
            cls.poll_message_set("No material to save")
            return False
        if not preferences.library_folder(context):
            cls.poll_message_set("Set the material library folder in the add-on preferences")
            return False
        return True

    def execute(self, context):
        material = settings_material(context)
        preview = None
        if material.nbtf.asset_path:
            try:
                import numpy as np  # noqa: PLC0415
                preview = np.exp(read_asset(material.nbtf.asset_path).whitening.mean)
            except Exception:  # noqa: BLE001 (the preview falls back to the material's own images)
                preview = None
        try:
            path = library.save_material(material, preferences.library_folder(context), preview_rgb=preview)
        except USER_ERRORS as exc:
            return _fail(self, f"Cannot save to the library: {exc}", material.nbtf)
        material.nbtf.set_status(f"Saved to library: {path}")
        self.report({"INFO"}, f"Neural BTF: saved {path}")
        return {"FINISHED"}


def _library_items(_self, context):
    folder = preferences.library_folder(context)
    items = [(f"{path}\t{name}", name, f"{name} from {path}")
             for path, name in library.list_entries(folder)]
    _library_items.cache = items or [("NONE", "(library is empty)", "")]  # Blender needs the strings alive
    return _library_items.cache


class NBTF_OT_apply_from_library(bpy.types.Operator):
    """Append a material from the material library into this file and assign it to the active object"""
    bl_idname = "nbtf.apply_from_library"
    bl_label = "Apply from Library"
    bl_options = {"REGISTER", "UNDO"}
    bl_property = "entry"

    filepath: bpy.props.StringProperty(name="Library File", subtype="FILE_PATH", options={"SKIP_SAVE"})
    material_name: bpy.props.StringProperty(name="Material", options={"SKIP_SAVE"})
    entry: bpy.props.EnumProperty(name="Material", items=_library_items, options={"SKIP_SAVE"})

    @classmethod
    def poll(cls, context):
        if _mesh_object(context) is None:
            cls.poll_message_set("Select a mesh object")
            return False
        return True

    def invoke(self, context, event):
        if self.filepath:
            return self.execute(context)
        context.window_manager.invoke_search_popup(self)
        return {"RUNNING_MODAL"}

    def execute(self, context):
        path, name = bpy.path.abspath(self.filepath), self.material_name or None
        if not self.filepath:
            if self.entry in ("", "NONE"):
                return _fail(self, "The material library is empty or not set")
            path, name = self.entry.split("\t", 1)
        try:
            material = library.append_material(path, name)
        except USER_ERRORS as exc:
            return _fail(self, f"Cannot apply from the library: {exc}")
        obj = context.object
        if obj.material_slots:
            obj.active_material = material
        else:
            obj.data.materials.append(material)
        material.nbtf.set_status(f"Applied {material.name} from {os.path.basename(path)}: lights keep their saved "
                                 "values until Update Lights binds this scene's lights")
        self.report({"INFO"}, f"Neural BTF: applied {material.name}")
        return {"FINISHED"}


CLASSES = (NBTF_OT_import_btf, NBTF_OT_train, NBTF_OT_fit_lobes, NBTF_OT_cancel_training, NBTF_OT_load_asset,
           NBTF_OT_build_material, NBTF_OT_update_lights, NBTF_OT_save_to_library, NBTF_OT_apply_from_library)
