# SPDX-License-Identifier: GPL-3.0-or-later
"""Starting the external trainer for a material: the ``fit`` command of a preset, the PCA fallback that follows
a neural run, the background runner and the settings that show its progress. Train, Train for This Scene and
Fit Closures call these.

Its own module, not part of workflow.py: it tracks the runner with timers.py, which imports workflow.py.
A failure raises one of :data:`workflow.USER_ERRORS` before anything is started.
"""

from __future__ import annotations

import os

import bpy

from . import preferences, presets, properties, runner, timers, workflow


def start_trainer(context, material, cmd, out, what: str, role: str = "main"):
    """Start ``cmd`` (a trainer command writing ``out``) as the material's background job; return the runner.

    ``role`` "fallback": the finished asset becomes the material's PCA fallback (timers.apply_state)."""
    s = material.nbtf
    prefs = preferences.preferences(context)
    hang = prefs.hang_timeout_s if prefs is not None else runner.DEFAULT_HANG_TIMEOUT_S
    env = dict(os.environ)
    root = str(preferences.EXTENSION_ROOT)
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env.setdefault("PYTHONUNBUFFERED", "1")
    trainer = runner.TrainerRunner(cmd, cwd=root, env=env, hang_timeout_s=hang, expected_asset=out).start()
    trainer.role = role
    timers.track(material, trainer)
    s.training_state = "RUNNING"
    s.training_progress = 0.0
    s.training_eta_s = -1.0
    s.training_loss = -1.0
    s.training_psnr_db = -1.0
    s.set_status(f"{what} -> {out}")
    return trainer


def start_training(context, material, src: str, preset: str | None = None, options: dict | None = None,
                   suffix: str = "", scope: str = "", detail: str = ""):
    """Start ``fit SRC`` for ``material`` with ``preset`` (default: the settings') and return (runner, what).

    ``options`` add to runner.fit_command's (the method defaults to Representation's; seed and overwrite come
    from the settings); ``suffix`` goes into the asset's name (workflow.training_output); ``scope`` ("for this
    scene") and ``detail`` into the status line (``Training for this scene (Fast: 42 texels ...)``). With a
    neural method and PCA Fallback on, the PCA fit of the same source and preset starts once the neural run is
    done."""
    s = material.nbtf
    key = preset or s.preset
    options = {"method": properties.REPRESENTATION_ARGUMENT[s.representation], "seed": s.seed, "overwrite": True,
               **(options or {})}
    python, _why = preferences.trainer_python(context)
    label = presets.PRESETS[key]["label"]
    out = workflow.training_output(s, context, method=options["method"], preset=key, suffix=suffix)
    cmd = runner.fit_command(python, src, out, presets.PRESETS[key], options)
    fallback = None
    if options["method"] == "neural" and s.train_fallback:   # one click: the neural asset, then its fallback
        pca_out = workflow.training_output(s, context, method="pca", preset=key, suffix=suffix)
        fallback = (runner.fit_command(python, src, pca_out, presets.PRESETS[key], {**options, "method": "pca"}),
                    pca_out)
    scope = f" {scope}" if scope else ""
    what = f"Training{scope} ({label}{': ' + detail if detail else ''})"
    trainer = start_trainer(context, material, cmd, out, what)
    if fallback is not None:
        def then(mat, cmd=fallback[0], pca_out=fallback[1]):
            start_trainer(bpy.context, mat, cmd, pca_out, f"Training the PCA fallback{scope} ({label})", "fallback")
        timers.then(material, then)
    return trainer, what
