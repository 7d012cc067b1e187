# SPDX-License-Identifier: GPL-3.0-or-later
"""The external trainer process, run without blocking Blender (bpy-free).

``fit_command`` builds the argument list of ``python -m trainer fit``;
``TrainerRunner`` starts it with ``subprocess.Popen`` (an argument list, never
a shell), reads stdout and stderr in background threads into a queue, and
``poll()`` turns what arrived into a ``RunnerState``.

Progress protocol (``--progress-jsonl``): the trainer writes one JSON object
per stderr line, ``{"event": "progress", "fraction": 0.42, "step": 420,
"total": 1000, "loss": 0.0123, "psnr_db": 27.1, "psnr_split": "validation",
"eta_s": 31.5, "message": "training neural"}`` (``psnr_db``: dB in linear RGB
at the last check, the unit of the held-out error the asset records; null
before the stage's first check), and at the end ``{"event": "done", "asset":
"/path/x.nbtf"}``. Other lines
are human text. A user error exits with status 2 after a last line
``error: <message>``; any other non-zero exit is a crash.

A watchdog reports a trainer that writes nothing for ``hang_timeout_s``
seconds as hung and stops it; ``cancel()`` terminates the process and kills
it if it has not exited after ``kill_timeout_s``. Neither call blocks.
"""

from __future__ import annotations

import os
import pathlib
import queue
import shutil
import subprocess
import threading
import time
from collections import deque
from dataclasses import dataclass, field

from ..trainer.core.errors import NBTFError
from ..trainer.core.progress import parse_event

EXIT_USER_ERROR = 2  # the trainer CLI's exit status for a reported user error

RUNNING, DONE, FAILED, CANCELLED, HUNG = "running", "done", "failed", "cancelled", "hung"
FINISHED_STATES = (DONE, FAILED, CANCELLED, HUNG)

DEFAULT_HANG_TIMEOUT_S = 180.0  # importing torch and opening a large BTF can take a while without output
DEFAULT_KILL_TIMEOUT_S = 5.0
TAIL_LINES = 40
PIPE_GRACE_S = 2.0


class TrainerStartError(NBTFError):
    """The trainer could not be started (interpreter missing, not executable, bad arguments)."""


# -- the command line ---------------------------------------------------------------------------
_FLAGS = {"latent": int, "layers": int, "width": int, "lobe_layers": int, "lobe_width": int, "lobe_ramps": int,
          "max_steps": int, "lobe_steps": int, "holdout": float, "max_minutes": float}
_NEURAL_ONLY = ("layers", "width", "lobe_layers", "lobe_width", "lobe_ramps", "max_steps", "lobe_steps")


def fit_command(python: str, src: str | os.PathLike, out: str | os.PathLike, preset: dict,
                options: dict | None = None) -> list[str]:
    """Argument list of ``python -m trainer fit SRC OUT ...`` for a preset and per-material options.

    ``preset``: one of presets.PRESETS (its ``name`` goes to ``fit --preset NAME``: the trainer holds the
    architecture and the step budgets, trainer/core/architecture.py), or a dict of ``latent``, ``layers``,
    ``width``, ``lobe_layers``, ``lobe_width``, ``lobe_ramps``, ``max_steps``, ``lobe_steps``, ``holdout``,
    ``max_minutes`` passed one by one. ``options`` may override any of those (passed as options, which
    override the preset) and add ``method`` ("neural" | "pca"), ``crop`` (x, y, w, h), ``focus`` (a
    requirements file: ``--focus``), ``seed``, ``overwrite`` and ``progress`` (default True:
    ``--progress-jsonl``).
    """
    if not python:
        raise TrainerStartError("no trainer interpreter set (Preferences > Add-ons > Neural BTF)")
    options = dict(options or {})
    opts = {**preset, **options}
    method = str(opts.get("method", "neural")).lower()
    if method not in ("neural", "pca"):
        raise TrainerStartError(f"unknown training method {method!r}; choose neural or pca")
    for key in ("max_steps", "lobe_steps"):   # step budgets: the same asset on any machine
        if opts.get(key) is not None and int(opts[key]) < 1:
            raise TrainerStartError(f"{key} must be a positive number of steps, got {int(opts[key])}")
    if opts.get("holdout") is not None and not 0.0 <= float(opts["holdout"]) < 1.0:
        raise TrainerStartError(f"holdout must be a fraction in [0, 1), got {float(opts['holdout']):g}")
    cmd = [str(python), "-m", "trainer", "fit", os.fspath(src), os.fspath(out), "--method", method]
    name = preset.get("name")
    if name:
        cmd += ["--preset", str(name)]
    given = options if name else opts
    for key, kind in _FLAGS.items():
        if given.get(key) is None or (method == "pca" and key in _NEURAL_ONLY):
            continue
        value = kind(given[key])
        cmd += ["--" + key.replace("_", "-"), f"{value:g}" if kind is float else str(value)]
    crop = opts.get("crop")
    if crop:
        x, y, w, h = (int(v) for v in crop)
        if w <= 0 or h <= 0 or x < 0 or y < 0:
            raise TrainerStartError(f"crop {x},{y},{w},{h}: position must be >= 0 and size > 0")
        cmd += ["--crop", f"{x},{y},{w},{h}"]
    if opts.get("focus"):   # Train for This Scene: the shot's requirements file (docs/focus.md)
        if crop:
            raise TrainerStartError("a focused fit crops to what the shot sees: turn Crop off")
        cmd += ["--focus", os.fspath(opts["focus"])]
    if opts.get("seed") is not None:
        cmd += ["--seed", str(int(opts["seed"]))]
    if opts.get("overwrite"):
        cmd.append("--overwrite")
    if opts.get("progress", True):
        cmd.append("--progress-jsonl")
    return cmd


def lobes_command(python: str, asset: str | os.PathLike, src: str | os.PathLike, max_minutes: float = 3.0,
                  lobe_layers: int = 2, lobe_width: int = 32, lobe_ramps: int = 1, progress: bool = True,
                  max_steps: int | None = None) -> list[str]:
    """Argument list of ``python -m trainer lobes ASSET SRC``: closure mode's lobe decoder for a neural asset
    (``max_steps``: a step budget, ``max_minutes`` then a safety cap)."""
    if not python:
        raise TrainerStartError("no trainer interpreter set (Preferences > Add-ons > Neural BTF)")
    cmd = [str(python), "-m", "trainer", "lobes", os.fspath(asset), os.fspath(src), "--max-minutes",
           f"{float(max_minutes):g}", "--lobe-layers", str(int(lobe_layers)), "--lobe-width", str(int(lobe_width)),
           "--lobe-ramps", str(int(lobe_ramps))]
    if max_steps is not None:
        if int(max_steps) < 1:
            raise TrainerStartError(f"max_steps must be a positive number of steps, got {max_steps}")
        cmd += ["--max-steps", str(int(max_steps))]
    if progress:
        cmd.append("--progress-jsonl")
    return cmd


def resolve_interpreter(python: str) -> str:
    """Absolute path of an executable interpreter (a path or a name on PATH); TrainerStartError if none."""
    if not python:
        raise TrainerStartError("no trainer interpreter set (Preferences > Add-ons > Neural BTF)")
    p = pathlib.Path(os.path.expanduser(python))
    if os.sep in python or (os.altsep and os.altsep in python):
        if not p.is_file():
            raise TrainerStartError(f"trainer interpreter not found: {python}")
        if not os.access(p, os.X_OK):
            raise TrainerStartError(f"trainer interpreter is not executable: {python}")
        return str(p)
    found = shutil.which(python)
    if not found:
        raise TrainerStartError(f"trainer interpreter {python!r} is not on PATH")
    return found


# -- the protocol -------------------------------------------------------------------------------
parse_line = parse_event   # the JSON event of a protocol line, or None for human text (trainer/core/progress.py)


def _finite(v) -> float | None:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if f == f and abs(f) != float("inf") else None


@dataclass
class RunnerState:
    state: str = RUNNING
    fraction: float = 0.0
    eta_s: float | None = None
    loss: float | None = None
    psnr_db: float | None = None   # dB at the trainer's last check (validation split); None before the first
    step: int | None = None
    total: int | None = None
    message: str = ""
    error: str = ""            # the last error line, or why it failed
    asset: str | None = None   # the written asset (state done)
    returncode: int | None = None
    elapsed_s: float = 0.0
    tail: list[str] = field(default_factory=list)  # the last human lines

    @property
    def finished(self) -> bool:
        return self.state in FINISHED_STATES


# -- the runner ---------------------------------------------------------------------------------
class TrainerRunner:
    """One trainer process. ``start()`` returns at once; call ``poll()`` from a timer."""

    def __init__(self, cmd: list[str], cwd: str | os.PathLike | None = None, env: dict | None = None,
                 hang_timeout_s: float = DEFAULT_HANG_TIMEOUT_S, kill_timeout_s: float = DEFAULT_KILL_TIMEOUT_S,
                 expected_asset: str | os.PathLike | None = None, clock=time.monotonic):
        if not cmd or not all(isinstance(a, str) for a in cmd):
            raise TrainerStartError("trainer command must be a non-empty list of strings")
        self.cmd = list(cmd)
        self.cwd = None if cwd is None else os.fspath(cwd)
        self.env = env
        self.hang_timeout_s = float(hang_timeout_s)
        self.kill_timeout_s = float(kill_timeout_s)
        self.expected_asset = None if expected_asset is None else os.fspath(expected_asset)
        self._clock = clock
        self._queue: queue.Queue = queue.Queue()
        self._proc: subprocess.Popen | None = None
        self._threads: list[threading.Thread] = []
        self._tail: deque[str] = deque(maxlen=TAIL_LINES)
        self._state = RunnerState()
        self._started_at = 0.0
        self._last_output = 0.0
        self._stop_reason: str | None = None  # CANCELLED or HUNG once we asked it to stop
        self._exited_at: float | None = None
        self._trainer_eta: tuple[float, float] | None = None  # (eta_s, when it was reported)

    # lifecycle
    def start(self) -> TrainerRunner:
        exe = resolve_interpreter(self.cmd[0])
        argv = [exe, *self.cmd[1:]]
        try:
            self._proc = subprocess.Popen(
                argv, cwd=self.cwd, env=self.env, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                stderr=subprocess.PIPE, text=True, encoding="utf-8", errors="replace", bufsize=1,
                shell=False)
        except OSError as exc:
            raise TrainerStartError(f"cannot start the trainer {exe}: {exc.strerror or exc}") from None
        self._started_at = self._last_output = self._clock()
        for name, stream in (("stdout", self._proc.stdout), ("stderr", self._proc.stderr)):
            t = threading.Thread(target=self._read, args=(name, stream), name=f"nbtf-trainer-{name}", daemon=True)
            t.start()
            self._threads.append(t)
        return self

    @property
    def pid(self) -> int | None:
        return None if self._proc is None else self._proc.pid

    def _read(self, name: str, stream) -> None:
        try:
            for line in stream:
                self._queue.put((name, line.rstrip("\r\n")))
        except (OSError, ValueError):
            pass
        finally:
            self._queue.put((name, None))

    def cancel(self) -> None:
        """Ask the trainer to stop (terminate), kill it after kill_timeout_s; returns at once."""
        self._stop(CANCELLED)

    def _stop(self, reason: str) -> None:
        proc = self._proc
        if proc is None or self._state.finished or self._stop_reason is not None:
            return
        self._stop_reason = reason
        if proc.poll() is not None:
            return
        try:
            proc.terminate()
        except OSError:
            return
        threading.Thread(target=self._reap, args=(proc,), name="nbtf-trainer-reaper", daemon=True).start()

    def _reap(self, proc: subprocess.Popen) -> None:
        try:
            proc.wait(timeout=self.kill_timeout_s)
        except subprocess.TimeoutExpired:
            try:
                proc.kill()
                proc.wait(timeout=self.kill_timeout_s)
            except (OSError, subprocess.TimeoutExpired):
                pass

    # state
    def poll(self) -> RunnerState:
        """Drain the output that arrived, run the watchdog, and return the current state."""
        st = self._state
        if self._proc is None or st.finished:
            return st
        now = self._clock()
        self._drain(now)
        st.elapsed_s = now - self._started_at
        if self._trainer_eta is not None:  # counts down between the trainer's progress lines
            st.eta_s = max(0.0, self._trainer_eta[0] - (now - self._trainer_eta[1]))
        elif st.fraction > 0.02:  # the trainer gave none: estimate from the elapsed time
            st.eta_s = st.elapsed_s * (1.0 - st.fraction) / st.fraction
        if self._stop_reason is None and now - self._last_output > self.hang_timeout_s:
            self._stop(HUNG)
        rc = self._proc.poll()
        if rc is not None:
            if self._exited_at is None:
                self._exited_at = now
            # a child the trainer left behind may hold the pipes open: stop waiting for them after a grace time
            if all(not t.is_alive() for t in self._threads) or now - self._exited_at > PIPE_GRACE_S:
                self._drain(now)
                self._finish(rc)
        st.tail = list(self._tail)
        return st

    def wait(self, timeout_s: float, interval_s: float = 0.05) -> RunnerState:
        """Poll until finished or timeout (for scripts and tests; never call it from the UI)."""
        deadline = time.monotonic() + timeout_s
        st = self.poll()
        while not st.finished and time.monotonic() < deadline:
            time.sleep(interval_s)
            st = self.poll()
        return st

    def _drain(self, now: float) -> None:
        st = self._state
        while True:
            try:
                name, line = self._queue.get_nowait()
            except queue.Empty:
                return
            if line is None:
                continue
            self._last_output = now
            event = parse_line(line) if name == "stderr" else None
            if event is None:
                if line.strip():
                    self._tail.append(line)
                    if line.startswith("error:"):
                        st.error = line[len("error:"):].strip()
                continue
            kind = event.get("event")
            if kind == "progress":
                f = _finite(event.get("fraction"))
                if f is not None:
                    st.fraction = min(1.0, max(0.0, f))
                eta = _finite(event.get("eta_s"))
                self._trainer_eta = None if eta is None else (eta, now)
                loss = _finite(event.get("loss"))
                st.loss = loss if loss is not None else st.loss
                if "psnr_db" in event:   # null at a stage's start: that stage has no figure yet
                    st.psnr_db = _finite(event.get("psnr_db"))
                for key in ("step", "total"):
                    v = event.get(key)
                    if isinstance(v, int):
                        setattr(st, key, v)
                if event.get("message"):
                    st.message = str(event["message"])
            elif kind == "done":
                st.asset = str(event.get("asset")) if event.get("asset") else st.asset
            elif kind == "error" and event.get("message"):
                st.error = str(event["message"])

    def _finish(self, rc: int) -> None:
        st = self._state
        st.returncode = rc
        last = self._tail[-1] if self._tail else ""
        if self._stop_reason == HUNG:
            st.state = HUNG
            st.error = (f"the trainer wrote nothing for {self.hang_timeout_s:g} s and was stopped"
                        + (f" (last output: {last})" if last else ""))
        elif self._stop_reason == CANCELLED:
            st.state = CANCELLED
            st.message = "cancelled"
        elif rc == 0:
            if st.asset is None and self.expected_asset and os.path.exists(self.expected_asset):
                st.asset = self.expected_asset
            if st.asset is None:
                st.state = FAILED
                st.error = "the trainer exited without reporting an asset"
            else:
                st.state = DONE
                st.fraction = 1.0
                st.eta_s = 0.0
                st.message = "done"
        elif rc == EXIT_USER_ERROR and st.error:
            st.state = FAILED
        elif rc < 0:
            st.state = FAILED
            st.error = f"the trainer was killed by signal {-rc}" + (f" (last output: {last})" if last else "")
        else:
            st.state = FAILED
            st.error = f"the trainer crashed (exit status {rc})" + (f": {last}" if last else "")
        for stream in (self._proc.stdout, self._proc.stderr):
            try:
                stream.close()
            except OSError:
                pass
