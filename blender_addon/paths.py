# SPDX-License-Identifier: GPL-3.0-or-later
"""Where the add-on reads and writes (bpy-free: the .blend path is passed in).

* A path the artist typed relative to the .blend (``//fabric.btf``) is resolved against the saved
  .blend's folder; in a file that was never saved there is no such folder, so it is refused with a
  message that says what to do (``bpy.path.abspath`` would silently make it relative to Blender's
  working directory, and training would fail far from the cause).
* Generated sources and trained assets go to a visible work folder: the one the preferences choose,
  else ``neural_btf`` next to the saved .blend, else ``Neural BTF`` in the home folder.
"""

from __future__ import annotations

import os

from ..trainer.core.errors import NBTFError

WORK_SUBFOLDER = "neural_btf"      # next to the .blend
HOME_FOLDER = "Neural BTF"         # in the home folder, for an unsaved file


class PathError(NBTFError):
    """A path that cannot be resolved (its message names it and says what to do)."""


def resolve(path: str, blend_file: str, what: str = "path") -> str:
    """``path`` made absolute: ``//`` against ``blend_file``'s folder, ``~`` expanded; normalised.

    Raises :class:`PathError` for an empty path, or a ``//`` path in an unsaved file (``blend_file`` "")."""
    path = (path or "").strip()
    if not path:
        raise PathError(f"no {what} chosen")
    if path.startswith("//"):
        if not blend_file:
            raise PathError(f"the {what} {path} is relative to the .blend file, but this file has not been saved: "
                            "save the file first, or choose an absolute path")
        path = os.path.join(os.path.dirname(blend_file), path[2:])
    return os.path.normpath(os.path.abspath(os.path.expanduser(path)))


def work_folder(preference: str, blend_file: str, home: str | None = None) -> str:
    """The folder for generated sources and trained assets (see the module docstring); not created here."""
    if preference and preference.strip():
        return resolve(preference, blend_file, "work folder (add-on preferences)")
    if blend_file:
        return os.path.join(os.path.dirname(os.path.abspath(blend_file)), WORK_SUBFOLDER)
    return os.path.join(home or os.path.expanduser("~"), HOME_FOLDER)


def writable_dir(folder: str) -> bool:
    """Whether ``folder`` exists (or can be created) and can be written."""
    try:
        os.makedirs(folder, exist_ok=True)
    except OSError:
        return False
    return os.access(folder, os.W_OK)
