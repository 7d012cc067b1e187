"""Trainer set-up: the interpreter check, the set-up's commands and every failure path (bpy-free, with fake
processes), then the operators and the panel line in bpy with a fast fake set-up. No network, no pip.

The real set-up end to end (pip installs torch): benchmarks/run_trainer_setup.py.
"""

from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys
import textwrap
import time
import tomllib
from collections import namedtuple

import pytest
from addon_env import ROOT, submodule

ts = submodule("blender_addon.trainer_setup")


# -- helpers ------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def bare_python(tmp_path_factory) -> str:
    """A real interpreter without torch or any trainer package: a throwaway venv without pip (a fraction of a s)."""
    folder = tmp_path_factory.mktemp("bare") / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(folder)], check=True, timeout=60)
    return str(ts.venv_python(folder))


class FakeProc:
    """Stands in for subprocess.Popen: prints ``lines``, exits ``rc``; ``block`` waits until terminated."""

    def __init__(self, lines, rc=0, block=False, on_start=None):
        self.lines, self.rc, self.block = list(lines), rc, block
        self.terminated = False
        self.returncode = None
        if on_start:
            on_start()
        self.stdout = self._out()

    def _out(self):
        yield from (ln + "\n" for ln in self.lines)
        while self.block and not self.terminated:
            time.sleep(0.01)

    def poll(self):
        return self.returncode

    def wait(self, timeout=None):
        self.returncode = -15 if self.terminated else self.rc
        return self.returncode

    def terminate(self):
        self.terminated = True

    kill = terminate


def fake_popen(script: dict):
    """A popen whose processes follow ``script``: step name -> (lines, rc[, block]); records the argvs."""
    calls = []

    def popen(argv, **kw):
        calls.append(argv)
        name = "venv" if "venv" in argv else "install"
        spec = script.get(name, ([], 0))
        if isinstance(spec, BaseException):
            raise spec
        lines, rc, *rest = spec
        on_start = None
        if name == "venv":  # a venv step makes the interpreter
            folder = pathlib.Path(argv[-1])

            def on_start():
                (folder / "bin").mkdir(parents=True, exist_ok=True)
                (folder / "bin" / "python").write_text("#!/bin/sh\n")
                (folder / "pyvenv.cfg").write_text("home = /usr/bin\n")
        return FakeProc(lines, rc, block=bool(rest and rest[0]), on_start=on_start)

    popen.calls = calls
    return popen


PIP_OK = ["Looking in links: /opt/wheels", "Collecting numpy<2,>=1.26", "  Downloading numpy-1.26.4-cp311-cp311-"
          "manylinux_2_17_x86_64.whl (18.2 MB)", "Collecting torch==2.13.0",
          "Processing /opt/wheels/torch-2.13.0+cpu-cp311-cp311-manylinux_2_28_x86_64.whl (from torch==2.13.0)",
          "Installing collected packages: numpy, torch", "Successfully installed numpy-1.26.4 torch-2.13.0+cpu"]


def run_plan(tmp_path, script, **plan_kw):
    plan = ts.plan_setup(tmp_path / ts.VENV_NAME, base_python=sys.executable, platform="linux", **plan_kw)
    popen = fake_popen(script)
    runner = ts.SetupRunner(plan, popen=popen).start()
    st = runner.wait(10)
    assert st.finished, st
    return plan, st, popen


# -- the requirements ---------------------------------------------------------------------------
def test_requirements_txt_equals_pyproject_dependencies():
    """The list the extension ships (pyproject.toml is not in the zip) cannot drift from pyproject.toml's."""
    deps = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    reqs = ts.read_requirements()
    assert reqs == deps
    assert ts.TORCH_PIN in reqs and [r for r in reqs if ts.requirement_name(r) == "torch"] == [ts.TORCH_PIN]
    assert set(ts.module_names(reqs)) == {"numpy", "scipy", "OpenEXR", "PIL", "tqdm", "matplotlib", "torch"}


def test_manifest_declares_the_network_permission():
    manifest = tomllib.loads((ROOT / "blender_manifest.toml").read_text())
    text = manifest["permissions"]["network"]
    # Blender's extension validator: at most 64 characters, ending alphanumeric or with a closing bracket
    assert 0 < len(text) <= 64 and (text[-1].isalnum() or text[-1] in ")]}"), text
    assert "requirements.txt" not in " ".join(manifest["build"]["paths_exclude_pattern"])


# -- the check ----------------------------------------------------------------------------------
def test_check_reports_missing_torch_in_one_line(bare_python):
    result = ts.check_interpreter(bare_python)
    assert not result.ok and "torch" in result.missing and "OpenEXR" in result.missing
    line = result.one_line()
    assert line == f"Trainer Python {bare_python} lacks numpy, scipy, OpenEXR, pillow, tqdm, matplotlib, torch"
    assert "\n" not in line
    assert "No module named 'torch'" in result.details["torch"]


def test_check_names_only_what_is_missing():
    result = ts.check_interpreter(sys.executable, requirements=["numpy>=1.26,<2", "nbtf-no-such-package>=1"])
    assert result.missing == ["nbtf-no-such-package"] and not result.ok
    assert result.one_line() == f"Trainer Python {sys.executable} lacks nbtf-no-such-package"
    ok = ts.check_interpreter(sys.executable, requirements=["numpy>=1.26,<2"])
    assert ok.ok and ok.versions["numpy"] and "every trainer package" in ok.one_line()


def test_check_of_a_missing_or_broken_interpreter(tmp_path):
    missing = ts.check_interpreter(str(tmp_path / "nope" / "python"))
    assert not missing.ok and "not found" in missing.error and "Set Up Trainer" in missing.one_line()
    assert str(tmp_path / "nope" / "python") in missing.one_line()
    assert "not on PATH" in ts.check_interpreter("nbtf-no-such-python").error
    not_exec = tmp_path / "python"
    not_exec.write_text("")
    assert "not executable" in ts.check_interpreter(str(not_exec)).error
    broken = tmp_path / "broken-python"
    broken.write_text("#!/bin/sh\necho 'libpython3.11.so: cannot open shared object file' >&2\nexit 127\n")
    broken.chmod(0o755)
    r = ts.check_interpreter(str(broken))
    assert not r.ok and "exit status 127" in r.error and "cannot open shared object" in r.error
    assert str(broken) in r.error and "preferences" in r.error

    def hang(*a, **k):
        raise subprocess.TimeoutExpired(a[0], 5)
    r = ts.check_interpreter(sys.executable, timeout=5, run=hang)
    assert "did not answer in 5 s" in r.one_line() and sys.executable in r.one_line()


# -- the plan -----------------------------------------------------------------------------------
def test_setup_commands(tmp_path):
    folder = tmp_path / "trainer_venv"
    plan = ts.plan_setup(folder, base_python="/blender/python/bin/python3.11", platform="linux")
    assert [s.name for s in plan.steps] == ["venv", "install"]
    assert plan.steps[0].argv == ["/blender/python/bin/python3.11", "-m", "venv", str(folder)]
    py = str(folder / "bin" / "python")
    assert plan.python == py
    install = plan.steps[1].argv
    assert install[:4] == [py, "-m", "pip", "install"]
    assert install[-len(plan.requirements):] == ts.read_requirements()
    assert [a for a in install if a.startswith("torch")] == ["torch==2.13.0"]   # never another torch
    assert "--progress-bar" in install and "--no-input" in install
    assert sum(s.weight for s in plan.steps) == pytest.approx(0.93)

    win = ts.plan_setup(folder, base_python="C:/Blender/python.exe", platform="win32", upgrade_pip=True,
                        index_url="https://download.pytorch.org/whl/cpu")
    assert win.python == str(folder / "Scripts" / "python.exe")
    assert [s.name for s in win.steps] == ["venv", "pip", "install"]
    assert win.steps[1].argv[:6] == [win.python, "-m", "pip", "install", "--upgrade", "pip"]
    assert "--extra-index-url" in win.steps[2].argv

    with pytest.raises(ValueError, match="torch==2.13.0"):
        ts.plan_setup(folder, base_python="python3", requirements=["numpy", "torch>=2"])

    # a finished venv from an earlier set-up: install into it (no venv step), never remove it
    (folder / "bin").mkdir(parents=True)
    (folder / "bin" / "python").write_text("")
    (folder / ts.MARKER_NAME).write_text("{}")
    again = ts.plan_setup(folder, base_python="python3", platform="linux")
    assert again.reuse and not again.stale and [s.name for s in again.steps] == ["install"]
    (folder / ts.MARKER_NAME).unlink()   # a half-made one: removed, then made again
    half = ts.plan_setup(folder, base_python="python3", platform="linux")
    assert half.stale and not half.reuse and half.steps[0].name == "venv"


def test_manual_command_is_the_exact_pip_command():
    cmd = ts.manual_command("/usr/bin/python3", ["numpy>=1.26,<2", "torch==2.13.0"])
    assert cmd == "/usr/bin/python3 -m pip install 'numpy>=1.26,<2' torch==2.13.0"


Usage = namedtuple("Usage", "total used free")


def test_preflight_refuses_what_cannot_work(tmp_path):
    plan = ts.plan_setup(tmp_path / "trainer_venv", base_python=sys.executable, platform="linux")
    roomy = lambda p: Usage(1e12, 0, 1e12)  # noqa: E731
    assert ts.preflight(plan, online=True, disk_usage=roomy) is None

    offline = ts.preflight(plan, online=False, disk_usage=roomy)
    assert "offline" in offline and "Allow Online Access" in offline
    assert ts.manual_command(plan.python, plan.requirements) in offline   # the exact command to run by hand
    assert f"-m venv {plan.folder}" in offline

    full = ts.preflight(plan, disk_usage=lambda p: Usage(1e12, 1e12, 0.4e9))
    assert "not enough disk space" in full and str(plan.folder) in full and "0.4 GB free" in full
    assert "Trainer Set-up Folder" in full
    assert ts.preflight(plan, disk_usage=lambda p: Usage(1e12, 0, ts.MIN_FREE_BYTES)) is None

    no_base = ts.plan_setup(tmp_path / "v2", base_python=str(tmp_path / "nope" / "python3.11"), platform="linux")
    msg = ts.preflight(no_base, disk_usage=roomy)
    assert "not found" in msg and str(tmp_path / "nope" / "python3.11") in msg

    other = tmp_path / "docs" / "trainer_venv"   # an existing folder that is not a venv is never removed
    other.mkdir(parents=True)
    (other / "thesis.txt").write_text("keep me")
    msg = ts.preflight(ts.plan_setup(other, base_python=sys.executable), disk_usage=roomy)
    assert "is not a virtual environment" in msg and str(other) in msg


# -- progress -----------------------------------------------------------------------------------
def test_pip_output_becomes_progress():
    p = ts.PipProgress(expected=4)
    seen = []
    for line in PIP_OK:
        p.feed(line)
        seen.append((p.fraction, p.message))
    fractions = [f for f, _ in seen]
    assert fractions == sorted(fractions) and fractions[-1] == 1.0 and 0 < fractions[1] < 0.6
    messages = [m for _, m in seen]
    assert "Downloading numpy-1.26.4 (18.2 MB)" in messages
    assert "Using torch-2.13.0+cpu (local)" in messages
    assert "Installing 2 packages (torch takes a minute)" in messages
    p.feed("Progress 50 of 200")   # pip's --progress-bar raw
    assert p.message == "Downloading 25 %"


# -- the runner and every failure ---------------------------------------------------------------
def test_setup_runs_the_plan_and_marks_the_venv_finished(tmp_path):
    plan, st, popen = run_plan(tmp_path, {"venv": ([], 0), "install": (PIP_OK, 0)})
    assert st.state == ts.DONE and st.python == plan.python and st.fraction == 1.0 and not st.error
    assert [c[1:3] for c in popen.calls] == [["-m", "venv"], ["-m", "pip"]]
    marker = json.loads((plan.folder / ts.MARKER_NAME).read_text())
    assert marker["requirements"] == plan.requirements
    assert "Successfully installed" in st.tail[-1]


NETWORK_LINES = [
    "ERROR: Could not find a version that satisfies the requirement torch==2.13.0 (from versions: none)",
    "WARNING: Retrying ... NewConnectionError('<...>: Failed to establish a new connection: [Errno 101] "
    "Network is unreachable')",
    "WARNING: Retrying ... Temporary failure in name resolution",
]


@pytest.mark.parametrize("line", NETWORK_LINES)
def test_no_network(tmp_path, line):
    plan, st, _ = run_plan(tmp_path, {"install": (["Collecting numpy", line], 1)})
    assert st.state == ts.FAILED and "pip could not download" in st.error
    assert plan.python in st.error and "connect and retry" in st.error
    assert ts.manual_command(plan.python, plan.requirements) in st.error
    if "satisfies" in line:
        assert "download torch==2.13.0" in st.error
    assert not plan.folder.exists()   # the half-made venv is gone


def test_no_disk_space(tmp_path):
    plan, st, _ = run_plan(tmp_path, {"install": (
        ["Installing collected packages: torch", "ERROR: Could not install packages due to an OSError: "
         "[Errno 28] No space left on device"], 1)})
    assert st.state == ts.FAILED and "no space left" in st.error and str(plan.folder) in st.error
    assert "free some space" in st.error and not plan.folder.exists()


def test_failed_install_shows_the_last_pip_error(tmp_path):
    plan, st, _ = run_plan(tmp_path, {"install": (
        ["Collecting OpenEXR>=3.2", "ERROR: Failed building wheel for OpenEXR", "error: subprocess-exited",
         "note: This error originates from a subprocess"], 1)})
    assert st.state == ts.FAILED and "exit status 1" in st.error and str(plan.folder) in st.error
    assert "ERROR: Failed building wheel for OpenEXR" in st.error and not plan.folder.exists()


def test_missing_interpreter_and_missing_venv_module(tmp_path):
    _, st, _ = run_plan(tmp_path, {"venv": FileNotFoundError(2, "No such file or directory")})
    assert st.state == ts.FAILED and "could not be started" in st.error and sys.executable in st.error
    plan, st, _ = run_plan(tmp_path, {"venv": (
        ["The virtual environment was not created successfully because ensurepip is not available."], 1)})
    assert st.state == ts.FAILED and "cannot create virtual environments" in st.error
    assert plan.base_python in st.error and "python3-venv" in st.error and not plan.folder.exists()
    _, st, _ = run_plan(tmp_path, {"venv": (["/usr/bin/python3: No module named venv"], 1)})
    assert "no venv/ensurepip module" in st.error


def test_cancel_removes_the_half_made_venv(tmp_path):
    plan = ts.plan_setup(tmp_path / ts.VENV_NAME, base_python=sys.executable, platform="linux")
    runner = ts.SetupRunner(plan, popen=fake_popen({"install": (["Collecting torch==2.13.0"], 0, True)})).start()
    deadline = time.monotonic() + 5
    while "Collecting" not in runner.poll().message and time.monotonic() < deadline:
        time.sleep(0.01)
    assert plan.folder.exists() and runner.poll().state == ts.RUNNING
    runner.cancel()
    st = runner.wait(5)
    assert st.state == ts.CANCELLED and not plan.folder.exists() and not st.python


def test_cancel_stops_a_real_process(tmp_path):
    folder = tmp_path / ts.VENV_NAME
    step = ts.SetupStep("install", "sleeping", [sys.executable, "-c", "import time; print('Collecting x', "
                                                "flush=True); time.sleep(60)"], 1.0)
    plan = ts.SetupPlan(folder, sys.executable, str(folder / "bin" / "python"), ["torch==2.13.0"], [step])
    folder.mkdir()
    t0 = time.monotonic()
    runner = ts.SetupRunner(plan).start()
    while "Collecting" not in runner.poll().message and time.monotonic() - t0 < 10:
        time.sleep(0.02)
    runner.cancel()
    st = runner.wait(10)
    assert st.state == ts.CANCELLED and time.monotonic() - t0 < 10 and not folder.exists()


def test_a_stale_venv_is_replaced_and_a_reused_one_is_kept_on_failure(tmp_path):
    folder = tmp_path / ts.VENV_NAME
    (folder / "bin").mkdir(parents=True)
    (folder / "pyvenv.cfg").write_text("home = /usr/bin\n")
    (folder / "leftover").write_text("from a crashed set-up")
    plan, st, _ = run_plan(tmp_path, {"install": (PIP_OK, 0)})
    assert plan.stale and st.state == ts.DONE and not (folder / "leftover").exists()
    plan, st, _ = run_plan(tmp_path, {"install": (["ERROR: boom"], 1)})   # reuse: the earlier venv stays
    assert plan.reuse and st.state == ts.FAILED and (folder / ts.MARKER_NAME).is_file()


# -- bpy: the operators and the panel -----------------------------------------------------------
@pytest.fixture
def addon(monkeypatch, tmp_path):
    bpy = pytest.importorskip("bpy")
    import addon_env  # noqa: PLC0415
    addon_env.register()
    addon_env.fresh_scene()
    prefs = addon_env.enable_preferences(trainer_python="", setup_folder=str(tmp_path / "setup"))
    so = submodule("blender_addon.setup_operators")
    so.wait_idle(30)
    so.invalidate_checks(recheck=False)
    monkeypatch.setattr(so, "_outcome", ("", ""))
    monkeypatch.setattr(so, "online_access", lambda: True)
    # fast checks: the real probe, of numpy only (the real list imports torch: seconds)
    monkeypatch.setattr(so, "check_interpreter", lambda py: ts.check_interpreter(py, requirements=["numpy"]))
    yield bpy, so, prefs
    if so._setup is not None:
        so._setup.cancel()
    so.wait_idle(10)
    so.invalidate_checks(recheck=False)
    # fetched again, not the `prefs` above: a test that unregisters and registers the add-on frees that
    # AddonPreferences struct, and writing to it crashed Blender now and then (a segfault in this teardown)
    addon_env.enable_preferences(trainer_python="", setup_folder="")


def fake_setup(so, monkeypatch, install_script: str, seen: list):
    """Replace the set-up's plan: a venv step that writes a python wrapper, and ``install_script`` as pip."""
    def plan_setup(folder, base_python=None, **kw):
        plan = ts.plan_setup(folder, base_python=base_python, platform="linux")
        seen.append(plan)
        py = pathlib.Path(plan.python)
        make_venv = textwrap.dedent(f"""
            import os, pathlib
            py = pathlib.Path({str(py)!r}); py.parent.mkdir(parents=True, exist_ok=True)
            py.write_text("#!/bin/sh\\nexec {sys.executable} \\"$@\\"\\n"); os.chmod(py, 0o755)
            (py.parent.parent / "pyvenv.cfg").write_text("home = /usr/bin\\n")
            print("created", py)""")
        plan.steps = [ts.SetupStep("venv", "Creating a venv", [sys.executable, "-c", make_venv], 0.1),
                      ts.SetupStep("install", "Installing", [sys.executable, "-c", install_script], 0.9)]
        return plan
    monkeypatch.setattr(so, "plan_setup", plan_setup)


PIP_FAKE = "print('Collecting torch==2.13.0'); print('Installing collected packages: torch'); " \
           "print('Successfully installed torch-2.13.0')"


def test_setup_operator_configures_the_new_interpreter(addon, monkeypatch, tmp_path, bare_python):
    bpy, so, prefs = addon
    prefs.trainer_python = bare_python
    plans = []
    fake_setup(so, monkeypatch, PIP_FAKE, plans)
    assert bpy.ops.nbtf.setup_trainer() == {"FINISHED"}
    assert so.is_setting_up() or so.setup_state().finished
    assert not bpy.ops.nbtf.setup_trainer.poll() or so.setup_state().finished  # one set-up at a time
    so.wait_idle(30)
    plan = plans[0]
    assert plan.folder == tmp_path / "setup" / ts.VENV_NAME   # the preferences' folder
    assert prefs.trainer_python == plan.python and (plan.folder / ts.MARKER_NAME).is_file()
    assert so.trainer_check(start=False).ok   # re-checked: the new interpreter has what the check asks for
    assert "Trainer set up" in so._outcome[1] and plan.python in so._outcome[1]


def test_setup_operator_failure_and_cancel_leave_the_preference(addon, monkeypatch, bare_python):
    bpy, so, prefs = addon
    prefs.trainer_python = bare_python
    plans = []
    fake_setup(so, monkeypatch, "print('ERROR: Could not find a version that satisfies the requirement "
                                "torch==2.13.0'); raise SystemExit(1)", plans)
    bpy.ops.nbtf.setup_trainer()
    so.wait_idle(30)
    assert prefs.trainer_python == bare_python and not plans[0].folder.exists()
    assert so._outcome[0] == "ERROR" and "pip could not download torch==2.13.0" in so._outcome[1]

    fake_setup(so, monkeypatch, "print('Collecting torch', flush=True); import time; time.sleep(60)", plans)
    bpy.ops.nbtf.setup_trainer()
    deadline = time.monotonic() + 10
    while "Collecting" not in so.setup_state().message and time.monotonic() < deadline:
        time.sleep(0.02)
    assert bpy.ops.nbtf.cancel_setup.poll()
    bpy.ops.nbtf.cancel_setup()
    so.wait_idle(15)
    assert so.setup_state().state == ts.CANCELLED and "cancelled" in so._outcome[1]
    assert prefs.trainer_python == bare_python and not plans[1].folder.exists()


def test_offline_setup_explains_what_to_install(addon, monkeypatch, bare_python):
    bpy, so, prefs = addon
    prefs.trainer_python = bare_python
    monkeypatch.setattr(so, "online_access", lambda: False)
    assert bpy.ops.nbtf.setup_trainer() == {"CANCELLED"}
    assert so.setup_state() is None or so.setup_state().finished
    level, text = so._outcome
    assert level == "WARNING" and "offline" in text and "-m pip install" in text and "torch==2.13.0" in text
    assert not os.path.exists(so.setup_folder())
    # the preferences list the commands by hand
    so.request_check()
    so.wait_idle(30)
    log = draw_preferences(bpy, prefs)
    labels = [e[1] for e in log if e[0] == "label"]
    assert any(ln.startswith(f"{sys.executable} -m venv") for ln in labels)
    assert any("-m pip install" in ln and "torch==2.13.0" in ln for ln in labels)


def test_unregister_stops_a_running_setup(addon, monkeypatch):
    bpy, so, prefs = addon
    plans = []
    fake_setup(so, monkeypatch, "print('Collecting torch', flush=True); import time; time.sleep(60)", plans)
    bpy.ops.nbtf.setup_trainer()
    runner = so._setup
    import addon_env  # noqa: PLC0415
    pkg = addon_env.package()
    pkg.unregister()
    try:
        assert not bpy.app.timers.is_registered(so.tick) and so._setup is None
        st = runner.wait(15)
        assert st.state == ts.CANCELLED and not plans[0].folder.exists()
    finally:
        pkg.register()
        addon_env.enable_preferences()


def draw_panel(bpy):
    from test_addon_register import RecordingLayout  # noqa: PLC0415
    panels = submodule("blender_addon.panels")
    obj = bpy.context.active_object
    if not obj.data.materials:
        obj.data.materials.append(bpy.data.materials.new("m"))
    log: list = []
    panels.draw_settings(RecordingLayout(log), bpy.context)
    return log


def draw_preferences(bpy, prefs):
    from test_addon_register import RecordingLayout  # noqa: PLC0415
    log: list = []

    class Proxy:
        layout = RecordingLayout(log)

        def __getattr__(self, name):
            return getattr(prefs, name)

    Proxy.bl_rna = prefs.bl_rna
    type(prefs).draw(Proxy(), bpy.context)
    return log


def test_panel_says_in_one_line_what_the_trainer_lacks(addon, monkeypatch, bare_python):
    bpy, so, prefs = addon
    monkeypatch.setattr(so, "check_interpreter", ts.check_interpreter)   # the real list: a bare venv lacks all
    prefs.trainer_python = bare_python
    log = draw_panel(bpy)
    assert ("label", "Checking the trainer Python ...") in log   # the first draw starts the check
    so.wait_idle(30)
    log = draw_panel(bpy)
    line = f"Trainer Python {bare_python} lacks numpy, scipy, OpenEXR, pillow, tqdm, matplotlib, torch"
    assert ("label", line) in log
    assert ("operator", "nbtf.setup_trainer", True) in log
    # the preferences show the same check next to the interpreter, with the folder to set up in
    plog = draw_preferences(bpy, prefs)
    assert ("label", line) in plog and any(e[0] == "prop" and e[1] == "setup_folder" for e in plog)

    # an interpreter with everything: nothing in the panel, the check's result in the preferences
    monkeypatch.setattr(so, "check_interpreter", lambda py: ts.check_interpreter(py, requirements=["numpy"]))
    prefs.trainer_python = sys.executable
    draw_panel(bpy)   # starts its check
    so.wait_idle(30)
    log = draw_panel(bpy)
    assert not any(e[0] == "operator" and e[1] == "nbtf.setup_trainer" for e in log)
    assert not any(e[0] == "label" and "Trainer Python" in e[1] for e in log)
    assert any(e[0] == "label" and "every trainer package" in e[1] for e in draw_preferences(bpy, prefs))


def test_panel_shows_the_setup_progress_with_cancel(addon, monkeypatch):
    bpy, so, prefs = addon
    plans = []
    fake_setup(so, monkeypatch, "print('Collecting torch==2.13.0', flush=True); import time; time.sleep(60)", plans)
    bpy.ops.nbtf.setup_trainer()
    deadline = time.monotonic() + 10
    while "Collecting" not in so.setup_state().message and time.monotonic() < deadline:
        time.sleep(0.02)
    log = draw_panel(bpy)
    progress = [e for e in log if e[0] == "progress"]
    assert progress and "Setting up the trainer" in progress[0][2] and 0 < progress[0][1] < 1
    assert ("label", "Collecting torch==2.13.0") in log
    assert ("operator", "nbtf.cancel_setup", True) in log
    bpy.ops.nbtf.cancel_setup()
    so.wait_idle(15)
    assert not any(e[0] == "progress" and "Setting up" in e[2] for e in draw_panel(bpy))


def test_default_setup_folder_is_outside_the_extension(addon):
    bpy, so, prefs = addon
    prefs.setup_folder = ""
    folder = so.setup_folder()
    assert folder.endswith(ts.VENV_NAME) and not pathlib.Path(folder).resolve().is_relative_to(ROOT.resolve())


def test_changing_the_preference_invalidates_the_check(addon, monkeypatch, bare_python):
    """A check is cached per interpreter; the preference's update forgets it (the artist installed torch by hand
    and picked the interpreter again), and it never runs the interpreter itself (it is checked where shown)."""
    bpy, so, prefs = addon
    calls = []
    monkeypatch.setattr(so, "check_interpreter", lambda py: calls.append(py) or ts.CheckResult(py, missing=["torch"]))
    prefs.trainer_python = bare_python
    assert calls == []
    draw_panel(bpy)
    so.wait_idle(10)
    draw_panel(bpy)
    assert calls == [bare_python]   # cached: drawn twice, checked once
    prefs.trainer_python = sys.executable
    prefs.trainer_python = bare_python
    assert calls == [bare_python]
    draw_panel(bpy)
    so.wait_idle(10)
    assert calls == [bare_python, bare_python]
    assert bpy.ops.nbtf.check_trainer() == {"FINISHED"}   # the button checks again at once
    so.wait_idle(10)
    assert calls == [bare_python] * 3


def test_enable_schedules_the_check_without_waiting(addon, monkeypatch):
    bpy, so, prefs = addon
    assert bpy.app.timers.is_registered(so._first_check)   # register() returned at once; the check runs soon
    calls = []
    monkeypatch.setattr(so, "check_interpreter", lambda py: calls.append(py) or ts.CheckResult(py))
    assert so._first_check() is None   # a one-shot timer
    so.wait_idle(10)
    assert calls == [submodule("blender_addon.preferences").trainer_python()[0]]


@pytest.mark.bpy
def test_a_training_that_fails_for_want_of_torch_points_to_set_up_trainer():
    bpy = pytest.importorskip("bpy")
    import addon_env

    addon_env.register()
    runner, timers = addon_env.submodule("blender_addon.runner"), addon_env.submodule("blender_addon.timers")
    mat = bpy.data.materials.new("no torch")
    st = runner.RunnerState(state=runner.FAILED, error="--method neural needs torch and trainer.training.neural: "
                                                       "No module named 'torch'")
    timers.apply_state(mat.nbtf, st)
    assert mat.nbtf.status_level == "ERROR" and "No module named 'torch'" in mat.nbtf.status
    assert "Set Up Trainer" in mat.nbtf.status
    timers.apply_state(mat.nbtf, runner.RunnerState(state=runner.FAILED, error="crop lies outside"))
    assert "Set Up Trainer" not in mat.nbtf.status
