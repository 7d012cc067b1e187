"""One exception family for everything a user can get wrong.

Every message names the file (or source) and the problem, so the CLI and the
add-on can show it verbatim without a traceback.
"""

from __future__ import annotations

import os


class NBTFError(Exception):
    """Base class of every error this project reports to a user."""


class BTFFormatError(NBTFError):
    """A BTF source cannot be read: bad signature, truncation, bad sizes, bad values."""

    def __init__(self, path: str | os.PathLike | None, problem: str):
        self.path = None if path is None else os.fspath(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}" if self.path else problem)


class AssetError(NBTFError):
    """A neural BTF / PCA asset folder is missing, malformed or inconsistent."""

    def __init__(self, path: str | os.PathLike | None, problem: str):
        self.path = None if path is None else os.fspath(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}" if self.path else problem)


class UsageError(NBTFError):
    """Bad options: unknown sampling spec, crop outside the texture, k above the rank."""


class FocusError(NBTFError):
    """A requirements file is missing, malformed, or belongs to another asset or source."""

    def __init__(self, path: str | os.PathLike | None, problem: str):
        self.path = None if path is None else os.fspath(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}" if self.path else problem)
