# SPDX-License-Identifier: GPL-3.0-or-later
"""The library operators: nbtf.save_to_library and nbtf.apply_from_library (thin: the work is in library.py and
``workflow.adapt_material``). Failures are reported with ``self.report({'ERROR'}, ...)`` and change nothing."""

from __future__ import annotations

import bpy

from . import library, preferences
from .bpy_env import poll_requirements
from .workflow import USER_ERRORS, adapt_material, fail, mesh_object, settings_material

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
        return poll_requirements(cls, [
            (settings_material(context) is None, "No material to save"),
            (not preferences.library_folder(context), "Set the material library folder in the add-on preferences")])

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
            return fail(self, f"Cannot save to the library: {exc}", material.nbtf)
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
        return poll_requirements(cls, [(mesh_object(context) is None, "Select a mesh object")])

    def invoke(self, context, event):
        if self.filepath:
            return self.execute(context)
        context.window_manager.invoke_search_popup(self)
        return {"RUNNING_MODAL"}

    def execute(self, context):
        path, name = bpy.path.abspath(self.filepath), self.material_name or None
        if not self.filepath:
            if self.entry in ("", "NONE"):
                return fail(self, "The material library is empty or not set")
            path, name = self.entry.split("\t", 1)
        try:
            material = library.append_material(path, name)
        except USER_ERRORS as exc:
            return fail(self, f"Cannot apply from the library: {exc}")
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
