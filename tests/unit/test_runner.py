"""The trainer process runner (bpy-free), driven by a fake trainer script."""

from __future__ import annotations

import os
import sys
import textwrap
import time

import pytest
from addon_env import submodule

runner = submodule("blender_addon.runner")
presets = submodule("blender_addon.presets")

FAKE_TRAINER = r'''
import json, os, sys, time
mode = os.environ.get("FAKE_MODE", "ok")
args = sys.argv[1:]
out = args[args.index("fit") + 2] if "fit" in args else "out.nbtf"
def emit(**kw):
    print(json.dumps(kw), file=sys.stderr, flush=True)
print("loading source", file=sys.stderr, flush=True)
print("stdout chatter", flush=True)
n = 5
for i in range(n):
    if mode == "crash" and i == 2:
        raise RuntimeError("CUDA exploded at step 2")
    if mode == "usage" and i == 1:
        print("error: crop 0,0,999,999 lies outside the 8 x 8 texture", file=sys.stderr, flush=True)
        sys.exit(2)
    if mode == "hang" and i == 1:
        time.sleep(60)
    emit(event="progress", fraction=(i + 1) / n, step=i + 1, total=n, loss=1.0 / (i + 1), eta_s=n - i - 1,
         psnr_db=20.0 + i if i < n - 1 else None, message="training neural")
    time.sleep(float(os.environ.get("FAKE_STEP_S", "0.02")))
if mode == "noasset":
    sys.exit(0)
os.makedirs(out, exist_ok=True)
emit(event="done", asset=out)
'''


@pytest.fixture
def fake(tmp_path):
    script = tmp_path / "fake_trainer.py"
    script.write_text(FAKE_TRAINER)

    def make(mode="ok", step_s=0.02, **kw):
        env = dict(os.environ, FAKE_MODE=mode, FAKE_STEP_S=str(step_s))
        cmd = [sys.executable, str(script), "fit", "src", str(tmp_path / "x.nbtf")]
        return runner.TrainerRunner(cmd, cwd=tmp_path, env=env, **kw)
    return make


def test_normal_run_reports_progress_and_asset(fake, tmp_path):
    st = fake().start().wait(20)
    assert st.state == runner.DONE, st
    assert st.asset == str(tmp_path / "x.nbtf")
    assert st.fraction == 1.0 and st.eta_s == 0.0
    assert st.loss == pytest.approx(0.2)
    assert st.psnr_db is None          # a stage's first lines have no check yet: no stale figure
    assert st.step == 5 and st.total == 5
    assert "loading source" in st.tail and "stdout chatter" in st.tail
    assert not any(line.startswith("{") for line in st.tail)


def test_progress_is_visible_while_running(fake):
    r = fake(step_s=0.3).start()
    deadline = time.monotonic() + 10
    seen = []
    while time.monotonic() < deadline:
        st = r.poll()
        if st.finished:
            break
        if st.fraction > 0:
            seen.append(st.fraction)
        time.sleep(0.05)
    assert seen and 0 < min(seen) < 1
    assert r.wait(10).state == runner.DONE


def test_crash_mid_run_reports_last_error_line(fake):
    st = fake("crash").start().wait(20)
    assert st.state == runner.FAILED
    assert st.returncode == 1
    assert "crashed (exit status 1)" in st.error
    assert "CUDA exploded at step 2" in st.error
    assert st.fraction == pytest.approx(0.4)


def test_user_error_reports_the_message(fake):
    st = fake("usage").start().wait(20)
    assert st.state == runner.FAILED and st.returncode == 2
    assert st.error == "crop 0,0,999,999 lies outside the 8 x 8 texture"


def test_exit_zero_without_asset_is_a_failure(fake):
    st = fake("noasset").start().wait(20)
    assert st.state == runner.FAILED and "without reporting an asset" in st.error


def test_missing_interpreter(tmp_path):
    missing = str(tmp_path / "no" / "python")
    with pytest.raises(runner.TrainerStartError, match="interpreter not found"):
        runner.TrainerRunner([missing, "-m", "trainer"]).start()
    with pytest.raises(runner.TrainerStartError, match="not on PATH"):
        runner.TrainerRunner(["no-such-python-3.99", "-m", "trainer"]).start()
    notexec = tmp_path / "python"
    notexec.write_text("")
    with pytest.raises(runner.TrainerStartError, match="not executable"):
        runner.TrainerRunner([str(notexec)]).start()


def test_cancel_terminates_without_blocking(fake):
    r = fake(step_s=5).start()
    t0 = time.monotonic()
    while r.poll().fraction == 0 and time.monotonic() - t0 < 10:
        time.sleep(0.02)
    t1 = time.monotonic()
    r.cancel()
    assert time.monotonic() - t1 < 0.5  # cancel() must not wait for the process
    st = r.wait(10)
    assert st.state == runner.CANCELLED
    assert r._proc.poll() is not None


def test_cancel_kills_a_trainer_that_ignores_terminate(tmp_path):
    script = tmp_path / "stubborn.py"
    script.write_text(textwrap.dedent("""
        import signal, sys, time
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        print("ignoring SIGTERM", file=sys.stderr, flush=True)
        time.sleep(60)
    """))
    r = runner.TrainerRunner([sys.executable, str(script)], kill_timeout_s=0.5).start()
    t0 = time.monotonic()
    while not r.poll().tail and time.monotonic() - t0 < 10:
        time.sleep(0.02)
    r.cancel()
    st = r.wait(10)
    assert st.state == runner.CANCELLED
    assert st.returncode is not None and st.returncode < 0


def test_watchdog_stops_a_hung_trainer(fake):
    st = fake("hang", hang_timeout_s=0.7, kill_timeout_s=0.5).start().wait(20)
    assert st.state == runner.HUNG
    assert "wrote nothing for 0.7 s" in st.error


def test_killed_trainer_is_reported(fake):
    r = fake(step_s=5).start()
    while r.poll().fraction == 0:
        time.sleep(0.02)
    r._proc.kill()  # killed from outside (OOM killer, user)
    st = r.wait(10)
    assert st.state == runner.FAILED and "killed by signal" in st.error


def test_parse_line():
    assert runner.parse_line('{"event": "progress", "fraction": 0.5}') == {"event": "progress", "fraction": 0.5}
    assert runner.parse_line("epoch 3 loss 0.1") is None
    assert runner.parse_line("{not json}") is None
    assert runner.parse_line('{"no_event": 1}') is None


def test_non_finite_progress_values_are_ignored(fake, tmp_path):
    r = runner.TrainerRunner([sys.executable, "-c",
                              "import sys; print('{\"event\": \"progress\", \"fraction\": NaN, \"loss\": Infinity}',"
                              " file=sys.stderr)"], expected_asset=tmp_path)
    st = r.start().wait(10)
    assert st.loss is None and st.fraction == 1.0 and st.state == runner.DONE


def resolved(cmd):
    """The FitOptions the trainer makes of a command line (its own parser and preset table)."""
    cli = pytest.importorskip("trainer.commands.cli")
    cli_fit = pytest.importorskip("trainer.commands.cli_fit")
    return cli_fit.options_from_args(cli.build_parser().parse_args(cmd[3:]))


PRESET_FIELDS = ("latent", "layers", "width", "lobe_layers", "lobe_width", "lobe_ramps", "max_steps", "lobe_steps",
                 "max_minutes", "holdout")


def test_fit_command_from_preset():
    p = presets.PRESETS["BALANCED"]
    cmd = runner.fit_command("/opt/py/bin/python", "/data/src.btf", "/out/x.nbtf", p,
                             {"crop": (1, 2, 30, 40), "seed": 7})
    assert cmd[:6] == ["/opt/py/bin/python", "-m", "trainer", "fit", "/data/src.btf", "/out/x.nbtf"]
    assert cmd[cmd.index("--method") + 1] == "neural"
    assert cmd[cmd.index("--preset") + 1] == "balanced" and "--latent" not in cmd   # the trainer holds the preset
    o = resolved(cmd)
    assert {k: getattr(o, k) for k in PRESET_FIELDS} == {k: p[k] for k in PRESET_FIELDS}
    assert cmd[cmd.index("--crop") + 1] == "1,2,30,40"
    assert cmd[cmd.index("--seed") + 1] == "7"
    assert cmd[-1] == "--progress-jsonl"
    assert all(isinstance(a, str) for a in cmd)


def test_psnr_of_the_last_check_while_running(fake):
    r = fake(step_s=0.3).start()
    deadline = time.monotonic() + 10
    seen = set()
    while time.monotonic() < deadline and not r.poll().finished:
        if r.poll().psnr_db is not None:
            seen.add(r.poll().psnr_db)
        time.sleep(0.05)
    assert seen and seen <= {20.0, 21.0, 22.0, 23.0}


def test_fit_command_passes_budgets_and_the_validation_split():
    trainer_cli = pytest.importorskip("trainer.commands.cli_fit")
    assert presets.HOLDOUT == trainer_cli.DEFAULT_HOLDOUT
    for key, p in presets.PRESETS.items():
        o = resolved(runner.fit_command("python3", "s.btf", "o.nbtf", p))
        assert (o.max_steps, o.lobe_steps, o.holdout, o.preset) == (p["max_steps"], p["lobe_steps"], presets.HOLDOUT,
                                                                   key.lower()), key
        pca = runner.fit_command("python3", "s", "o", p, {"method": "pca"})
        assert "--max-steps" not in pca and resolved(pca).holdout == presets.HOLDOUT
    # an option given besides the preset overrides it
    over = runner.fit_command("python3", "s", "o", presets.PRESETS["FAST"], {"max_steps": 50, "latent": 4})
    assert (resolved(over).max_steps, resolved(over).latent, resolved(over).width) == (50, 4, 32)
    with pytest.raises(runner.TrainerStartError, match="max_steps"):
        runner.fit_command("python3", "s", "o", presets.PRESETS["FAST"], {"max_steps": 0})
    with pytest.raises(runner.TrainerStartError, match="holdout"):
        runner.fit_command("python3", "s", "o", presets.PRESETS["FAST"], {"holdout": 1.0})
    cmd = runner.lobes_command("python3", "a.nbtf", "s.btf", max_steps=300)
    assert cmd[cmd.index("--max-steps") + 1] == "300"


def test_fit_command_passes_the_lobe_decoder_of_the_preset():
    p = presets.PRESETS["ACCURATE"]
    cmd = runner.fit_command("python3", "s.btf", "o.nbtf", p)
    o = resolved(cmd)
    assert (o.lobe_layers, o.lobe_width, o.lobe_ramps) == (p["lobe_layers"], p["lobe_width"], p["lobe_ramps"])
    assert "--no-lobes" not in cmd and o.lobes   # the add-on's Train writes closure mode's decoder, as fit does
    assert "--lobe-layers" not in runner.fit_command("python3", "s", "o", p, {"method": "pca"})
    # a dict without a name (not one of the presets) is passed option by option
    custom = {k: p[k] for k in PRESET_FIELDS}
    cmd = runner.fit_command("python3", "s.btf", "o.nbtf", custom)
    assert "--preset" not in cmd and cmd[cmd.index("--lobe-ramps") + 1] == str(p["lobe_ramps"])
    assert {k: getattr(resolved(cmd), k) for k in PRESET_FIELDS} == custom


def test_fit_command_pca_and_errors():
    cmd = runner.fit_command("python3", "a b/src dir", "o.nbtf", presets.PRESETS["FAST"],
                             {"method": "pca", "latent": 4, "progress": False})
    assert "a b/src dir" in cmd  # one argument, no shell quoting needed
    assert "--layers" not in cmd and "--progress-jsonl" not in cmd
    assert cmd[cmd.index("--latent") + 1] == "4"
    with pytest.raises(runner.TrainerStartError):
        runner.fit_command("", "s", "o", presets.PRESETS["FAST"])
    with pytest.raises(runner.TrainerStartError):
        runner.fit_command("python3", "s", "o", presets.PRESETS["FAST"], {"method": "svd"})
    with pytest.raises(runner.TrainerStartError):
        runner.fit_command("python3", "s", "o", presets.PRESETS["FAST"], {"crop": (0, 0, 0, 5)})


def test_eta_is_estimated_when_the_trainer_gives_none(tmp_path):
    code = ("import json, sys, time\n"
            "print(json.dumps({'event': 'progress', 'fraction': 0.25}), file=sys.stderr, flush=True)\n"
            "time.sleep(1.0)\n")
    r = runner.TrainerRunner([sys.executable, "-c", code], expected_asset=tmp_path).start()
    deadline = time.monotonic() + 10
    st = r.poll()
    while st.fraction == 0 and time.monotonic() < deadline:
        time.sleep(0.02)
        st = r.poll()
    time.sleep(0.2)
    st = r.poll()
    assert st.eta_s is not None and st.eta_s > 0  # elapsed * (1 - f) / f
    assert r.wait(10).state == runner.DONE
