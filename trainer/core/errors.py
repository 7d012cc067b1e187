"""One exception family for everything a user can get wrong.

Every message names the file (or source) and the problem, so the CLI and the
add-on can show it verbatim without a traceback.
"""

from __future__ import annotations

import json
import os
import pathlib


class NBTFError(Exception):
    """Base class of every error this project reports to a user."""


class FileProblemError(NBTFError):
    """An error about one file: ``path`` (or None) and ``problem``, the message "path: problem"."""

    def __init__(self, path: str | os.PathLike | None, problem: str):
        self.path = None if path is None else os.fspath(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}" if self.path else problem)


def read_json(path: pathlib.Path, error: type[FileProblemError], missing: str):
    """The JSON document in ``path``; ``error(path, ...)`` where it is missing (``missing``), unreadable or not
    JSON."""
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise error(path, missing) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise error(path, f"cannot read: {exc}") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise error(path, f"invalid JSON: {exc}") from None


class BTFFormatError(FileProblemError):
    """A BTF source cannot be read: bad signature, truncation, bad sizes, bad values."""


class AssetError(FileProblemError):
    """A neural BTF / PCA asset folder is missing, malformed or inconsistent."""


class UsageError(NBTFError):
    """Bad options: unknown sampling spec, crop outside the texture, k above the rank."""


class FocusError(FileProblemError):
    """A requirements file is missing, malformed, or belongs to another asset or source."""
