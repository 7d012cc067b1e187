# SPDX-License-Identifier: GPL-3.0-or-later
"""The trainer's interpreter: is it complete, and making one that is (bpy-free).

``check_interpreter(python)`` runs a small probe script in ``python`` (a subprocess with a timeout; call it
from a thread in Blender) that imports every module of the trainer's requirements and answers one JSON
line; ``CheckResult.one_line()`` says in one line what is missing ("Trainer Python /usr/bin/python3 lacks torch").

``plan_setup(folder)`` lists the commands that make a complete interpreter: ``BASE -m venv FOLDER`` (Blender's
own Python may serve as BASE), optionally ``pip install --upgrade pip``, then ``pip install`` of the pinned
requirements (``trainer/requirements.txt``, equal to pyproject.toml's dependencies; torch is pinned to the
CPU build's version). ``preflight`` refuses what cannot work before anything runs (no base interpreter,
offline, too little disk space, a folder that is not ours). ``SetupRunner`` runs the plan in a background
thread, turns pip's output into progress (``PipProgress``), can be cancelled, classifies a failure into a
message that names the interpreter or folder and says what to do (``classify_failure``), and removes a
virtual environment it created but did not finish, so a half-made one is never configured.
"""

from __future__ import annotations

import contextlib
import json
import os
import pathlib
import re
import shlex
import shutil
import subprocess
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field

from .runner import TrainerStartError, resolve_interpreter

EXTENSION_ROOT = pathlib.Path(__file__).resolve().parent.parent
REQUIREMENTS_TXT = EXTENSION_ROOT / "trainer" / "requirements.txt"
VENV_NAME = "trainer_venv"
MARKER_NAME = "nbtf-setup.json"  # written last: a venv without it is half-made
TORCH_PIN = "torch==2.13.0"      # the CPU build's version; others pull multi-GB CUDA builds
MIN_FREE_BYTES = 3 * 1024 ** 3   # the CPU torch, scipy and matplotlib take about 1.5 GB installed, plus pip's cache
CHECK_TIMEOUT_S = 90.0           # importing torch, scipy and matplotlib cold can take a while
PROBE_TAG = "NBTF-PROBE "
EXPECTED_PACKAGES = 24           # what pip collects for the requirements with their dependencies (for progress)

# distribution name (lower case) -> the module the probe imports
IMPORT_NAMES = {"numpy": "numpy", "scipy": "scipy", "openexr": "OpenEXR", "pillow": "PIL", "tqdm": "tqdm",
                "matplotlib": "matplotlib", "torch": "torch"}

RUNNING, DONE, FAILED, CANCELLED = "running", "done", "failed", "cancelled"


# -- the requirements ---------------------------------------------------------------------------
def read_requirements(path: str | os.PathLike = REQUIREMENTS_TXT) -> list[str]:
    """The requirement lines of a requirements file (comments and blank lines dropped)."""
    out = []
    for line in pathlib.Path(path).read_text(encoding="utf-8").splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            out.append(line)
    return out


def requirement_name(requirement: str) -> str:
    """The distribution name of a requirement line: ``"numpy>=1.26,<2"`` -> ``"numpy"``."""
    m = re.match(r"\s*([A-Za-z0-9][A-Za-z0-9._-]*)", requirement)
    if not m:
        raise ValueError(f"not a requirement: {requirement!r}")
    return m.group(1)


def module_names(requirements: list[str]) -> dict[str, str]:
    """{module to import: distribution name} for the requirements."""
    out = {}
    for req in requirements:
        dist = requirement_name(req)
        out[IMPORT_NAMES.get(dist.lower(), dist.replace("-", "_"))] = dist
    return out


def pip_install_args(requirements: list[str], index_url: str | None = None, unattended: bool = True) -> list[str]:
    """``-m pip install ...`` arguments (after the interpreter) for the requirements; ``unattended``: no progress
    bars, no questions (for a pipe)."""
    args = ["-m", "pip", "install"]
    if unattended:
        args += ["--progress-bar", "off", "--disable-pip-version-check", "--no-input"]
    if index_url:
        args += ["--extra-index-url", index_url]
    return args + list(requirements)


def manual_command(python: str, requirements: list[str] | None = None) -> str:
    """The exact command an artist runs by hand to make ``python`` a complete trainer interpreter."""
    reqs = read_requirements() if requirements is None else requirements
    return shlex.join([python, *pip_install_args(reqs, unattended=False)])


# -- the check ----------------------------------------------------------------------------------
PROBE_SCRIPT = r"""
import importlib, json, sys
missing, errors, versions = [], {}, {}
for name in json.loads(sys.argv[1]):
    try:
        module = importlib.import_module(name)
    except BaseException as exc:  # a broken install can raise anything on import
        missing.append(name)
        errors[name] = (type(exc).__name__ + ": " + str(exc))[:300]
    else:
        versions[name] = str(getattr(module, "__version__", ""))
print("NBTF-PROBE " + json.dumps({"executable": sys.executable, "version": list(sys.version_info[:3]),
                                  "missing": missing, "errors": errors, "versions": versions}), flush=True)
"""


@dataclass
class CheckResult:
    python: str                                   # the interpreter as configured
    missing: list[str] = field(default_factory=list)   # distribution names, in requirement order
    error: str = ""                               # not found / cannot run: the whole message
    version: tuple[int, ...] = ()
    versions: dict[str, str] = field(default_factory=dict)   # distribution -> version found
    details: dict[str, str] = field(default_factory=dict)    # distribution -> why its import failed

    @property
    def ok(self) -> bool:
        return not self.error and not self.missing

    def one_line(self) -> str:
        if self.error:
            return self.error
        if self.missing:
            return f"Trainer Python {self.python} lacks {', '.join(self.missing)}"
        torch = self.versions.get("torch", "")
        py = ".".join(str(v) for v in self.version)
        return f"Trainer Python {self.python} (Python {py}) has torch {torch} and every trainer package"


def _clean_env(extra: dict | None = None) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    env.update({"PYTHONUNBUFFERED": "1", "PIP_DISABLE_PIP_VERSION_CHECK": "1", "PIP_NO_INPUT": "1"})
    env.update(extra or {})
    return env


def check_interpreter(python: str, timeout: float = CHECK_TIMEOUT_S, requirements: list[str] | None = None,
                      run=subprocess.run) -> CheckResult:
    """Probe ``python`` for the trainer's modules (blocks up to ``timeout``: call it from a thread)."""
    reqs = read_requirements() if requirements is None else requirements
    modules = module_names(reqs)
    try:
        exe = resolve_interpreter(python)
    except TrainerStartError as exc:
        return CheckResult(python, error=f"{exc}: pick another Trainer Python in the preferences, "
                                         "or click Set Up Trainer")
    try:
        # the environment the trainer runs in (operators.py adds only the extension to PYTHONPATH)
        r = run([exe, "-c", PROBE_SCRIPT, json.dumps(list(modules))], capture_output=True, text=True,
                timeout=timeout, stdin=subprocess.DEVNULL, env=dict(os.environ, PYTHONUNBUFFERED="1"),
                encoding="utf-8", errors="replace")
    except subprocess.TimeoutExpired:
        return CheckResult(python, error=f"Trainer Python {python} did not answer in {timeout:g} s: "
                                         "check it in a terminal, or pick another in the preferences")
    except OSError as exc:
        return CheckResult(python, error=f"Trainer Python {python} cannot run ({exc.strerror or exc}): "
                                         "pick another in the preferences, or click Set Up Trainer")
    doc = None
    for line in (r.stdout or "").splitlines():
        if line.startswith(PROBE_TAG):
            try:
                doc = json.loads(line[len(PROBE_TAG):])
            except ValueError:
                doc = None
    if not isinstance(doc, dict):
        last = _last_line(((r.stderr or "") + "\n" + (r.stdout or "")).splitlines())
        return CheckResult(python, error=f"Trainer Python {python} cannot run Python (exit status {r.returncode}"
                                         + (f": {last}" if last else "")
                                         + "): pick another in the preferences, or click Set Up Trainer")
    missing = [modules[m] for m in doc.get("missing", []) if m in modules]
    return CheckResult(python, missing=missing, version=tuple(doc.get("version") or ()),
                       versions={modules[m]: v for m, v in doc.get("versions", {}).items() if m in modules},
                       details={modules[m]: e for m, e in doc.get("errors", {}).items() if m in modules})


def _last_line(lines: list[str]) -> str:
    for line in reversed(lines):
        if line.strip():
            return line.strip()[:200]
    return ""


# -- the plan -----------------------------------------------------------------------------------
@dataclass
class SetupStep:
    name: str          # "venv" | "pip" | "install"
    label: str         # shown as the current step in the panel
    argv: list[str]
    weight: float      # share of the progress bar


@dataclass
class SetupPlan:
    folder: pathlib.Path       # the virtual environment
    base_python: str
    python: str                # the venv's interpreter (the preference's value on success)
    requirements: list[str]
    steps: list[SetupStep]
    reuse: bool = False        # a complete venv from an earlier set-up is there: install into it, never remove it
    stale: bool = False        # a half-made venv (no marker) is there: remove it first

    def manual_commands(self) -> list[str]:
        """The commands to run by hand (offline, or after a failure): make the venv, install into it."""
        return [shlex.join([self.base_python, "-m", "venv", os.fspath(self.folder)]),
                manual_command(self.python, self.requirements)]

    def manual_instructions(self) -> str:
        """The same in one line."""
        venv, pip = self.manual_commands()
        return f"run {venv} then {pip}"


def venv_python(folder: str | os.PathLike, platform: str = sys.platform) -> pathlib.Path:
    folder = pathlib.Path(folder)
    return folder / "Scripts" / "python.exe" if platform.startswith("win") else folder / "bin" / "python"


def plan_setup(folder: str | os.PathLike, base_python: str | None = None, requirements: list[str] | None = None,
               upgrade_pip: bool = False, index_url: str | None = None,
               platform: str = sys.platform) -> SetupPlan:
    """The commands that make ``folder`` a virtual environment with the trainer's requirements."""
    folder = pathlib.Path(os.path.abspath(os.fspath(folder)))
    base = base_python or sys.executable
    reqs = read_requirements() if requirements is None else list(requirements)
    if TORCH_PIN not in reqs:
        raise ValueError(f"the requirements must pin {TORCH_PIN} (found {reqs})")
    py = str(venv_python(folder, platform))
    reuse = (folder / MARKER_NAME).is_file() and pathlib.Path(py).is_file()
    stale = folder.exists() and not reuse and any(folder.iterdir()) if folder.is_dir() else False
    steps = []
    if not reuse:
        steps.append(SetupStep("venv", f"Creating a virtual environment in {folder}",
                               [base, "-m", "venv", os.fspath(folder)], 0.08))
    if upgrade_pip:
        steps.append(SetupStep("pip", "Upgrading pip", [py, "-m", "pip", "install", "--upgrade", "pip",
                                                        "--progress-bar", "off", "--no-input"], 0.07))
    steps.append(SetupStep("install", "Installing torch and the trainer's packages",
                           [py, *pip_install_args(reqs, index_url)], 0.85))
    return SetupPlan(folder, base, py, reqs, steps, reuse=reuse, stale=stale)


def _existing_parent(path: pathlib.Path) -> pathlib.Path:
    while not path.exists() and path.parent != path:
        path = path.parent
    return path


def preflight(plan: SetupPlan, online: bool = True, disk_usage=shutil.disk_usage,
              min_free_bytes: int = MIN_FREE_BYTES) -> str | None:
    """Why the plan cannot run (one line that says what to do), or None."""
    if not online:
        return (f"Blender is offline (Preferences > System > Network > Allow Online Access): "
                f"allow it, or {plan.manual_instructions()}")
    if not plan.reuse:
        try:
            resolve_interpreter(plan.base_python)
        except TrainerStartError as exc:
            return f"cannot create the trainer's environment: base {exc}; install Python 3.11"
    if plan.stale and not (plan.folder / "pyvenv.cfg").is_file():
        return (f"{plan.folder} exists and is not a virtual environment: remove it, "
                "or choose another Trainer Set-up Folder in the preferences")
    try:
        free = disk_usage(os.fspath(_existing_parent(plan.folder))).free
    except OSError as exc:
        return f"cannot use {plan.folder}: {exc.strerror or exc}; choose another Trainer Set-up Folder"
    if free < min_free_bytes:
        return (f"not enough disk space for the trainer in {plan.folder}: {free / 1e9:.1f} GB free, "
                f"{min_free_bytes / 1e9:.1f} GB needed; free some space or choose another Trainer Set-up Folder")
    return None


# -- failures -----------------------------------------------------------------------------------
NETWORK_PATTERNS = ("Could not find a version that satisfies", "No matching distribution found",
                    "Failed to establish a new connection", "Network is unreachable",
                    "Temporary failure in name resolution", "Name or service not known", "Connection timed out",
                    "Read timed out", "ConnectTimeoutError", "SSLError")
DISK_PATTERNS = ("No space left on device", "[Errno 28]", "ENOSPC", "Disk quota exceeded")
VENV_PATTERNS = ("No module named venv", "ensurepip is not available", "No module named ensurepip",
                 "No module named 'venv'", "No module named 'ensurepip'")
NOT_FOUND_PATTERNS = ("No such file or directory", "command not found", "not recognized as")


def classify_failure(step: SetupStep, returncode: int | None, lines: list[str], plan: SetupPlan) -> str:
    """One line for a failed step: what went wrong (naming the interpreter or folder) and what to do."""
    text = "\n".join(lines)
    last_error = next((ln.strip() for ln in reversed(lines) if ln.strip().startswith("ERROR:")), "")
    last = last_error or _last_line(lines)
    if any(p in text for p in DISK_PATTERNS):
        return (f"no space left on the disk of {plan.folder}: free some space, or choose another "
                "Trainer Set-up Folder in the preferences")
    if step.name == "venv" and any(p in text for p in VENV_PATTERNS):
        return (f"{plan.base_python} cannot create virtual environments (no venv/ensurepip module): install "
                "python3-venv, or set Trainer Python to an interpreter with torch")
    if any(p in text for p in NETWORK_PATTERNS):
        wanted = re.search(r"satisfies the requirement (\S+)", text)
        what = wanted.group(1) if wanted else "the trainer's packages"
        return (f"pip could not download {what} for {plan.python}: no network, or no wheel for this Python "
                f"(last: {last}); connect and retry, or {plan.manual_instructions()}")
    if returncode is None:
        return f"{step.argv[0]} could not be started ({last}): install Python 3.11 or pick another base interpreter"
    if step.name == "venv":
        return f"creating the virtual environment {plan.folder} with {plan.base_python} failed " \
               f"(exit status {returncode}): {last or 'no output'}"
    return f"{step.label} into {plan.folder} failed (exit status {returncode}): {last or 'no output'}"


# -- progress -----------------------------------------------------------------------------------
class PipProgress:
    """pip's output lines -> (fraction of the install step, a short message)."""

    def __init__(self, expected: int = EXPECTED_PACKAGES):
        self.expected = max(1, expected)
        self.collected = 0
        self.fraction = 0.0
        self.message = ""

    def feed(self, line: str) -> None:
        s = line.strip()
        if s.startswith(("Collecting ", "Requirement already satisfied: ")):
            self.collected += 1
            name = s.split(" ", 1)[1] if s.startswith("Collecting") else s.split(": ", 1)[1].split(" ", 1)[0]
            self.message = f"Collecting {name.split(' ')[0]}"
            self._at_least(0.6 * min(1.0, self.collected / self.expected))
        elif s.startswith("Downloading "):
            m = re.match(r"Downloading (?:\S*/)?([^/\s]+?)(?:-(?:cp|py)\d.*)?\.(?:whl|tar\.gz|zip)\S*\s*(\(.*\))?", s)
            self.message = f"Downloading {m.group(1)} {m.group(2) or ''}".strip() if m else s[:80]
        elif s.startswith("Processing "):
            name = pathlib.PurePath(s.split()[1]).name
            m = re.match(r"(.+?)-(?:cp|py)\d", name)
            self.message = f"Using {m.group(1) if m else name} (local)"
        elif s.startswith("Installing collected packages:"):
            n = len([p for p in s.split(":", 1)[1].split(",") if p.strip()])
            self.message = f"Installing {n} packages (torch takes a minute)"
            self._at_least(0.7)
        elif s.startswith("Successfully installed"):
            self.message = "Installed"
            self._at_least(1.0)
        elif (m := re.match(r"Progress (\d+) of (\d+)", s)) and int(m.group(2)) > 0:  # pip's --progress-bar raw
            self.message = f"Downloading {100 * int(m.group(1)) / int(m.group(2)):.0f} %"

    def _at_least(self, f: float) -> None:
        self.fraction = max(self.fraction, min(1.0, f))


# -- the runner ---------------------------------------------------------------------------------
@dataclass
class SetupState:
    state: str = RUNNING
    fraction: float = 0.0
    step: str = ""            # the current step's label
    message: str = ""         # the current pip line, shortened
    error: str = ""
    python: str = ""          # the venv's interpreter (state done)
    elapsed_s: float = 0.0
    tail: list[str] = field(default_factory=list)

    @property
    def finished(self) -> bool:
        return self.state in (DONE, FAILED, CANCELLED)


class SetupRunner:
    """Runs a SetupPlan in a background thread; ``poll()`` returns a snapshot, ``cancel()`` stops it."""

    def __init__(self, plan: SetupPlan, popen=subprocess.Popen, rmtree=shutil.rmtree, clock=time.monotonic,
                 kill_timeout_s: float = 5.0):
        self.plan = plan
        self._popen = popen
        self._rmtree = rmtree
        self._clock = clock
        self.kill_timeout_s = kill_timeout_s
        self._lock = threading.Lock()
        self._state = SetupState()
        self._tail: deque[str] = deque(maxlen=40)
        self._proc = None
        self._cancelled = threading.Event()
        self._thread: threading.Thread | None = None
        self._started_at = 0.0
        self._created = False  # this run made (or emptied) the folder: remove it unless it finishes

    def start(self) -> SetupRunner:
        self._started_at = self._clock()
        self._thread = threading.Thread(target=self._run, name="nbtf-trainer-setup", daemon=True)
        self._thread.start()
        return self

    def poll(self) -> SetupState:
        with self._lock:
            st = self._state
            if not st.finished:
                st.elapsed_s = self._clock() - self._started_at
            return SetupState(st.state, st.fraction, st.step, st.message, st.error, st.python, st.elapsed_s,
                              list(self._tail))

    def wait(self, timeout_s: float) -> SetupState:
        """Block until finished (scripts and tests; never from the UI)."""
        if self._thread is not None:
            self._thread.join(timeout_s)
        return self.poll()

    def cancel(self) -> None:
        self._cancelled.set()
        proc = self._proc
        if proc is not None and proc.poll() is None:
            with contextlib.suppress(OSError):   # already gone
                proc.terminate()

    # the worker thread
    def _set(self, **kw) -> None:
        with self._lock:
            for k, v in kw.items():
                setattr(self._state, k, v)

    def _run(self) -> None:
        plan = self.plan
        try:
            if plan.stale:
                self._set(step=f"Removing the half-made {plan.folder}")
                self._rmtree(plan.folder)
            self._created = not plan.reuse
            done_weight, total = 0.0, sum(s.weight for s in plan.steps) or 1.0
            for step in plan.steps:
                if self._cancelled.is_set():
                    break
                self._set(step=step.label, message="")
                error = self._run_step(step, done_weight, total)
                if error is not None:
                    self._fail(error)
                    return
                done_weight += step.weight
                self._set(fraction=done_weight / total)
            if self._cancelled.is_set():
                self._cleanup()
                self._set(state=CANCELLED, message="cancelled")
                return
            if not pathlib.Path(plan.python).is_file():
                self._fail(f"the set-up finished but {plan.python} is missing: remove {plan.folder} and retry")
                return
            (plan.folder / MARKER_NAME).write_text(json.dumps(
                {"requirements": plan.requirements, "base_python": plan.base_python,
                 "set_up_at": time.strftime("%Y-%m-%d %H:%M:%S")}, indent=1), encoding="utf-8")
            self._set(state=DONE, fraction=1.0, python=plan.python, message="done")
        except Exception as exc:  # noqa: BLE001 (a thread must report, never raise)
            self._fail(f"the trainer set-up in {plan.folder} failed: {type(exc).__name__}: {exc}")

    def _fail(self, error: str) -> None:
        self._cleanup()
        if self._cancelled.is_set():
            self._set(state=CANCELLED, message="cancelled")
        else:
            self._set(state=FAILED, error=error)

    def _cleanup(self) -> None:
        if self._created and self.plan.folder.exists():
            self._set(message=f"Removing the unfinished {self.plan.folder}")
            try:
                self._rmtree(self.plan.folder)
            except OSError as exc:
                self._tail.append(f"could not remove {self.plan.folder}: {exc}")

    def _run_step(self, step: SetupStep, done_weight: float, total: float) -> str | None:
        lines: list[str] = []
        progress = PipProgress()
        try:
            proc = self._popen(step.argv, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                               stderr=subprocess.STDOUT, text=True, encoding="utf-8", errors="replace", bufsize=1,
                               env=_clean_env(), shell=False)
        except OSError as exc:
            return classify_failure(step, None, [f"{step.argv[0]}: {exc.strerror or exc}"], self.plan)
        self._proc = proc
        if self._cancelled.is_set():
            self.cancel()
        for raw in proc.stdout:
            line = raw.rstrip("\r\n")
            if not line.strip():
                continue
            lines.append(line)
            progress.feed(line)
            with self._lock:
                self._tail.append(line)
                if step.name == "install":
                    self._state.fraction = (done_weight + step.weight * progress.fraction) / total
                self._state.message = progress.message or line.strip()[:120]
        try:
            rc = proc.wait(timeout=self.kill_timeout_s if self._cancelled.is_set() else None)
        except subprocess.TimeoutExpired:
            proc.kill()
            rc = proc.wait()
        self._proc = None
        if self._cancelled.is_set():
            return None
        return None if rc == 0 else classify_failure(step, rc, lines, self.plan)
