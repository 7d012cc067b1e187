# SPDX-License-Identifier: GPL-3.0-or-later
"""The Neural BTF operators (thin: the work is in trainer/, runner.py, material.py, library.py).

idnames are part of the contract: nbtf.import_btf, nbtf.train, nbtf.cancel_training,
nbtf.load_asset, nbtf.build_material, nbtf.update_lights, nbtf.remove_material, nbtf.save_to_library,
nbtf.apply_from_library. Every failure is reported with ``self.report({'ERROR'}, ...)``
and returns {'CANCELLED'} before anything in the scene changed.
"""

from __future__ import annotations

import os
import pathlib

import bpy
from bpy_extras.io_utils import ImportHelper

from ..trainer.errors import NBTFError
from . import build_notes, library, paths, preferences, presets, properties, runner, timers

SUPPORTED_GLOB = "*.btf;*.zip;*.binary;btf.json"
USER_ERRORS = (NBTFError, OSError, ValueError, RuntimeError)  # MaterialError is a RuntimeError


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
SYNTHETIC_TEXEL_MM = 2.0   # trainer.synth.SAMPLE_TEXEL_MM: one 32-texel tile is 6.4 cm, the weave shows on a 2 m cube


def synthetic_folder(context) -> str:
    """Where synthetic sources are written: ``synthetic`` in the visible work folder (``preferences.work_folder``:
    the preference, else next to the saved .blend, else in the home folder), so the artist can find them and
    the assets trained next to them."""
    return os.path.join(preferences.work_folder(context), "synthetic")


def synthetic_source(material: str, folder: str) -> str:
    """A synthetic BTF as a Bonn DFMF file (numpy only, ~1 s), written once and reused."""
    from ..trainer.formats import write_btf  # noqa: PLC0415
    from ..trainer.sampling import parse_spec  # noqa: PLC0415
    from ..trainer.synth import make_synthetic  # noqa: PLC0415
    path = os.path.join(folder, f"synthetic_{material}_{SYNTHETIC_SIZE}.btf")
    if os.path.isfile(path) and _texel_size_of(path) != SYNTHETIC_TEXEL_MM:
        os.remove(path)   # written by an earlier version (0.1 mm texels): write it again
    if not os.path.isfile(path):
        os.makedirs(folder, exist_ok=True)
        ds = make_synthetic(material, SYNTHETIC_SIZE, parse_spec(SYNTHETIC_SAMPLING), seed=0,
                            texel_size_mm=SYNTHETIC_TEXEL_MM)
        tmp = path + ".tmp"
        write_btf(ds, tmp, "dfmf")
        os.replace(tmp, path)
    return path


def _texel_size_of(path: str):
    from ..trainer.formats import open_btf  # noqa: PLC0415
    try:
        return open_btf(path).texel_size_mm
    except (NBTFError, OSError, ValueError):
        return None


def read_asset(path: str):
    from ..trainer.asset import read_asset as _read  # noqa: PLC0415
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
    from ..trainer.asset import summary_line  # noqa: PLC0415
    settings.asset_numbers = summary_line(asset)   # "1.2 MiB stored, 38 x smaller, held-out 31.2 dB"
    if asset.texel_size_mm:
        settings.texel_size_mm = asset.texel_size_mm
    from .material import physical_tile_size  # noqa: PLC0415
    settings.tile_size = physical_tile_size(asset)   # 0 (unknown): Build picks one repeat per UV unit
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


def _uv_scale(material_mod, asset, obj, scale: float, tile: float = 0.0):
    """The Mapping scale of a build: ``tile`` scene units per repeat on ``obj`` if set, else the asset's physical
    size times ``scale`` (None: the builder's default)."""
    length = material_mod.uv_length(obj) if tile > 0 else 0.0
    if length:
        return (length / tile, length / (tile * asset.height / asset.width))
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
        primary = settings_asset(settings)
    fallback = None
    if settings.fallback_asset_path:
        fallback = settings_asset(settings, fallback=True)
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
                                      uv_scale=_uv_scale(material_mod, asset, obj, settings.mapping_scale,
                                                         settings.tile_size))
    if settings.id_data != mat and mat.nbtf.tile_size > 0:   # the settings show the tile size that was built
        settings.tile_size = mat.nbtf.tile_size
    properties.apply_representation(mat, settings.representation)
    return mat


def scene_state(scene) -> build_notes.SceneState:
    from .material import osl_runs_on  # noqa: PLC0415
    return build_notes.SceneState(scene.render.engine, bool(scene.cycles.shading_system), osl_runs_on(scene))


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
                path = abspath(self.filepath, "BTF file")
                if os.path.isdir(path) and not os.path.isfile(os.path.join(path, "btf.json")):
                    raise paths.PathError(f"{path} is a folder without btf.json: choose a BTF file (.btf, .zip, "
                                          ".binary) or an image folder's btf.json")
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
        try:
            src = abspath(s.source_path, "BTF source")
            out = training_output(s, context)
        except paths.PathError as exc:
            return _fail(self, str(exc), s)
        if not os.path.exists(src):
            return _fail(self, f"{src}: BTF source not found", s)
        crop = s.crop()
        if crop and s.source_width and (crop[0] + crop[2] > s.source_width or crop[1] + crop[3] > s.source_height):
            return _fail(self, f"Crop {crop[0]},{crop[1]} + {crop[2]} x {crop[3]} lies outside the "
                               f"{s.source_width} x {s.source_height} source", s)
        python, _why = preferences.trainer_python(context)
        options = {"method": properties.REPRESENTATION_ARGUMENT[s.representation], "crop": crop,
                   "seed": s.seed, "overwrite": True}
        label = presets.PRESETS[s.preset]["label"]
        try:
            cmd = runner.fit_command(python, src, out, presets.PRESETS[s.preset], options)
            fallback = None
            if options["method"] == "neural" and s.train_fallback:   # one click: the neural asset, then its fallback
                pca_out = training_output(s, context, method="pca")
                fallback = (runner.fit_command(python, src, pca_out, presets.PRESETS[s.preset],
                                               {**options, "method": "pca"}), pca_out)
        except USER_ERRORS as exc:
            return _fail(self, f"Cannot start the trainer: {exc}", s)
        result = _start_trainer(self, context, material, cmd, out, f"Training ({label})")
        if fallback is not None and result == {"FINISHED"}:
            def then(mat, cmd=fallback[0], pca_out=fallback[1]):
                start_trainer(bpy.context, mat, cmd, pca_out, f"Training the PCA fallback ({label})", "fallback")
            timers.then(material, then)
        return result


def start_trainer(context, material, cmd, out, what: str, role: str = "main"):
    """Start ``cmd`` (a trainer command writing ``out``) as the material's background job; return the runner.

    ``role`` "fallback": the finished asset becomes the material's PCA fallback (timers.apply_state)."""
    s = material.nbtf
    prefs = preferences.preferences(context)
    hang = prefs.hang_timeout_s if prefs is not None else runner.DEFAULT_HANG_TIMEOUT_S
    env = dict(os.environ)
    root = str(preferences.EXTENSION_ROOT)
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env.setdefault("PYTHONUNBUFFERED", "1")
    trainer = runner.TrainerRunner(cmd, cwd=root, env=env, hang_timeout_s=hang, expected_asset=out).start()
    trainer.role = role
    timers.track(material, trainer)
    s.training_state = "RUNNING"
    s.training_progress = 0.0
    s.training_eta_s = -1.0
    s.training_loss = -1.0
    s.training_psnr_db = -1.0
    s.set_status(f"{what} -> {out}")
    return trainer


def _start_trainer(op, context, material, cmd, out, what: str) -> set[str]:
    """Start ``cmd`` for an operator: its failure reported, nothing changed."""
    s = material.nbtf
    try:
        trainer = start_trainer(context, material, cmd, out, what)
    except USER_ERRORS as exc:
        return _fail(op, f"Cannot start the trainer: {exc}", s)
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
        try:
            src = abspath(s.source_path, "BTF source")
            asset = read_asset(s.asset_path)
        except USER_ERRORS as exc:
            return _fail(self, str(exc), s)
        if not os.path.exists(src):
            return _fail(self, f"{src}: BTF source not found", s)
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
        before = scene_state(context.scene)
        try:
            built = build_for(context, obj, source.nbtf, slot=None if self.slot < 0 else self.slot)
        except USER_ERRORS as exc:
            return _fail(self, f"Cannot build the material: {exc}", source.nbtf)
        if built != source:
            properties.copy_settings(source.nbtf, built.nbtf)
        mode, rep = built.get("nbtf_mode"), str(built.get("nbtf_representation", "neural"))
        note, level = build_notes.build_note(mode, rep, before, scene_state(context.scene),
                                             shows_pca=built.nbtf.representation == "PCA")
        if mode == "closure":
            what = "closures, lit like any material"
        else:
            n = len(modeled_lights(context.scene, built.nbtf))
            what = f"{describe_build(built)}, {n} modeled light{'s' if n != 1 else ''}"
        built.nbtf.set_status(f"Built {built.name} ({what}); {note}", level)
        self.report({"WARNING"} if level == "WARNING" else {"INFO"}, built.nbtf.status)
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


class NBTF_OT_remove_material(bpy.types.Operator):
    """Remove the BTF material from the active slot (or replace it by a Principled BSDF) and give the object
    back the lights that Exact Key Lights excluded it from"""
    bl_idname = "nbtf.remove_material"
    bl_label = "Remove BTF Material"
    bl_options = {"REGISTER", "UNDO"}

    replace: bpy.props.BoolProperty(name="Replace by Principled BSDF", default=True,
                                    description="Put a new Principled BSDF material in the slot (off: empty it)")

    @classmethod
    def poll(cls, context):
        obj = _mesh_object(context)
        if obj is None or obj.active_material is None or "nbtf_mode" not in obj.active_material:
            cls.poll_message_set("The active slot holds no built BTF material")
            return False
        return True

    def execute(self, context):
        from .material import needs_light_exclusion, release_light_linking  # noqa: PLC0415
        obj = context.object
        old = obj.active_material
        new = None
        if self.replace:
            new = bpy.data.materials.new(f"{old.name} Principled")
            if new.node_tree is None:   # Blender < 5: no node tree until use_nodes
                new.use_nodes = True
        obj.material_slots[obj.active_material_index].material = new
        restored = 0 if needs_light_exclusion(obj) else release_light_linking(obj)
        text = f"Removed {old.name} from {obj.name}"
        if restored:
            text += f"; light linking restored for {restored} light{'s' if restored != 1 else ''}"
        self.report({"INFO"}, f"Neural BTF: {text}")
        if new is not None:
            new.nbtf.set_status(text)
        return {"FINISHED"}


IF_EXISTS_ITEMS = [
    ("ASK", "Ask", "Refuse to save over a material of the same name in the library"),
    ("RENAME", "Save as New", "Save under a free name (NAME 2, NAME 3, ...)"),
    ("REPLACE", "Replace", "Replace the library's material of the same name"),
]


class NBTF_OT_save_to_library(bpy.types.Operator):
    """Save this material to the material library: self-contained (maps packed, the asset embedded, shader
    internal), with tags, a catalog and a rendered preview"""
    bl_idname = "nbtf.save_to_library"
    bl_label = "Save to Library"
    bl_options = {"REGISTER"}

    asset_name: bpy.props.StringProperty(name="Name", options={"SKIP_SAVE"},
                                         description="Name of the library material (empty: the material's)")
    tags: bpy.props.StringProperty(
        name="Tags", options={"SKIP_SAVE"},
        description="Comma-separated tags (e.g. 'Fabric, Blue'); the first names the catalog. The lighting mode "
                    "is always a tag")
    catalog: bpy.props.StringProperty(
        name="Catalog", options={"SKIP_SAVE"},
        description="Asset Browser catalog path (empty: Neural BTF/<first tag>, else Neural BTF/<lighting mode>)")
    if_exists: bpy.props.EnumProperty(name="If It Exists", items=IF_EXISTS_ITEMS, default="ASK",
                                      options={"SKIP_SAVE"},
                                      description="What to do when the library holds a material of that name")
    render_preview: bpy.props.BoolProperty(
        name="Render Preview", default=True, options={"SKIP_SAVE"},
        description="Render a small Cycles shader ball as the asset's preview (a few seconds)")

    @classmethod
    def poll(cls, context):
        if settings_material(context) is None:
            cls.poll_message_set("No material to save")
            return False
        if not preferences.library_folder(context):
            cls.poll_message_set("Set the material library folder in the add-on preferences")
            return False
        return True

    def _target(self, context):
        material = settings_material(context)
        return library.library_file(preferences.library_folder(context), self.asset_name or material.name)

    def invoke(self, context, event):
        if self._target(context).exists():   # ask: replace, or save as new
            self.if_exists = "RENAME"
            return context.window_manager.invoke_props_dialog(self, title="Save to Library")
        return self.execute(context)

    def draw(self, context):
        layout = self.layout
        target = self._target(context)
        if target.exists():
            layout.label(text=f"{target.name} is already in the library", icon="ERROR")
            layout.prop(self, "if_exists", expand=True)
        layout.prop(self, "tags")
        layout.prop(self, "catalog")

    def execute(self, context):
        material = settings_material(context)
        try:
            path = library.save_material(material, preferences.library_folder(context), name=self.asset_name,
                                         tags=library.parse_tags(self.tags), catalog=self.catalog,
                                         if_exists=self.if_exists, preview=self.render_preview)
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
    from . import bpy_env  # noqa: PLC0415
    from . import material as material_mod  # noqa: PLC0415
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


class NBTF_OT_apply_from_library(bpy.types.Operator):
    """Append a material from the material library into this file, assign it to the active object and fit it to
    the object (tile size) and the scene (its lights)"""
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
        text, level = adapt_material(context, obj, material)
        shown = obj.active_material
        if shown is not None and shown != material:
            shown.nbtf.set_status(text, level)
        self.report({"WARNING" if level == "WARNING" else "INFO"}, f"Neural BTF: {text}")
        return {"FINISHED"}


CLASSES = (NBTF_OT_import_btf, NBTF_OT_train, NBTF_OT_fit_lobes, NBTF_OT_cancel_training, NBTF_OT_load_asset,
           NBTF_OT_build_material, NBTF_OT_update_lights, NBTF_OT_remove_material, NBTF_OT_save_to_library,
           NBTF_OT_apply_from_library)
