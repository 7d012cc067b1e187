"""One identity per module (trainer/identity.py): the add-on's view of trainer and osl is the top-level packages
themselves, so an Asset made by the trainer is the add-on's Asset class, whichever way it was imported."""

from __future__ import annotations

import subprocess
import sys

import bpy_scene as bs

import osl.generator
import trainer.core.asset
import trainer.core.decoder


def test_the_extension_package_shares_trainer_and_osl():
    assert bs.load("trainer.core.asset") is trainer.core.asset
    assert bs.load("trainer.core.asset").Asset is trainer.core.asset.Asset
    assert bs.load("osl.generator") is osl.generator
    assert osl.generator.DecoderWeights is trainer.core.decoder.DecoderWeights
    assert bs.package() is bs.package()                         # idempotent


def test_render_cmp_and_the_tests_alias_the_same_way():
    # the comparison package (render_cmp.py's logic) sees the trainer the tests see, through its relative imports
    code = ("import sys; sys.path.insert(0, 'tests'); "
            "import render_cmp, bpy_scene, trainer.core.focus, trainer.core.exr; "
            "a = render_cmp.addon_module('trainer.core.focus'); b = bpy_scene.load('trainer.core.focus'); "
            "assert a is b is trainer.core.focus, (a, b); "
            "r = render_cmp.addon_module('blender_addon.comparison.render'); "
            "assert r is bpy_scene.load('blender_addon.comparison.render') and r.exr is trainer.core.exr, r.exr; "
            "print('one')")
    r = subprocess.run([sys.executable, "-c", code], cwd=bs.ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and r.stdout.strip().endswith("one"), r.stdout + r.stderr
