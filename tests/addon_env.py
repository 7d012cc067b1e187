"""Add-on test helpers; the package alias ``neural_btf`` comes from ``bpy_scene`` (see its docstring).

``submodule("blender_addon.runner")`` -> the module ``neural_btf.blender_addon.runner``.
"""

from __future__ import annotations

import pathlib

from bpy_scene import PACKAGE, package  # noqa: F401  (one package alias for every test helper)
from bpy_scene import load as submodule  # noqa: F401

ROOT = pathlib.Path(__file__).resolve().parent.parent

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


def expect_failure(op, match: str, **kwargs):
    """Run ``op``; it must report an error (RuntimeError from bpy.ops) or return CANCELLED, and leave the scene's
    data (scene_counts) unchanged."""
    before = scene_counts()
    try:
        result = op(**kwargs)
    except RuntimeError as exc:
        assert match in str(exc), str(exc)
    else:
        assert result == {"CANCELLED"}
    assert scene_counts() == before
