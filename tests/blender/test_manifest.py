"""The extension manifest passes Blender's own validator (bl_pkg's blender_ext.py)."""

from __future__ import annotations

import pathlib
import shutil
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[2]


def blender_ext_script() -> pathlib.Path:
    bpy = pytest.importorskip("bpy")
    script = (pathlib.Path(bpy.utils.resource_path("LOCAL")) / "scripts" / "addons_core" / "bl_pkg" / "cli"
              / "blender_ext.py")
    assert script.is_file(), script
    return script


def validate(directory: pathlib.Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(blender_ext_script()), "validate", str(directory)],
                          capture_output=True, text=True, timeout=120)


def test_manifest_passes_blender_validator():
    r = validate(ROOT)
    assert r.returncode == 0, r.stdout + r.stderr


def test_validator_rejects_a_broken_manifest(tmp_path):
    # proves the check above can fail: a tagline ending in '.' is invalid
    text = (ROOT / "blender_manifest.toml").read_text()
    (tmp_path / "blender_manifest.toml").write_text(
        text.replace('tagline = "', 'tagline = "Bad tagline.', 1).replace('Cycles"', 'Cycles."', 1))
    shutil.copy(ROOT / "__init__.py", tmp_path / "__init__.py")
    r = validate(tmp_path)
    assert r.returncode != 0


def test_version_lives_in_the_manifest_only():
    import tomllib

    import trainer
    manifest = tomllib.loads((ROOT / "blender_manifest.toml").read_text())
    assert trainer.__version__ == manifest["version"]
