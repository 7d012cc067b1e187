# SPDX-License-Identifier: GPL-3.0-or-later
"""bpy.app.timers glue: polls the trainer runners and writes their state into ``material.nbtf``.

One timer serves every running training; it removes itself when none is left,
and ``stop_all()`` (called on unregister) cancels the trainers and removes it.
A training whose material disappeared (deleted, or another file was opened)
is cancelled. Each tick only drains queues, so Blender never waits on a trainer.
"""

from __future__ import annotations

import os

import bpy

from . import runner as runner_mod
from . import workflow

INTERVAL_S = 0.25
LOG_LINES = 6  # trainer output lines kept for the panel

_runners: dict[int, runner_mod.TrainerRunner] = {}  # material.session_uid -> its trainer
_owners: dict[int, tuple[str, str]] = {}  # session_uid -> (material name, blend file path) to re-find it after undo
_then: dict[int, object] = {}   # session_uid -> what to start once its training is done (the PCA fallback)
_STATE_ENUM = {runner_mod.RUNNING: "RUNNING", runner_mod.DONE: "DONE", runner_mod.FAILED: "FAILED",
               runner_mod.CANCELLED: "CANCELLED", runner_mod.HUNG: "HUNG"}


def then(material, start) -> None:
    """Once ``material``'s running training is done, call ``start(material)`` (not after a failure or cancel)."""
    _then[material.session_uid] = start


def track(material, trainer: runner_mod.TrainerRunner) -> None:
    """Follow ``trainer`` for ``material`` (replacing a finished one) and make sure the timer runs."""
    _runners[material.session_uid] = trainer
    _owners[material.session_uid] = (material.name, bpy.data.filepath)
    if not bpy.app.timers.is_registered(tick):
        bpy.app.timers.register(tick, first_interval=INTERVAL_S, persistent=True)


def runner_for(material) -> runner_mod.TrainerRunner | None:
    if material is None:
        return None
    trainer = _runners.get(material.session_uid)
    if trainer is None:
        for uid, (name, _filepath) in list(_owners.items()):
            if name == material.name and _find_material(uid) == material:
                return _runners.get(material.session_uid)
    return trainer


def is_training(material) -> bool:
    return runner_for(material) is not None


def _find_material(uid: int):
    """The material a training belongs to; after an undo step (new session uid) found by name in the same file."""
    for material in bpy.data.materials:
        if material.session_uid == uid:
            return material
    name, filepath = _owners.get(uid, (None, None))
    if name is not None and filepath == bpy.data.filepath:
        material = bpy.data.materials.get(name)
        if material is not None and material.session_uid not in _runners:
            _runners[material.session_uid] = _runners.pop(uid)
            if uid in _then:
                _then[material.session_uid] = _then.pop(uid)
            _owners[material.session_uid] = _owners.pop(uid)
            return material
    return None


def apply_state(settings, st: runner_mod.RunnerState, role: str = "main") -> None:
    """Copy a runner state into the material's settings (also used by tests without a timer).

    ``role`` "fallback": a finished asset becomes the PCA fallback, not the main asset."""
    settings.training_state = _STATE_ENUM.get(st.state, "FAILED")
    settings.training_progress = min(1.0, max(0.0, st.fraction))
    settings.training_eta_s = -1.0 if st.eta_s is None else max(0.0, float(st.eta_s))
    settings.training_loss = -1.0 if st.loss is None else float(st.loss)
    # the panel shows this, not the loss: dB, the unit of the held-out error after training
    settings.training_psnr_db = -1.0 if st.psnr_db is None else max(0.0, float(st.psnr_db))
    settings.training_message = st.message
    settings.training_log = "\n".join(st.tail[-LOG_LINES:])
    if st.state == runner_mod.RUNNING:
        settings.set_status(f"Training: {st.message or 'starting'}", "INFO")
    elif st.state == runner_mod.DONE and role == "fallback":
        try:
            workflow.describe_fallback_into(settings, st.asset or "")
            settings.set_status(f"Trained the neural asset and its PCA fallback "
                                f"{os.path.basename(os.path.normpath(settings.fallback_asset_path))}; Build Material "
                                "to hold both", "INFO")
        except workflow.USER_ERRORS as exc:   # a bad asset is reported; a bug propagates
            settings.set_status(f"Trained, but the PCA fallback cannot be read: {exc}", "ERROR")
    elif st.state == runner_mod.DONE:
        settings.asset_path = st.asset or settings.asset_path
        settings.set_status(f"Trained {os.path.basename(os.path.normpath(settings.asset_path))}; "
                            "Build Material to use it", "INFO")
        _load_summary(settings)
    elif st.state == runner_mod.CANCELLED:
        settings.set_status("Training cancelled", "WARNING")
    else:
        error = st.error or "unknown error"
        if "needs torch" in error or "No module named" in error:   # the interpreter lacks the trainer's packages
            error += " -> click Set Up Trainer (Training box), or pick an interpreter with torch in the preferences"
        settings.set_status(f"Training failed: {error}", "ERROR")


def _load_summary(settings) -> None:
    try:
        workflow.describe_asset_into(settings, settings.asset_path)
    except workflow.USER_ERRORS as exc:   # a bad asset is reported; a bug propagates
        settings.set_status(f"Trained, but the asset cannot be read: {exc}", "ERROR")


def tick() -> float | None:
    """Poll every trainer once; return the next interval, or None (timer removed) when none is left."""
    for uid, trainer in list(_runners.items()):
        material = _find_material(uid)
        if material is None:
            trainer.cancel()
            _runners.pop(uid, None)
            _owners.pop(uid, None)
            _then.pop(uid, None)
            continue
        st = trainer.poll()
        apply_state(material.nbtf, st, getattr(trainer, "role", "main"))
        if st.finished:
            _runners.pop(material.session_uid, None)
            _owners.pop(material.session_uid, None)
            start = _then.pop(material.session_uid, None)
            if start is not None and st.state == runner_mod.DONE:
                try:
                    start(material)
                except workflow.USER_ERRORS as exc:   # a user error is reported; a bug propagates
                    material.nbtf.set_status(f"Trained; the PCA fallback could not start: {exc}", "ERROR")
            if st.state != runner_mod.DONE:
                print(f"Neural BTF: training of {material.name!r} {st.state}: {st.error or st.message}")
    _redraw()
    return INTERVAL_S if _runners else None


def _redraw() -> None:
    wm = getattr(bpy.context, "window_manager", None)
    if wm is None:
        return
    for window in wm.windows:
        screen = window.screen
        if screen is None:
            continue
        for area in screen.areas:
            if area.type in {"PROPERTIES", "VIEW_3D"}:
                area.tag_redraw()


def stop_all() -> None:
    """Cancel every trainer and remove the timer (unregister)."""
    for trainer in _runners.values():
        trainer.cancel()
    _runners.clear()
    _owners.clear()
    _then.clear()
    if bpy.app.timers.is_registered(tick):
        bpy.app.timers.unregister(tick)
