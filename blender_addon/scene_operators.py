# SPDX-License-Identifier: GPL-3.0-or-later
"""The scene-analysis operator ``nbtf.analyze_scene`` (thin: the work is in scene_analysis.py and trainer/focus.py).

Analyze Scene samples what the active camera sees of the panel's material (at the current frame, or a few
frames of the scene's range), writes the requirements file ``NAME_SCENE_CAMERA.focus.json`` (+ ``.npz``) next
to the asset (else in the work folder), and stores its path and one-line summary on ``material.nbtf``
(``focus_path``, ``focus_summary``). A failure reports ERROR and changes nothing: no file, no property.
"""

from __future__ import annotations

import os
import pathlib

import bpy

from ..trainer import focus
from ..trainer.errors import NBTFError
from . import operators, preferences, scene_analysis


def output_path(context, mat) -> pathlib.Path:
    """Where the requirements go: beside the asset folder, else beside the source, else the work folder."""
    s = mat.nbtf
    scene = context.scene
    cam = scene.camera.name if scene.camera is not None else "camera"
    if s.asset_path:
        asset = pathlib.Path(operators.abspath(s.asset_path, "Neural BTF asset"))
        folder, stem = asset.parent, asset.name[:-5] if asset.name.endswith(".nbtf") else asset.name
    elif s.source_path:
        src = pathlib.Path(operators.abspath(s.source_path, "BTF source"))
        src = src.parent if src.name == "btf.json" else src
        folder, stem = pathlib.Path(preferences.work_folder(context)), src.stem
    else:
        folder, stem = pathlib.Path(preferences.work_folder(context)), mat.name
    return focus.requirements_path(folder, f"{stem}_{scene.name}_{cam}")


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
            return self._fail("Select an object with a Neural BTF material first")
        scene = context.scene
        s = mat.nbtf
        try:
            frames = None
            if self.use_frame_range:
                frames = scene_analysis.frame_list(scene.frame_start, scene.frame_end, self.frames)
            lights = operators.modeled_lights(scene, s, "KEY_LIGHTS")   # the key lights, whatever the mode
            req = scene_analysis.analyze_scene(scene, mat, frames=frames, rays=self.rays, lights=lights,
                                               world_directions=s.world_directions)
            path = output_path(context, mat)
            focus.write_requirements(req, path)
        except (scene_analysis.AnalysisError, NBTFError, OSError, ValueError) as exc:
            return self._fail(str(exc))
        s.focus_path = str(path)
        s.focus_summary = req.summary()
        self.report({"INFO"}, f"{os.path.basename(path)}: {req.summary()}")
        return {"FINISHED"}

    def _fail(self, message: str) -> set[str]:
        self.report({"ERROR"}, message)
        return {"CANCELLED"}


CLASSES = (NBTF_OT_analyze_scene,)
