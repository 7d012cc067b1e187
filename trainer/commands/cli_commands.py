"""The bodies of ``python -m trainer fit | lobes | tables | eval | asset-info | compare`` and their argparse
(``add_subcommands``): plain functions of the parsed ``args`` returning an exit status. The fit itself is
``trainer.commands.cli_fit.fit_asset`` (``trainer.commands.cli_fit`` re-exports these names). With ``--json``
exactly one JSON document goes to stdout; human progress goes to stderr.
"""

from __future__ import annotations

import json
import pathlib
import sys

from ..core.architecture import DEFAULT, DEFAULT_HOLDOUT, PRESETS
from ..core.asset import (
    Asset,
    coefficient_counts,
    jsonable,
    read_asset,
    summary_line,
    write_asset,
)
from ..core.errors import UsageError
from ..fitting.prepare import prepare, split_configs
from .cli_fit import (
    FitOptions,
    _fit_lobes,
    attach_tables,
    fit_asset,
    parse_crop,
    progress_jsonl_logger,
    record_holdouts,
    say,
)


def tables_command(args) -> int:
    """``tables ASSET``: (re)compute the closure node group's tables from the asset's own lobe decoder."""
    asset = read_asset(args.asset)
    if asset.lobe_decoder is None:
        raise UsageError(f"{args.asset}: has no lobe decoder to tabulate; fit one first "
                         "(`python -m trainer lobes ASSET SRC`)")
    out = pathlib.Path(args.out) if args.out else pathlib.Path(args.asset)
    if out.resolve() != pathlib.Path(args.asset).resolve() and out.exists() and not args.overwrite:
        raise UsageError(f"{out}: already exists; pass --overwrite to replace it")
    try:
        stats = attach_tables(asset, say, views=args.views, rank=args.rank, clusters=args.clusters)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    training = asset.manifest.setdefault("training", {})
    training.setdefault("fit", {})["closure_tables"] = stats
    if training.pop("holdout_nodes", None) is not None:   # measured on the old tables; this has no source
        say("the node group's held-out figures were of the old tables and are dropped; "
            "`python -m trainer eval ASSET SRC` measures the new ones")
    return _write_and_report(asset, out, True, None, args.json)


# -- commands -----------------------------------------------------------------------------------
def _emit(doc) -> None:
    json.dump(jsonable(doc), sys.stdout, indent=2, allow_nan=False)
    sys.stdout.write("\n")
    sys.stdout.flush()


def _open(src, orientation: str | None = None):
    """The source; ``orientation``: the Bonn texel order (``--orientation``; formats.bonn.ORIENTATIONS)."""
    from ..formats import open_btf
    return open_btf(src, **({"orientation": orientation} if orientation else {}))


# The options a preset sets; each is None on the command line unless given, and then overrides the preset.
PRESET_KEYS = ("latent", "layers", "width", "activation", "lobe_layers", "lobe_width", "lobe_ramps", "max_steps",
               "lobe_steps", "max_minutes", "holdout")


def options_from_args(args) -> FitOptions:
    """FitOptions from ``fit``'s arguments: an option given on the command line, else the ``--preset``'s,
    else FitOptions' default (the DEFAULT architecture, no step budget)."""
    values = {}
    name = getattr(args, "preset", None)
    if name is not None:
        if name.lower() not in PRESETS:
            raise UsageError(f"--preset {name!r} unknown; choose one of {', '.join(PRESETS)}")
        values.update(PRESETS[name.lower()].fit_options())
    for key in PRESET_KEYS:
        if getattr(args, key, None) is not None:
            values[key] = getattr(args, key)
    return FitOptions(**values, crop=parse_crop(args.crop), seed=args.seed, sanitize=args.sanitize,
                      checkpoint=getattr(args, "checkpoint", None), lobes=not getattr(args, "no_lobes", False),
                      lobe_share=getattr(args, "lobe_share", 0.3), focus=getattr(args, "focus", None),
                      focus_floor=getattr(args, "focus_floor", None), focus_level=getattr(args, "focus_level", None),
                      preset=None if name is None else name.lower(), name=pathlib.Path(args.out).stem)


def fit_command(args) -> int:
    options = options_from_args(args)
    options.validate()
    out = pathlib.Path(args.out)
    if (out.exists() or out.is_symlink()) and not args.overwrite:
        raise UsageError(f"{out}: already exists; pass --overwrite to replace it")
    log = progress_jsonl_logger(options) if args.progress_jsonl else None
    if log is not None:
        options.neural.setdefault("progress", False)  # the JSON lines replace the tqdm bar
        options.lobe.setdefault("progress", False)
        log({"event": "stage", "message": "reading the source"})
    dataset = _open(args.src, getattr(args, "orientation", None))
    asset = fit_asset(dataset, args.method, options, log=log)
    return _write_and_report(asset, out, args.overwrite, log, args.json)


def _write_and_report(asset: Asset, out, overwrite: bool, log, json_doc: bool) -> int:
    """Write the asset (atomically), tell the add-on's runner and the user, emit --json."""
    if asset.albedo is None:   # the exact key-light modes' ambient term (trainer.core.albedo), stored at export
        from ..core.albedo import directional_albedo, quadrature_for

        if log is not None:
            log({"event": "stage", "message": "integrating the texel albedo"})
        asset.albedo = directional_albedo(asset, *quadrature_for(asset.height, asset.width))
    if log is not None:
        log({"event": "stage", "message": "writing the asset"})
    path = write_asset(asset, out, overwrite=overwrite)
    say(f"wrote {path}: {summary_line(asset)}")
    if log is not None:
        log({"event": "done", "asset": str(path)})
    if json_doc:
        _emit(info_document(asset))
    return 0


def lobes_command(args) -> int:
    """``lobes ASSET SRC``: fit closure mode's lobe decoder onto an existing neural asset's latents.

    The configurations, whitening and latents are the asset's own (its recorded holdout and seed), so the
    asset keeps one set of maps; the result replaces ASSET (atomically) or goes to ``--out``.
    """
    asset = read_asset(args.asset)
    if asset.method != "neural":
        raise UsageError(f"{args.asset}: a {asset.method} asset has no latents for a lobe decoder; fit a neural one")
    if asset.manifest.get("training", {}).get("focus"):
        raise UsageError(f"{args.asset}: was fitted to a shot (fit --focus); fit it again with --focus, which "
                         "fits the lobes too")
    out = pathlib.Path(args.out) if args.out else pathlib.Path(args.asset)
    if out.resolve() != pathlib.Path(args.asset).resolve() and out.exists() and not args.overwrite:
        raise UsageError(f"{out}: already exists; pass --overwrite to replace it")
    max_steps = getattr(args, "max_steps", None)
    if max_steps is not None and max_steps < 1:
        raise UsageError(f"--max-steps must be a positive integer (training steps), got {max_steps}")
    log = progress_jsonl_logger(FitOptions(max_minutes=args.max_minutes, lobe_steps=max_steps), lobes_only=True) \
        if args.progress_jsonl else None
    if log is not None:
        log({"event": "stage", "message": "reading the source"})
    dataset = _open(args.src, getattr(args, "orientation", None))
    crop = asset.manifest.get("source", {}).get("crop")
    if crop and (dataset.height, dataset.width) != (asset.height, asset.width):
        dataset = dataset.crop(*crop)
    if (dataset.height, dataset.width) != (asset.height, asset.width):
        raise UsageError(f"{args.src}: {dataset.width} x {dataset.height} texels, the asset {asset.width} x "
                         f"{asset.height}; give the source the asset was fitted on")
    opts = asset.manifest.get("training", {}).get("options", {})
    train_idx, hold_idx = split_configs(dataset.n_configs, float(opts.get("holdout", 0.0)), int(opts.get("seed", 0)))
    if train_idx.size != asset.sampling.n_configs:
        raise UsageError(f"{args.src}: {train_idx.size} training configurations, the asset was fitted on "
                         f"{asset.sampling.n_configs}; give the source the asset was fitted on")
    options = FitOptions(latent=asset.k, activation=asset.decoder.activation, max_minutes=args.max_minutes,
                         lobe_layers=args.lobe_layers, lobe_width=args.lobe_width, lobe_ramps=args.lobe_ramps,
                         seed=int(opts.get("seed", 0)), lobe_steps=max_steps)
    if log is not None:
        options.lobe["progress"] = False
    options.validate()
    say(f"preparing {dataset.source or 'source'}: {train_idx.size:,} training configurations")
    train = prepare(dataset, train_idx, whitening=asset.whitening)
    hold = prepare(dataset, hold_idx, whitening=asset.whitening) if hold_idx.size else None
    asset.lobe_decoder, stats = _fit_lobes(train, hold, asset.latents, options, say, log, minutes=args.max_minutes)
    training = asset.manifest.setdefault("training", {})
    training.setdefault("fit", {})["lobes"] = stats
    training["fit"]["closure_tables"] = attach_tables(asset, say, log)
    record_holdouts(asset, dataset, hold_idx, say)
    asset.manifest["coefficients"] = coefficient_counts(asset)
    return _write_and_report(asset, out, True, log, args.json)


def eval_command(args) -> int:
    from ..fitting.evaluate import METRIC_KEYS, MODE_NAMES, evaluate_asset, modes_of
    asset = read_asset(args.asset)
    dataset = _open(args.src, getattr(args, "orientation", None))
    crop = parse_crop(args.crop) if getattr(args, "crop", None) else asset.manifest.get("source", {}).get("crop")
    if crop and (dataset.height, dataset.width) != (asset.height, asset.width):
        dataset = dataset.crop(*crop)
    say(f"evaluating {args.asset} on {dataset.source}: {dataset.n_texels * dataset.n_configs:,} samples")
    res = evaluate_asset(asset, dataset)
    for mode in modes_of(asset)[1:]:   # closure mode, the closure node group (GPU Cycles, EEVEE): the same keys
        say(f"evaluating the {MODE_NAMES[mode]}")
        other = evaluate_asset(asset, dataset, mode=mode)
        res[mode] = {k: other[k] for k in METRIC_KEYS}
    if args.json:
        _emit(res)
    else:
        for key in ("rmse", "rmse_preprocessed", "psnr", "relative_rmse", "compression_ratio", "bytes_on_disk"):
            print(f"{key:20s} {res[key]}")
        print(f"{'coefficients':20s} {res['coefficients']}")
        for mode in ("closure", "nodes"):
            for key, val in res.get(mode, {}).items():
                print(f"{mode + ' ' + key:20s} {val}")
    return 0


def info_document(asset: Asset) -> dict:
    man = asset.manifest
    training = man.get("training", {})
    return {"path": str(asset.path) if asset.path else None, "name": asset.name, "method": asset.method,
            "asset_version": man.get("asset_version"), "k": asset.k, "texels": [asset.height, asset.width],
            "n_configs": asset.sampling.n_configs, "sampling": asset.sampling.name,
            "architecture": man.get("architecture"), "cosine_included": asset.cosine_included,
            "texel_size_mm": asset.texel_size_mm, "coefficients": coefficient_counts(asset),
            "files": man.get("files"), "source": man.get("source"),
            "holdout": training.get("holdout"), "holdout_closure": training.get("holdout_closure"),
            "holdout_nodes": training.get("holdout_nodes"), "seconds_fit": training.get("seconds_fit"),
            "bytes_on_disk": _bytes(asset)}


def _bytes(asset):
    from ..core.asset import bytes_on_disk
    return bytes_on_disk(asset.path) if asset.path is not None else None


def asset_info_command(args) -> int:
    asset = read_asset(args.asset)
    doc = info_document(asset)
    if args.json:
        _emit(doc)
    else:
        for key in ("path", "method", "k", "texels", "n_configs", "sampling", "architecture", "coefficients",
                    "holdout", "holdout_closure", "holdout_nodes", "bytes_on_disk"):
            if doc[key] is not None or key in ("holdout", "bytes_on_disk"):
                print(f"{key:15s} {doc[key]}")
    return 0


def compare_command(args) -> int:
    from .compare import compare_assets, markdown_table, plot_tradeoff
    dataset = _open(args.src, getattr(args, "orientation", None))
    rows = compare_assets(args.assets, dataset, log=say)
    md = markdown_table(rows)
    if args.markdown:
        pathlib.Path(args.markdown).write_text(md, encoding="utf-8")
        say(f"wrote {args.markdown}")
    if args.plot:
        plot_tradeoff(rows, args.plot)
        say(f"wrote {args.plot}")
    if args.json:
        _emit({"rows": rows})
    elif not args.markdown:
        print(md)
    return 0


def add_subcommands(subparsers) -> None:
    f = subparsers.add_parser("fit", help="fit a neural BTF or PCA to a BTF source and write NAME.nbtf")
    f.add_argument("src")
    f.add_argument("out", help="output asset folder, NAME.nbtf")
    f.add_argument("--method", default="neural", help="neural or pca")
    f.add_argument("--preset", default=None, metavar="NAME", type=str.lower, choices=list(PRESETS),
                   help="architecture and step budgets of the add-on's preset (fast, balanced, accurate); options "
                        "given besides it override it")
    f.add_argument("--latent", type=int, default=None, metavar="K",
                   help=f"latents (neural) or components (pca) (default {DEFAULT.latent})")
    f.add_argument("--layers", type=int, default=None, metavar="N",
                   help=f"decoder hidden layers (default {DEFAULT.layers})")
    f.add_argument("--width", type=int, default=None, metavar="W",
                   help=f"decoder units per hidden layer (default {DEFAULT.width})")
    f.add_argument("--activation", default=None, help=f"relu, leaky_relu or tanh (default {DEFAULT.activation})")
    f.add_argument("--holdout", type=float, default=None, metavar="FRACTION",
                   help=f"fraction of configurations held out for validation and the held-out error "
                        f"(default {DEFAULT_HOLDOUT})")
    f.add_argument("--max-minutes", type=float, default=None, metavar="M",
                   help="time budget (default 10); with --max-steps a safety cap")
    f.add_argument("--max-steps", type=int, default=None, metavar="N",
                   help="neural: step budget; the same command gives the same asset on any machine with the same "
                        "number of threads")
    f.add_argument("--lobe-steps", type=int, default=None, metavar="N",
                   help="closure mode's lobe fit: step budget (default: --max-steps)")
    f.add_argument("--crop", metavar="X,Y,W,H")
    f.add_argument("--orientation", default=None,
                   help="Bonn texel order of SRC (btflib, btfhh, transpose, flipud, fliplr; as info and convert)")
    f.add_argument("--focus", metavar="FILE.focus.json", default=None,
                   help="train to one shot's requirements (Analyze Scene): its texels, level and (wi, wo) weights")
    f.add_argument("--focus-floor", type=float, default=None, metavar="F",
                   help="with --focus: the weight every configuration keeps, 0..1 (default 0.3)")
    f.add_argument("--focus-level", type=int, default=None, metavar="L",
                   help="with --focus: train at this level instead of the file's (0: full resolution)")
    f.add_argument("--seed", type=int, default=0)
    f.add_argument("--checkpoint", default=None, help="neural: checkpoint file (resumed if it exists)")
    f.add_argument("--sanitize", action="store_true", help="replace NaN/Inf source values by 0 (counted)")
    f.add_argument("--overwrite", action="store_true")
    f.add_argument("--json", action="store_true")
    f.add_argument("--no-lobes", action="store_true",
                   help="neural: skip the closure-mode lobe decoder (the asset then renders only as exact key lights)")
    f.add_argument("--lobe-share", type=float, default=0.3, metavar="F",
                   help="fraction of --max-minutes for the closure-mode lobe decoder (default 0.3)")
    f.add_argument("--lobe-layers", type=int, default=None, metavar="N",
                   help=f"lobe decoder hidden layers (default {DEFAULT.lobe_layers})")
    f.add_argument("--lobe-width", type=int, default=None, metavar="W",
                   help=f"lobe decoder units per hidden layer (default {DEFAULT.lobe_width})")
    f.add_argument("--lobe-ramps", type=int, default=None, metavar="R",
                   help="diffuse_ramp lobes (0..8; ramp 0 on the normal, the others tilted)")
    f.add_argument("--progress-jsonl", action="store_true",
                   help="machine-readable progress: one JSON object per stderr line (used by the add-on)")
    f.set_defaults(func=fit_command)

    lo = subparsers.add_parser("lobes", help="fit closure mode's lobe decoder onto a neural asset (its latents)")
    lo.add_argument("asset", help="a neural NAME.nbtf")
    lo.add_argument("src", help="the BTF source it was fitted on")
    lo.add_argument("--out", default=None, help="write here instead of replacing ASSET")
    lo.add_argument("--orientation", default=None,
                   help="Bonn texel order of SRC (btflib, btfhh, transpose, flipud, fliplr; as info and convert)")
    lo.add_argument("--max-minutes", type=float, default=3.0, metavar="M",
                    help="time budget (default 3); with --max-steps a safety cap")
    lo.add_argument("--max-steps", type=int, default=None, metavar="N", help="step budget of the lobe fit")
    lo.add_argument("--lobe-layers", type=int, default=DEFAULT.lobe_layers, metavar="N")
    lo.add_argument("--lobe-width", type=int, default=DEFAULT.lobe_width, metavar="W")
    lo.add_argument("--lobe-ramps", type=int, default=DEFAULT.lobe_ramps, metavar="R")
    lo.add_argument("--overwrite", action="store_true", help="replace --out if it exists")
    lo.add_argument("--json", action="store_true")
    lo.add_argument("--progress-jsonl", action="store_true", help="machine-readable progress (the add-on)")
    lo.set_defaults(func=lobes_command)

    tb = subparsers.add_parser("tables", help="(re)compute the closure node group's tables of an asset with lobes")
    tb.add_argument("asset", help="a neural NAME.nbtf with a lobe decoder")
    tb.add_argument("--out", default=None, help="write here instead of replacing ASSET")
    tb.add_argument("--views", type=int, default=None, metavar="V", help="view grid size (default 17)")
    tb.add_argument("--clusters", type=int, default=None, metavar="M",
                    help="texel clusters, each with its own tables (default 64, at most texels / 2)")
    tb.add_argument("--rank", type=int, default=None, metavar="K",
                    help="components per cluster (default 1; each costs the node group 4 table reads)")
    tb.add_argument("--overwrite", action="store_true", help="replace --out if it exists")
    tb.add_argument("--json", action="store_true")
    tb.set_defaults(func=tables_command)

    e = subparsers.add_parser("eval", help="evaluate an asset at every sample of a BTF source")
    e.add_argument("asset")
    e.add_argument("--orientation", default=None,
                   help="Bonn texel order of SRC (btflib, btfhh, transpose, flipud, fliplr; as info and convert)")
    e.add_argument("src")
    e.add_argument("--crop", metavar="X,Y,W,H", default=None,
                   help="crop of SRC (default: the crop recorded in the asset, if SRC is larger)")
    e.add_argument("--json", action="store_true")
    e.set_defaults(func=eval_command)

    i = subparsers.add_parser("asset-info", help="describe an asset folder")
    i.add_argument("asset")
    i.add_argument("--json", action="store_true")
    i.set_defaults(func=asset_info_command)

    c = subparsers.add_parser("compare", help="Table-1-style comparison of several assets on one source")
    c.add_argument("assets", nargs="+", metavar="ASSET")
    c.add_argument("--orientation", default=None,
                   help="Bonn texel order of SRC (btflib, btfhh, transpose, flipud, fliplr; as info and convert)")
    c.add_argument("--src", required=True)
    c.add_argument("--markdown", metavar="OUT.md")
    c.add_argument("--plot", metavar="OUT.png")
    c.add_argument("--json", action="store_true")
    c.set_defaults(func=compare_command)
