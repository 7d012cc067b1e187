# SPDX-License-Identifier: GPL-3.0-or-later
"""Register and unregister every class, property and timer of the extension (called by ../__init__.py).

Unregistering stops running trainers and removes the timer; registering again in
the same process works (tests do it). One app handler (handlers.py) gives an object its
lights back when its Exact Key Lights material is swapped away.
"""

from __future__ import annotations

import bpy

from . import handlers, library, operators, panels, preferences, properties, scene_operators, setup_operators, timers

CLASSES = (*properties.CLASSES, *preferences.CLASSES, *operators.CLASSES, *setup_operators.CLASSES,
           *scene_operators.CLASSES,
           *panels.CLASSES)


def register() -> None:
    for cls in CLASSES:
        bpy.utils.register_class(cls)
    properties.register_properties()
    handlers.register()
    setup_operators.register()  # checks the trainer interpreter soon after enable (a timer and a thread)
    folder = preferences.library_folder()
    if folder:
        try:
            library.ensure_asset_library(folder)
        except (OSError, library.LibraryError) as exc:
            print(f"Neural BTF: material library {folder!r} not registered: {exc}")


def unregister() -> None:
    timers.stop_all()
    setup_operators.stop_all()  # cancels a running trainer set-up (its unfinished venv is removed)
    handlers.unregister()
    properties.unregister_properties()
    for cls in reversed(CLASSES):
        if getattr(cls, "is_registered", False):
            bpy.utils.unregister_class(cls)
