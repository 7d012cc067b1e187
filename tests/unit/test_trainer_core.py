"""The numpy core of the trainer imports without torch and scipy (Blender ships neither): every module of
trainer/core/, and of the readers and the generator above it (trainer/formats/, trainer/synth/), which the add-on
imports too."""

from __future__ import annotations

import pathlib
import subprocess
import sys
import textwrap

ROOT = pathlib.Path(__file__).resolve().parents[2]

NUMPY_PACKAGES = ("core", "formats", "synth")


def numpy_modules(root=ROOT) -> tuple[str, ...]:
    """Every module of the numpy subpackages, listed from their folders: a new one is covered as it is added."""
    names = []
    for package in NUMPY_PACKAGES:
        folder = pathlib.Path(root) / "trainer" / package
        names += [f"trainer.{package}" + ("" if p.stem == "__init__" else f".{p.stem}")
                  for p in sorted(folder.glob("*.py"))]
    return tuple(names)


CORE = numpy_modules()

_CHILD = textwrap.dedent("""
    import importlib
    import importlib.abc
    import sys

    BLOCKED = ("torch", "scipy")

    class Block(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] in BLOCKED:
                raise ImportError(f"{{name}} is blocked: the trainer's numpy core must not import it")
            return None

    sys.meta_path.insert(0, Block())
    sys.path.insert(0, {root!r})
    for name in {core!r}:
        importlib.import_module(name)
    loaded = sorted(m for m in sys.modules if m.split(".")[0] in BLOCKED)
    assert not loaded, loaded
    print("ok", len({core!r}))
""")


def core_imports(root=ROOT, core=CORE) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", _CHILD.format(root=str(root), core=tuple(core))],
                          capture_output=True, text=True, timeout=120, cwd=str(root))


def test_the_numpy_core_imports_without_torch_and_scipy():
    proc = core_imports()
    assert proc.returncode == 0, proc.stderr[-4000:]
    assert proc.stdout.strip() == f"ok {len(CORE)}"


def test_the_list_is_the_folders():
    """Every core module is in the list (not a hand-kept one), the moved ones included."""
    core = {p.stem for p in (ROOT / "trainer" / "core").glob("*.py")} - {"__init__"}
    assert {f"trainer.core.{m}" for m in core} <= set(CORE)
    assert {"trainer.core.asset", "trainer.core.interpolate", "trainer.core.focus", "trainer.formats.bonn",
            "trainer.synth.ground_truth"} <= set(CORE)


def test_the_blocker_blocks():
    """The check itself: a core module importing torch at its top makes it fail."""
    proc = subprocess.run([sys.executable, "-c", _CHILD.format(root=str(ROOT), core=("trainer.core.errors",)).replace(
        'importlib.import_module(name)', 'importlib.import_module(name); import torch')],
        capture_output=True, text=True, timeout=120, cwd=str(ROOT))
    assert proc.returncode != 0 and "torch is blocked" in proc.stderr
