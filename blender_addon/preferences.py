# SPDX-License-Identifier: GPL-3.0-or-later
"""Add-on preferences: the trainer's Python interpreter and the material library folder.

Default interpreter detection (used while the preference is empty), first match wins:
  1. a development checkout: ``.venv/bin/python`` (Windows: ``.venv\\Scripts\\python.exe``)
     in the extension's own folder (the repository root is the extension);
  2. ``python3`` (then ``python``) found on PATH;
  3. Blender's own interpreter (``sys.executable``): torch must then be installed
     into Blender's Python for training to work.
"""

from __future__ import annotations

import os
import pathlib
import shutil
import sys

import bpy

from . import library, paths

ADDON_PACKAGE = __package__.rpartition(".")[0]  # the extension package (bl_ext.<repo>.neural_btf)
EXTENSION_ROOT = pathlib.Path(__file__).resolve().parent.parent


def detect_trainer_python(root: pathlib.Path = EXTENSION_ROOT, which=shutil.which,
                          blender_python: str = sys.executable) -> tuple[str, str]:
    """(interpreter, where it came from) by the rule in this module's docstring."""
    for rel in (pathlib.Path(".venv", "bin", "python"), pathlib.Path(".venv", "Scripts", "python.exe")):
        candidate = root / rel
        if candidate.is_file() and os.access(candidate, os.X_OK):
            return str(candidate), "development checkout (.venv next to the extension)"
    for name in ("python3", "python"):
        found = which(name)
        if found:
            return found, f"{name} on PATH"
    return blender_python, "Blender's own Python: install torch into it to train"


def preferences(context=None):
    """This add-on's preferences, or None when it is not enabled as an add-on (scripts, tests)."""
    context = context or bpy.context
    addon = context.preferences.addons.get(ADDON_PACKAGE)
    return None if addon is None else addon.preferences


def trainer_python(context=None) -> tuple[str, str]:
    """The interpreter to run the trainer with, and why that one."""
    prefs = preferences(context)
    if prefs is not None and prefs.trainer_python.strip():
        return bpy.path.abspath(prefs.trainer_python.strip()), "set in the add-on preferences"
    return detect_trainer_python()


def library_folder(context=None) -> str:
    """The material library folder (absolute), or "" when none is set."""
    prefs = preferences(context)
    if prefs is None or not prefs.library_path.strip():
        return ""
    return os.path.normpath(bpy.path.abspath(prefs.library_path.strip()))


def work_folder(context=None) -> str:
    """Where generated sources and trained assets go (``paths.work_folder``: the preference, else next to the
    saved .blend, else in the home folder)."""
    prefs = preferences(context)
    return paths.work_folder(prefs.work_folder if prefs is not None else "", bpy.data.filepath)


def _trainer_python_update(self, context):
    from . import setup_operators  # noqa: PLC0415 (setup_operators imports this module)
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
        from . import setup_operators  # noqa: PLC0415 (setup_operators imports this module)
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
