"""trainer.core.atomic: a write that fails or is killed (SIGKILL) leaves the old file or folder, never a half one."""

from __future__ import annotations

import os
import pathlib
import signal
import subprocess
import sys
import textwrap
import time

import pytest

from trainer.core import atomic

ROOT = pathlib.Path(__file__).resolve().parents[2]
SIZE = 4 << 20   # bytes per version of the big file
CHUNK = 1 << 16


def _version(path: pathlib.Path):
    """The byte value a whole file was written with, or None if it is not one whole version."""
    data = path.read_bytes()
    if len(data) != SIZE or data.count(data[:1]) != SIZE:
        return None
    return data[0]


def test_write_bytes_and_text(tmp_path):
    p = tmp_path / "a.json"
    assert atomic.atomic_write_text(p, "{}\n") == p and p.read_text() == "{}\n"
    atomic.atomic_write_bytes(p, b"new")
    assert p.read_bytes() == b"new"
    assert sorted(q.name for q in tmp_path.iterdir()) == ["a.json"]
    assert (p.stat().st_mode & 0o777) == 0o666 & ~atomic.umask()  # an ordinary file, not mkstemp's 0600
    with atomic.atomic_file(p, "w") as f:
        f.write("text mode")
    assert p.read_text() == "text mode"
    with pytest.raises(ValueError):
        with atomic.atomic_file(p, "a"):
            pass


def test_exception_inside_the_writer_keeps_the_old_file(tmp_path):
    p = tmp_path / "big.bin"
    atomic.atomic_write_bytes(p, b"old")
    with pytest.raises(RuntimeError, match="boom"):
        with atomic.atomic_file(p) as f:
            f.write(b"x" * 100_000)
            raise RuntimeError("boom")
    assert p.read_bytes() == b"old"
    assert sorted(q.name for q in tmp_path.iterdir()) == ["big.bin"]   # no temporary left
    with pytest.raises(KeyboardInterrupt):
        with atomic.atomic_file(tmp_path / "new.bin") as f:
            f.write(b"half")
            raise KeyboardInterrupt
    assert not (tmp_path / "new.bin").exists() and sorted(q.name for q in tmp_path.iterdir()) == ["big.bin"]


def test_atomic_path_for_a_writer_by_name(tmp_path):
    p = tmp_path / "lib.blend"
    atomic.atomic_write_bytes(p, b"old")
    with pytest.raises(OSError):
        with atomic.atomic_path(p, suffix=".blend") as tmp:
            assert tmp.name.startswith(".lib.blend.tmp-") and tmp.suffix == ".blend"
            tmp.write_bytes(b"half")
            raise OSError("the writer failed")
    assert p.read_bytes() == b"old" and sorted(q.name for q in tmp_path.iterdir()) == ["lib.blend"]
    with atomic.atomic_path(p) as tmp:
        tmp.write_bytes(b"new")
    assert p.read_bytes() == b"new" and sorted(q.name for q in tmp_path.iterdir()) == ["lib.blend"]


def test_exception_inside_atomic_dir_keeps_the_old_folder(tmp_path):
    d = tmp_path / "f.nbtf"
    with atomic.atomic_dir(d) as tmp:
        (tmp / "x").write_text("old")
    with pytest.raises(FileExistsError):
        with atomic.atomic_dir(d):
            pass
    with pytest.raises(RuntimeError):
        with atomic.atomic_dir(d, overwrite=True) as tmp:
            (tmp / "x").write_text("new, half")
            raise RuntimeError("boom")
    assert (d / "x").read_text() == "old" and sorted(q.name for q in tmp_path.iterdir()) == ["f.nbtf"]
    with atomic.atomic_dir(d, overwrite=True) as tmp:
        (tmp / "x").write_text("new")
    assert (d / "x").read_text() == "new" and sorted(q.name for q in tmp_path.iterdir()) == ["f.nbtf"]


def test_a_stale_temporary_is_removed_a_fresh_one_kept(tmp_path):
    p = tmp_path / "a.bin"
    dead, running = tmp_path / ".a.bin.tmp-dead", tmp_path / ".a.bin.tmp-running"
    dead.write_bytes(b"half")
    running.write_bytes(b"half")
    past = time.time() - atomic.STALE_TMP_S - 5
    os.utime(dead, (past, past))
    atomic.atomic_write_bytes(p, b"new")
    assert not dead.exists() and running.exists() and p.read_bytes() == b"new"


_FILE_CHILD = textwrap.dedent("""
    import sys
    sys.path.insert(0, {root!r})
    from trainer.core import atomic
    i = 0
    while True:
        with atomic.atomic_file({path!r}) as f:
            chunk = bytes([i % 200]) * {chunk}
            for _ in range({size} // {chunk}):
                f.write(chunk)
        i += 1
        if i == 1:
            print("wrote", flush=True)
""")

_DIR_CHILD = textwrap.dedent("""
    import sys
    sys.path.insert(0, {root!r})
    from trainer.core import atomic
    i = 0
    while True:
        with atomic.atomic_dir({path!r}, overwrite=True, is_complete=lambda d: (d / "done").is_file()) as tmp:
            for j in range(20):
                (tmp / f"part{{j}}").write_bytes(bytes([i % 200]) * 4096)
            (tmp / "done").write_text(str(i))
        i += 1
        if i == 1:
            print("wrote", flush=True)
""")


def _run_and_kill(script: str, delay: float) -> None:
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "wrote"
        time.sleep(delay)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL


@pytest.mark.parametrize("delay", [0.0, 0.13, 0.37])
def test_sigkill_mid_write_leaves_a_whole_file(tmp_path, delay):
    p = tmp_path / "big.bin"
    atomic.atomic_write_bytes(p, bytes([250]) * SIZE)
    _run_and_kill(_FILE_CHILD.format(root=str(ROOT), path=str(p), size=SIZE, chunk=CHUNK), delay)
    assert _version(p) is not None and _version(p) < 200   # a whole new version, never a half one
    others = [q.name for q in tmp_path.iterdir() if q.name != "big.bin"]
    assert all(n.startswith(".big.bin.tmp-") for n in others)   # only a recognisable temporary, if any
    for n in others:
        past = time.time() - atomic.STALE_TMP_S - 5
        os.utime(tmp_path / n, (past, past))
    atomic.atomic_write_bytes(p, bytes([1]) * SIZE)   # the next writer cleans up the killed one's temporary
    assert sorted(q.name for q in tmp_path.iterdir()) == ["big.bin"] and _version(p) == 1


@pytest.mark.parametrize("delay", [0.0, 0.05, 0.21])
def test_sigkill_mid_folder_write_leaves_a_whole_folder(tmp_path, delay):
    d = tmp_path / "f.nbtf"

    def complete(folder):
        return (folder / "done").is_file()

    with atomic.atomic_dir(d) as tmp:
        (tmp / "done").write_text("old")
    _run_and_kill(_DIR_CHILD.format(root=str(ROOT), path=str(d)), delay)
    atomic.recover_dir(d, complete, stale_s=-1.0)   # what the next writer does first
    assert complete(d) and len(list(d.iterdir())) == 21   # old or new, and whole
    assert sorted(q.name for q in tmp_path.iterdir()) == ["f.nbtf"]


def test_a_kill_between_the_renames_is_recovered(tmp_path):
    d = tmp_path / "f.nbtf"
    with atomic.atomic_dir(d) as tmp:
        (tmp / "done").write_text("old")
    os.replace(d, tmp_path / ".f.nbtf.old-xyz")   # what a kill between the two renames leaves
    with pytest.raises(FileExistsError):   # the next writer first puts the old folder back
        with atomic.atomic_dir(d, is_complete=lambda f: (f / "done").is_file()):
            pass
    assert (d / "done").read_text() == "old" and sorted(q.name for q in tmp_path.iterdir()) == ["f.nbtf"]
