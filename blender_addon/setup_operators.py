# SPDX-License-Identifier: GPL-3.0-or-later
"""Trainer set-up operators (thin: the work is in trainer_setup.py) and the lines the panel draws for them.

nbtf.check_trainer re-checks the trainer interpreter, nbtf.setup_trainer makes one (a virtual environment with
torch and the trainer's packages, in the background), nbtf.cancel_setup stops that. The check runs in a thread
(a subprocess), once per interpreter: on enable, when the panel or the preferences first show it after the
preference changed, on Check, and when a set-up finishes. One timer polls the check threads and the set-up,
redraws, and removes itself when nothing is left to follow; ``stop_all()`` (unregister) cancels a running set-up
and removes the timers.
"""

from __future__ import annotations

import os
import sys
import threading

import bpy

from . import addon_prefs as preferences
from . import trainer_setup
from .bpy_env import poll_requirements

INTERVAL_S = 0.25
FIRST_CHECK_DELAY_S = 1.0   # on enable: after Blender has drawn its first frame

_checks: dict[str, trainer_setup.CheckResult] = {}   # interpreter -> its check's result
_pending: dict[str, threading.Thread] = {}           # interpreter -> the check running for it
_generation = 0                                      # bumped by invalidate_checks: older checks' results are dropped
_setup: trainer_setup.SetupRunner | None = None      # the running (or last) set-up
_outcome: tuple[str, str] = ("", "")                 # (INFO | WARNING | ERROR, one line) of the last set-up action
_reported = True                                     # the last set-up's end was handled (preference set, re-check)

# replaced by tests (a fast fake plan; the online state)
plan_setup = trainer_setup.plan_setup
check_interpreter = trainer_setup.check_interpreter


def online_access() -> bool:
    """Blender's "Allow Online Access" (Preferences > System > Network); False in a headless bpy by default."""
    return bool(getattr(bpy.app, "online_access", True))


# -- the check ----------------------------------------------------------------------------------
def trainer_check(context=None, start: bool = True) -> trainer_setup.CheckResult | None:
    """The check of the configured interpreter, or None while it runs (``start``: start it if it never ran)."""
    python, _why = preferences.trainer_python(context)
    result = _checks.get(python)
    if result is None and start:
        request_check(python)
    return result


def request_check(python: str | None = None) -> None:
    """Check ``python`` (default: the configured one) in a background thread, unless a check of it is running."""
    python = python or preferences.trainer_python()[0]
    if python in _pending and _pending[python].is_alive():
        return
    thread = threading.Thread(target=_check_thread, args=(python, _generation), name="nbtf-trainer-check",
                              daemon=True)
    _pending[python] = thread
    thread.start()
    _ensure_timer()


def _check_thread(python: str, generation: int) -> None:
    try:
        result = check_interpreter(python)
    except Exception as exc:  # noqa: BLE001 (a thread reports, never raises)
        result = trainer_setup.CheckResult(python, error=f"checking {python} failed: {exc}")
    if generation == _generation:   # else the preference changed or Check was clicked meanwhile
        _checks[python] = result


def invalidate_checks(recheck: bool = True) -> None:
    """Forget every check (the preference changed, a set-up finished); ``recheck``: check the configured one now
    (else where it is shown next)."""
    global _generation
    _generation += 1
    _checks.clear()
    _pending.clear()   # a check still running is superseded (its result is dropped)
    if recheck:
        request_check()


def wait_idle(timeout_s: float = 120.0) -> None:
    """Join the check threads and the set-up and apply their results (scripts and tests; never from the UI)."""
    for thread in list(_pending.values()):
        thread.join(timeout_s)
    if _setup is not None:
        _setup.wait(timeout_s)
    tick()
    for thread in list(_pending.values()):  # the re-check a finished set-up asked for
        thread.join(timeout_s)
    tick()


# -- the set-up ---------------------------------------------------------------------------------
def setup_folder(context=None) -> str:
    """Where the set-up creates its venv: ``trainer_venv`` in the preferences' folder, else in the extension's
    user folder (kept across upgrades), else in Blender's user config folder (scripts, tests)."""
    prefs = preferences.preferences(context)
    if prefs is not None and prefs.setup_folder.strip():
        return os.path.join(os.path.normpath(bpy.path.abspath(prefs.setup_folder.strip())), trainer_setup.VENV_NAME)
    try:
        base = bpy.utils.extension_path_user(preferences.ADDON_PACKAGE, create=True)
    except ValueError:  # not installed as an extension (a development checkout, tests)
        base = ""
    if not base:
        base = os.path.join(bpy.utils.user_resource("CONFIG"), "neural_btf")
    return os.path.join(base, trainer_setup.VENV_NAME)


def is_setting_up() -> bool:
    return _setup is not None and not _setup.poll().finished


def setup_state() -> trainer_setup.SetupState | None:
    return None if _setup is None else _setup.poll()


def start_setup(context=None, base_python: str = "") -> tuple[str, str]:
    """Start the set-up (or say why not); returns (level, message) and remembers it for the panel."""
    global _setup, _outcome, _reported
    folder = setup_folder(context)
    base = base_python or sys.executable
    try:
        plan = plan_setup(folder, base_python=base)
    except (OSError, ValueError) as exc:
        _outcome = ("ERROR", f"Cannot plan the trainer set-up in {folder}: {exc}")
        return _outcome
    problem = trainer_setup.preflight(plan, online=online_access())
    if problem:
        _outcome = ("ERROR" if online_access() else "WARNING", problem[0].upper() + problem[1:])
        print(f"Neural BTF: trainer set-up: {problem}")
        return _outcome
    _setup = trainer_setup.SetupRunner(plan).start()
    _reported = False
    _outcome = ("INFO", f"Setting up the trainer in {plan.folder}")
    _ensure_timer()
    return _outcome


def _finish_setup(st: trainer_setup.SetupState) -> None:
    global _outcome
    if st.state == trainer_setup.DONE:
        prefs = preferences.preferences()
        if prefs is not None:
            prefs.trainer_python = st.python   # its update re-checks
            bpy.context.preferences.is_dirty = True
            _outcome = ("INFO", f"Trainer set up in {st.elapsed_s:.0f} s: Trainer Python is now {st.python}")
        else:
            _outcome = ("INFO", f"Trainer set up: set Trainer Python to {st.python} in the preferences")
        invalidate_checks(recheck=True)
    elif st.state == trainer_setup.CANCELLED:
        _outcome = ("WARNING", "Trainer set-up cancelled; nothing was changed")
    else:
        _outcome = ("ERROR", f"Trainer set-up failed: {st.error}")
    print(f"Neural BTF: {_outcome[1]}")


# -- the timer ----------------------------------------------------------------------------------
def _ensure_timer() -> None:
    if not bpy.app.timers.is_registered(tick):
        bpy.app.timers.register(tick, first_interval=INTERVAL_S, persistent=True)


def tick() -> float | None:
    """Collect finished checks, follow the set-up; the next interval, or None when nothing is left to follow."""
    global _reported
    for python, thread in list(_pending.items()):
        if not thread.is_alive():
            _pending.pop(python, None)
    if _setup is not None and not _reported:
        st = _setup.poll()
        if st.finished:
            _reported = True
            _finish_setup(st)
    _redraw()
    return INTERVAL_S if (_pending or is_setting_up()) else None


def _first_check() -> None:
    request_check()
    return None


def _redraw() -> None:
    wm = getattr(bpy.context, "window_manager", None)
    for window in getattr(wm, "windows", ()):
        screen = window.screen
        for area in getattr(screen, "areas", ()):
            if area.type in {"PROPERTIES", "VIEW_3D", "PREFERENCES"}:
                area.tag_redraw()


def manual_commands(context=None) -> list[str]:
    """What to run by hand for the set-up (offline): the venv, then pip install of the requirements."""
    return plan_setup(setup_folder(context), base_python=sys.executable).manual_commands()


def register() -> None:
    """On enable: check the configured interpreter soon (a timer, so enabling never waits on it)."""
    if not bpy.app.timers.is_registered(_first_check):
        bpy.app.timers.register(_first_check, first_interval=FIRST_CHECK_DELAY_S, persistent=True)  # survives the
        # startup file's load


def stop_all() -> None:
    """Unregister: cancel a running set-up (it removes its unfinished venv) and remove the timers."""
    global _setup
    if _setup is not None:
        _setup.cancel()
    _setup = None
    for fn in (tick, _first_check):
        if bpy.app.timers.is_registered(fn):
            bpy.app.timers.unregister(fn)


# -- drawing (the Training box and the preferences) ---------------------------------------------
def draw_trainer_status(layout, context, always: bool = False) -> None:
    """The set-up's progress, or one line when the trainer interpreter lacks something, with the button.
    Nothing when the interpreter is complete, unless ``always`` (the preferences)."""
    st = setup_state()
    if st is not None and not st.finished:
        layout.progress(factor=min(1.0, max(0.0, st.fraction)), type="BAR",
                        text=f"Setting up the trainer: {st.fraction * 100:.0f} %  {st.elapsed_s:.0f} s")
        layout.label(text=(st.message or st.step)[:200])
        layout.operator(NBTF_OT_cancel_setup.bl_idname, text="Cancel Set-up", icon="CANCEL")
        return
    level, text = _outcome
    result = trainer_check(context)
    if result is None:
        layout.label(text="Checking the trainer Python ...", icon="TIME")
    elif not result.ok:
        layout.label(text=result.one_line(), icon="ERROR")
    elif always:
        layout.label(text=result.one_line(), icon="CHECKMARK")
    if text and (always or result is None or not result.ok or (st is not None and st.state == trainer_setup.DONE)):
        icon = {"INFO": "INFO", "WARNING": "ERROR", "ERROR": "CANCEL"}.get(level, "INFO")
        layout.label(text=text[:300], icon=icon)
    if always or (result is not None and not result.ok):
        row = layout.row(align=True)
        row.operator(NBTF_OT_setup_trainer.bl_idname, icon="CONSOLE")
        row.operator(NBTF_OT_check_trainer.bl_idname, text="", icon="FILE_REFRESH")


# -- operators ----------------------------------------------------------------------------------
class NBTF_OT_setup_trainer(bpy.types.Operator):
    """Create a Python environment with the CPU torch and the trainer's packages (a download of about
    200 MB, in the background) and use it as the Trainer Python"""
    bl_idname = "nbtf.setup_trainer"
    bl_label = "Set Up Trainer"
    bl_options = {"REGISTER"}

    base_python: bpy.props.StringProperty(
        name="Base Python", description="Interpreter the environment is made from (empty: Blender's own)",
        default="", options={"SKIP_SAVE"})

    @classmethod
    def poll(cls, context):
        return poll_requirements(cls, [(is_setting_up(), "The trainer set-up is running")])

    def execute(self, context):
        level, message = start_setup(context, self.base_python)
        self.report({level}, f"Neural BTF: {message}")
        return {"FINISHED"} if level == "INFO" else {"CANCELLED"}


class NBTF_OT_cancel_setup(bpy.types.Operator):
    """Stop the trainer set-up and remove the environment it had begun"""
    bl_idname = "nbtf.cancel_setup"
    bl_label = "Cancel Set-up"
    bl_options = {"REGISTER"}

    @classmethod
    def poll(cls, context):
        return is_setting_up()

    def execute(self, context):
        _setup.cancel()
        self.report({"INFO"}, "Neural BTF: cancelling the trainer set-up")
        return {"FINISHED"}


class NBTF_OT_check_trainer(bpy.types.Operator):
    """Check again whether the Trainer Python has torch and the trainer's packages"""
    bl_idname = "nbtf.check_trainer"
    bl_label = "Check Trainer Python"
    bl_options = {"REGISTER"}

    def execute(self, context):
        invalidate_checks()
        self.report({"INFO"}, f"Neural BTF: checking {preferences.trainer_python(context)[0]}")
        return {"FINISHED"}


CLASSES = (NBTF_OT_setup_trainer, NBTF_OT_cancel_setup, NBTF_OT_check_trainer)
