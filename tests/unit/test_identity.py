"""One identity per module (trainer/identity.py): the add-on's view of trainer and osl is the top-level packages
themselves, so an Asset made by the trainer is the add-on's Asset class, whichever way it was imported."""

from __future__ import annotations

import subprocess
import sys

import bpy_scene as bs

import osl.generator
import trainer.asset
import trainer.decoder


def test_the_extension_package_shares_trainer_and_osl():
    assert bs.load("trainer.asset") is trainer.asset
    assert bs.load("trainer.asset").Asset is trainer.asset.Asset
    assert bs.load("osl.generator") is osl.generator
    assert osl.generator.DecoderWeights is trainer.decoder.DecoderWeights
    assert bs.package() is bs.package()                         # idempotent


def test_render_cmp_and_the_tests_alias_the_same_way():
    # the comparison package (render_cmp.py's logic) sees the trainer the tests see, through its relative imports
    code = ("import sys; sys.path.insert(0, 'tests'); import render_cmp, bpy_scene, trainer.focus, trainer.exr; "
            "a = render_cmp.addon_module('trainer.focus'); b = bpy_scene.load('trainer.focus'); "
            "assert a is b is trainer.focus, (a, b); "
            "r = render_cmp.addon_module('blender_addon.comparison.render'); "
            "assert r is bpy_scene.load('blender_addon.comparison.render') and r.exr is trainer.exr, r.exr; "
            "print('one')")
    r = subprocess.run([sys.executable, "-c", code], cwd=bs.ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and r.stdout.strip().endswith("one"), r.stdout + r.stderr
