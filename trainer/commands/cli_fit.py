"""The fit of ``python -m trainer fit``: ``FitOptions`` and ``fit_asset(dataset, method, options) -> Asset``
(PCA with its grid atlas, or the paper's decoder and, in closure mode, the lobe decoder and its tables),
so tests and the add-on call it without files; ``progress_jsonl_logger``, the ``--progress-jsonl`` protocol
of the add-on's runner. torch is imported only by the neural fit.

The command bodies (``fit_command``, ``lobes_command``, ``tables_command``, ``eval_command``,
``asset_info_command``, ``compare_command``) and their argparse (``add_subcommands``) are in
``trainer.commands.cli_commands``; this module re-exports them (lazily: that module imports this one).
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time

import numpy as np

from ..core.architecture import DEFAULT, DEFAULT_HOLDOUT
from ..core.asset import (
    Asset,
    coefficient_counts,
    compute_pca_grid,
    jsonable,
    source_fingerprint,
)
from ..core.errors import BTFFormatError, UsageError
from ..fitting.prepare import prepare, split_configs

METHODS = ("neural", "pca")


def say(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


@dataclasses.dataclass
class FitOptions:
    """Everything ``fit`` takes besides the source; saved in the manifest (``training.options``)."""

    latent: int = DEFAULT.latent       # k: latents (neural) or PCA components
    layers: int = DEFAULT.layers       # hidden layers of the decoder
    width: int = DEFAULT.width         # units per hidden layer
    activation: str = DEFAULT.activation
    holdout: float = DEFAULT_HOLDOUT   # fraction of configurations held out for validation/evaluation
    max_minutes: float = 10.0          # the time budget; with max_steps a safety cap
    max_steps: int | None = None       # neural: step budget (reproducible: no dependence on the machine's speed)
    lobe_steps: int | None = None      # closure mode's lobe fit: step budget (default: max_steps)
    crop: tuple[int, int, int, int] | None = None   # X, Y, W, H
    focus: str | None = None           # a requirements file NAME.focus.json: train to that shot (fitting.focus_fit)
    focus_floor: float | None = None   # the weight every configuration keeps (None: focus_fit.DEFAULT_FLOOR)
    focus_level: int | None = None     # override the file's level (0: full resolution)
    seed: int = 0
    sanitize: bool = False
    checkpoint: str | None = None
    name: str | None = None
    evaluate_holdout: bool = True      # evaluate the asset on the held-out configurations after the fit
    neural: dict = dataclasses.field(default_factory=dict)  # extra NeuralConfig fields (e.g. max_steps)
    # Closure mode: a lobe decoder on the neural fit's latents, fitted after it (neural method only).
    lobes: bool = True
    lobe_share: float = 0.3            # fraction of max_minutes the lobe fit gets (the neural fit the rest)
    lobe_layers: int = DEFAULT.lobe_layers
    lobe_width: int = DEFAULT.lobe_width
    lobe_ramps: int = DEFAULT.lobe_ramps
    preset: str | None = None          # the trainer preset these options came from (architecture.PRESETS), if any
    lobe: dict = dataclasses.field(default_factory=dict)    # extra LobeConfig fields (e.g. max_steps)
    quiet: bool = False

    def validate(self) -> None:
        for key in ("latent", "layers", "width"):
            v = getattr(self, key)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool):
                raise UsageError(f"--{key} must be an integer, got {v!r}")
        if self.latent < 1:
            raise UsageError(f"--latent must be at least 1, got {self.latent}")
        if self.layers < 0:
            raise UsageError(f"--layers must be >= 0, got {self.layers}")
        if self.width < 1:
            raise UsageError(f"--width must be at least 1, got {self.width}")
        if not (self.max_minutes > 0):
            raise UsageError(f"--max-minutes must be positive, got {self.max_minutes}")
        for key in ("max_steps", "lobe_steps"):
            v = getattr(self, key)
            if v is not None and (not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 1):
                raise UsageError(f"--{key.replace('_', '-')} must be a positive integer (training steps), got {v!r}")
        if not (isinstance(self.holdout, (int, float)) and 0.0 <= self.holdout < 1.0):
            raise UsageError(f"--holdout must be a fraction in [0, 1), got {self.holdout!r}")
        if self.lobes and not (0.0 < self.lobe_share < 1.0):
            raise UsageError(f"--lobe-share must be between 0 and 1 (exclusive), got {self.lobe_share}")
        for key in ("lobe_layers", "lobe_width", "lobe_ramps"):
            v = getattr(self, key)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < (1 if key == "lobe_width" else 0):
                raise UsageError(f"--{key.replace('_', '-')} must be a non-negative integer, got {v!r}")
        if self.focus is not None and self.crop is not None:
            raise UsageError("--focus crops to the texels the shot uses by itself; drop --crop")
        if self.focus_floor is not None and not (0.0 <= float(self.focus_floor) <= 1.0):
            raise UsageError(f"--focus-floor must be a share in 0..1, got {self.focus_floor}")
        if self.focus_level is not None and (isinstance(self.focus_level, bool) or int(self.focus_level) < 0):
            raise UsageError(f"--focus-level must be a level >= 0, got {self.focus_level!r}")
        from ..core.decoder import ACTIVATIONS
        if self.activation not in ACTIVATIONS:
            raise UsageError(f"--activation {self.activation!r} unknown; choose one of {', '.join(ACTIVATIONS)}")


def parse_crop(text):
    if text is None or isinstance(text, tuple):
        return text
    try:
        x, y, w, h = (int(v) for v in str(text).split(","))
    except ValueError:
        raise UsageError(f"--crop expects X,Y,W,H as four integers, got {text!r}") from None
    return x, y, w, h


def fit_asset(dataset, method: str, options: FitOptions | None = None, log=None) -> Asset:
    """Fit ``dataset`` with ``method`` ("neural" or "pca"); returns an unsaved Asset.

    With ``options.holdout`` > 0 a deterministic fraction of the configurations
    is held out: the fit sees the rest (the asset's sampling), and the held-out
    ones give the validation split (neural early stopping) and the held-out
    metrics in ``manifest["training"]["holdout"]`` (PCA through interpolation).
    """
    options = options or FitOptions()
    options.validate()
    if method not in METHODS:
        raise UsageError(f"--method {method!r} unknown; choose one of {', '.join(METHODS)}")
    note = (lambda m: None) if options.quiet else say
    source_full = dataset
    plan = None
    if options.crop is not None:
        dataset = dataset.crop(*parse_crop(options.crop))
    if options.focus is not None:
        from ..fitting.focus_fit import DEFAULT_FLOOR, focus_dataset, plan_focus
        floor = DEFAULT_FLOOR if options.focus_floor is None else float(options.focus_floor)
        plan = plan_focus(options.focus, dataset, floor, options.focus_level)
        dataset = focus_dataset(dataset, plan)
        x, y, w, h = plan.crop
        note(f"focus {plan.path}: {plan.req.summary()}; training {w} x {h} texels at ({x}, {y}) of the "
             f"{plan.req.width} x {plan.req.height} tile at level {plan.level} ({dataset.width} x {dataset.height}), "
             f"weight floor {plan.floor:g}")
    t0 = time.perf_counter()
    train_idx, hold_idx = split_configs(dataset.n_configs, options.holdout, options.seed)
    if method == "pca":   # the rank bound is known before any data is read
        bound = min(dataset.n_texels, 3 * int(train_idx.size))
        if options.latent > bound:
            raise UsageError(f"PCA: k={options.latent} exceeds the rank bound {bound} of the {dataset.n_texels} "
                             f"texel x {3 * int(train_idx.size)} (configurations x RGB) matrix; "
                             f"choose --latent <= {bound}")
    note(f"preparing {dataset.source or 'source'}: {dataset.width} x {dataset.height} texels, "
         f"{train_idx.size:,} training / {hold_idx.size:,} held-out configurations")
    train = prepare(dataset, train_idx, sanitize=options.sanitize)
    hold = None
    if hold_idx.size and method == "neural":   # validation split for early stopping (PCA does not use it)
        hold = prepare(dataset, hold_idx, whitening=train.whitening, sanitize=options.sanitize)
    weights = None
    if plan is not None:
        from ..fitting.focus_fit import sampling_weights
        weights = sampling_weights(plan, train.sampling)
    t_prep = time.perf_counter() - t0
    sampling = train.sampling
    name = options.name or "asset"
    common = dict(name=name, method=method, height=dataset.height, width=dataset.width, sampling=sampling,
                  cosine_included=bool(dataset.cosine_included), texel_size_mm=dataset.texel_size_mm,
                  whitening=train.whitening)
    t1 = time.perf_counter()
    if method == "pca":
        from ..fitting.pca import fit_pca
        note(f"PCA: k={options.latent} of a {train.height * train.width:,} x {train.n_configs * 3:,} matrix")
        model = fit_pca(train, options.latent, seed=options.seed, config_weights=weights)
        asset = Asset(pca_coeffs=model.coeffs, pca_basis=model.basis, pca_mean=model.mean, **common)
        try:  # the grid atlas the Blender PCA fallback reads (Blender has no scipy to resample); the writer stores it
            asset.pca_grid = compute_pca_grid(asset)
        except ImportError as exc:  # pragma: no cover (scipy is a trainer dependency)
            note(f"PCA grid atlas not computed ({exc}); Blender will need scipy to render this asset's PCA fallback")
        # residual of an orthogonal projection: |Xc|^2 - |coeffs|^2 (no reconstructed copy of the data)
        resid = model.total_variance - float(np.sum(model.coeffs.astype(np.float64) ** 2))
        train_rmse_pre = float(np.sqrt(max(resid, 0.0) / train.values.size))
        fit_stats = {"svd": model.method, "singular_values": model.singular_values.tolist(),
                     "explained_variance": float(np.sum(model.explained_variance_ratio)),
                     "train_rmse_preprocessed": train_rmse_pre}
    else:
        try:
            from ..training.neural import NeuralConfig, fit_neural
        except ImportError as exc:
            raise UsageError(f"--method neural needs torch and trainer.training.neural: {exc}") from None
        fields = {f.name for f in dataclasses.fields(NeuralConfig)}
        neural_minutes = float(options.max_minutes) * ((1.0 - options.lobe_share) if options.lobes else 1.0)
        cfg_kw = dict(latent_dim=int(options.latent), hidden=[int(options.width)] * int(options.layers),
                      activation=options.activation, max_minutes=neural_minutes,
                      seed=int(options.seed), checkpoint=options.checkpoint)
        if options.max_steps is not None:
            cfg_kw["max_steps"] = int(options.max_steps)
        unknown = set(options.neural) - fields
        if unknown:
            raise UsageError(f"unknown neural options: {', '.join(sorted(unknown))}")
        cfg_kw.update(options.neural)
        config = NeuralConfig(**{k: v for k, v in cfg_kw.items() if k in fields})
        val = None
        if hold is not None:
            val = (hold.values, hold.light_dirs, hold.view_dirs)
        budget = f"{config.max_steps:,} steps (at most {config.max_minutes:g} min)" \
            if config.max_steps is not None else f"at most {config.max_minutes:g} min"
        note(f"neural: k={options.latent}, decoder {config.hidden} {config.activation}, {budget}")
        result = fit_neural(train.values, train.light_dirs, train.view_dirs, config, val=val, log=log,
                            whitening=train.whitening, config_weights=weights)
        del val
        _warn_time_cap("neural", config.max_steps, result.stats, note)
        asset = Asset(latents=np.asarray(result.latents, np.float32), decoder=result.decoder, **common)
        fit_stats = dict(result.stats)
        fit_stats["config"] = config.to_json() if hasattr(config, "to_json") else dataclasses.asdict(config)
        if options.lobes:
            asset.lobe_decoder, fit_stats["lobes"] = _fit_lobes(train, hold, asset.latents, options, note, log,
                                                                config_weights=weights)
            if plan is None:   # a focused fit tabulates the whole tile, after pad_to_tile below
                fit_stats["closure_tables"] = attach_tables(asset, note, log)
    t_fit = time.perf_counter() - t1
    training = {
        "options": {**dataclasses.asdict(options), "method": method},
        "train_configs": int(train_idx.size),
        "holdout_configs": int(hold_idx.size),
        "holdout_indices": hold_idx.tolist() if hold_idx.size <= 100000 else None,
        "sanitized_values": int(train.n_sanitized + (hold.n_sanitized if hold is not None else 0)),
        "seconds_prepare": t_prep,
        "seconds_fit": t_fit,
        "fit": fit_stats,
    }
    if plan is not None:
        training["focus"] = plan.to_json()
        training["focus"]["weights"] = {"min": float(weights.min()), "max": float(weights.max())}
    del train
    asset.manifest = {"training": training, "source": source_fingerprint(dataset)}
    asset.manifest["source"]["uncropped"] = source_full.source if options.crop is not None else None
    asset.manifest["source"]["crop"] = list(parse_crop(options.crop)) if options.crop is not None else None
    if plan is not None:   # the asset covers the requirements' tile (scene analysis reads its level-0 grid here)
        asset.manifest["source"] = source_fingerprint(source_full)
        asset.manifest["source"].update(uncropped=None, crop=None, focus={
            "tile": [plan.req.height, plan.req.width], "offset": list(plan.offset), "level": plan.level,
            "crop": list(plan.crop)})
    asset.manifest["coefficients"] = coefficient_counts(asset)
    hold = None
    if hold_idx.size and options.evaluate_holdout:
        from ..fitting.evaluate import evaluate_asset
        res = evaluate_asset(asset, dataset.with_sampling_subset(hold_idx))
        if res["skipped_nonfinite"] and method == "pca":   # the neural path counted them in prepare
            if not options.sanitize:
                raise BTFFormatError(dataset.source or None,
                                     f"{res['skipped_nonfinite']:,} non-finite values (NaN or Inf) in the "
                                     "source's held-out configurations; pass --sanitize to replace them by 0")
            training["sanitized_values"] += int(res["skipped_nonfinite"])
        training["holdout"] = {k: res[k] for k in HOLDOUT_KEYS}
        note(f"held-out configurations: rmse {res['rmse']:.5g}, preprocessed {res['rmse_preprocessed']:.5g}")
        record_holdouts(asset, dataset, hold_idx, note)
    if plan is not None:   # held out on the crop it was fitted on; then the whole tile
        from ..fitting.focus_fit import pad_to_tile
        pad_to_tile(asset, plan)
        if asset.lobe_decoder is not None:
            training["fit"]["closure_tables"] = attach_tables(asset, note, log)
        asset.manifest["coefficients"] = coefficient_counts(asset)
    return asset


def _warn_time_cap(stage: str, max_steps, stats: dict, note) -> None:
    """Say so when a step budget was cut by the time cap: the figures then depend on the machine's speed."""
    if max_steps is not None and stats.get("stopped") == "max_minutes":
        note(f"warning: {stage} stopped at the --max-minutes cap after {stats.get('steps', 0):,} of {max_steps:,} "
             "steps; the result depends on this machine's speed (raise --max-minutes to reproduce it)")


HOLDOUT_KEYS = ("rmse", "rmse_preprocessed", "psnr", "relative_rmse", "n_samples")


def record_holdouts(asset: Asset, dataset, hold_idx, note) -> None:
    """``training.holdout_closure`` and ``training.holdout_nodes``: closure mode's and the closure node group's
    metrics on the held-out configurations (those the asset has), under the keys of ``training.holdout``.
    Figures of an earlier decoder or earlier tables are dropped, also where nothing is held out."""
    from ..fitting.evaluate import MODE_NAMES, evaluate_asset, modes_of

    training = asset.manifest.setdefault("training", {})
    held = dataset.with_sampling_subset(hold_idx) if len(hold_idx) else None
    present = modes_of(asset)
    for mode, what in MODE_NAMES.items():
        training.pop(f"holdout_{mode}", None)
        if mode not in present or held is None:
            continue
        res = evaluate_asset(asset, held, mode=mode)
        note(f"held-out configurations, {what}: rmse {res['rmse']:.5g}, preprocessed {res['rmse_preprocessed']:.5g}")
        training[f"holdout_{mode}"] = {k: res[k] for k in HOLDOUT_KEYS}


def _fit_lobes(train, hold, latents, options: FitOptions, note, log, minutes: float | None = None,
               config_weights=None):
    """The lobe decoder on the neural fit's latents (frozen, so the asset keeps one set of maps).

    ``minutes``: its budget (default: ``lobe_share`` of ``max_minutes``)."""
    from ..training.lobes_torch import LobeConfig, fit_lobes

    fields = {f.name for f in dataclasses.fields(LobeConfig)}
    unknown = set(options.lobe) - fields
    if unknown:
        raise UsageError(f"unknown lobe options: {', '.join(sorted(unknown))}")
    kw = dict(latent_dim=int(options.latent), hidden=[int(options.lobe_width)] * int(options.lobe_layers),
              activation=options.activation, ramps=int(options.lobe_ramps),
              max_minutes=float(options.max_minutes) * options.lobe_share if minutes is None else float(minutes),
              seed=int(options.seed))
    for key in ("progress", "threads", "max_steps"):   # a step budget stays a step budget (tests, resumes)
        if key in options.neural:
            kw[key] = options.neural[key]
    steps = options.lobe_steps if options.lobe_steps is not None else options.max_steps
    if steps is not None:
        kw["max_steps"] = int(steps)
    kw.update(options.lobe)
    config = LobeConfig(**kw)
    budget = f"{config.max_steps:,} steps (at most {config.max_minutes:g} min)" \
        if config.max_steps is not None else f"at most {config.max_minutes:g} min"
    note(f"closure mode: lobe decoder {config.hidden}, {config.ramps} ramps + GGX, {budget}")
    if log is not None:
        log({"event": "stage", "message": "fitting the closure-mode lobes"})
    val = (hold.values, hold.light_dirs, hold.view_dirs) if hold is not None else None
    res = fit_lobes(train.values, train.light_dirs, train.view_dirs, train.whitening.mean, train.whitening.std,
                    config, latents=latents, train_latents=False, val=val, log=log, config_weights=config_weights)
    _warn_time_cap("closure mode's lobe fit", config.max_steps, res.stats, note)
    stats = {k: v for k, v in res.stats.items() if k != "history"}
    stats["history"] = res.stats["history"][-50:]
    return res.decoder, stats


def attach_tables(asset: Asset, note, log=None, views: int | None = None, rank: int | None = None,
                  clusters: int | None = None) -> dict:
    """The closure node group's tables of ``asset``'s lobe decoder (trainer.core.closure_tables), attached to it."""
    from ..core import closure_tables as ct

    views = ct.DEFAULT_VIEWS if views is None else int(views)
    rank = ct.DEFAULT_RANK if rank is None else int(rank)
    clusters = ct.DEFAULT_CLUSTERS if clusters is None else int(clusters)
    if log is not None:
        log({"event": "stage", "message": "tabulating the closure node group"})
    t0 = time.perf_counter()
    asset.closure_tables = ct.compute_tables(asset.lobe_decoder, asset.latents, asset.whitening.mean,
                                             views=views, rank=rank, clusters=clusters)
    seconds = time.perf_counter() - t0
    size = asset.closure_tables.flat_size
    made = asset.closure_tables.n_clusters
    note(f"closure node group: {views} x {views} views, {made} texel clusters of rank {rank}, Toon size {size:g}, "
         f"{asset.closure_tables.nbytes() / 1024:.0f} KiB, {seconds:.1f} s")
    return {"views": views, "rank": rank, "clusters": made, "flat_size": size, "seconds": seconds}


def progress_jsonl_logger(options: FitOptions, lobes_only: bool = False):
    """Machine-readable progress for the add-on's runner: one JSON object per stderr line.

    Training events of ``fit_neural`` and ``fit_lobes`` become ``{"event": "progress", "fraction",
    "step", "total", "loss", "psnr_db", "psnr_split", "eta_s", "message"}``. ``fraction`` covers the
    whole fit: the neural stage gets ``1 - lobe_share`` of it, the lobe stage the rest, each by its
    steps under a step budget, else by its share of the time budget (a stage may end earlier, by
    early stopping). ``psnr_db``: the last check's PSNR (dB, linear RGB) of the current stage, on
    the validation split (``psnr_split`` "validation") or, with nothing held out, a training subset;
    the same unit as the held-out PSNR in the asset's summary. ``loss`` stays the raw training loss.
    """
    lobes = lobes_only or options.lobes
    share = 1.0 if lobes_only else (options.lobe_share if lobes else 0.0)
    budget = max(float(options.max_minutes) * 60.0, 1e-9)
    neural_steps = options.max_steps
    lobe_steps = options.lobe_steps if options.lobe_steps is not None else options.max_steps
    last = {"stage": None, "psnr_db": None, "psnr_split": None, "eta_s": None}

    def write(record: dict) -> None:
        sys.stderr.write(json.dumps(jsonable(record), allow_nan=False) + "\n")
        sys.stderr.flush()

    def fraction(stage: str, event: dict) -> float:
        steps = lobe_steps if stage == "lobes" else neural_steps
        span = share if stage == "lobes" else 1.0 - share
        start = 1.0 - share if stage == "lobes" else 0.0
        if steps:
            part = float(event.get("step") or 0) / steps
        else:
            part = float(event.get("seconds", 0.0)) / (budget * span) if span > 0 else 1.0
        return round(min(1.0, start + span * min(1.0, part)), 4)

    def progress_line(stage: str, event: dict, message: str) -> dict:
        psnr = last["psnr_db"] if last["stage"] == stage else None
        total = lobe_steps if stage == "lobes" else neural_steps
        if event.get("eta_s") is not None:   # checks carry none: keep the last estimate
            last["eta_s"] = event["eta_s"]
        return {"event": "progress", "fraction": fraction(stage, event), "step": event.get("step"),
                "total": total, "loss": event.get("train_loss"), "psnr_db": psnr,
                "psnr_split": last["psnr_split"] if psnr is not None else None,
                "eta_s": last["eta_s"], "message": message}

    def log(event: dict) -> None:
        kind = event.get("event")
        stage = "lobes" if event.get("stage") == "lobes" else "neural"
        name = "training closure lobes" if stage == "lobes" else "training neural"
        if kind == "val":
            if event.get("psnr_db") is not None:
                last.update(stage=stage, psnr_db=event["psnr_db"], psnr_split=event.get("psnr_split"))
            write(progress_line(stage, event, "validating"))
        elif kind == "progress":
            write(progress_line(stage, event, name))
        elif kind == "stage" or (kind == "done" and "asset" in event):  # the fits' own "done" has none
            write(event)
    return log


_COMMANDS = ("PRESET_KEYS", "_bytes", "_emit", "_open", "_write_and_report", "add_subcommands", "asset_info_command",
             "compare_command", "eval_command", "fit_command", "info_document", "lobes_command", "options_from_args",
             "tables_command")


def __getattr__(name):  # the command bodies, re-exported from trainer.commands.cli_commands (which imports this module)
    if name in _COMMANDS:
        from . import cli_commands  # noqa: PLC0415
        return getattr(cli_commands, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
