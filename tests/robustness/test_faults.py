"""Faults: kill -9 of the trainer (resume from the checkpoint), kill -9 during write_asset, and the add-on's
runner facing a killed and a hung real trainer. The long version is benchmarks/bench_faults.py (>= 10 kills),
which imports the drivers from here.

Trainer under test: ``python -m trainer fit SRC OUT --method neural --checkpoint CK --seed S`` with a step
budget. The CLI has no ``--max-steps`` / ``--checkpoint-every`` flags (only ``--max-minutes``, a time
budget whose cosine schedule is projected from the measured speed, hence not reproducible), so the driver
``FIT_DRIVER`` runs exactly the CLI's code path (``cli_fit.fit_asset`` then ``write_asset``) with
``NeuralConfig.max_steps`` and ``checkpoint_every_s`` set; ``test_cli_fit_with_checkpoint_resumes`` checks
the real CLI command resumes from a checkpoint too.

What is reproducible: with ``max_steps`` and one torch thread, a run resumed from a checkpoint redoes the
steps since that checkpoint with the same RNG stream, Adam state and weights, so the final latents and
decoder are *bitwise* equal to an uninterrupted run (measured: max |difference| = 0). The tolerance stated
(and asserted) is ``RESUME_ATOL`` = 1e-5 absolute on latents and weights, for machines whose BLAS is not
bitwise deterministic run to run. Not reproducible: wall-clock fields (seconds, samples/s) and with
``--max-minutes`` budgets the step count itself.
"""

from __future__ import annotations

import json
import math
import os
import pathlib
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

ROOT = pathlib.Path(__file__).resolve().parents[2]
RESUME_ATOL = 1e-5

def run_fit(src, out, ck, seed: int, steps: int) -> dict:
    """The fit under test: the CLI's ``fit_asset`` + ``write_asset`` with a step budget and frequent checkpoints."""
    from trainer.commands.cli_fit import FitOptions, fit_asset
    from trainer.core.asset import write_asset
    from trainer.formats import open_btf
    opts = FitOptions(latent=4, layers=2, width=24, seed=seed, checkpoint=str(ck), quiet=True, max_minutes=60.0,
                      neural={"max_steps": steps, "checkpoint_every_s": 0.25, "progress": False, "threads": 1,
                              "batch_size": 1024, "warmup_steps": 20, "lr": 1e-2, "early_stopping_patience": None,
                              "precision": "fp32"},
                      lobe={"max_steps": 100})   # the lobe fit (not checkpointed, redone after a kill) stays short
    asset = fit_asset(open_btf(src), "neural", opts)
    write_asset(asset, out, overwrite=True)   # a kill after the write, before exiting: the rerun replaces it
    fit = asset.manifest["training"]["fit"]
    return {"steps": fit["steps"], "resumed": fit["resumed"], "seconds": fit["seconds"]}


FIT_DRIVER = """import json, sys
from test_faults import run_fit
print(json.dumps(run_fit(sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4]), int(sys.argv[5]))), flush=True)
"""


def env() -> dict:
    return dict(os.environ, OMP_NUM_THREADS="1", NBTF_NUM_THREADS="1",
                PYTHONPATH=os.pathsep.join([str(ROOT), str(ROOT / "tests"), str(ROOT / "tests" / "robustness")]))


def make_source(folder: pathlib.Path, h: int = 6, w: int = 6, seed: int = 0) -> pathlib.Path:
    """A tiny image-folder BTF (EXR) with a smooth, learnable signal."""
    from trainer.core.dataset import DatasetInfo, DenseDataset
    from trainer.core.sampling import parse_spec
    from trainer.formats import write_btf
    s = parse_spec("grid:4,3")
    rng = np.random.default_rng(seed)
    alb = rng.uniform(0.1, 0.8, (h, w, 1, 3))
    cos = np.cos(s.light_theta)[None, None, :, None]
    vals = (alb * (0.3 + cos) * (1 + 0.2 * np.sin(s.view_phi))[None, None, :, None]).astype(np.float32)
    return write_btf(DenseDataset(vals, s, DatasetInfo(cosine_included=True)), folder, "images")


def write_driver(tmp: pathlib.Path) -> pathlib.Path:
    p = tmp / "fit_driver.py"
    p.write_text(FIT_DRIVER)
    return p


def fit_in_process(src, out, ck, seed, steps) -> dict:
    """``run_fit`` in this process (one torch thread, restored afterwards): the uninterrupted reference."""
    import torch
    before = torch.get_num_threads()
    try:
        return run_fit(src, out, ck, seed, steps)
    finally:
        torch.set_num_threads(before)


def fit_once(driver, src, out, ck, seed, steps, timeout=600) -> dict:
    r = subprocess.run([sys.executable, str(driver), str(src), str(out), str(ck), str(seed), str(steps)],
                       capture_output=True, text=True, env=env(), cwd=ROOT, timeout=timeout)
    assert r.returncode == 0, r.stderr[-3000:]
    return json.loads(r.stdout.strip().splitlines()[-1])


def _mtime(p) -> float | None:
    try:
        return os.stat(p).st_mtime_ns
    except FileNotFoundError:
        return None


def fit_with_kills(driver, src, out, ck, seed, steps, kills: int, rng, max_delay=2.0, blind_fraction=0.0,
                   log=None) -> dict:
    """Start the fit and kill -9 it, ``kills`` times, resuming each time from the checkpoint; then let it
    finish. A kill comes a random 0..max_delay s after the new process has written a checkpoint (so every
    run makes progress), or with probability ``blind_fraction`` at a random time from the start (during
    imports, reading, or training). Only kills that hit a running process count."""
    done_kills, steps_at_kill, blind = 0, [], 0
    for _ in range(20 * kills + 10):
        before = _mtime(ck)
        proc = subprocess.Popen([sys.executable, str(driver), str(src), str(out), str(ck), str(seed), str(steps)],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env(), cwd=ROOT)
        if done_kills < kills:
            is_blind = rng.random() < blind_fraction
            if not is_blind:   # wait for this process's first checkpoint
                while proc.poll() is None and _mtime(ck) == before:
                    time.sleep(0.01)
            delay = float(rng.uniform(0.0, max_delay if not is_blind else 3 * max_delay))
            try:
                proc.wait(timeout=delay)
            except subprocess.TimeoutExpired:
                os.kill(proc.pid, signal.SIGKILL)
                proc.wait()
                proc.stdout.close()
                proc.stderr.close()
                done_kills += 1
                blind += int(is_blind)
                step = _checkpoint_step(ck)
                steps_at_kill.append(step)
                if log:
                    log(f"kill {done_kills}{' (blind)' if is_blind else ''} {delay:.2f} s in: "
                        f"checkpoint at step {step}")
                continue
        out_s, err_s = proc.communicate(timeout=600)
        if proc.returncode != 0:
            raise RuntimeError(f"fit failed (rc {proc.returncode}): {err_s[-3000:]}")
        if not out.exists():
            raise RuntimeError("fit exited 0 without an asset")
        res = json.loads(out_s.strip().splitlines()[-1])
        res.update(kills=done_kills, blind_kills=blind, checkpoint_steps_at_kills=steps_at_kill)
        return res
    raise RuntimeError("too many attempts")


def _checkpoint_step(ck) -> int | None:
    if not pathlib.Path(ck).exists():
        return None
    import torch
    try:
        return int(torch.load(ck, map_location="cpu", weights_only=True)["step"])
    except Exception:  # noqa: BLE001 (a half-written checkpoint would show here: it must never happen)
        return -1


def compare_assets(a_path, b_path) -> dict:
    from trainer.core.asset import read_asset
    a, b = read_asset(a_path), read_asset(b_path)
    d_lat = float(np.max(np.abs(a.latents - b.latents)))
    d_w = max(float(np.max(np.abs(wa - wb))) for wa, wb in zip(a.decoder.weights + a.decoder.biases,
                                                                b.decoder.weights + b.decoder.biases))
    return {"max_abs_latents": d_lat, "max_abs_weights": d_w,
            "steps": (a.manifest["training"]["fit"]["steps"], b.manifest["training"]["fit"]["steps"])}


# -- trainer kill -9 and resume ------------------------------------------------------------------------
@pytest.fixture(scope="module")
def source(tmp_path_factory):
    return make_source(tmp_path_factory.mktemp("faults") / "src")


def _steps_lasting(source, tmp_path, seconds: float, least: int = 900) -> int:
    """A step budget (at least ``least``, in hundreds) whose fit trains for about ``seconds`` on this machine,
    from a 300-step probe: the kills must land mid-training however fast the machine is (at a fixed 900 steps
    a fast one finished training within the kill delay, and both kills hit the final checkpoint)."""
    probe = fit_in_process(source, tmp_path / "probe.nbtf", tmp_path / "probe.ckpt", seed=3, steps=300)
    per_step = max(probe["seconds"], 1e-3) / 300
    return int(min(max(least, 100 * math.ceil(seconds / per_step / 100)), 20_000))


def test_kill9_and_resume_matches_uninterrupted_run(tmp_path, source):
    pytest.importorskip("torch")
    driver = write_driver(tmp_path)
    steps = _steps_lasting(source, tmp_path, 3.0)   # the kills come 0..0.7 s after each run's first checkpoint
    ref = tmp_path / "ref.nbtf"
    fit_in_process(source, ref, tmp_path / "ref.ckpt", seed=3, steps=steps)
    out = tmp_path / "killed.nbtf"
    ck = tmp_path / "killed.ckpt"
    res = fit_with_kills(driver, source, out, ck, seed=3, steps=steps, kills=2, rng=np.random.default_rng(5),
                         max_delay=0.7)
    assert res["kills"] == 2 and res["resumed"]
    assert -1 not in res["checkpoint_steps_at_kills"]          # a checkpoint is never half written
    print("checkpoint steps at the kills:", res["checkpoint_steps_at_kills"])
    assert any(0 < s < steps for s in res["checkpoint_steps_at_kills"] if s is not None), res  # mid-training
    cmp = compare_assets(ref, out)
    assert cmp["steps"] == (steps, steps)
    assert cmp["max_abs_latents"] <= RESUME_ATOL and cmp["max_abs_weights"] <= RESUME_ATOL, cmp


def test_cli_fit_with_checkpoint_resumes(tmp_path, source):
    """The real CLI resumes from a checkpoint: one is made here with the CLI's own defaults (only
    max_steps differs, which a resume may change), then ``fit --checkpoint`` continues from it."""
    torch = pytest.importorskip("torch")
    from trainer.commands.cli_fit import FitOptions, fit_asset
    from trainer.formats import open_btf
    from trainer.training.neural import NeuralConfig
    ck = tmp_path / "cli.ckpt"
    before = torch.get_num_threads()
    try:
        fit_asset(open_btf(source), "neural", FitOptions(latent=2, layers=1, width=8, seed=1, checkpoint=str(ck),
                                                        max_minutes=0.5, quiet=True,
                                                        neural={"max_steps": 5, "progress": False}))
    finally:
        torch.set_num_threads(before)
    assert ck.exists() and _checkpoint_step(ck) == 5
    cmd = [sys.executable, "-m", "trainer", "fit", str(source), str(tmp_path / "b.nbtf"), "--method", "neural",
           "--latent", "2", "--layers", "1", "--width", "8", "--max-minutes", "0.04", "--seed", "1",
           "--checkpoint", str(ck)]
    assert NeuralConfig().max_minutes > 0
    r = subprocess.run(cmd, capture_output=True, text=True, env=env(), cwd=ROOT, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    from trainer.core.asset import read_asset
    fit = read_asset(tmp_path / "b.nbtf").manifest["training"]["fit"]
    assert fit["resumed"] is True and fit["steps"] >= 5


# -- kill -9 during write_asset -------------------------------------------------------------------------
WRITE_DRIVER = r'''
import sys, numpy as np
from trainer.core.asset import Asset, write_asset
from trainer.core.decoder import DecoderWeights
from trainer.core.preprocess import Whitening
from trainer.core.sampling import parse_spec
dest, size, seed, overwrite = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4] == "1"
rng = np.random.default_rng(seed)
k = 12
ws = [rng.normal(0, 0.3, (16, k + 4)).astype(np.float32), rng.normal(0, 0.3, (3, 16)).astype(np.float32)]
bs = [np.zeros(16, np.float32), np.zeros(3, np.float32)]
lat = np.full((size, size, k), float(seed), np.float32) + rng.normal(0, 1, (size, size, k)).astype(np.float32)
wh = Whitening(rng.normal(-2, 1, (size, size, 3)).astype(np.float32),
               rng.uniform(0.2, 1, (size, size, 3)).astype(np.float32))
a = Asset(name=f"big{seed}", method="neural", height=size, width=size, sampling=parse_spec("grid:3,2"),
          cosine_included=True, texel_size_mm=None, whitening=wh, latents=lat, decoder=DecoderWeights(k, ws, bs))
print("writing", flush=True)
write_asset(a, dest, overwrite=overwrite, half=False)
print("written", flush=True)
'''


def _seed_of(a) -> int:
    """The driver's seed, read back from an asset it wrote (latents = seed + N(0, 1))."""
    return int(round(float(np.median(a.latents))))


def _leftovers(tmp: pathlib.Path, kind: str) -> list[pathlib.Path]:
    return sorted(tmp.glob(f".big.nbtf.{kind}-*"))


def kill_during_write(tmp: pathlib.Path, n: int, size: int, rng, overwrite: bool = False, log=None) -> dict:
    """Kill a process writing a large asset at random times after it starts writing, and check the
    contract of docs/asset-format.md ("Atomic writing") after every kill:

    * ``NAME`` is absent or reads back completely: the new asset, or (overwrite) the previous one;
    * with ``overwrite=True`` the previous asset is never lost: either ``NAME`` reads back (old or new)
      or ``NAME`` is absent and ``.NAME.old-*`` holds the previous asset, which ``recover_leftovers``
      (run by the next write) puts back -- checked here by calling it;
    * a kill leaves at most one new ``.NAME.tmp-*`` folder, a write that finished leaves none, and
      nothing else appears beside the destination.
    """
    from trainer.core.asset import read_asset, recover_leftovers
    from trainer.core.errors import AssetError
    driver = tmp / "write_driver.py"
    driver.write_text(WRITE_DRIVER)
    dest = tmp / "big.nbtf"
    stats = {"kills": 0, "absent": 0, "complete_new": 0, "complete_old": 0, "finished": 0, "leftover_tmp": 0,
             "absent_after_overwrite": 0, "recovered_old": 0}
    # time one complete write first, to spread the kills over it
    proc = subprocess.Popen([sys.executable, str(driver), str(tmp / "timing.nbtf"), str(size), "0", "0"],
                            stdout=subprocess.PIPE, text=True, env=env(), cwd=ROOT)
    assert proc.stdout.readline().strip() == "writing"
    t0 = time.perf_counter()
    assert proc.stdout.readline().strip() == "written"
    total = time.perf_counter() - t0          # write_asset alone
    proc.wait()
    expected_names = {driver.name, "timing.nbtf", dest.name}
    if overwrite:   # one overwrite that is not killed: the new asset in, nothing left beside it
        for s_, flag in ((99, "0"), (98, "1")):
            r = subprocess.run([sys.executable, str(driver), str(dest), str(size), str(s_), flag],
                               capture_output=True, text=True, env=env(), cwd=ROOT, timeout=300)
            assert r.returncode == 0, r.stderr
        assert _seed_of(read_asset(dest)) == 98
        assert not _leftovers(tmp, "tmp") and not _leftovers(tmp, "old"), "a finished overwrite left folders"
    for i in range(n):
        seed = i + 1
        if overwrite and not dest.exists():   # a complete previous asset to overwrite
            r = subprocess.run([sys.executable, str(driver), str(dest), str(size), str(100 + i), "0"],
                               capture_output=True, text=True, env=env(), cwd=ROOT, timeout=300)
            assert r.returncode == 0, r.stderr
        previous = _seed_of(read_asset(dest)) if overwrite else None
        tmps_before = set(_leftovers(tmp, "tmp"))
        proc = subprocess.Popen([sys.executable, str(driver), str(dest), str(size), str(seed),
                                 "1" if overwrite else "0"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                text=True, env=env(), cwd=ROOT)
        assert proc.stdout.readline().strip() == "writing"      # the arrays are built; write_asset starts now
        t_start = time.perf_counter()
        time.sleep(float(rng.uniform(0.0, total * 1.1)))
        finished = proc.poll() is not None
        if not finished:
            os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        err = proc.stderr.read()
        proc.stdout.close()
        proc.stderr.close()
        elapsed = time.perf_counter() - t_start
        what = f"kill {i + 1} after {elapsed:.3f} s" if not finished else f"write {i + 1} (finished)"
        stats["finished" if finished else "kills"] += 1
        if finished:
            assert proc.returncode == 0, err[-2000:]
        # nothing but the destination and the writer's hidden folders beside it
        stray = [p.name for p in tmp.iterdir() if p.name not in expected_names
                 and not p.name.startswith((".big.nbtf.tmp-", ".big.nbtf.old-"))]
        assert not stray, f"{what} left {stray}"
        new_tmps = set(_leftovers(tmp, "tmp")) - tmps_before
        assert len(new_tmps) <= (0 if finished else 1), f"{what} left temp folders {sorted(new_tmps)}"
        olds = _leftovers(tmp, "old")
        assert not (finished and olds), f"{what} left the moved-aside asset {olds}"
        assert len(olds) <= 1, f"{what}: {olds}"
        if not dest.exists():
            stats["absent"] += 1
            if overwrite:
                # documented: between moving the old asset aside and the new one in, NAME is absent and
                # .NAME.old-* holds the previous asset; the next write puts it back
                stats["absent_after_overwrite"] += 1
                assert olds, f"{what}: the previous asset is gone (no {dest.name}, no .{dest.name}.old-*)"
                recover_leftovers(dest)
                assert dest.exists(), f"{what}: recover_leftovers did not put the previous asset back"
                stats["recovered_old"] += 1
        if dest.exists():
            try:
                a = read_asset(dest)
            except AssetError as exc:
                raise AssertionError(f"{what} left a half asset: {exc}") from None
            got = _seed_of(a)
            assert a.latents.shape == (size, size, 12)
            if got == seed:
                stats["complete_new"] += 1
            else:
                assert overwrite, f"{what}: a new destination holds another write's asset ({got})"
                assert got == previous, f"{what}: holds asset {got}, neither the new {seed} nor the old {previous}"
                stats["complete_old"] += 1
            if not overwrite:
                import shutil
                shutil.rmtree(dest)
        stats["leftover_tmp"] = len(_leftovers(tmp, "tmp"))
        if log:
            log(f"write {what}: {'present' if dest.exists() else 'absent'}")
    stats["write_seconds"] = total
    return stats


def _check_cleanup(tmp: pathlib.Path, monkeypatch, overwrite: bool) -> None:
    """What the kills left, the next write's ``recover_leftovers`` removes once it is stale; the asset stays."""
    import trainer.core.asset as asset_mod
    import trainer.core.asset_io as asset_io
    monkeypatch.setattr(asset_io, "STALE_TMP_SECONDS", -1.0)   # every temp folder counts as stale now
    asset_mod.recover_leftovers(tmp / "big.nbtf")
    assert not _leftovers(tmp, "tmp") and not _leftovers(tmp, "old")
    if overwrite:
        asset_mod.read_asset(tmp / "big.nbtf")


def test_kill_during_write_asset_never_leaves_a_half_asset(tmp_path, monkeypatch):
    stats = kill_during_write(tmp_path, n=6, size=256, rng=np.random.default_rng(0))
    assert stats["kills"] + stats["finished"] == 6
    assert stats["kills"] >= 3
    assert stats["complete_old"] == 0 and stats["leftover_tmp"] <= stats["kills"]
    _check_cleanup(tmp_path, monkeypatch, overwrite=False)


def test_kill_during_overwrite_keeps_old_or_new(tmp_path, monkeypatch):
    """With ``overwrite=True`` every kill leaves the old or the new asset readable (after the recovery the
    next write does); a writer that deletes the old asset before the new one is in fails here."""
    stats = kill_during_write(tmp_path, n=4, size=256, rng=np.random.default_rng(1), overwrite=True)
    assert stats["kills"] >= 2
    assert stats["complete_new"] + stats["complete_old"] == 4    # after recovery: always one of the two
    assert stats["leftover_tmp"] <= stats["kills"]
    _check_cleanup(tmp_path, monkeypatch, overwrite=True)


# -- the add-on's runner against a real trainer ------------------------------------------------------------
def _runner_module():
    from addon_env import submodule
    return submodule("blender_addon.runner")


def _start_real_trainer(runner, tmp_path, source, **kw):
    preset = {"latent": 2, "layers": 1, "width": 8, "max_minutes": 5.0}
    cmd = runner.fit_command(sys.executable, source, tmp_path / "r.nbtf", preset, {"method": "neural"})
    return runner.TrainerRunner(cmd, cwd=ROOT, env=env(), expected_asset=tmp_path / "r.nbtf", **kw).start()


def _wait_for_progress(r, timeout=120):
    deadline = time.monotonic() + timeout
    st = r.poll()
    while st.step is None and not st.finished and time.monotonic() < deadline:
        time.sleep(0.05)
        st = r.poll()
    assert st.step is not None and not st.finished, st
    return st


def test_runner_reports_a_killed_and_a_hung_trainer(tmp_path, source):
    """Two real trainers at once (one startup's wait): one is killed with SIGKILL, the other stopped with
    SIGSTOP (alive but silent: a hang). The runner reports FAILED "killed by signal 9" for the first, and
    for the second HUNG after hang_timeout_s, terminates it and kills it after kill_timeout_s."""
    pytest.importorskip("torch")
    runner = _runner_module()
    (tmp_path / "k").mkdir()
    (tmp_path / "h").mkdir()
    killed = _start_real_trainer(runner, tmp_path / "k", source)
    hung = _start_real_trainer(runner, tmp_path / "h", source, kill_timeout_s=1.0)
    try:
        _check_killed_and_hung(runner, killed, hung, tmp_path)
    finally:
        for r in (killed, hung):   # never leave a (stopped) trainer behind, whatever failed
            try:
                os.kill(r.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass


def _check_killed_and_hung(runner, killed, hung, tmp_path):
    _wait_for_progress(killed)
    _wait_for_progress(hung)

    os.kill(killed.pid, signal.SIGKILL)
    hung.hang_timeout_s = 1.5             # after the (silent) imports: a short watchdog for the test
    pid = hung.pid
    os.kill(pid, signal.SIGSTOP)
    t0 = time.monotonic()

    st = killed.wait(20)
    assert st.finished and st.state == runner.FAILED, st
    assert "killed by signal 9" in st.error
    assert not (tmp_path / "k" / "r.nbtf").exists()
    assert killed.poll() is st   # stays finished

    st = hung.wait(30)
    assert st.state == runner.HUNG, st
    assert "wrote nothing for 1.5 s" in st.error
    assert time.monotonic() - t0 < 15
    # the stopped process was terminated, then killed after kill_timeout_s: it is gone
    deadline = time.monotonic() + 10
    state = "alive"
    while time.monotonic() < deadline:
        try:
            with open(f"/proc/{pid}/stat") as f:
                state = f.read().split()[2]
        except FileNotFoundError:
            state = "gone"
        if state in ("Z", "gone"):
            break
        time.sleep(0.1)
    assert state in ("Z", "gone"), f"trainer {pid} still alive ({state})"
