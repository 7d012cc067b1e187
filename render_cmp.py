# SPDX-License-Identifier: GPL-3.0-or-later
"""Comparison renders: one scene, each BTF representation, images, errors, timings, report.

Run either way (arguments after ``--``):

    blender -b [scene.blend] --python render_cmp.py -- --src BTF --asset A.nbtf ... --out DIR
    python render_cmp.py -- --src BTF --asset A.nbtf ... --out DIR        (bpy module)

    python render_cmp.py                                                     (the bare command)

The entry point only: the comparison lives in ``blender_addon/comparison/`` (its docstring describes the
modes, the first-use fits and the reference), imported through ``trainer.identity`` so the add-on's relative
imports resolve and every module keeps one identity. A development tool: not in the extension zip.
"""

from __future__ import annotations

import importlib
import pathlib
import sys

ROOT = pathlib.Path(__file__).resolve().parent
if str(ROOT) not in sys.path:  # running as a script, not as the extension
    sys.path.insert(0, str(ROOT))

PACKAGE_ALIAS = "neural_btf"


def addon_module(name: str):
    """``neural_btf.<name>``: the repository root imported as the extension package, its trainer and osl the
    top-level packages (trainer/identity.py: one identity per module)."""
    from trainer.identity import extension_package  # noqa: PLC0415 (after the sys.path line above)
    extension_package(PACKAGE_ALIAS, ROOT)
    return importlib.import_module(f"{PACKAGE_ALIAS}.{name}")


def main(argv: list[str]) -> int:
    cli = addon_module("blender_addon.comparison.cli")
    return cli.run(cli.script_args(argv))


if __name__ == "__main__":
    sys.exit(main(sys.argv))
