# SPDX-License-Identifier: GPL-3.0-or-later
"""bpy glue of the Neural BTF extension (material builder, PCA node group, bpy environment helpers).

Import scheme (one, used everywhere):

* The repository root is the extension package (``bl_ext.<repo>.neural_btf`` inside
  Blender). ``trainer/`` and ``osl/`` are its sub-packages and never import bpy;
  ``blender_addon/`` modules import them with relative imports only
  (``from ..osl import generator``, ``from ..trainer.core.decoder import ...``) and
  never edit ``sys.path`` for their own modules.
* ``osl.generator`` imports ``..trainer`` relatively and falls back to a top-level
  ``trainer`` import, so pure-Python tests can ``import osl.generator`` with the
  repository root on ``sys.path``.
* Tests that need ``blender_addon`` register the repository root as the package
  ``neural_btf`` (``tests/bpy_scene.py: package()/load()``, same as
  ``tests/addon_env.py``, render_cmp.py) through ``trainer.identity.extension_package``,
  which aliases ``neural_btf.trainer`` / ``neural_btf.osl`` to the top-level packages: one
  module, one ``Asset`` class, whichever way it was imported.
"""
