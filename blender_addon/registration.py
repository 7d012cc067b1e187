# SPDX-License-Identifier: GPL-3.0-or-later
"""Register and unregister every class, property and timer of the extension (called by ../__init__.py).

Unregistering stops running trainers and removes the timer; registering again in
the same process works (tests do it). No app handlers are used.
"""

from __future__ import annotations

import bpy

from . import library, operators, panels, preferences, properties, timers

CLASSES = (*properties.CLASSES, *preferences.CLASSES, *operators.CLASSES, *panels.CLASSES)


def register() -> None:
    for cls in CLASSES:
        bpy.utils.register_class(cls)
    properties.register_properties()
    folder = preferences.library_folder()
    if folder:
        try:
            library.ensure_asset_library(folder)
        except (OSError, library.LibraryError) as exc:
            print(f"Neural BTF: material library {folder!r} not registered: {exc}")


def unregister() -> None:
    timers.stop_all()
    properties.unregister_properties()
    for cls in reversed(CLASSES):
        if getattr(cls, "is_registered", False):
            bpy.utils.unregister_class(cls)
