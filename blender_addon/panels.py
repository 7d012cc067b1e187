# SPDX-License-Identifier: GPL-3.0-or-later
"""The "Neural BTF" panel, in Material Properties and in the 3D viewport sidebar (same drawing code)."""

from __future__ import annotations

import bpy

from . import material as material_mod
from . import operators, preferences, presets, properties, setup_operators, timers

STATUS_ICONS = {"INFO": "INFO", "WARNING": "ERROR", "ERROR": "CANCEL"}


def draw_settings(layout, context) -> None:
    material = operators.settings_material(context)
    obj = context.object
    col = layout.column()
    if obj is None or obj.type != "MESH":
        col.label(text="Select a mesh object", icon="INFO")
        return
    if material is None:
        row = col.row(align=True)
        row.operator(operators.NBTF_OT_import_btf.bl_idname, icon="IMPORT")
        row.operator(operators.NBTF_OT_load_asset.bl_idname, icon="FILE_FOLDER")
        col.operator_menu_enum(operators.NBTF_OT_import_btf.bl_idname, "synthetic", text="Synthetic Default",
                               icon="TEXTURE")
        col.operator(operators.NBTF_OT_apply_from_library.bl_idname, icon="ASSET_MANAGER")
        return
    s = material.nbtf
    training = timers.is_training(material)

    # source
    box = col.box()
    box.label(text="Source", icon="TEXTURE")
    row = box.row(align=True)
    row.enabled = not training
    row.operator(operators.NBTF_OT_import_btf.bl_idname, icon="IMPORT")
    row.operator(operators.NBTF_OT_load_asset.bl_idname, icon="FILE_FOLDER")
    row.operator_menu_enum(operators.NBTF_OT_import_btf.bl_idname, "synthetic", text="", icon="TEXTURE")
    if s.source_path:
        box.label(text=bpy.path.basename(s.source_path.rstrip("/\\")) or s.source_path, icon="FILE")
        if s.source_summary:
            box.label(text=s.source_summary)
    if s.asset_path:
        box.label(text=bpy.path.basename(s.asset_path.rstrip("/\\")), icon="PACKAGE")
        if s.asset_summary:
            box.label(text=s.asset_summary)
        if s.asset_numbers:
            box.label(text=s.asset_numbers)
    row = box.row(align=True)
    row.enabled = not training
    fallback_op(row, text="Load PCA Fallback" if not s.fallback_asset_path else "Replace PCA Fallback")
    if s.fallback_asset_path:
        name = bpy.path.basename(s.fallback_asset_path.rstrip("/\\"))
        box.label(text=f"{name} (PCA fallback)", icon="PACKAGE")
        if s.fallback_asset_summary:
            box.label(text=s.fallback_asset_summary)

    # training
    box = col.box()
    box.label(text="Training", icon="SETTINGS")
    sub = box.column()
    sub.enabled = not training
    sub.prop(s, "preset")
    sub.label(text=presets.short_line(s.preset))
    sub.label(text=f"Fits a {'PCA' if s.representation == 'PCA' else 'neural'} asset (Representation, "
                   "under Material)")
    row = sub.row(align=True)
    row.prop(s, "use_crop")
    if s.source_width:
        row.label(text=f"Resolution {s.source_width} x {s.source_height}")
    if s.use_crop:
        grid = sub.grid_flow(columns=2, align=True)
        grid.prop(s, "crop_x")
        grid.prop(s, "crop_y")
        grid.prop(s, "crop_width")
        grid.prop(s, "crop_height")
    sub.prop(s, "seed")
    if s.representation == "NEURAL":
        sub.prop(s, "train_fallback")
    row = box.row(align=True)
    row.operator(operators.NBTF_OT_train.bl_idname, icon="PLAY")
    row.operator(operators.NBTF_OT_cancel_training.bl_idname, text="Cancel", icon="CANCEL")
    row = box.row(align=True)    # scene_operators.py: the shot's requirements, and training to them
    row.operator("nbtf.analyze_scene", icon="VIEW_CAMERA")
    row.operator("nbtf.train_for_scene", icon="RENDER_STILL")
    if s.focus_summary:
        box.label(text=s.focus_summary, icon="INFO")
    if s.focus_suggestion:
        box.label(text=s.focus_suggestion)
    setup_operators.draw_trainer_status(box, context)  # the trainer Python lacks torch: one line, Set Up Trainer
    if s.asset_summary.endswith("no closures"):   # an asset from before closure mode, or fit --no-lobes
        box.operator(operators.NBTF_OT_fit_lobes.bl_idname, icon="SHADING_RENDERED")
    if s.training_state == "RUNNING" or training:
        text = f"{s.training_progress * 100:.0f} %  {properties.format_eta(s.training_eta_s)}"
        if s.training_psnr_db >= 0:   # the unit of the held-out error shown after training
            text += f"  PSNR {s.training_psnr_db:.1f} dB"
        box.progress(factor=s.training_progress, type="BAR", text=text)
        if s.training_message:
            box.label(text=s.training_message)
    elif s.training_state in {"FAILED", "HUNG"} and s.training_log:
        log = box.column(align=True)
        log.scale_y = 0.8
        for line in s.training_log.splitlines()[-timers.LOG_LINES:]:
            log.label(text=line[:200])

    # material
    box = col.box()
    box.label(text="Material", icon="MATERIAL")
    draw_representation(box, material)
    box.prop(s, "lighting_mode")
    if s.lighting_mode == "CLOSURE":
        box.label(text="Lit by the renderer: every light, the world, bounces", icon="LIGHT_SUN")
        box.label(text=backend_line(context.scene), icon="INFO")
    else:
        box.prop(s, "key_light")
    if s.lighting_mode == "KEY_LIGHTS":
        box.prop(s, "light_collection")
        box.prop(s, "max_lights")
        others = other_slot_materials(context.object, material)
        if others:
            box.label(text=f"Light linking acts on the whole object: {', '.join(others)} would lose the "
                           "modeled lights", icon="ERROR")
            box.prop(s, "exclude_whole_object")
    if any(o.data.type == "AREA" for o in operators.modeled_lights(context.scene, s)):
        row = box.row()
        row.enabled = s.lighting_mode == "KEY_LIGHTS"  # the closure mode evaluates an area key light at its centre
        row.prop(s, "area_samples")
    row = box.row()
    row.enabled = s.lighting_mode == "KEY_LIGHTS" and context.scene.world is not None
    if s.lighting_mode != "CLOSURE":
        row.prop(s, "world_directions")
    if s.lighting_mode == "KEY_CLOSURE":
        box.label(text="World directions: Exact Key Lights mode only")
    elif s.lighting_mode == "KEY_LIGHTS" and context.scene.world is None:
        box.label(text="World directions: the scene has no world")
    elif s.lighting_mode == "KEY_LIGHTS" and world_changed(material, context.scene):
        box.label(text="The world changed since the build: Update Lights", icon="ERROR")
    box.prop(s, "tile_size")   # live: the mapping follows at once (properties._tile_size_changed)
    if s.tile_size <= 0:
        box.label(text="Tile size: from the asset at Build" if s.texel_size_mm > 0
                  else "Texel size unknown: one tile per UV unit (or set Tile Size)")
    elif s.texel_size_mm > 0:
        box.label(text=f"Measured texel {s.texel_size_mm:g} mm")
    row = box.row(align=True)
    row.operator(operators.NBTF_OT_build_material.bl_idname, icon="NODE_MATERIAL")
    row.operator(operators.NBTF_OT_update_lights.bl_idname, icon="LIGHT")
    if "nbtf_mode" in material:
        box.operator(operators.NBTF_OT_remove_material.bl_idname, icon="TRASH")

    # library
    box = col.box()
    box.label(text="Library", icon="ASSET_MANAGER")
    row = box.row(align=True)
    row.operator(operators.NBTF_OT_save_to_library.bl_idname, icon="EXPORT")
    row.operator(operators.NBTF_OT_apply_from_library.bl_idname, icon="IMPORT")
    if not preferences.library_folder(context):
        box.label(text="Set a library folder in the preferences", icon="INFO")

    if s.status:
        col.label(text=s.status, icon=STATUS_ICONS.get(s.status_level, "INFO"))


def fallback_op(layout, text: str) -> None:
    """The Load Asset button that loads a PCA asset as the fallback (``as_fallback``)."""
    props = layout.operator(operators.NBTF_OT_load_asset.bl_idname, text=text, icon="FILE_FOLDER")
    if props is not None:  # a real UILayout returns the operator's properties (a test's recording layout: None)
        props.as_fallback = True


def other_slot_materials(obj, material) -> list[str]:
    """The other materials on ``obj``'s slots (what light linking in the key-light mode would darken)."""
    if obj is None or getattr(obj, "data", None) is None or not hasattr(obj.data, "materials"):
        return []
    return sorted({m.name for m in obj.data.materials if m is not None and m != material})


def world_changed(material, scene) -> bool:
    return material_mod.world_changed(material, scene)


def backend_line(scene) -> str:
    """Which back end of the closure material renders ``scene``, in one line (and what it lacks)."""
    if scene.render.engine == "CYCLES":
        if scene.cycles.shading_system and material_mod.osl_runs_on(scene):
            return "Cycles OSL: the lobe decoder's closures"
        return "Cycles without OSL: the closure node group (diffuse ramps as Diffuse + Toon)"
    if scene.render.engine.startswith("BLENDER_EEVEE"):
        return "EEVEE: the closure node group (Toon as Diffuse; nearest table view; probes: specular as diffuse)"
    return f"{scene.render.engine}: no closure material support (black or default shading)"


def draw_representation(layout, material) -> None:
    """The Neural / PCA switch, and why it switches live, applies at the next build, or cannot apply."""
    s = material.nbtf
    layout.prop(s, "representation")
    has_pca = s.asset_summary.startswith("pca") or bool(s.fallback_asset_path)
    has_neural = s.asset_summary.startswith("neural")
    if properties.has_switch(material):
        layout.label(text="Switches live: Neural OSL (CPU) or PCA fallback (GPU, EEVEE)", icon="INFO")
    elif s.representation == "PCA" and not has_pca and (s.asset_path or s.fallback_asset_path):
        layout.label(text="PCA needs a PCA asset: Load PCA Fallback", icon="ERROR")
    elif s.representation == "NEURAL" and not has_neural and (s.asset_path or s.fallback_asset_path):
        layout.label(text="Neural OSL needs a neural asset", icon="ERROR")
    elif has_neural and s.fallback_asset_path:
        layout.label(text="Build Material to hold both (then the switch is live)", icon="INFO")
    elif "nbtf_representation" in material.keys() and \
            material["nbtf_representation"] != properties.REPRESENTATION_ARGUMENT[s.representation]:
        layout.label(text="Build Material to apply", icon="INFO")


class _SettingsPanel:
    """What both Neural BTF panels share: the label and the settings they draw."""
    bl_label = "Neural BTF"

    def draw(self, context):
        draw_settings(self.layout, context)


class NBTF_PT_material(_SettingsPanel, bpy.types.Panel):
    bl_idname = "NBTF_PT_material"
    bl_space_type = "PROPERTIES"
    bl_region_type = "WINDOW"
    bl_context = "material"

    @classmethod
    def poll(cls, context):
        return context.object is not None


class NBTF_PT_view3d(_SettingsPanel, bpy.types.Panel):
    bl_idname = "NBTF_PT_view3d"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "Neural BTF"


CLASSES = (NBTF_PT_material, NBTF_PT_view3d)
