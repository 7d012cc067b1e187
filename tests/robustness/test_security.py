"""Security: no unsafe deserialization or shells in the code, asset files confined, manifests validated,
hostile names never reach generated OSL or Blender data raw.

The code scan parses every ``.py`` file of the repository (not .venv) with ``ast``, resolves import aliases,
from-imports and ``getattr`` with constant names, and looks at references and calls (docs/reliability.md, 5),
so text inside strings and comments (like this docstring) does not count.
"""

from __future__ import annotations

import ast
import copy
import importlib
import json
import os
import pathlib
import re
import shutil

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from trainer.core.asset import MANIFEST, Asset, read_asset, write_asset
from trainer.core.decoder import DecoderWeights
from trainer.core.errors import AssetError
from trainer.core.preprocess import Whitening
from trainer.core.sampling import parse_spec

ROOT = pathlib.Path(__file__).resolve().parents[2]
SKIP_DIRS = {".venv", ".git", "build", "dist", "__pycache__", "demo_out", "node_modules"}


# -- code scans ------------------------------------------------------------------------------------
def _sources() -> list[pathlib.Path]:
    out = []
    for dirpath, dirnames, filenames in os.walk(ROOT):
        dirnames[:] = [d for d in dirnames if d not in SKIP_DIRS and not d.startswith(".")]
        out += [pathlib.Path(dirpath) / f for f in filenames if f.endswith(".py")]
    return sorted(out)


def _kw(call: ast.Call, name: str):
    for k in call.keywords:
        if k.arg == name:
            return k.value
    return None


def _is_true(node) -> bool:
    return isinstance(node, ast.Constant) and node.value is True


# Modules whose loaders run code from the data they read: importing them at all is a violation.
PICKLE_MODULES = {"pickle", "cPickle", "_pickle", "dill", "shelve", "marshal", "cloudpickle", "joblib"}
# Functions that are unsafe whatever their arguments: any reference to them (called or not) is a violation.
ALWAYS_UNSAFE = {"os.system": "runs a shell", "os.popen": "runs a shell", "subprocess.getoutput": "runs a shell",
                 "subprocess.getstatusoutput": "runs a shell", "pty.spawn": "replaces the process",
                 "os.posix_spawn": "replaces the process", "os.posix_spawnp": "replaces the process",
                 "builtins.eval": "builtin eval", "builtins.exec": "builtin exec"}
ALWAYS_UNSAFE_PREFIXES = {"os.exec": "replaces the process", "os.spawn": "replaces the process"}
# Functions safe only with the right arguments: checked where called; a reference to them that is not a
# direct call (``f = torch.load``, ``getattr(torch, "load")``) hides the arguments and is a violation.
CHECKED_CALLS = {"torch.load", "torch.serialization.load", "numpy.load", "yaml.load"}
SUBPROCESS_CALLS = {"run", "Popen", "call", "check_call", "check_output"}


def _unsafe(qualified: str) -> str | None:
    """Why the fully qualified name ``qualified`` may never be referenced, or None."""
    if qualified.split(".")[0] in PICKLE_MODULES:
        return "unpickles"
    if qualified in ALWAYS_UNSAFE:
        return ALWAYS_UNSAFE[qualified]
    for prefix, why in ALWAYS_UNSAFE_PREFIXES.items():
        if qualified.startswith(prefix):
            return why
    return None


class _Scanner(ast.NodeVisitor):
    """Resolves every name to what it was imported as, then checks references and calls.

    Resolution: ``import torch as T`` binds ``T`` -> ``torch``; ``import os.path`` binds ``os`` -> ``os``;
    ``from torch import load as L`` binds ``L`` -> ``torch.load``; the builtins ``eval``/``exec``/
    ``getattr``/``__import__`` resolve to ``builtins.*`` unless the module rebinds them. An expression
    resolves when it is such a name followed by attributes (``T.serialization.load``), ``getattr(X, "a")``
    with a constant string (-> ``X.a``), or ``__import__("m")`` / ``importlib.import_module("m")`` with a
    constant string (-> ``m``). Bindings are per module, not per scope (an over-approximation).
    """

    BUILTINS = {"eval", "exec", "getattr", "__import__"}

    def __init__(self, rel):
        self.rel = rel
        self.aliases: dict[str, str] = {}
        self.found: list[str] = []

    def report(self, node, what: str) -> None:
        self.found.append(f"{self.rel}:{getattr(node, 'lineno', 0)}: {what}")

    # -- bindings ---------------------------------------------------------------------------------
    def collect(self, tree) -> None:
        rebound = set()
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                for a in node.names:
                    if a.asname:
                        self.aliases[a.asname] = a.name
                    else:
                        top = a.name.split(".")[0]
                        self.aliases[top] = top
            elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
                for a in node.names:
                    if a.name != "*":
                        self.aliases[a.asname or a.name] = f"{node.module}.{a.name}"
            elif isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                rebound.add(node.name)
            elif isinstance(node, ast.Name) and isinstance(node.ctx, ast.Store):
                rebound.add(node.id)
        for b in self.BUILTINS - rebound - set(self.aliases):
            self.aliases[b] = f"builtins.{b}"

    def resolve(self, node) -> str | None:
        """The fully qualified name ``node`` refers to, or None."""
        if isinstance(node, ast.Name):   # a name never imported stands for itself (``torch`` -> ``torch``)
            return self.aliases.get(node.id, node.id)
        if isinstance(node, ast.Attribute):
            base = self.resolve(node.value)
            return f"{base}.{node.attr}" if base else None
        if isinstance(node, ast.Call):
            f = self.resolve(node.func)
            const = (node.args[1] if f == "builtins.getattr" and len(node.args) >= 2 else
                     node.args[0] if f in ("builtins.__import__", "importlib.import_module") and node.args else None)
            if not (isinstance(const, ast.Constant) and isinstance(const.value, str)):
                return None
            if f == "builtins.getattr":
                base = self.resolve(node.args[0])
                return f"{base}.{const.value}" if base else None
            return const.value
        return None

    # -- checks -----------------------------------------------------------------------------------
    def visit_Import(self, node):
        for a in node.names:
            if a.name.split(".")[0] in PICKLE_MODULES:
                self.report(node, f"imports {a.name}")

    def visit_ImportFrom(self, node):
        mod = node.module or ""
        if not node.level and mod.split(".")[0] in PICKLE_MODULES:
            self.report(node, f"imports from {mod}")
        for a in node.names:
            q = f"{mod}.{a.name}"
            if not node.level and a.name == "*" and mod.split(".")[0] in {"os", "subprocess", "pty", "torch",
                                                                          "numpy", "yaml", "builtins"}:
                self.report(node, f"from {mod} import * (hides what is called)")
            elif not node.level and _unsafe(q):
                self.report(node, f"imports {q} ({_unsafe(q)})")

    def _reference(self, node, qualified: str, called: bool) -> None:
        why = _unsafe(qualified)
        if why:
            self.report(node, f"{qualified} ({why})")
        elif qualified in CHECKED_CALLS and not called:
            self.report(node, f"{qualified} referenced, not called: its arguments cannot be checked")

    def visit_Name(self, node):
        q = self.resolve(node)
        if q and isinstance(node.ctx, ast.Load):
            self._reference(node, q, called=False)

    def visit_Attribute(self, node):
        q = self.resolve(node)
        if q and isinstance(node.ctx, ast.Load):
            self._reference(node, q, called=False)
        else:
            self.generic_visit(node)

    def visit_Call(self, node):
        q = self.resolve(node.func)
        where = f"{q or ast.unparse(node.func)}("
        if q:
            self._reference(node, q, called=True)
            if isinstance(node.func, ast.Call):          # getattr(os, "system")(...): look inside too
                self.visit(node.func)
        else:
            self.visit(node.func)
        if q in ("builtins.getattr", "builtins.__import__", "importlib.import_module"):
            target = self.resolve(node)
            if target:
                self._reference(node, target, called=False)
        if q in ("torch.load", "torch.serialization.load") and not _is_true(_kw(node, "weights_only")):
            self.report(node, where + " without weights_only=True")
        if q == "yaml.load" and _kw(node, "Loader") is None:
            self.report(node, where + " yaml.load without a Loader")
        if _is_true(_kw(node, "allow_pickle")):
            self.report(node, where + " allow_pickle=True")
        if _is_true(_kw(node, "shell")):
            self.report(node, where + " shell=True")
        if q and q.startswith("subprocess.") and q.rsplit(".", 1)[-1] in SUBPROCESS_CALLS and node.args:
            if isinstance(node.args[0], (ast.Constant, ast.JoinedStr, ast.BinOp)):
                self.report(node, where + " command given as a string, not an argument list")
        for a in [*node.args, *node.keywords]:
            self.visit(a)


def scan_source(text: str, rel="<source>") -> list[str]:
    """The violations in Python source ``text`` (see docs/reliability.md, section 5)."""
    tree = ast.parse(text, filename=str(rel))
    sc = _Scanner(rel)
    sc.collect(tree)
    sc.visit(tree)
    return list(dict.fromkeys(sc.found))


def _violations(path: pathlib.Path) -> list[str]:
    rel = path.relative_to(ROOT) if path.is_relative_to(ROOT) else path
    return scan_source(path.read_text(encoding="utf-8"), rel)


def test_scan_covers_the_project():
    files = {str(p.relative_to(ROOT)) for p in _sources()}
    for must in ("trainer/core/asset.py", "trainer/training/neural.py", "blender_addon/runner.py", "osl/generator.py",
                 "trainer/formats/bonn.py"):
        assert must in files
    assert len(files) > 60


def test_no_unsafe_deserialization_shells_or_eval_in_code():
    bad = [v for p in _sources() for v in _violations(p)]
    assert not bad, "\n".join(bad)


def test_scanner_catches_what_it_looks_for(tmp_path):
    """The scan is not vacuous: each forbidden pattern in a scratch file is reported."""
    snippets = ["import pickle", "pickle.loads(b'')", "torch.load('x')", "torch.load('x', weights_only=False)",
                "np.load('x', allow_pickle=True)", "subprocess.run('ls', shell=True)", "os.system('ls')",
                "eval('1')", "exec('1')", "subprocess.Popen('ls -l')", "os.popen('ls')"]
    for i, code in enumerate(snippets):
        p = tmp_path / f"probe_{i}.py"
        p.write_text(code + "\n")
        assert _violations(p), code
    ok = tmp_path / "probe_ok.py"
    ok.write_text("torch.load('x', weights_only=True)\nmodel.eval()\nsubprocess.run(['ls'])\n"
                  "np.load('x', allow_pickle=False)\n")
    assert _violations(ok) == []


ALIASED = {
    # import aliases and from-imports
    "import torch as T\nT.load('x')": "torch.load( without weights_only=True",
    "from torch import load\nload('x')": "torch.load( without weights_only=True",
    "from torch import load as L\nL('x', weights_only=False)": "torch.load( without weights_only=True",
    "import torch.serialization as ts\nts.load('x')": "torch.serialization.load( without",
    "import os as o\no.system('ls')": "os.system (runs a shell)",
    "from os import system\nsystem('ls')": "imports os.system (runs a shell)",
    "from os import popen as p\np('ls')": "os.popen (runs a shell)",
    "from os import execv\nexecv('/bin/sh', ['sh'])": "os.execv (replaces the process)",
    "import subprocess as sp\nsp.run('ls')": "subprocess.run( command given as a string",
    "from subprocess import check_output as co\nco(f'ls {x}')": "subprocess.check_output( command given",
    "from subprocess import getoutput\ngetoutput('ls')": "subprocess.getoutput (runs a shell)",
    "import pickle as pk": "imports pickle",
    "from pickle import loads": "imports from pickle",
    "import numpy as n\nn.load('x', allow_pickle=True)": "allow_pickle=True",
    "import yaml as y\ny.load(s)": "yaml.load without a Loader",
    "import builtins\nbuiltins.eval('1')": "builtins.eval (builtin eval)",
    "from builtins import exec as run_it\nrun_it('1')": "builtins.exec (builtin exec)",
    # getattr with a constant name, __import__ / import_module with a constant module
    "import os\ngetattr(os, 'system')('ls')": "os.system (runs a shell)",
    "import os as o\nf = getattr(o, 'popen')": "os.popen (runs a shell)",
    "import torch\ngetattr(torch, 'load')('x', weights_only=True)": "torch.load referenced, not called",
    "getattr(__import__('os'), 'system')('ls')": "os.system (runs a shell)",
    "import importlib\nimportlib.import_module('pickle').loads(b'')": "pickle.loads (unpickles)",
    "__import__('marshal')": "marshal (unpickles)",
    "import builtins\ngetattr(builtins, 'eval')('1')": "builtins.eval (builtin eval)",
    # references that hide the arguments, star imports
    "import torch\nf = torch.load": "torch.load referenced, not called",
    "f = eval": "builtins.eval (builtin eval)",
    "from os import *": "from os import * (hides what is called)",
}


@pytest.mark.parametrize("code", list(ALIASED), ids=lambda c: c.replace("\n", "; ")[:40])
def test_scanner_resolves_aliases_from_imports_and_getattr(code):
    found = scan_source(code)
    assert any(ALIASED[code] in f for f in found), found


def test_scanner_leaves_safe_code_alone():
    safe = ("import torch as T\nT.load('x', weights_only=True)\n"
            "from torch import load\nload('x', weights_only=True)\n"
            "import os\nos.path.join('a', 'b')\ngetattr(os, 'getcwd')()\ngetattr(os, name)\n"
            "import subprocess as sp\nsp.run(['ls'], check=True)\nrun = sp.run\n"
            "import numpy as np\nnp.load('x.npz', allow_pickle=False)\nmodel.eval()\nx.system('ls')\n"
            "def eval(x):\n    return x\neval(1)\nfrom . import pickle_free\nimport json\njson.load(f)\n")
    assert scan_source(safe) == []


# -- asset folders ---------------------------------------------------------------------------------
def _decoder(rng, k, hidden=(8,)):
    sizes = [k + 4, *hidden, 3]
    ws = [(rng.standard_normal((o, i)) / np.sqrt(i)).astype(np.float32) for i, o in zip(sizes[:-1], sizes[1:])]
    bs = [(0.1 * rng.standard_normal(o)).astype(np.float32) for o in sizes[1:]]
    return DecoderWeights(k, ws, bs, "relu")


def tiny_neural_asset(seed=0, h=3, w=4, k=5, name="tiny"):
    rng = np.random.default_rng(seed)
    wh = Whitening(rng.normal(-2, 1, (h, w, 3)).astype(np.float32), rng.uniform(0.2, 1.5, (h, w, 3)).astype(np.float32))
    return Asset(name=name, method="neural", height=h, width=w, sampling=parse_spec("grid:3,2"), cosine_included=True,
                 texel_size_mm=0.1, whitening=wh, latents=rng.normal(0, 1, (h, w, k)).astype(np.float32),
                 decoder=_decoder(rng, k))


def tiny_pca_asset(seed=0, h=3, w=4, k=3):
    rng = np.random.default_rng(seed)
    s = parse_spec("grid:3,2")
    wh = Whitening(rng.normal(-2, 1, (h, w, 3)).astype(np.float32), rng.uniform(0.2, 1.5, (h, w, 3)).astype(np.float32))
    return Asset(name="tinypca", method="pca", height=h, width=w, sampling=s, cosine_included=False, texel_size_mm=None,
                 whitening=wh, pca_coeffs=rng.normal(0, 1, (h, w, k)).astype(np.float32),
                 pca_basis=rng.normal(0, 0.3, (k, s.n_configs, 3)).astype(np.float32),
                 pca_mean=rng.normal(0, 0.3, (s.n_configs, 3)).astype(np.float32))


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    d = tmp_path_factory.mktemp("sec")
    return {"neural": write_asset(tiny_neural_asset(), d / "n.nbtf"),
            "pca": write_asset(tiny_pca_asset(), d / "p.nbtf")}


def _copy_with_manifest(src: pathlib.Path, dst: pathlib.Path, edit) -> pathlib.Path:
    if dst.exists():
        shutil.rmtree(dst)
    shutil.copytree(src, dst)
    man = json.loads((dst / MANIFEST).read_text())
    edit(man)
    (dst / MANIFEST).write_text(json.dumps(man))
    return dst


BAD_NAMES = ["../x", "../../etc/passwd", "/etc/passwd", "/tmp/stats_mean.exr", "sub/stats_mean.exr",
             "..", ".", "..\\x.exr", "C:\\x.exr", "stats_mean.exr\x00.txt", "", "~/.ssh/id_rsa", 7, None,
             ["stats_mean.exr"], "a" * 200 + ".exr"]


@pytest.mark.parametrize("bad", BAD_NAMES, ids=lambda b: repr(b)[:24])
@pytest.mark.parametrize("slot", ["stats_mean", "stats_std", "latents", "decoder"])
def test_asset_file_names_confined_to_the_folder(written, tmp_path, bad, slot):
    def edit(man):
        if slot == "latents":
            man["files"]["latents"][0]["file"] = bad
        else:
            man["files"][slot]["file"] = bad
    p = _copy_with_manifest(written["neural"], tmp_path / "c.nbtf", edit)
    (tmp_path / "x").write_bytes(b"outside")   # a target that exists, one level up
    with pytest.raises(AssetError):
        read_asset(p)


def test_overlong_file_name_is_an_asset_error(written, tmp_path):
    p = _copy_with_manifest(written["neural"], tmp_path / "c.nbtf",
                            lambda m: m["files"]["stats_mean"].__setitem__("file", "a" * 300))
    with pytest.raises(AssetError):
        read_asset(p)


def test_symlink_out_of_the_folder_refused(written, tmp_path):
    p = _copy_with_manifest(written["neural"], tmp_path / "c.nbtf", lambda m: None)
    outside = tmp_path / "outside.exr"
    shutil.copy(p / "stats_mean.exr", outside)
    (p / "stats_mean.exr").unlink()
    (p / "stats_mean.exr").symlink_to(outside)
    with pytest.raises(AssetError, match="symbolic link"):
        read_asset(p)


def _set(path):
    def edit(man, value):
        d = man
        for key in path[:-1]:
            d = d[key]
        d[path[-1]] = value
    return edit


BAD_VALUES = [
    (("height",), "3"), (("height",), 0), (("height",), -3), (("height",), True), (("height",), 3.0),
    (("height",), 2 ** 40), (("width",), None), (("k",), 0), (("k",), 10 ** 6), (("k",), "5"), (("k",), 4),
    (("method",), "os.system"), (("method",), 1), (("asset_version",), "1"), (("asset_version",), 99),
    (("asset_version",), True), (("cosine_included",), "yes"), (("cosine_included",), 1),
    (("texel_size_mm",), -1.0), (("texel_size_mm",), "0.1"), (("texel_size_mm",), True), (("texel_size_mm",), 0),
    (("preprocessing", "LOG_EPS"), 0.5), (("preprocessing", "LOG_MAX"), "13.8"), (("preprocessing",), []),
    (("sampling",), "grid:3,2"), (("sampling",), {"kind": "nope"}), (("sampling",), {"kind": "product"}),
    (("sampling", "lights_deg"), "x"), (("sampling", "lights_deg"), [[1, 2, 3]]), (("sampling",), {}),
    (("files",), []), (("files", "latents"), {}), (("files", "latents"), []),
    (("files", "latents", 0, "maps"), [0, 1, 2, 99]), (("files", "latents", 0, "maps"), ["0", 1, 2, 3]),
    (("files", "latents", 0, "maps"), [True, 1, 2, 3]), (("files", "latents", 0, "channels"), "RGBA"),
    (("files", "latents", 0, "channels"), ["X", "G", "B", "A"]), (("files", "decoder"), "decoder.npz"),
    (("architecture",), None), (("architecture", "activation"), "__import__('os')"),
    (("architecture", "hidden"), [9]), (("architecture", "latent_dim"), 4), (("files", "stats_std"), None),
]


@pytest.mark.parametrize("path,value", BAD_VALUES, ids=lambda v: repr(v)[:30])
def test_manifest_values_validated(written, tmp_path, path, value):
    p = _copy_with_manifest(written["neural"], tmp_path / "c.nbtf", lambda m: _set(path)(m, value))
    with pytest.raises(AssetError):
        read_asset(p)


@pytest.mark.parametrize("path,value", [(("files", "pca_basis", "file"), "../p.npz"), (("k",), 2),
                                        (("sampling",), {"kind": "explicit", "configs_deg": [[0, 0, 0, 0]]}),
                                        (("files", "pca_coeffs", 0, "maps"), [0, 0, 1, None])])
def test_pca_manifest_values_validated(written, tmp_path, path, value):
    p = _copy_with_manifest(written["pca"], tmp_path / "c.nbtf", lambda m: _set(path)(m, value))
    with pytest.raises(AssetError):
        read_asset(p)


def _paths(doc, prefix=()):
    """Every key path into a JSON document (dicts and lists)."""
    out = []
    if isinstance(doc, dict):
        for k, v in doc.items():
            out.append(prefix + (k,))
            out += _paths(v, prefix + (k,))
    elif isinstance(doc, list):
        for i, v in enumerate(doc[:3]):
            out.append(prefix + (i,))
            out += _paths(v, prefix + (i,))
    return out


json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-2 ** 70, 2 ** 70) | st.floats(allow_nan=False, allow_infinity=False)
    | st.text(max_size=12) | st.sampled_from(["../x", "/etc/passwd", "decoder.npz", "latents_0.exr", "relu"]),
    lambda children: st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=6), children, max_size=4),
    max_leaves=8)


def test_non_string_channel_name_is_an_asset_error(written, tmp_path):
    p = _copy_with_manifest(written["neural"], tmp_path / "c.nbtf",
                            lambda m: m["files"]["latents"][0].__setitem__("channels", [[], "G", "B", "A"]))
    with pytest.raises(AssetError):
        read_asset(p)


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture,
                                                                  HealthCheck.too_slow])
@given(data=st.data())
def test_any_manifest_value_gives_an_asset_or_an_asset_error(written, tmp_path, data):
    """Replace one value anywhere in the manifest by arbitrary JSON: read_asset returns a valid asset or raises
    AssetError, never another exception."""
    method = data.draw(st.sampled_from(["neural", "pca"]))
    src = written[method]
    man = json.loads((src / MANIFEST).read_text())
    path = data.draw(st.sampled_from(_paths(man)))
    value = data.draw(json_values)
    _read_edited(src, man, path, value, tmp_path / "h.nbtf")


def _read_edited(src, man, path, value, dst) -> None:
    """The asset ``src`` with the manifest value at ``path`` replaced by ``value``: it reads and validates,
    or raises AssetError, never another exception."""
    edited = copy.deepcopy(man)
    _set(path)(edited, value)
    _copy_with_manifest(src, dst, lambda m: (m.clear(), m.update(edited)))
    try:
        asset = read_asset(dst)
    except AssetError:
        return
    asset.validate()
    assert asset.method in ("neural", "pca")


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture,
                                                                 HealthCheck.too_slow])
@given(data=st.data())
def test_any_channels_value_gives_an_asset_or_an_asset_error(written, tmp_path, data):
    """The shapes an exclusion once skipped (lists and objects, nested, as a map group's ``channels`` or one of
    its names), drawn on purpose: only ``channels`` paths, values mostly lists and objects."""
    method = data.draw(st.sampled_from(["neural", "pca"]))
    src = written[method]
    man = json.loads((src / MANIFEST).read_text())
    path = data.draw(st.sampled_from([p for p in _paths(man) if "channels" in p]))
    value = data.draw(st.lists(json_values, max_size=5) | st.dictionaries(st.text(max_size=4), json_values,
                                                                           max_size=3) | json_values)
    _read_edited(src, man, path, value, tmp_path / "h.nbtf")


# -- names that reach OSL and Blender data -----------------------------------------------------------
HOSTILE = ['"; exit(); //', 'x\n}\nshader evil() { exit(); }\n//', "a\r\nb\tc\x00d", "../../etc/evil",
           "name with 'quotes' and \\backslash", "ünïcødé ☃ 名前", "#include </etc/passwd>", "*/ exit(); /*"]


def _assert_no_raw(name: str, src: str) -> None:
    """Neither the raw name nor its code-like pieces (quote, semicolon, braces, comment ends, newlines,
    preprocessor) reach the source; the only shader declaration is the sanitized one."""
    if re.search(r"[^A-Za-z0-9 _.,:()+=^/-]", name):   # a name of only comment-safe characters may appear
        assert name not in src
    for dangerous in ('"; exit', "exit();", "#include", "*/ exit", "\x00", "\r", "{ exit", "\\backslash"):
        if dangerous in name:
            assert dangerous not in src, (name, dangerous)
    shader_lines = [ln for ln in src.splitlines() if ln.startswith("shader ")]
    assert len(shader_lines) == 1 and re.fullmatch(r"shader [A-Za-z_][A-Za-z0-9_]*\(", shader_lines[0]), shader_lines
    for line in src.splitlines():
        if ("evil" in line or "exit" in line) and not line.startswith("shader "):  # comments, help strings only
            s = line.strip()
            assert s.startswith(("/*", "*", "//")) or "help" in s or s.startswith("{ /*"), line


def test_osl_from_hostile_names_contains_no_raw_text():
    from osl.generator import GeneratorOptions, LightSpec, generate_osl
    rng = np.random.default_rng(1)
    for name in HOSTILE:
        src = generate_osl(_decoder(rng, 4), [LightSpec("sun", name), LightSpec("point", name)],
                           GeneratorOptions(shader_name=f"nbtf_{name}", asset_name=name))
        _assert_no_raw(name, src)


bpy_osl = pytest.mark.skipif("not __import__('bpy_scene').have_bpy_osl()", reason="needs bpy with Cycles OSL")


def _literal_text(literal: str) -> str:
    """The text of an OSL string literal (its escapes undone)."""
    assert literal[0] == literal[-1] == '"'
    return re.sub(r"\\(.)", r"\1", literal[1:-1], flags=re.S)


@pytest.mark.bpy
@bpy_osl
@pytest.mark.parametrize("name", HOSTILE)
def test_hostile_uv_map_names_reach_the_shaders_only_as_string_literals(name):
    """The shaders read the UV map's tangent attributes by name: the name goes into a string literal that
    compiles and holds exactly the attribute name (control characters, which no attribute name holds,
    dropped), in both generated shaders."""
    import bpy_scene as bs
    from lobe_assets import random_lobe_decoder

    from osl.closure_shader import ClosureShaderOptions, generate_closure_shader
    from osl.generator import GeneratorOptions, LightSpec, generate_osl
    from osl.osl_source import uv_tangent_attributes

    bpy_env = bs.load("blender_addon.bpy_env")
    lobes = importlib.import_module("trainer.core.lobes")
    rng = np.random.default_rng(2)
    lobe_dec = random_lobe_decoder(lobes, latent_dim=4, seed=1, hidden=(8,))
    sources = [generate_osl(_decoder(rng, 4), [LightSpec("sun")], GeneratorOptions(uv_map=name)),
               generate_closure_shader(lobe_dec, ClosureShaderOptions(uv_map=name))]
    clean = "".join(c for c in name if c >= " " and c != "\x7f")
    for src in sources:
        ok, messages = bpy_env.compile_osl_source(src)
        assert ok, messages
        reads = re.findall(r'getattribute\(("(?:[^"\\\n]|\\.)*"), t_(?:obj|sign)\)', src)
        assert [_literal_text(r) for r in reads] == [a.replace(name, clean) for a in uv_tangent_attributes(name)]


@pytest.mark.bpy
@bpy_osl
def test_hostile_asset_names_compile_and_stay_out_of_the_shader(tmp_path):
    import bpy
    import bpy_scene as bs

    material = bs.load("blender_addon.material")
    bpy_env = bs.load("blender_addon.bpy_env")
    scene, plane, _ = bs.reset_scene(4)
    light_name = 'Sun"; exit(); //'
    bs.add_sun(scene, bs.direction(30.0, 0.0), name=light_name)
    folder = tmp_path / "maps"
    folder.mkdir()
    for i, name in enumerate(HOSTILE[:4]):
        asset = bs.random_asset(4, latent_dim=3, hidden=(8,), seed=i, name=name)
        mat = material.build_material(asset, plane, image_dir=folder if i == 3 else None, mode="key_lights")
        src = bpy.data.texts[material.text_name(asset)].as_string()
        ok, messages = bpy_env.compile_osl_source(src)
        assert ok, messages
        _assert_no_raw(name, src)
        _assert_no_raw(light_name, src)
        assert mat.node_tree.nodes["NBTF Decoder"].script == bpy.data.texts[material.text_name(asset)]
    # image files saved for the "../../etc/evil" asset stay inside the folder
    saved = [p for p in folder.rglob("*") if p.is_file()]
    assert saved and all(p.parent == folder for p in saved)
    assert not (tmp_path / "etc").exists()


@pytest.mark.bpy
@bpy_osl
def test_long_names_of_different_assets_do_not_share_blender_data():
    """Blender truncates data-block names; two assets whose names differ only after the limit must still get
    their own material, images and text (or an error), never each other's."""
    import bpy
    import bpy_scene as bs

    material = bs.load("blender_addon.material")
    scene, plane, _ = bs.reset_scene(4)
    bs.add_sun(scene, bs.direction(30.0, 0.0))
    base = "m" * 300
    a = bs.random_asset(4, latent_dim=3, hidden=(8,), seed=1, name=base + "A")
    b = bs.random_asset(4, latent_dim=3, hidden=(8,), seed=2, name=base + "B")
    ma = material.build_material(a, plane, mode="key_lights")
    la = np.array(bpy.data.images[ma.node_tree.nodes["NBTF Latents0"].image.name].pixels[:4])
    bpy.ops.mesh.primitive_plane_add(size=1.0, location=(3.0, 0.0, 0.0))
    other = bpy.context.active_object
    mb = material.build_material(b, other, mode="key_lights")
    assert mb != ma
    assert ma.node_tree.nodes["NBTF Latents0"].image != mb.node_tree.nodes["NBTF Latents0"].image
    np.testing.assert_array_equal(np.array(ma.node_tree.nodes["NBTF Latents0"].image.pixels[:4]), la)
