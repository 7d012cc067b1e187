# SPDX-License-Identifier: GPL-3.0-or-later
"""Reading the add-on preferences (``preferences.py`` defines them and their panel; this leaf module is what
the rest of the add-on reads them through, so ``setup_operators`` needs no import of ``preferences``).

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

from . import paths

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
