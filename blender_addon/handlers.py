# SPDX-License-Identifier: GPL-3.0-or-later
"""The one app handler: give an object its lights back once no Exact Key Lights material is left on it.

The key-light material excludes its object from the modeled lights (light linking acts on the whole
object). When the artist swaps that material for another in the slot, or deletes the slot, nothing in
the add-on runs, yet the object would stay dark under those lights. ``depsgraph_update_post`` sees the
swap; it only looks at objects that carry our link record (``material.LINK_RECORD``), so it costs
nothing in scenes without such objects.

The same handler fits a library material just dropped from the Asset Browser to its object
(``workflow.adapt_pending``: only materials marked pending are looked at).
"""

from __future__ import annotations

import bpy

from . import workflow
from .material_common import LINK_RECORD, needs_light_exclusion, release_light_linking

_busy = False   # our own edits trigger another depsgraph update: do not re-enter


def objects_to_release() -> list:
    return [o for o in bpy.data.objects if LINK_RECORD in o and not needs_light_exclusion(o)]


@bpy.app.handlers.persistent
def sync_light_linking(_scene=None, _depsgraph=None) -> None:
    global _busy
    if _busy:
        return
    workflow.adapt_pending(_scene)   # a library material just dropped from the Asset Browser: fit it

    stale = objects_to_release()
    if not stale:
        return
    _busy = True
    try:
        for obj in stale:
            n = release_light_linking(obj)
            print(f"Neural BTF: {obj.name} holds no Exact Key Lights material any more: light linking "
                  f"restored for {n} light{'s' if n != 1 else ''}")
    finally:
        _busy = False


def register() -> None:
    if sync_light_linking not in bpy.app.handlers.depsgraph_update_post:
        bpy.app.handlers.depsgraph_update_post.append(sync_light_linking)


def unregister() -> None:
    while sync_light_linking in bpy.app.handlers.depsgraph_update_post:
        bpy.app.handlers.depsgraph_update_post.remove(sync_light_linking)
