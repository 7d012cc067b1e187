# SPDX-License-Identifier: GPL-3.0-or-later
"""The scene operators ``nbtf.analyze_scene`` and ``nbtf.train_for_scene`` (thin: the work is in scene_analysis.py,
training.py (as Train's), trainer/core/focus.py and, in the trainer process, trainer/fitting/focus_fit.py).

Analyze Scene samples what the active camera sees of the panel's material (at the current frame, or a few
frames of the scene's range), writes the requirements file ``NAME_SCENE_CAMERA.focus.json`` (+ ``.npz``) next
to the asset (else in the work folder), and stores its path and one-line summary on ``material.nbtf``
(``focus_path``, ``focus_summary``, ``focus_suggestion``). Train for This Scene does the same, then starts
``fit --focus FILE`` with the preset the shot's screen coverage suggests (``presets.suggest_preset``), writing
``SOURCE_METHOD_PRESET_SCENE_CAMERA.nbtf`` beside the uniform asset; the finished asset is loaded like Train's.
A failure reports ERROR and changes nothing: no file, no property, no trainer started.
"""

from __future__ import annotations

import os
import pathlib

import bpy

from ..trainer.core import focus
from . import operators, preferences, presets, scene_analysis, training
from .bpy_env import poll_requirements
from .workflow import fail


def output_path(context, mat) -> pathlib.Path:
    """Where the requirements go: beside the asset folder, else beside the source, else the work folder."""
    s = mat.nbtf
    if s.asset_path:
        asset = pathlib.Path(operators.abspath(s.asset_path, "Neural BTF asset"))
        folder, stem = asset.parent, asset.name[:-5] if asset.name.endswith(".nbtf") else asset.name
    elif s.source_path:
        src = pathlib.Path(operators.abspath(s.source_path, "BTF source"))
        src = src.parent if src.name == "btf.json" else src
        folder, stem = pathlib.Path(preferences.work_folder(context)), src.stem
    else:
        folder, stem = pathlib.Path(preferences.work_folder(context)), mat.name
    return focus.requirements_path(folder, f"{stem}_{shot_name(context.scene)}")


def shot_name(scene) -> str:
    """``SCENE_CAMERA``: what names a shot's requirements file and its focused asset."""
    return f"{scene.name}_{scene.camera.name if scene.camera is not None else 'camera'}"


def analyze_into(context, mat, use_frame_range: bool = False, frames: int = scene_analysis.DEFAULT_FRAMES,
                 rays: int = scene_analysis.DEFAULT_RAYS):
    """Analyze the shot for ``mat``, write its requirements file, store its path, summary and preset suggestion
    on ``mat.nbtf``; returns (requirements, path). Raises AnalysisError / NBTFError / OSError (nothing stored)."""
    scene = context.scene
    s = mat.nbtf
    frame_list = None
    if use_frame_range:
        frame_list = scene_analysis.frame_list(scene.frame_start, scene.frame_end, frames)
    lights = operators.modeled_lights(scene, s, "KEY_LIGHTS")   # the key lights, whatever the mode
    req = scene_analysis.analyze_scene(scene, mat, frames=frame_list, rays=rays, lights=lights,
                                       world_directions=s.world_directions)
    path = output_path(context, mat)
    focus.write_requirements(req, path)
    key, pixels = presets.suggest_preset(req)
    s.focus_path = str(path)
    s.focus_summary = req.summary()
    s.focus_suggestion = f"{presets.PRESETS[key]['label']} suffices: the material covers about {pixels:,.0f} pixels"
    return req, path


ANALYSIS_ERRORS = operators.USER_ERRORS   # AnalysisError, PathError, ... are NBTFErrors


class NBTF_OT_analyze_scene(bpy.types.Operator):
    bl_idname = "nbtf.analyze_scene"
    bl_label = "Analyze Scene"
    bl_description = ("Sample what the active camera sees of this material (texels, view and light directions, "
                      "screen size) and write the requirements file that Train for This Scene uses")
    bl_options = {"REGISTER"}

    use_frame_range: bpy.props.BoolProperty(
        name="Frame Range", default=False,
        description="Analyze several frames of the scene's frame range (else the current frame)")
    frames: bpy.props.IntProperty(name="Frames", default=scene_analysis.DEFAULT_FRAMES, min=1, max=64,
                                  description="How many frames of the range to analyze")
    rays: bpy.props.IntProperty(name="Rays", default=scene_analysis.DEFAULT_RAYS, min=4, max=512,
                                description="Camera rays per side of the frame (rays x rays per frame)")

    def execute(self, context):
        mat = operators.settings_material(context)
        if mat is None:
            return fail(self, "Select an object with a Neural BTF material first")
        try:
            req, path = analyze_into(context, mat, self.use_frame_range, self.frames, self.rays)
        except ANALYSIS_ERRORS as exc:
            return fail(self, str(exc))
        self.report({"INFO"}, f"{os.path.basename(path)}: {req.summary()}")
        return {"FINISHED"}


class NBTF_OT_train_for_scene(bpy.types.Operator):
    bl_idname = "nbtf.train_for_scene"
    bl_label = "Train for This Scene"
    bl_description = ("Analyze what the active camera sees of this material, then train to that shot only "
                      "(fit --focus: the texels it uses, the level its screen size needs, its view and light "
                      "directions weighted), with the preset its screen coverage suggests")
    bl_options = {"REGISTER"}

    use_frame_range: bpy.props.BoolProperty(name="Frame Range", default=False,
                                            description="Analyze several frames of the scene's frame range")
    frames: bpy.props.IntProperty(name="Frames", default=scene_analysis.DEFAULT_FRAMES, min=1, max=64)
    rays: bpy.props.IntProperty(name="Rays", default=scene_analysis.DEFAULT_RAYS, min=4, max=512)
    use_suggested_preset: bpy.props.BoolProperty(
        name="Suggested Preset", default=True,
        description="Train with the preset the shot's screen coverage suggests (else the panel's preset)")

    @classmethod
    def poll(cls, context):
        return poll_requirements(cls, operators.source_requirements(operators.settings_material(context)))

    def execute(self, context):
        mat = operators.settings_material(context)
        s = mat.nbtf
        if s.use_crop:
            return fail(self, "Train for This Scene crops to what the camera sees: turn Crop off first")
        try:
            src = operators.source_file(s)
            req, path = analyze_into(context, mat, self.use_frame_range, self.frames, self.rays)
        except ANALYSIS_ERRORS as exc:
            return fail(self, str(exc))
        key = presets.suggest_preset(req)[0] if self.use_suggested_preset else s.preset
        suffix = "_" + bpy.path.clean_name(shot_name(context.scene))
        return operators.started(self, lambda: training.start_training(
            context, mat, src, key, {"focus": str(path)}, suffix=suffix, scope="for this scene",
            detail=req.summary()))


CLASSES = (NBTF_OT_analyze_scene, NBTF_OT_train_for_scene)
