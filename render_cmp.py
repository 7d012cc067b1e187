# SPDX-License-Identifier: GPL-3.0-or-later
"""Comparison renders: one scene, each BTF representation, images, errors, timings, report.

Run either way (arguments after ``--``):

    blender -b [scene.blend] --python render_cmp.py -- --src BTF --asset A.nbtf ... --out DIR
    python render_cmp.py -- --src BTF --asset A.nbtf ... --out DIR        (bpy module)

    python render_cmp.py                                                     (the bare command)

Methods (modes): ``reference`` (for a synthetic source the closed-form ground truth, for a
measured source barycentric interpolation of the measured data), ``neural`` (exact key lights:
the paper's decoder per modeled light, OSL), ``closure`` (closure mode: the lobe decoder's OSL
closures, lit by Cycles), ``closure_nodes`` (the same closure material with Representation PCA
and OSL off: its closure node group, SVM), ``pca`` (the raw-BTF PCA: the PCA asset's emission
node group), ``lambert`` (mean albedo, diffuse BSDF); one render per asset that has the mode.

Without ``--asset`` (the bare command: the embedded synthetic fabric) the asset modes use
small assets fitted on first use with ``python -m trainer fit`` (a PCA asset and a neural asset
with lobe decoder and closure tables; the trainer's progress streams to stderr), cached in
``--cache`` (default ``render_cmp_cache/`` in the current folder), keyed by the source's
fingerprint and the fit arguments, so a changed source or budget refits; ``--no-fit`` skips
those modes instead. Modes without an asset are listed in the report as skipped.

The reference is evaluated in numpy at each pixel's shading point, read from a
Cycles render of the same scene with AOV passes (UV, shading normal, tangent,
view vector): the same geometry, camera and pixel centres as every other render,
but exact values rather than a second approximation of the BTF.

All renders use direct light only from the key light (no bounces), a tiny pixel
filter (so each pixel samples its centre, like the AOV pass) and no denoiser, so
differences are the representations' own.
"""

from __future__ import annotations

import argparse
import hashlib
import importlib
import importlib.util
import json
import math
import os
import pathlib
import re
import resource
import shutil
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parent
if str(ROOT) not in sys.path:  # running as a script, not as the extension
    sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

METHODS = ("reference", "closure", "closure_nodes", "neural", "pca", "lambert")
AOVS = ("uv", "normal", "tangent", "incoming")
PACKAGE_ALIAS = "neural_btf"
MODE_NAMES = {"reference": "reference", "closure": "closure mode (OSL)", "closure_nodes": "closure node group",
              "neural": "exact key lights", "pca": "raw-BTF PCA", "lambert": "Lambertian"}
ASSET_KIND = {"closure": "neural", "closure_nodes": "neural", "neural": "neural", "pca": "pca"}
DEFAULT_SOURCE = {"material": "fabric", "size": 32, "sampling": "ubo2014:every=3", "seed": 0}
FIT_VERSION = 1          # part of every cache key: bump when what a fit means changes
STALE_TMP_S = 6 * 3600   # a .tmp-* folder in the cache older than this is a killed run's: removed


class CmpError(Exception):
    """A problem found before rendering: printed as one line, exit status 2."""


# -- arguments ------------------------------------------------------------------------------------
def script_args(argv: list[str]) -> list[str]:
    """The arguments after ``--``; without one, those after the script when Python runs it (``python
    render_cmp.py --samples 4``), none inside Blender (its own options come first: ``blender -b --python ...``)."""
    if "--" in argv:
        return argv[argv.index("--") + 1:]
    if argv and pathlib.Path(argv[0]).name == pathlib.Path(__file__).name:
        return argv[1:]
    return []


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="render_cmp.py", description="render one scene with each BTF representation")
    p.add_argument("--src", help="BTF source (image folder, .btf, .zip, .binary); default: the embedded fabric")
    p.add_argument("--orientation", default=None,
                   help="Bonn texel order of --src (btflib, btfhh, transpose, flipud, fliplr), as the trainer's")
    p.add_argument("--asset", action="append", default=[], help="a .nbtf asset (repeatable)")
    p.add_argument("--methods", default="reference,closure,closure_nodes,neural,pca,lambert",
                   help=f"comma-separated subset of {', '.join(METHODS)}")
    p.add_argument("--samples", type=int, default=16)
    p.add_argument("--resolution", default="256x192", help="WxH pixels")
    p.add_argument("--out", default="render_out")
    p.add_argument("--blend", help="open this .blend first (when run as python with the bpy module)")
    p.add_argument("--light-theta", type=float, default=50.0, help="key light elevation from zenith (deg)")
    p.add_argument("--light-phi", type=float, default=30.0)
    p.add_argument("--strength", type=float, default=3.0, help="sun strength (irradiance)")
    p.add_argument("--tiles", type=float, default=3.0, help="texture repeats across the cloth")
    p.add_argument("--env", type=float, default=0.0, metavar="STRENGTH",
                   help="a constant white environment of this radiance (0: none)")
    p.add_argument("--env-directions", type=int, default=16, metavar="K",
                   help="directions the BTF materials model the environment with (the reference uses 512)")
    f = p.add_argument_group("first-use fits (without --asset)")
    f.add_argument("--cache", default="render_cmp_cache",
                   help="folder of the fitted assets, keyed by source fingerprint and fit arguments "
                        "(default: render_cmp_cache in the current folder)")
    f.add_argument("--no-fit", action="store_true", help="skip the asset modes instead of fitting assets")
    f.add_argument("--fit-latent", type=int, default=8, metavar="K", help="latents / PCA components (default 8)")
    f.add_argument("--fit-steps", type=int, default=200, metavar="N", help="neural fit: step budget (default 200)")
    f.add_argument("--fit-lobe-steps", type=int, default=600, metavar="N",
                   help="closure mode's lobe fit: step budget (default 600)")
    f.add_argument("--fit-minutes", type=float, default=4.0, metavar="M",
                   help="safety cap on the neural fit's time (default 4; the budget is the steps)")
    f.add_argument("--trainer-python", metavar="PYTHON",
                   help="interpreter with torch for the fits (default: this one if it has torch, else the "
                        "checkout's .venv, else python3 on PATH)")
    return p


def parse_resolution(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
        if w < 8 or h < 8 or w > 8192 or h > 8192:
            raise ValueError
    except ValueError:
        raise CmpError(f"--resolution expects WxH between 8 and 8192, got {text!r}") from None
    return w, h


# -- package access (the add-on modules use relative imports) ----------------------------------------
def addon_package():
    """The repository root imported as a package, so blender_addon's relative imports resolve; its trainer and
    osl are the top-level packages this script imports (trainer/identity.py: one identity per module)."""
    from trainer.identity import extension_package  # noqa: PLC0415
    return extension_package(PACKAGE_ALIAS, ROOT)


def addon_module(name: str):
    addon_package()
    return importlib.import_module(f"{PACKAGE_ALIAS}.{name}")


# -- validation (everything before the first render) ---------------------------------------------
def validate(args) -> dict:
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        raise CmpError(f"unknown method(s) {', '.join(unknown)}; known: {', '.join(METHODS)}")
    if args.samples < 1:
        raise CmpError("--samples must be at least 1")
    if not (args.env >= 0.0 and math.isfinite(args.env)) or not 1 <= args.env_directions <= 64:
        raise CmpError("--env must be >= 0 and --env-directions between 1 and 64")
    res = parse_resolution(args.resolution)
    asset_mod = addon_module("trainer.core.asset")
    errors_mod = addon_module("trainer.core.errors")
    assets = []
    for a in args.asset:
        try:
            assets.append(asset_mod.read_asset(a))
        except errors_mod.NBTFError as exc:
            raise CmpError(f"cannot use asset: {exc}") from None
    out = pathlib.Path(args.out).resolve()
    check_writable(out, "output folder")
    fits = [] if assets or args.no_fit else fit_specs(args, methods)
    cache = None
    if fits:
        if args.fit_latent < 1 or args.fit_steps < 1 or args.fit_lobe_steps < 1 or not args.fit_minutes > 0:
            raise CmpError("--fit-latent, --fit-steps, --fit-lobe-steps and --fit-minutes must be positive")
        cache = pathlib.Path(args.cache).resolve()
        check_writable(cache, "cache folder")
    source = load_source(args.src, args.orientation)
    for a in assets:
        if (a.height, a.width) != (source["dataset"].height, source["dataset"].width):
            raise CmpError(f"{a.path}: asset texel grid {a.width} x {a.height} differs from the source's "
                           f"{source['dataset'].width} x {source['dataset'].height}")
    return {"methods": methods, "resolution": res, "assets": assets, "out": out, "source": source,
            "fits": fits, "cache": cache, "no_fit": bool(args.no_fit)}


def check_writable(folder: pathlib.Path, what: str) -> None:
    try:
        folder.mkdir(parents=True, exist_ok=True)
        probe = folder / f".write_probe-{os.getpid()}"
        probe.write_text("ok")
        probe.unlink()
    except OSError as exc:
        raise CmpError(f"{folder}: {what} cannot be written: {exc.strerror or exc}") from None


def load_source(src: str | None, orientation: str | None = None) -> dict:
    formats = addon_module("trainer.formats")
    synth = addon_module("trainer.synth")
    errors_mod = addon_module("trainer.core.errors")
    sampling_mod = addon_module("trainer.core.sampling")
    try:
        if src is None:
            d = DEFAULT_SOURCE
            ds = synth.make_synthetic(d["material"], d["size"], sampling_mod.parse_spec(d["sampling"]), seed=d["seed"])
            return {"dataset": ds, "ground_truth": ds, "label": ds.source, "path": None}
        ds = formats.open_btf(src, **({"orientation": orientation} if orientation else {}))
    except errors_mod.NBTFError as exc:
        raise CmpError(str(exc)) from None
    try:
        truth = addon_module("trainer.synth.ground_truth").load_ground_truth(src, ds.sampling)
    except errors_mod.NBTFError as exc:
        raise CmpError(str(exc)) from None
    return {"dataset": ds, "ground_truth": truth, "label": ds.source, "path": pathlib.Path(src).resolve()}


# -- first-use fits (no --asset): small assets, cached -------------------------------------------
def say(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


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
    fp = addon_module("trainer.core.asset").source_fingerprint(source["dataset"], n_samples=1024)
    h = hashlib.sha256(fp["sha256"].encode("ascii"))
    path = source.get("path")
    if path is None:
        d = DEFAULT_SOURCE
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


def _remove_stale_tmp(folder: pathlib.Path) -> None:
    now = time.time()
    for p in folder.glob(".tmp-*"):
        try:
            if now - p.stat().st_mtime > STALE_TMP_S:
                shutil.rmtree(p, ignore_errors=True)
        except OSError:
            pass


def _cached_asset(path: pathlib.Path):
    """The asset at ``path`` if it is there and reads back; a broken one is moved aside and removed."""
    if not path.exists():
        return None
    try:
        return addon_module("trainer.core.asset").read_asset(path)
    except addon_module("trainer.core.errors").NBTFError as exc:
        say(f"cached asset {path} cannot be used ({exc}): fitting it again")
        trash = pathlib.Path(tempfile.mkdtemp(prefix=".tmp-broken-", dir=path.parent))
        os.replace(path, trash / path.name)
        shutil.rmtree(trash, ignore_errors=True)
        return None


def _publish(tmp: pathlib.Path, dest: pathlib.Path) -> None:
    """Move a finished ``tmp`` into place in one rename; another run that got there first wins."""
    try:
        os.rename(tmp, dest)
    except OSError:
        if not dest.exists():
            raise


def _stream(what: str, cmd: list[str], log: pathlib.Path, failed_log: pathlib.Path) -> None:
    """Run a trainer command, its output streaming to stderr (progress compacted, a line at least every
    10 s: ``trainer.commands.demo.stream``); on failure its log is kept as ``failed_log``, named in the error."""
    demo = addon_module("trainer.commands.demo")
    errors_mod = addon_module("trainer.core.errors")
    try:
        demo.stream(cmd, log, show=say, cwd=ROOT)
    except errors_mod.NBTFError as exc:
        m = re.search(r"exit -?\d+", str(exc))
        try:
            os.replace(log, failed_log)
        except OSError:
            failed_log = log
        raise CmpError(f"{what} failed ({m.group(0) if m else exc}); its log: {failed_log}") from None


def _default_source_on_disk(sdir: pathlib.Path, python: str) -> pathlib.Path:
    """The embedded fabric written as an image folder for the trainer (once per cache folder)."""
    folder = sdir / "source"
    path = folder / "fabric_btf"
    if path.is_dir() and addon_module("trainer.synth.ground_truth").sidecar_path(path).is_file():
        return path
    tmp = pathlib.Path(tempfile.mkdtemp(prefix=".tmp-source-", dir=sdir))
    try:
        d = DEFAULT_SOURCE
        _stream("writing the embedded fabric", [python, "-m", "trainer", "synth", str(tmp / path.name), "--material",
                d["material"], "--size", str(d["size"]), "--sampling", d["sampling"], "--seed", str(d["seed"])],
                tmp / "synth.log", sdir / "source.failed.log")
        _publish(tmp, folder)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return path


def ensure_assets(cfg, args) -> list[dict]:
    """Without --asset: read the cached fits the modes need, fitting the missing ones first (into a
    ``.tmp-*`` folder renamed into place when done, so the cache never holds a half-written asset).
    Appends the assets to ``cfg["assets"]``; returns one record per fit for the report."""
    specs = cfg["fits"]
    if not specs:
        return []
    ident = source_identity(cfg["source"])
    sdir = cfg["cache"] / ident["folder"]
    try:
        sdir.mkdir(parents=True, exist_ok=True)
        _remove_stale_tmp(sdir)
        info = {"source": cfg["source"]["label"], "path": str(cfg["source"]["path"] or "(embedded default)"),
                "fingerprint": ident["fingerprint"], "fits": {s["folder"]: s["args"] for s in specs}}
        addon_module("trainer.core.atomic").atomic_write_text(sdir / "source.json", json.dumps(info, indent=2) + "\n")
    except OSError as exc:
        raise CmpError(f"{sdir}: cache folder cannot be written: {exc.strerror or exc}") from None
    records, found = [], {}
    for s in specs:
        found[s["folder"]] = _cached_asset(sdir / s["folder"] / f"{s['label']}.nbtf")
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
                src = _default_source_on_disk(sdir, python)
            for s in todo:
                stage += 1
                say(f"[fit {stage}/{n}] fitting {s['label']} ({' '.join(s['args'])})")
                t0 = time.perf_counter()
                tmp = pathlib.Path(tempfile.mkdtemp(prefix=f".tmp-{s['folder']}-", dir=sdir))
                try:
                    _stream(f"fitting {s['label']}", [python, "-m", "trainer", "fit", str(src),
                                                      str(tmp / f"{s['label']}.nbtf"), *s["args"], "--progress-jsonl"],
                            tmp / "fit.log", sdir / f"{s['folder']}.failed.log")
                    _publish(tmp, sdir / s["folder"])
                    (sdir / f"{s['folder']}.failed.log").unlink(missing_ok=True)   # an earlier failure's
                finally:
                    shutil.rmtree(tmp, ignore_errors=True)
                s["seconds"] = time.perf_counter() - t0
        except OSError as exc:
            raise CmpError(f"{sdir}: cache folder cannot be written: {exc.strerror or exc}") from None
    for s in specs:
        path = sdir / s["folder"] / f"{s['label']}.nbtf"
        asset = found[s["folder"]] or _cached_asset(path)
        if asset is None:
            raise CmpError(f"{path}: the fitted asset cannot be read")
        cfg["assets"].append(asset)
        records.append({"label": s["label"], "path": str(path), "cached": found[s["folder"]] is not None,
                        "fit_seconds": s.get("seconds"), "args": s["args"]})
    cfg["cache_folder"] = sdir
    return records


# -- scene ------------------------------------------------------------------------------------------
def build_default_scene(bpy, args, resolution):
    """A cloth draped over a sphere, a key sun, a camera. Returns (cloth object, sun object)."""
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    mesh = bpy.data.meshes.new("Cloth")
    n = 96
    xs = np.linspace(-1.6, 1.6, n)
    verts, faces, uvs = [], [], []
    for y in xs:
        for x in xs:
            # a cloth draped over a ball: a smooth dome, a skirt, and radial folds growing outwards
            r = math.hypot(x, y)
            dome = 0.95 / (1.0 + (r / 0.8) ** 4)
            folds = 0.06 * math.sin(7.0 * math.atan2(y, x)) * min(1.0, max(0.0, r - 0.7) / 0.6)
            z = dome + folds * (1.0 - dome)
            verts.append((x, y, z))
    for j in range(n - 1):
        for i in range(n - 1):
            a = j * n + i
            faces.append((a, a + 1, a + n + 1, a + n))
    mesh.from_pydata(verts, [], faces)
    uv = mesh.uv_layers.new(name="UVMap")
    for poly in mesh.polygons:
        for li in poly.loop_indices:
            vi = mesh.loops[li].vertex_index
            uvs.append(((vi % n) / (n - 1) * args.tiles, (vi // n) / (n - 1) * args.tiles))
    uv.data.foreach_set("uv", np.asarray(uvs, dtype=np.float32).ravel())
    for poly in mesh.polygons:
        poly.use_smooth = True
    cloth = bpy.data.objects.new("Cloth", mesh)
    scene.collection.objects.link(cloth)

    sun_data = bpy.data.lights.new("Key", "SUN")
    sun_data.energy = args.strength
    sun_data.angle = 0.0
    sun = bpy.data.objects.new("Key", sun_data)
    th, ph = math.radians(args.light_theta), math.radians(args.light_phi)
    sun.rotation_euler = (th, 0.0, ph + math.pi / 2)
    scene.collection.objects.link(sun)

    cam = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
    cam.location = (0.0, -4.2, 3.4)
    cam.rotation_euler = (math.radians(52), 0.0, 0.0)
    scene.collection.objects.link(cam)
    scene.camera = cam
    configure_render(scene, resolution, args.env)
    return cloth, sun


def configure_render(scene, resolution, env: float = 0.0):
    addon_module("blender_addon.bpy_env").measurement_render(scene, resolution, film_transparent=True)
    if scene.world is None:
        scene.world = bpy_module().data.worlds.new("World")
    scene.world.color = (0.0, 0.0, 0.0)
    # a new world is node-based with a grey background: black, or the constant white --env
    for node in scene.world.node_tree.nodes if scene.world.node_tree else ():
        if node.type == "BACKGROUND":
            node.inputs["Color"].default_value = (1.0, 1.0, 1.0, 1.0)
            node.inputs["Strength"].default_value = float(env)


def bpy_module():
    import bpy
    return bpy


def find_scene_objects(bpy):
    """In a user's .blend: the active (or first) mesh object and the first sun/point/spot light."""
    scene = bpy.context.scene
    obj = bpy.context.view_layer.objects.active
    if obj is None or obj.type != "MESH":
        obj = next((o for o in scene.objects if o.type == "MESH"), None)
    light = next((o for o in scene.objects if o.type == "LIGHT" and o.data.type in ("SUN", "POINT", "SPOT")), None)
    if obj is None or light is None or scene.camera is None:
        raise CmpError("the scene needs a mesh object, a sun/point/spot light and a camera")
    if not obj.data.uv_layers:
        raise CmpError(f"object {obj.name!r} has no UV map")
    return obj, light


# -- rendering --------------------------------------------------------------------------------------
class StatsProbe:
    """Cycles' own peak memory, read from the render_stats handler strings."""

    def __init__(self, bpy):
        self.bpy, self.peak_mb = bpy, 0.0

    def __call__(self, stats, *_):
        import re
        m = re.search(r"Peak[: ]+([\d.]+)\s*([MG])", str(stats))
        if m:
            self.peak_mb = max(self.peak_mb, float(m.group(1)) * (1024 if m.group(2) == "G" else 1))

    def __enter__(self):
        self.bpy.app.handlers.render_stats.append(self)
        return self

    def __exit__(self, *exc):
        if self in self.bpy.app.handlers.render_stats:
            self.bpy.app.handlers.render_stats.remove(self)


def render_to_exr(bpy, scene, path: pathlib.Path, samples: int, multilayer: bool = False) -> dict:
    scene.cycles.samples = samples
    s = scene.render.image_settings
    # Blender 5 splits the media type (single or multi-layer) from the file format
    s.media_type = "MULTI_LAYER_IMAGE" if multilayer else "IMAGE"
    s.file_format = "OPEN_EXR_MULTILAYER" if multilayer else "OPEN_EXR"
    s.color_depth = "32"
    s.exr_codec = "ZIP"
    if not multilayer:
        s.color_mode = "RGBA"
    scene.render.filepath = str(path)
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    with StatsProbe(bpy) as probe:
        t0 = time.perf_counter()
        bpy.ops.render.render(write_still=True)
        seconds = time.perf_counter() - t0
    rss1 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return {"seconds": seconds, "seconds_per_sample": seconds / samples, "samples": samples,
            "cycles_peak_mb": probe.peak_mb or None, "process_peak_rss_mb": rss1 / 1024,
            "process_peak_growth_mb": (rss1 - rss0) / 1024}


def read_rgba(path: pathlib.Path) -> np.ndarray:
    import OpenEXR
    with OpenEXR.File(str(path)) as f:
        ch = f.channels()
        if "RGBA" in ch:
            return np.asarray(ch["RGBA"].pixels, dtype=np.float32)
        if "RGB" in ch:
            rgb = np.asarray(ch["RGB"].pixels, dtype=np.float32)
            return np.concatenate([rgb, np.ones_like(rgb[..., :1])], axis=-1)
        return np.stack([np.asarray(ch[c].pixels, dtype=np.float32) for c in "RGBA"], axis=-1)


def read_multilayer(path: pathlib.Path) -> dict[str, np.ndarray]:
    import OpenEXR
    out = {}
    with OpenEXR.File(str(path)) as f:
        for part in f.parts:
            for name, ch in part.channels.items():
                out[name.split(".")[-1] if "." in name else name] = np.asarray(ch.pixels, dtype=np.float32)
    return out


def write_rgb_exr(path: pathlib.Path, rgb: np.ndarray) -> None:
    import OpenEXR
    hdr = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with OpenEXR.File(hdr, {"RGB": np.ascontiguousarray(rgb[..., :3], dtype=np.float32)}) as f:
        f.write(str(path))


def srgb_png(path: pathlib.Path, rgb: np.ndarray, alpha: np.ndarray | None = None) -> None:
    from PIL import Image
    x = np.clip(np.nan_to_num(rgb[..., :3]), 0.0, 1.0)
    x = np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)
    img = (x * 255 + 0.5).astype(np.uint8)
    if alpha is not None:
        img = np.concatenate([img, (np.clip(alpha, 0, 1)[..., None] * 255 + 0.5).astype(np.uint8)], axis=-1)
    Image.fromarray(img).save(path)


def error_png(path: pathlib.Path, err: np.ndarray, scale: float) -> None:
    """Signed error of the luminance as a diverging colour map (blue = too dark, red = too bright)."""
    import matplotlib
    matplotlib.use("Agg")
    from matplotlib import colormaps
    from PIL import Image
    lum = err[..., :3] @ np.array([0.2126, 0.7152, 0.0722])
    rgba = colormaps["RdBu_r"](np.clip(0.5 + 0.5 * lum / max(scale, 1e-12), 0, 1))
    Image.fromarray((rgba[..., :3] * 255 + 0.5).astype(np.uint8)).save(path)


# -- materials --------------------------------------------------------------------------------------
def aov_material(bpy, scene):
    """Writes the shading point's UV, normal, tangent and view vector into AOV passes."""
    for name in AOVS:
        if name not in scene.view_layers[0].aovs:
            aov = scene.view_layers[0].aovs.add()
            aov.name, aov.type = name, "COLOR"
    mat = bpy.data.materials.new("NBTF_AOV_probe")
    nt = mat.node_tree
    nt.nodes.clear()
    geo = nt.nodes.new("ShaderNodeNewGeometry")
    tc = nt.nodes.new("ShaderNodeTexCoord")
    tan = nt.nodes.new("ShaderNodeTangent")
    tan.direction_type = "UV_MAP"
    tan.uv_map = "UVMap"
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    em = nt.nodes.new("ShaderNodeEmission")
    em.inputs["Strength"].default_value = 0.0
    nt.links.new(em.outputs[0], out.inputs["Surface"])
    for name, socket in (("uv", tc.outputs["UV"]), ("normal", geo.outputs["Normal"]),
                         ("tangent", tan.outputs["Tangent"]), ("incoming", geo.outputs["Incoming"])):
        node = nt.nodes.new("ShaderNodeOutputAOV")
        node.aov_name = name
        nt.links.new(socket, node.inputs["Color"])
    return mat


def lambert_material(bpy, albedo: np.ndarray, tiles_node_uv: bool = True):
    """Diffuse BSDF whose colour is the per-texel mean albedo (Closest filtering, tiled by the UVs)."""
    h, w, _ = albedo.shape
    img = bpy.data.images.new("NBTF_lambert_albedo", w, h, alpha=True, float_buffer=True)
    img.colorspace_settings.name = "Non-Color"
    rgba = np.concatenate([albedo, np.ones((h, w, 1), np.float32)], axis=-1)
    img.pixels.foreach_set(np.ascontiguousarray(rgba[::-1]).ravel())  # Blender stores rows bottom-up
    img.pack()
    mat = bpy.data.materials.new("NBTF_lambert")
    nt = mat.node_tree
    nt.nodes.clear()
    tex = nt.nodes.new("ShaderNodeTexImage")
    tex.image, tex.interpolation, tex.extension = img, "Closest", "REPEAT"
    dif = nt.nodes.new("ShaderNodeBsdfDiffuse")
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    nt.links.new(tex.outputs["Color"], dif.inputs["Color"])
    nt.links.new(dif.outputs[0], out.inputs["Surface"])
    return mat


def mean_albedo(ds, max_configs: int = 400) -> np.ndarray:
    """Per-texel albedo of the best Lambertian fit: pi * mean of f over (a subset of) configurations."""
    idx = np.linspace(0, ds.n_configs - 1, min(max_configs, ds.n_configs)).astype(int)
    vals = ds.block(0, 0, ds.height, ds.width, idx).astype(np.float64)
    if ds.cosine_included:
        cos_l = np.maximum(np.cos(ds.sampling.light_theta[idx]), 1e-3)
        vals = vals / cos_l[None, None, :, None]
    return (np.pi * vals.mean(axis=2)).astype(np.float32)


def assign(obj, mat):
    obj.data.materials.clear()
    obj.data.materials.append(mat)


# -- reference from the AOV pass --------------------------------------------------------------------
def tangent_frames(aov: dict[str, np.ndarray]):
    n = aov["normal"][..., :3].astype(np.float64)
    t = aov["tangent"][..., :3].astype(np.float64)
    n /= np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
    t -= n * np.sum(t * n, axis=-1, keepdims=True)
    t /= np.maximum(np.linalg.norm(t, axis=-1, keepdims=True), 1e-12)
    b = np.cross(n, t)
    return t, b, n


def to_tangent(v, t, b, n):
    return np.stack([np.sum(v * t, -1), np.sum(v * b, -1), np.sum(v * n, -1)], axis=-1)


def reference_image(aov, lights: list[tuple[np.ndarray, np.ndarray]], truth, dataset) -> np.ndarray:
    """Radiance at each pixel from the closed-form BTF (or interpolated measurement).

    ``lights``: (world direction towards the light, RGB irradiance at normal incidence) pairs: the
    key sun, plus, with an environment, many fixed directions standing for it.
    """
    # Cycles accumulates AOV colour and alpha per contribution (alpha reached 9 at 1 sample on folds):
    # the per-pixel mean is colour / alpha; pixels mixing several surfaces are left out.
    alpha = aov["uv"][..., 3]
    aov = {k: v / np.maximum(alpha, 1e-12)[..., None] for k, v in aov.items() if k in AOVS}
    t, b, n = tangent_frames(aov)
    covered = (alpha > 0.5) & (np.linalg.norm(aov["normal"][..., :3], axis=-1) > 0.99) & (
        np.linalg.norm(aov["tangent"][..., :3], axis=-1) > 0.99)
    sel = covered
    wo = to_tangent(aov["incoming"][..., :3].astype(np.float64), t, b, n)[sel]
    tsel, bsel, nsel = t[sel], b[sel], n[sel]
    uv = aov["uv"][..., :2].astype(np.float64)
    u = np.mod(uv[..., 0], 1.0)[sel]
    v = np.mod(uv[..., 1], 1.0)[sel]
    # texel (0, 0) is the top-left of the map; UV v = 1 is the top of an image in Blender
    tx = np.clip((u * dataset.width).astype(int), 0, dataset.width - 1)
    ty = np.clip(((1.0 - v) * dataset.height).astype(int), 0, dataset.height - 1)
    interp = None if truth is not None else addon_module("trainer.core.interpolate").Interpolator(dataset.sampling)
    total = np.zeros((int(sel.sum()), 3))
    for direction, irradiance in lights:
        wi = to_tangent(np.broadcast_to(np.asarray(direction, np.float64), wo.shape), tsel, bsel, nsel)
        up = (wi[:, 2] > 0) & (wo[:, 2] > 0)
        if not up.any():
            continue
        if truth is not None:
            vals = np.zeros_like(total)
            vals[up] = truth.evaluate_uv(u[up], v[up], wi[up], wo[up])
        else:
            cfg, wts = interp.weights(wi, wo)
            flat = ty * dataset.width + tx
            vals = np.zeros_like(total)
            for j in range(cfg.shape[1]):
                vals += wts[:, j:j + 1] * dataset.values(flat, cfg[:, j])
            vals *= up[:, None]
            if not dataset.cosine_included:
                vals *= np.maximum(wi[:, 2:3], 0.0)
        total += np.asarray(vals, np.float64) * np.asarray(irradiance, np.float64)[None, :]
    img = np.zeros(covered.shape + (3,), dtype=np.float64)
    img[sel] = total
    return np.concatenate([img, covered[..., None].astype(np.float64)], axis=-1).astype(np.float32)


def environment_lights(strength: float, count: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """A constant white world of radiance ``strength`` as ``2 * count`` directions over the whole sphere
    (``osl.world.world_directions_constant``, the set the BTF materials use with fewer directions)."""
    dirs, weights = addon_module("osl.world").world_directions_constant(2 * count)
    return [(d, np.full(3, strength * w)) for d, w in zip(dirs, weights)]


# -- report -----------------------------------------------------------------------------------------
def rmse(a: np.ndarray, b: np.ndarray, mask: np.ndarray) -> float:
    d = (a[..., :3] - b[..., :3])[mask]
    return float(np.sqrt(np.mean(d ** 2))) if d.size else float("nan")


def write_report(out: pathlib.Path, report: dict) -> None:
    atomic = addon_module("trainer.core.atomic")   # a kill never leaves a half report
    atomic.atomic_write_text(out / "report.json", json.dumps(report, indent=2))
    env = report.get("env")
    env_text = (f", constant white environment {env['strength']} (BTF materials: {env['directions']} directions; "
                "reference: 512 over the sphere)") if env else ""
    lines = [f"# Render comparison: {report['source']}", "",
             f"{report['resolution'][0]} x {report['resolution'][1]} px, {report['samples']} samples, "
             f"key sun at theta {report['light']['theta_deg']} deg, strength {report['light']['strength']}"
             + env_text + "; direct light only.", "",
             f"RMSE over the {report.get('reference_pixels', '?')} pixels that see one surface; "
             f"{report.get('excluded_pixels', '?')} pixels mixing several surfaces (silhouettes, folds) are left "
             "out of the reference and of every RMSE.", "",
             *report_table(report)]
    missing = [r["label"] for r in report["renders"] if r["status"] not in ("done", "skipped")]
    skipped = [f"{r['label']} ({r.get('reason')})" for r in report["renders"] if r["status"] == "skipped"]
    lines += ["", f"Missing: {', '.join(missing)}" if missing else "All renders done.", ""]
    if skipped:
        lines += [f"Skipped: {'; '.join(skipped)}.", ""]
    if report.get("fits"):
        lines += ["Assets fitted on first use (cache " + str(report.get("cache")) + "): " + "; ".join(
            f"{f['label']} " + ("cached" if f["cached"] else f"fitted in {f['fit_seconds']:.0f} s")
            + f" (`fit {' '.join(f['args'])}`)" for f in report["fits"]) + ".", ""]
    for key, title in (("contact_sheet", "Contact sheet"), ("pareto", "Speed / accuracy")):
        if report.get(key):
            lines += [f"![{title}]({os.path.basename(report[key])})", ""]
    atomic.atomic_write_text(out / "report.md", "\n".join(lines))


def report_table(report: dict) -> list[str]:
    """The markdown table of the renders (report.md; printed at the end of a run)."""
    lines = ["| method | mode | status | render s | s / sample | RMSE vs reference | stored coefficients "
             "| bytes on disk |", "|---|---|---|---:|---:|---:|---:|---:|"]
    for r in report["renders"]:
        def fmt(key, spec, r=r):
            v = r.get(key)
            return format(v, spec) if isinstance(v, (int, float)) and v is not None else "-"
        lines.append(f"| {r['label']} | {r.get('mode', '-')} | {r['status']} | {fmt('seconds', '.2f')} "
                     f"| {fmt('seconds_per_sample', '.4f')} | {fmt('rmse', '.5f')} | {fmt('coefficients', ',')} "
                     f"| {fmt('bytes_on_disk', ',')} |")
    return lines


def contact_sheet(out: pathlib.Path, renders: list[dict]) -> str | None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from PIL import Image
    done = [r for r in renders if r["status"] == "done"]
    if not done:
        return None
    rows = 2 if any(r.get("error_png") for r in done) else 1
    fig, axes = plt.subplots(rows, len(done), figsize=(3.2 * len(done), 2.9 * rows), squeeze=False)
    for i, r in enumerate(done):
        ax = axes[0, i]
        ax.imshow(Image.open(out / r["png"]))
        sub = f"{r['seconds']:.1f} s" + (f", RMSE {r['rmse']:.4f}" if r.get("rmse") is not None else "")
        ax.set_title(f"{r['label']}\n{sub}", fontsize=9)
        ax.axis("off")
        if rows == 2:
            axes[1, i].axis("off")
            if r.get("error_png"):
                axes[1, i].imshow(Image.open(out / r["error_png"]))
                axes[1, i].set_title("signed error (luminance)", fontsize=8)
    fig.tight_layout()
    path = out / "contact_sheet.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return str(path)


def pareto_plot(out: pathlib.Path, renders: list[dict]) -> str | None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    pts = [r for r in renders if r["status"] == "done" and r.get("rmse") is not None and r["method"] != "reference"]
    if not pts:
        return None
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 4))
    for r in pts:
        a1.scatter(r["seconds_per_sample"] * 1000, r["rmse"])
        a1.annotate(r["label"], (r["seconds_per_sample"] * 1000, r["rmse"]), fontsize=8)
        if r.get("coefficients"):
            a2.scatter(r["coefficients"], r["rmse"])
            a2.annotate(r["label"], (r["coefficients"], r["rmse"]), fontsize=8)
    a1.set_xlabel("render time per sample (ms)")
    a2.set_xlabel("stored coefficients")
    a2.set_xscale("log")
    for a in (a1, a2):
        a.set_ylabel("RMSE vs reference (linear radiance)")
        a.grid(alpha=0.3)
    fig.suptitle("Speed / accuracy / storage")
    fig.tight_layout()
    path = out / "pareto.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return str(path)


# -- main -------------------------------------------------------------------------------------------
SKIP_REASONS = {"closure": "no neural asset with a lobe decoder", "closure_nodes": "no neural asset with closure "
                "tables", "neural": "no neural asset", "pca": "no PCA asset"}


def plan(cfg) -> list[dict]:
    """One item per render; a requested mode that no asset has is one ``skip`` item (listed, not rendered)."""
    items = []
    for m in cfg["methods"]:
        before = len(items)
        if m == "closure":   # closure mode: the neural assets' lobe decoders, lit by Cycles
            for a in cfg["assets"]:
                if a.method == "neural" and a.lobe_decoder is not None:
                    items.append({"method": m, "label": f"closure({a.latents.shape[-1]}) {a.name}", "asset": a})
        elif m == "closure_nodes":   # the same material without OSL: its closure node group (GPU, EEVEE)
            for a in cfg["assets"]:
                if a.method == "neural" and getattr(a, "closure_tables", None) is not None:
                    items.append({"method": m, "label": f"closure nodes({a.latents.shape[-1]}) {a.name}",
                                  "asset": a})
        elif m in ("neural", "pca"):
            for a in cfg["assets"]:
                if a.method == m:
                    k = a.latents.shape[-1] if a.latents is not None else a.pca_coeffs.shape[-1]
                    items.append({"method": m, "label": f"{m}({k}) {a.name}", "asset": a})
        else:
            items.append({"method": m, "label": m})
        if len(items) == before:
            why = SKIP_REASONS[m] + (" (--no-fit and no --asset)" if cfg.get("no_fit") and not cfg["assets"] else "")
            items.append({"method": m, "label": MODE_NAMES[m], "skip": why})
    for i, it in enumerate(items):
        it["file"] = f"{i:02d}_{it['method']}"
        it["mode"] = MODE_NAMES[it["method"]]
    return items


def run(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    try:
        cfg = validate(args)
        fits = ensure_assets(cfg, args)
    except CmpError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted while fitting: nothing of it is left in the cache", file=sys.stderr)
        return 130
    import bpy
    bpy_env = addon_module("blender_addon.bpy_env")
    bpy_env.ensure_oslquery()
    out, res = cfg["out"], cfg["resolution"]
    if args.blend:
        bpy.ops.wm.open_mainfile(filepath=args.blend)
    if args.blend or len(bpy.data.objects) > 0 and bpy.data.filepath:
        try:
            obj, light = find_scene_objects(bpy)
        except CmpError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        configure_render(bpy.context.scene, res, args.env)
    else:
        obj, light = build_default_scene(bpy, args, res)
    scene = bpy.context.scene
    items = plan(cfg)
    report = {"source": cfg["source"]["label"], "resolution": list(res), "samples": args.samples,
              "light": {"theta_deg": args.light_theta, "phi_deg": args.light_phi, "strength": light.data.energy},
              "env": {"strength": args.env, "directions": args.env_directions} if args.env > 0 else None,
              "modes": [MODE_NAMES[m] for m in cfg["methods"]],
              "fits": fits, "cache": str(cfg["cache_folder"]) if fits else None,
              "renders": [{"method": i["method"], "mode": i["mode"], "label": i["label"],
                           **({"status": "skipped", "reason": i["skip"]} if i.get("skip") else {"status": "missing"})}
                          for i in items]}
    write_report(out, report)

    # a Blender sun shines along its local -Z: the direction towards it is local +Z.
    # matrix_world is stale until the view layer is evaluated (it read (0, 0, 1) before this call).
    bpy.context.view_layer.update()
    sun_dir = np.array(light.matrix_world.to_3x3().col[2], dtype=np.float64)
    sun_dir /= np.linalg.norm(sun_dir)
    strength = float(light.data.energy)
    ds = cfg["source"]["dataset"]

    print("rendering the geometry (AOV) pass", file=sys.stderr)
    assign(obj, aov_material(bpy, scene))
    scene.cycles.shading_system = False  # Cycles writes no AOVs from OSL shading (measured: all zero)
    aov_info = render_to_exr(bpy, scene, out / "aov_pass.exr", 1, multilayer=True)
    scene.cycles.shading_system = True
    aov = read_multilayer(out / "aov_pass.exr")
    lights = [(sun_dir, np.full(3, strength))]
    if args.env > 0:
        lights += environment_lights(args.env, 256)  # 512 directions over the sphere
    reference = reference_image(aov, lights, cfg["source"]["ground_truth"], ds)
    mask = reference[..., 3] > 0.5
    report["reference_pixels"] = int(mask.sum())
    report["excluded_pixels"] = int(((aov["uv"][..., 3] > 0.5) & ~mask).sum())
    peak = float(np.percentile(reference[..., :3][mask], 99)) if mask.any() else 1.0

    material_mod = None
    try:
        for entry, it in zip(report["renders"], items):
            if it.get("skip"):
                print(f"skipping {it['mode']}: {it['skip']}", file=sys.stderr)
                continue
            print(f"rendering {it['label']} ({it['mode']})", file=sys.stderr)
            exr = out / f"{it['file']}.exr"
            if it["method"] == "reference":
                write_rgb_exr(exr, reference)
                img, info = reference, {"seconds": aov_info["seconds"], "seconds_per_sample": None,
                                        "note": "AOV pass render time + numpy evaluation"}
            else:
                if it["method"] != "lambert":
                    material_mod = material_mod or addon_module("blender_addon.material")
                if it["method"] == "lambert":
                    mat = lambert_material(bpy, mean_albedo(ds))
                    # the BTF materials exclude the cloth from the key light (they add it themselves);
                    # the diffuse BSDF needs Cycles to light it
                    light.light_linking.receiver_collection = None
                elif it["method"] in ("closure", "closure_nodes"):
                    # Cycles lights it (the sun, the world); the builder drops our key-light linking.
                    # closure_nodes: the same material switched to Representation PCA (its node group)
                    representation = "pca" if it["method"] == "closure_nodes" else "neural"
                    mat = material_mod.build_material(it["asset"], obj, mode="closure", representation=representation,
                                                      uv_scale=1.0)
                else:
                    # the cloth's UVs already carry the tiling, so the material uses them as they are
                    mat = material_mod.build_material(it["asset"], obj, lights=[light], mode="key_lights",
                                                      representation=it["method"], uv_scale=1.0,
                                                      world_directions=args.env_directions if args.env > 0 else 0)
                assign(obj, mat)
                osl = scene.cycles.shading_system
                if it["method"] == "closure_nodes":
                    scene.cycles.shading_system = False   # SVM, as GPU Cycles renders it
                try:
                    info = render_to_exr(bpy, scene, exr, args.samples)
                finally:
                    scene.cycles.shading_system = osl
                img = read_rgba(exr)
                if it.get("asset") is not None:
                    counts = it["asset"].manifest.get("coefficients", {})
                    info["coefficients"] = counts.get("total")
                    info["bytes_on_disk"] = it["asset"].manifest.get("bytes_on_disk") or sum(
                        f.stat().st_size for f in pathlib.Path(it["asset"].path).iterdir() if f.is_file())
            entry.update(info)
            entry["exr"] = exr.name
            entry["png"] = f"{it['file']}.png"
            alpha = img[..., 3] if img.shape[-1] > 3 else None
            srgb_png(out / entry["png"], img[..., :3] / max(peak, 1e-6) * 0.8, alpha)
            if it["method"] != "reference":
                err = img[..., :3] - reference[..., :3]
                write_rgb_exr(out / f"{it['file']}_error.exr", err)
                error_png(out / f"{it['file']}_error.png", err * mask[..., None], scale=0.25 * peak)
                entry["error_exr"] = f"{it['file']}_error.exr"
                entry["error_png"] = f"{it['file']}_error.png"
                entry["rmse"] = rmse(img, reference, mask)
                entry["finite"] = bool(np.isfinite(img).all())
            entry["status"] = "done"
            write_report(out, report)
    except KeyboardInterrupt:
        print("interrupted: the report lists what is missing", file=sys.stderr)
        write_report(out, report)
        return 130
    report["contact_sheet"] = contact_sheet(out, report["renders"])
    report["pareto"] = pareto_plot(out, report["renders"])
    write_report(out, report)
    print("\n".join(report_table(report)))
    print(f"Report: {out / 'report.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(run(script_args(sys.argv)))
