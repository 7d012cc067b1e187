# SPDX-License-Identifier: GPL-3.0-or-later
"""Add-on preferences: the trainer's Python interpreter and the material library folder (read through
``addon_prefs``, re-exported here; its docstring gives the default interpreter's detection).
"""

from __future__ import annotations

import bpy

from . import library, paths, setup_operators
from .addon_prefs import (  # noqa: F401 (also preferences' interface)
    ADDON_PACKAGE,
    EXTENSION_ROOT,
    detect_trainer_python,
    library_folder,
    preferences,
    trainer_python,
    work_folder,
)


def _trainer_python_update(self, context):
    setup_operators.invalidate_checks(recheck=False)  # checked again where it is shown (panel, preferences)


def _library_path_update(self, context):
    if self.library_path:
        try:
            library.ensure_asset_library(bpy.path.abspath(self.library_path))
        except OSError as exc:
            print(f"Neural BTF: cannot use the library folder {self.library_path}: {exc}")


class NBTF_AddonPreferences(bpy.types.AddonPreferences):
    bl_idname = ADDON_PACKAGE

    trainer_python: bpy.props.StringProperty(
        name="Trainer Python",
        description="Python interpreter with torch that runs `python -m trainer fit`. Empty: auto-detect "
                    "(.venv next to the extension, else python3 on PATH, else Blender's own Python)",
        subtype="FILE_PATH", default="", update=_trainer_python_update)
    setup_folder: bpy.props.StringProperty(
        name="Trainer Set-up Folder",
        description="Where Set Up Trainer creates its Python environment (a trainer_venv folder inside, about "
                    "1.5 GB). Empty: the extension's user folder",
        subtype="DIR_PATH", default="")
    library_path: bpy.props.StringProperty(
        name="Material Library",
        description="Folder where Save to Library writes .blend files; registered as an Asset Browser library "
                    f"named \"{library.LIBRARY_NAME}\"",
        subtype="DIR_PATH", default="", update=_library_path_update)
    work_folder: bpy.props.StringProperty(
        name="Work Folder",
        description="Where generated sample sources and trained assets go. Empty: a neural_btf folder next to the "
                    f"saved .blend, else \"{paths.HOME_FOLDER}\" in your home folder",
        subtype="DIR_PATH", default="")
    hang_timeout_s: bpy.props.FloatProperty(
        name="Hang Timeout", description="A trainer that writes nothing for this long is reported as hung "
                                         "and stopped", default=180.0, min=5.0, soft_max=1800.0, unit="TIME_ABSOLUTE")

    def draw(self, context):
        layout = self.layout
        layout.use_property_split = True
        layout.prop(self, "trainer_python")
        python, why = trainer_python(context)
        row = layout.row()
        row.alignment = "RIGHT"
        row.label(text=f"Using {python} ({why})", icon="CONSOLE")
        self.draw_trainer_check(layout, context)
        layout.prop(self, "work_folder")
        row = layout.row()
        row.alignment = "RIGHT"
        row.label(text=f"Now: {work_folder(context)}", icon="FILE_FOLDER")
        layout.prop(self, "hang_timeout_s")
        layout.prop(self, "library_path")

    def draw_trainer_check(self, layout, context):
        """The check of the trainer interpreter, Set Up Trainer, and offline what to install by hand."""
        box = layout.box()
        setup_operators.draw_trainer_status(box, context, always=True)
        box.prop(self, "setup_folder")
        result = setup_operators.trainer_check(context, start=False)
        if result is not None and not result.ok and not setup_operators.online_access():
            col = box.column(align=True)
            col.label(text="Offline (Allow Online Access is off): install by hand in a terminal:", icon="INFO")
            for line in setup_operators.manual_commands(context):
                col.label(text=line)


CLASSES = (NBTF_AddonPreferences,)
