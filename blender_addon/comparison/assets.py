# SPDX-License-Identifier: GPL-3.0-or-later
"""The first-use fits (no --asset): small assets fitted with ``python -m trainer fit``, cached per source.

A fit runs in a ``.tmp-*`` folder renamed into place when done (:func:`publish`), so the cache never holds a
half-written asset; a broken cached asset is removed and fitted again.
"""

from __future__ import annotations

import hashlib
import importlib.util
import json
import os
import pathlib
import re
import shutil
import sys
import tempfile
import time

from ...trainer.commands import demo
from ...trainer.core import asset as asset_mod
from ...trainer.core import atomic
from ...trainer.core.errors import NBTFError
from ...trainer.synth import ground_truth
from . import config
from .config import ASSET_KIND, FIT_VERSION, ROOT, STALE_TMP_S, CmpError, say


def fit_specs(args, methods: list[str]) -> list[dict]:
    """The fits the requested modes need (PCA first: it is quick), each with the trainer's arguments and
    its cache key (the arguments, hashed with :data:`FIT_VERSION`)."""
    kinds = {ASSET_KIND[m] for m in methods if m in ASSET_KIND}
    specs = []
    for kind in ("pca", "neural"):
        if kind not in kinds:
            continue
        fit_args = ["--method", kind, "--latent", str(args.fit_latent), "--seed", "0"]
        if getattr(args, "orientation", None):   # the fit reads the source in the same texel order
            fit_args += ["--orientation", args.orientation]
        if kind == "neural":   # with the lobe decoder and the closure tables (fit's default)
            fit_args += ["--max-steps", str(args.fit_steps), "--lobe-steps", str(args.fit_lobe_steps),
                         "--max-minutes", f"{args.fit_minutes:g}"]
        key = hashlib.sha256(json.dumps({"version": FIT_VERSION, "args": fit_args}).encode()).hexdigest()[:10]
        label = f"{kind}{args.fit_latent}"
        specs.append({"kind": kind, "label": label, "args": fit_args, "key": key, "folder": f"{label}-{key}"})
    return specs


def source_identity(source: dict) -> dict:
    """The cache folder of a source: a readable name and a hash of its content fingerprint (a sample of its
    values, its shape and sampling: ``trainer.core.asset.source_fingerprint``) and, for a file or folder, the
    names, sizes and modification times of its files."""
    fp = asset_mod.source_fingerprint(source["dataset"], n_samples=1024)
    h = hashlib.sha256(fp["sha256"].encode("ascii"))
    path = source.get("path")
    if path is None:
        d = config.DEFAULT_SOURCE
        name = f"{d['material']}{d['size']}"
    else:
        name = path.name
        files = sorted(path.rglob("*")) if path.is_dir() else [path]
        for f in files:
            st = f.stat()
            h.update(f"{f.relative_to(path) if path.is_dir() else f.name}:{st.st_size}:{st.st_mtime_ns}\n".encode())
    name = re.sub(r"[^A-Za-z0-9._]+", "_", name).strip("._")[:40] or "source"
    return {"folder": f"{name}-{h.hexdigest()[:12]}", "fingerprint": fp}


def trainer_python(arg: str | None) -> str:
    """The interpreter for ``python -m trainer``: --trainer-python, else this one when it has torch (the
    bpy module's venv), else the checkout's .venv, else python3 / python on PATH (Blender's own has no torch)."""
    if arg:
        p = shutil.which(arg) if os.sep not in arg else arg
        if not p or not os.path.isfile(p) or not os.access(p, os.X_OK):
            raise CmpError(f"--trainer-python {arg}: not an executable file")
        return str(p)
    if importlib.util.find_spec("torch") is not None:
        return sys.executable
    for rel in (pathlib.Path(".venv", "bin", "python"), pathlib.Path(".venv", "Scripts", "python.exe")):
        if (ROOT / rel).is_file() and os.access(ROOT / rel, os.X_OK):
            return str(ROOT / rel)
    found = shutil.which("python3") or shutil.which("python")
    if not found:
        raise CmpError("no Python with torch for the first-use fits: pass --trainer-python, --asset or --no-fit")
    return found


def remove_stale_tmp(folder: pathlib.Path) -> None:
    now = time.time()
    for p in folder.glob(".tmp-*"):
        try:
            if now - p.stat().st_mtime > STALE_TMP_S:
                shutil.rmtree(p, ignore_errors=True)
        except OSError:
            pass


def cached_asset(path: pathlib.Path):
    """The asset at ``path`` if it is there and reads back; a broken one is moved aside and removed."""
    if not path.exists():
        return None
    try:
        return asset_mod.read_asset(path)
    except NBTFError as exc:
        say(f"cached asset {path} cannot be used ({exc}): fitting it again")
        trash = pathlib.Path(tempfile.mkdtemp(prefix=".tmp-broken-", dir=path.parent))
        os.replace(path, trash / path.name)
        shutil.rmtree(trash, ignore_errors=True)
        return None


def publish(tmp: pathlib.Path, dest: pathlib.Path) -> None:
    """Move a finished ``tmp`` into place in one rename; another run that got there first wins."""
    try:
        os.rename(tmp, dest)
    except OSError:
        if not dest.exists():
            raise


def stream(what: str, cmd: list[str], log: pathlib.Path, failed_log: pathlib.Path) -> None:
    """Run a trainer command, its output streaming to stderr (progress compacted, a line at least every
    10 s: ``trainer.commands.demo.stream``); on failure its log is kept as ``failed_log``, named in the error."""
    try:
        demo.stream(cmd, log, show=say, cwd=ROOT)
    except NBTFError as exc:
        m = re.search(r"exit -?\d+", str(exc))
        try:
            os.replace(log, failed_log)
        except OSError:
            failed_log = log
        raise CmpError(f"{what} failed ({m.group(0) if m else exc}); its log: {failed_log}") from None


def default_source_on_disk(sdir: pathlib.Path, python: str) -> pathlib.Path:
    """The embedded fabric written as an image folder for the trainer (once per cache folder)."""
    folder = sdir / "source"
    path = folder / "fabric_btf"
    if path.is_dir() and ground_truth.sidecar_path(path).is_file():
        return path
    tmp = pathlib.Path(tempfile.mkdtemp(prefix=".tmp-source-", dir=sdir))
    try:
        d = config.DEFAULT_SOURCE
        stream("writing the embedded fabric", [python, "-m", "trainer", "synth", str(tmp / path.name), "--material",
               d["material"], "--size", str(d["size"]), "--sampling", d["sampling"], "--seed", str(d["seed"])],
               tmp / "synth.log", sdir / "source.failed.log")
        publish(tmp, folder)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return path


def _fit(s: dict, src, sdir: pathlib.Path, python: str) -> None:
    tmp = pathlib.Path(tempfile.mkdtemp(prefix=f".tmp-{s['folder']}-", dir=sdir))
    try:
        stream(f"fitting {s['label']}", [python, "-m", "trainer", "fit", str(src), str(tmp / f"{s['label']}.nbtf"),
                                         *s["args"], "--progress-jsonl"],
               tmp / "fit.log", sdir / f"{s['folder']}.failed.log")
        publish(tmp, sdir / s["folder"])
        (sdir / f"{s['folder']}.failed.log").unlink(missing_ok=True)   # an earlier failure's
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _retabulate(path: pathlib.Path, sdir: pathlib.Path, args):
    """A cached asset whose closure tables an older version wrote (or none): recompute them from its own lobe
    decoder (seconds, ``python -m trainer tables``) instead of fitting it again."""
    say(f"cached asset {path}: its closure node group's tables are missing or of an older version: "
        "recomputing them from its lobe decoder")
    stream("recomputing the closure tables", [trainer_python(args.trainer_python), "-m", "trainer", "tables",
                                              str(path)], sdir / "tables.log", sdir / "tables.failed.log")
    asset = cached_asset(path)
    if asset is None or asset.closure_tables is None:
        raise CmpError(f"{path}: the closure tables could not be recomputed")
    return asset


def ensure_assets(cfg, args) -> list[dict]:
    """Without --asset: read the cached fits the modes need, fitting the missing ones first.
    Appends the assets to ``cfg["assets"]``; returns one record per fit for the report."""
    specs = cfg["fits"]
    if not specs:
        return []
    ident = source_identity(cfg["source"])
    sdir = cfg["cache"] / ident["folder"]
    try:
        sdir.mkdir(parents=True, exist_ok=True)
        remove_stale_tmp(sdir)
        info = {"source": cfg["source"]["label"], "path": str(cfg["source"]["path"] or "(embedded default)"),
                "fingerprint": ident["fingerprint"], "fits": {s["folder"]: s["args"] for s in specs}}
        atomic.atomic_write_text(sdir / "source.json", json.dumps(info, indent=2) + "\n")
    except OSError as exc:
        raise CmpError(f"{sdir}: cache folder cannot be written: {exc.strerror or exc}") from None
    found = {s["folder"]: cached_asset(sdir / s["folder"] / f"{s['label']}.nbtf") for s in specs}
    todo = [s for s in specs if found[s["folder"]] is None]
    for s in specs:
        if found[s["folder"]] is not None:
            say(f"using the cached {s['label']} asset: {sdir / s['folder']}")
    if todo:
        python = trainer_python(args.trainer_python)
        src = cfg["source"]["path"]
        n = len(todo) + (1 if src is None else 0)
        say(f"no --asset: fitting {', '.join(s['label'] for s in todo)} once, cached in {sdir}")
        stage = 0
        try:
            if src is None:
                stage += 1
                say(f"[fit {stage}/{n}] writing the embedded fabric for the trainer")
                src = default_source_on_disk(sdir, python)
            for s in todo:
                stage += 1
                say(f"[fit {stage}/{n}] fitting {s['label']} ({' '.join(s['args'])})")
                t0 = time.perf_counter()
                _fit(s, src, sdir, python)
                s["seconds"] = time.perf_counter() - t0
        except OSError as exc:
            raise CmpError(f"{sdir}: cache folder cannot be written: {exc.strerror or exc}") from None
    records = []
    for s in specs:
        path = sdir / s["folder"] / f"{s['label']}.nbtf"
        asset = found[s["folder"]] or cached_asset(path)
        if asset is None:
            raise CmpError(f"{path}: the fitted asset cannot be read")
        if asset.lobe_decoder is not None and asset.closure_tables is None:
            asset = _retabulate(path, sdir, args)
        cfg["assets"].append(asset)
        records.append({"label": s["label"], "path": str(path), "cached": found[s["folder"]] is not None,
                        "fit_seconds": s.get("seconds"), "args": s["args"]})
    cfg["cache_folder"] = sdir
    return records
