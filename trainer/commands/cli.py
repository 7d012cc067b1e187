"""``python -m trainer``: synthesize, inspect, convert, fit, evaluate, export.

Human progress goes to stderr; ``--json`` prints one JSON document on stdout.
Every user error is an ``NBTFError``: printed as one line, exit status 2, no traceback; so is an option
error from argparse (``error: python -m trainer fit: argument --latent: invalid int value: 'x' ...``).
"""

from __future__ import annotations

import argparse
import json
import os
import sys

from ..core.errors import NBTFError, UsageError
from ..core.progress import say
from . import cli_commands, demo

EXIT_USER_ERROR = 2


def parse_crop(text: str | None) -> tuple[int, int, int, int] | None:
    if text is None:
        return None
    try:
        x, y, w, h = (int(v) for v in text.split(","))
    except ValueError:
        raise UsageError(f"--crop expects X,Y,W,H as four integers, got {text!r}") from None
    return x, y, w, h


def emit_json(doc) -> None:
    json.dump(doc, sys.stdout, indent=2, default=_json_default)
    sys.stdout.write("\n")


def _json_default(o):
    import numpy as np
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def open_source(path: str, crop: str | None = None, orientation: str | None = None):
    from ..formats import open_btf
    opts = {"orientation": orientation} if orientation else {}
    ds = open_btf(path, **opts)
    c = parse_crop(crop)
    return ds.crop(*c) if c else ds


# -- commands -----------------------------------------------------------------------------------
def cmd_synth(args) -> int:
    from ..core.sampling import parse_spec
    from ..formats import write_btf
    from ..synth import make_synthetic
    from ..synth.ground_truth import write_sidecar
    sampling = parse_spec(args.sampling)
    ds = make_synthetic(args.material, args.size, sampling, seed=args.seed, texel_size_mm=args.texel_size)
    say(f"synthesizing {ds.source}: {ds.n_configs:,} configurations -> {args.out} ({args.format})")
    path = write_btf(ds, args.out, args.format, **({"overwrite": True} if args.overwrite else {}))
    write_sidecar(path, args.material, args.size, args.seed, ds.texel_size_mm)
    doc = {"output": str(path), "format": args.format, "material": args.material, "size": args.size,
           "sampling": sampling.name, "configurations": sampling.n_configs, "seed": args.seed,
           "cosine_included": ds.cosine_included}
    if args.json:
        emit_json(doc)
    else:
        say(f"wrote {path}")
    return 0


def cmd_info(args) -> int:
    from ..core.summary import describe, format_description
    if os.path.isfile(os.path.join(args.src, "manifest.json")):  # an asset folder NAME.nbtf
        from .cli_commands import asset_info_command
        args.asset = args.src
        return asset_info_command(args)
    ds = open_source(args.src, args.crop, args.orientation)
    d = describe(ds, sample=args.sample, show_progress=not args.json)
    if args.json:
        emit_json(d)
    else:
        print(format_description(d))
    return 0


def cmd_convert(args) -> int:
    from ..formats import write_btf
    ds = open_source(args.src, args.crop, args.orientation)
    say(f"converting {ds.source} ({ds.width} x {ds.height}, {ds.n_configs:,} configurations) -> {args.out}")
    path = write_btf(ds, args.out, args.format, **({"overwrite": True} if args.overwrite else {}))
    if args.json:
        emit_json({"output": str(path), "format": args.format, "cosine_included": ds.cosine_included})
    else:
        say(f"wrote {path}")
    return 0


class OptionError(Exception):
    """A command-line option error (unknown option, bad value, missing argument) from argparse."""


class Parser(argparse.ArgumentParser):
    """argparse, except that an option error is one line ``error: ...`` (exit status 2), not the usage text.

    The sub-command parsers (``add_parser``) are of this class too: argparse makes them ``type(parent)``.
    """

    def error(self, message: str):
        raise OptionError(f"{self.prog}: {' '.join(str(message).split())} (see {self.prog} --help)")


def build_parser() -> argparse.ArgumentParser:
    p = Parser(prog="python -m trainer",
                                description="Neural BTF trainer: synthesize, inspect, convert, fit, evaluate, export.")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    s = sub.add_parser("synth", help="write a synthetic BTF with closed-form ground truth")
    s.add_argument("out")
    s.add_argument("--material", default="fabric", help="fabric, leather, satin or lambert")
    s.add_argument("--size", type=int, default=32, help="texels per side")
    s.add_argument("--sampling", default="ubo2014:every=3",
                   help="ubo2014, ubo2014:every=N, sparse[:N[:SEED]], grid:NL,NV, list:FILE.csv")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--texel-size", type=float, default=0.1, metavar="MM",
                   help="physical size of one texel in mm (the panel's embedded sample uses 2.0)")
    s.add_argument("--format", choices=("images", "dfmf", "bdi"), default="images")
    s.add_argument("--overwrite", action="store_true")
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=cmd_synth)

    for name, func, hlp in (("info", cmd_info, "sizes, sampling, value statistics of a BTF source (or an asset)"),
                            ("convert", cmd_convert, "convert any readable BTF source to a writable format")):
        c = sub.add_parser(name, help=hlp)
        c.add_argument("src")
        if name == "convert":
            c.add_argument("out")
            c.add_argument("--format", choices=("images", "dfmf", "bdi"), default="images")
            c.add_argument("--overwrite", action="store_true")
        else:
            c.add_argument("--sample", type=int, default=None,
                           help="estimate statistics from N random values instead of a full scan")
        c.add_argument("--crop", metavar="X,Y,W,H")
        c.add_argument("--orientation", default=None, help="Bonn texel order (btflib, btfhh, transpose, ...)")
        c.add_argument("--json", action="store_true")
        c.set_defaults(func=func)

    cli_commands.add_subcommands(sub)
    demo.add_subcommand(sub)
    return p


def run(argv: list[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except OptionError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_USER_ERROR
    try:
        return int(args.func(args) or 0)
    except NBTFError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_USER_ERROR
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


def main() -> int:
    return run(sys.argv[1:])
