"""One identity per module: the repository root as the extension package, its ``trainer`` and ``osl`` the
top-level packages themselves.

Inside Blender the repository root is the extension (``bl_ext.<repo>.neural_btf``) and every module has one
name. Outside it (the tests, ``python render_cmp.py``), the add-on's relative imports need the root imported
as a package too, and the same files would then load twice: ``trainer.core.asset`` and
``neural_btf.trainer.core.asset``, two ``Asset`` classes that ``isinstance`` tells apart. ``extension_package``
registers the root as the package ``name`` and aliases ``name.trainer...`` and ``name.osl...`` to the
top-level modules (imported once, under their own names), so an object made by either side is the same class.
Pure stdlib.
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.util
import os
import sys

ALIASED = ("trainer", "osl")


class _Alias(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """``PACKAGE.trainer.x`` -> the module ``trainer.x`` (the same object, never a second copy)."""

    def __init__(self, package: str):
        self.package = package

    def find_spec(self, fullname, path=None, target=None):
        head, _, rest = fullname.partition(".")
        if head != self.package or rest.split(".", 1)[0] not in ALIASED:
            return None
        return importlib.util.spec_from_loader(fullname, self)

    def create_module(self, spec):
        return importlib.import_module(spec.name.partition(".")[2])

    def exec_module(self, module):   # already executed under its own name
        pass


def extension_package(name: str, root: str | os.PathLike):
    """The folder ``root`` (holding ``__init__.py``, ``trainer/``, ``osl/``, ``blender_addon/``) as the package
    ``name``, with ``trainer`` and ``osl`` aliased to the top-level packages (``root`` goes on sys.path for
    them). Idempotent; returns the package module."""
    if name in sys.modules:
        return sys.modules[name]
    root = os.fspath(root)
    if root not in sys.path:
        sys.path.insert(0, root)
    if not any(isinstance(f, _Alias) and f.package == name for f in sys.meta_path):
        sys.meta_path.insert(0, _Alias(name))
    spec = importlib.util.spec_from_file_location(name, os.path.join(root, "__init__.py"),
                                                  submodule_search_locations=[root])
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod
