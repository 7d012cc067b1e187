# SPDX-License-Identifier: GPL-3.0-or-later
"""Neural BTF extension entry point: register/unregister only.

bpy is imported inside register() so the bpy-free parts of the package
(``trainer``, ``blender_addon.runner``) stay importable without Blender.
"""


def register():
    from .blender_addon import registration
    registration.register()


def unregister():
    from .blender_addon import registration
    registration.unregister()
