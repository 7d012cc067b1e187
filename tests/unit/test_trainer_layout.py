"""trainer/'s subpackages import along one direction (read from the source with the AST, every import counted:
at the top, inside functions, under TYPE_CHECKING): core <- formats, synth <- fitting <- training <- commands."""

from __future__ import annotations

import ast
import pathlib

ROOT = pathlib.Path(__file__).resolve().parents[2]
TRAINER = ROOT / "trainer"

# subpackage -> the subpackages it may import (itself included)
ALLOWED = {
    "core": {"core"},
    "formats": {"core", "formats"},
    "synth": {"core", "synth"},
    "fitting": {"core", "fitting"},
    "training": {"core", "fitting", "training"},
    "commands": {"core", "formats", "synth", "fitting", "training", "commands"},
}
# the modules at trainer/'s top and what they may import: the package and its identity stay light
TOP = {"__init__": set(), "identity": set(), "__main__": {"commands"}}


def imported_subpackages(path: pathlib.Path, trainer: pathlib.Path = TRAINER) -> set[str]:
    """The trainer subpackages the module at path imports (``trainer.X`` and relative forms alike)."""
    package = ["trainer", *path.parent.relative_to(trainer).parts]
    found = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
        if isinstance(node, ast.Import):
            targets = [alias.name.split(".") for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[:len(package) - node.level + 1] + (node.module.split(".") if node.module else [])
            else:
                base = (node.module or "").split(".")
            # ``from trainer import x`` / ``from .. import x``: x may be a subpackage
            targets = [base + [alias.name] for alias in node.names] if base == ["trainer"] else [base]
        else:
            continue
        found |= {t[1] for t in targets if len(t) >= 2 and t[0] == "trainer"}
    return found


def violations(trainer: pathlib.Path = TRAINER) -> list[str]:
    out = []
    for path in sorted(trainer.rglob("*.py")):
        rel = path.relative_to(trainer)
        if len(rel.parts) == 1:
            allowed = TOP.get(path.stem)
            if allowed is None:
                out.append(f"trainer/{rel}: a flat module; it belongs in a subpackage ({', '.join(ALLOWED)})")
                continue
        else:
            allowed = ALLOWED.get(rel.parts[0])
            if allowed is None:
                out.append(f"trainer/{rel}: subpackage {rel.parts[0]!r} has no place in ALLOWED")
                continue
        subpackages = {name for name in imported_subpackages(path, trainer) if (trainer / name).is_dir()}
        for name in sorted(subpackages - allowed):
            out.append(f"trainer/{rel} imports trainer.{name}")
    return out


def test_subpackages_import_along_the_dependency_line():
    assert violations() == []


def test_the_layout_is_the_expected_one():
    assert {p.name for p in TRAINER.iterdir() if p.is_dir() and (p / "__init__.py").is_file()} == set(ALLOWED)
    assert (TRAINER / "core" / "asset.py").is_file() and (TRAINER / "commands" / "cli.py").is_file()


def _write(root: pathlib.Path, files: dict[str, str]) -> pathlib.Path:
    trainer = root / "trainer"
    for rel, text in files.items():
        (trainer / rel).parent.mkdir(parents=True, exist_ok=True)
        (trainer / rel).write_text(text, encoding="utf-8")
    for package in ALLOWED:
        (trainer / package).mkdir(exist_ok=True)
        (trainer / package / "__init__.py").touch()
    return trainer


def test_the_check_sees_each_import_form(tmp_path):
    """The checker itself: a core module reaching up, in every spelling, is reported; allowed ones are not."""
    trainer = _write(tmp_path, {
        "__init__.py": "",
        "core/a.py": "from ..commands import cli\n",
        "core/b.py": "def f():\n    from ..training.models import Decoder\n",
        "core/c.py": "import trainer.fitting.pca\n",
        "core/d.py": "from trainer import commands\n",
        "core/ok.py": "from . import a\nfrom .. import __version__\nfrom .a import x\nimport numpy\n",
        "fitting/e.py": "import typing\nif typing.TYPE_CHECKING:\n    from trainer.training import neural\n",
        "fitting/ok.py": "from ..core import asset\n",
        "training/ok.py": "from ..fitting import pca\nfrom ..core.errors import UsageError\n",
        "commands/ok.py": "from ..training import neural\nfrom ..formats import open_btf\n",
        "flat.py": "",
    })
    assert violations(trainer) == [
        "trainer/core/a.py imports trainer.commands",
        "trainer/core/b.py imports trainer.training",
        "trainer/core/c.py imports trainer.fitting",
        "trainer/core/d.py imports trainer.commands",
        "trainer/fitting/e.py imports trainer.training",
        "trainer/flat.py: a flat module; it belongs in a subpackage (core, formats, synth, fitting, training, "
        "commands)",
    ]
