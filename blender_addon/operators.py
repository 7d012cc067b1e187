# SPDX-License-Identifier: GPL-3.0-or-later
"""The Neural BTF operators (thin: the work is in workflow.py, training.py, trainer/, runner.py, material.py,
library.py).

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

from . import build_notes, paths, preferences, presets, properties, runner, timers, training
from .bpy_env import poll_requirements
from .library_operators import IF_EXISTS_ITEMS, NBTF_OT_apply_from_library, NBTF_OT_save_to_library  # noqa: F401
from .material_common import needs_light_exclusion, release_light_linking
from .workflow import (  # noqa: F401 (also operators' interface: tests use them)
    SYNTHETIC_ITEMS,
    SYNTHETIC_SIZE,
    SYNTHETIC_TEXEL_MM,
    USER_ERRORS,
    abspath,
    adapt_material,
    asset_folder,
    build_for,
    describe_asset_into,
    describe_build,
    describe_fallback_into,
    describe_source,
    fail,
    mesh_object,
    modeled_lights,
    read_asset,
    scene_state,
    settings_material,
    source_file,
    synthetic_folder,
    synthetic_source,
    training_output,
)

SUPPORTED_GLOB = "*.btf;*.zip;*.binary;btf.json"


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
        return poll_requirements(cls, [(mesh_object(context) is None, "Select a mesh object to hold the BTF material")])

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
            return fail(self, str(exc))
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
        return poll_requirements(cls, source_requirements(settings_material(context)))

    def execute(self, context):
        material = settings_material(context)
        s = material.nbtf
        try:
            src = source_file(s)
        except USER_ERRORS as exc:
            return fail(self, str(exc), s)
        crop = s.crop()
        if crop and s.source_width and (crop[0] + crop[2] > s.source_width or crop[1] + crop[3] > s.source_height):
            return fail(self, f"Crop {crop[0]},{crop[1]} + {crop[2]} x {crop[3]} lies outside the "
                               f"{s.source_width} x {s.source_height} source", s)
        return started(self, lambda: training.start_training(context, material, src, options={"crop": crop}), s)


def source_requirements(material):
    """``poll`` requirements of an operator that trains ``material``'s BTF source (poll_requirements)."""
    yield material is None or not material.nbtf.source_path, "Import a BTF source first"
    yield timers.is_training(material), "Training is running"


def started(op, start, settings=None) -> set[str]:
    """Call ``start()`` (training.start_training or start_trainer: -> (runner, what)) for an operator: its
    failure reported (``settings``: in the panel's status line too), nothing started."""
    try:
        trainer, what = start()
    except USER_ERRORS as exc:
        return fail(op, f"Cannot start the trainer: {exc}", settings)
    asset = os.path.basename(os.path.normpath(trainer.expected_asset))
    op.report({"INFO"}, f"Neural BTF: {what.lower()} started (pid {trainer.pid}) -> {asset}")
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
        return poll_requirements(cls, cls._requirements(settings_material(context)))

    @staticmethod
    def _requirements(material):
        yield material is None or not material.nbtf.asset_path, "Load or train a neural asset first"
        yield not material.nbtf.source_path, "Import the BTF source the asset was fitted on"
        yield timers.is_training(material), "Training is running"

    def execute(self, context):
        material = settings_material(context)
        s = material.nbtf
        try:
            src = source_file(s)
            asset = read_asset(s.asset_path)
        except USER_ERRORS as exc:
            return fail(self, str(exc), s)
        if asset.method != "neural":
            return fail(self, f"asset {asset.name!r} is a {asset.method} asset: closures need a neural asset", s)
        python, _why = preferences.trainer_python(context)
        p = presets.PRESETS[s.preset]

        def start():
            cmd = runner.lobes_command(python, s.asset_path, src, self.max_minutes,
                                       p.get("lobe_layers", 2), p.get("lobe_width", 32), p.get("lobe_ramps", 1))
            what = "Fitting closures"
            return training.start_trainer(context, material, cmd, s.asset_path, what), what
        return started(self, start, s)


class NBTF_OT_cancel_training(bpy.types.Operator):
    """Stop the running trainer of this material"""
    bl_idname = "nbtf.cancel_training"
    bl_label = "Cancel Training"
    bl_options = {"REGISTER"}

    @classmethod
    def poll(cls, context):
        return poll_requirements(cls, [(not timers.is_training(settings_material(context)),
                                        "No training is running for this material")])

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
        return poll_requirements(cls, [(mesh_object(context) is None, "Select a mesh object to hold the BTF material")])

    def execute(self, context):
        path = self.filepath or self.directory
        if os.path.isdir(bpy.path.abspath(self.directory)) and not os.path.exists(bpy.path.abspath(self.filepath)):
            path = self.directory
        try:
            asset = read_asset(path)  # validate before touching anything
            if self.as_fallback:
                self._check_fallback(context, asset)
        except USER_ERRORS as exc:
            return fail(self, str(exc))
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
        return poll_requirements(cls, [
            (mesh_object(context) is None, "Select a mesh object"),
            (material is None or not (material.nbtf.asset_path or material.nbtf.fallback_asset_path),
             "Train or load an asset first")])

    def execute(self, context):
        obj = context.object
        source = settings_material(context)
        before = scene_state(context.scene)
        try:
            built = build_for(context, obj, source.nbtf, slot=None if self.slot < 0 else self.slot)
        except USER_ERRORS as exc:
            return fail(self, f"Cannot build the material: {exc}", source.nbtf)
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
            return fail(self, f"Cannot update the lights: {exc}", material.nbtf)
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
        obj = mesh_object(context)
        return poll_requirements(cls, [(obj is None or obj.active_material is None
                                        or "nbtf_mode" not in obj.active_material,
                                        "The active slot holds no built BTF material")])

    def execute(self, context):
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


CLASSES = (NBTF_OT_import_btf, NBTF_OT_train, NBTF_OT_fit_lobes, NBTF_OT_cancel_training, NBTF_OT_load_asset,
           NBTF_OT_build_material, NBTF_OT_update_lights, NBTF_OT_remove_material, NBTF_OT_save_to_library,
           NBTF_OT_apply_from_library)
