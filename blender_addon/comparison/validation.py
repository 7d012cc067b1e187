# SPDX-License-Identifier: GPL-3.0-or-later
"""Everything checked before the first render: modes, numbers, assets, folders, the source."""

from __future__ import annotations

import math
import os
import pathlib

from ...trainer import formats, synth
from ...trainer.core import asset as asset_mod
from ...trainer.core import sampling
from ...trainer.core.errors import NBTFError
from ...trainer.synth import ground_truth
from . import config
from .assets import fit_specs
from .config import METHODS, CmpError


def parse_resolution(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
        if w < 8 or h < 8 or w > 8192 or h > 8192:
            raise ValueError
    except ValueError:
        raise CmpError(f"--resolution expects WxH between 8 and 8192, got {text!r}") from None
    return w, h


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
    assets = []
    for a in args.asset:
        try:
            assets.append(asset_mod.read_asset(a))
        except NBTFError as exc:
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
    """The BTF to compare against: the dataset, its ground truth (None: interpolate the measurement), a label
    and its path (None: the embedded default, ``config.DEFAULT_SOURCE``)."""
    try:
        if src is None:
            d = config.DEFAULT_SOURCE   # read here, not bound at import: the tests shrink it
            ds = synth.make_synthetic(d["material"], d["size"], sampling.parse_spec(d["sampling"]), seed=d["seed"])
            return {"dataset": ds, "ground_truth": ds, "label": ds.source, "path": None}
        ds = formats.open_btf(src, **({"orientation": orientation} if orientation else {}))
        truth = ground_truth.load_ground_truth(src, ds.sampling)
    except NBTFError as exc:
        raise CmpError(str(exc)) from None
    return {"dataset": ds, "ground_truth": truth, "label": ds.source, "path": pathlib.Path(src).resolve()}
