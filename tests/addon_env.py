"""Import the repository root as the package ``neural_btf`` (as Blender imports the extension).

The extension uses relative imports (``from ..trainer ...``), so its modules must be imported
as submodules of a package. ``package()`` registers the root ``__init__.py`` under the name
``neural_btf`` once; then ``importlib.import_module("neural_btf.blender_addon.runner")`` works.
"""

from __future__ import annotations

import importlib
import importlib.util
import pathlib
import sys

ROOT = pathlib.Path(__file__).resolve().parent.parent
PACKAGE = "neural_btf"


def package():
    if PACKAGE in sys.modules:
        return sys.modules[PACKAGE]
    spec = importlib.util.spec_from_file_location(PACKAGE, ROOT / "__init__.py",
                                                  submodule_search_locations=[str(ROOT)])
    module = importlib.util.module_from_spec(spec)
    sys.modules[PACKAGE] = module
    spec.loader.exec_module(module)
    return module


def submodule(name: str):
    """``submodule("blender_addon.runner")`` -> the module ``neural_btf.blender_addon.runner``."""
    package()
    return importlib.import_module(f"{PACKAGE}.{name}")


# -- bpy helpers (import bpy lazily: the runner tests run without it) ---------------------------
def register():
    """Register the extension once per process (idempotent); returns the package."""
    import bpy  # noqa: PLC0415
    pkg = package()
    if not hasattr(bpy.types.Material, "nbtf"):
        pkg.register()
    return pkg


def enable_preferences(**values):
    """Make the add-on's preferences exist (as if enabled in Blender) and set ``values``; returns them."""
    import bpy  # noqa: PLC0415
    addons = bpy.context.preferences.addons
    addon = addons.get(PACKAGE)
    if addon is None:
        addon = addons.new()
        addon.module = PACKAGE
    for key, value in values.items():
        setattr(addon.preferences, key, value)
    return addon.preferences


def fresh_scene(with_plane: bool = True):
    """Factory-empty file; a 2 x 2 m plane (with UVs) as the active object; returns it (or None)."""
    import bpy  # noqa: PLC0415
    bpy.ops.wm.read_factory_settings(use_empty=True)
    if not with_plane:
        return None
    bpy.ops.mesh.primitive_plane_add(size=2.0)
    return bpy.context.active_object


def scene_counts() -> dict:
    """What an operator failure must leave unchanged."""
    import bpy  # noqa: PLC0415
    return {name: len(getattr(bpy.data, name)) for name in
            ("objects", "materials", "images", "texts", "node_groups", "lights", "collections", "meshes")}
