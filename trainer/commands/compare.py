"""A Table-1-style comparison of several assets on one source, as markdown and as a plot.

Each asset is evaluated (``trainer.fitting.evaluate.evaluate_asset``) at every sample
of the source in every mode it renders in: its own (the paper's decoder, exact key
lights, or PCA), and a neural asset's closure mode (with a lobe decoder) and closure
node group (with its tables: what GPU Cycles and EEVEE render). The table lists
representation, rmse, psnr, coefficients (decoder / maps / total), compression ratio
and bytes on disk; the plot shows rmse against compression ratio (log x axis), one
labelled point per row.

Coefficients: the asset's own row counts everything it stores but the tables
(``coefficient_counts``: both decoders and the maps, as the seed paper's Table 1
counts a decoder); a closure-mode row what closure mode reads (the lobe decoder and
the maps); a node-group row its tables (shared: the cluster bases; per texel: the
means, the coefficients and the cluster index). Bytes on disk are the asset's, shared.
"""

from __future__ import annotations

import pathlib

from ..core.asset import read_asset
from ..core.errors import UsageError

COLUMNS = ("asset", "method", "k", "rmse", "rmse_preprocessed", "psnr", "decoder", "maps", "total",
           "compression_ratio", "bytes_on_disk")


MODE_LABELS = {"closure": "closure mode", "nodes": "node group"}   # after the asset's label: "Neural(8) ..."


def label(row: dict) -> str:
    base = f"{'Neural' if row['method'] == 'neural' else 'PCA'}({row['k']})"
    mode = MODE_LABELS.get(row.get("mode"))
    return f"{base} {mode}" if mode else base


def mode_coefficients(asset, mode: str, counts: dict) -> dict:
    """(decoder, maps, total) of what ``mode`` reads (see the module docstring)."""
    if mode == "closure":
        shared, maps = asset.lobe_decoder.n_parameters, counts["maps"]
    elif mode == "nodes":
        t = asset.closure_tables
        shared, maps = int(t.basis.size), int(t.mean.size + t.coeffs.size + t.clusters.size)
    else:
        shared, maps = counts["decoder"], counts["maps"]
    return {"decoder": int(shared), "maps": int(maps), "total": int(shared + maps)}


def compare_assets(paths, dataset, log=None) -> list[dict]:
    """One row per asset and mode it renders in (``modes_of``): its evaluation on ``dataset`` (flattened
    coefficient counts, ``mode``; ``metrics``: every key of the evaluation's)."""
    from ..fitting.evaluate import METRIC_KEYS, evaluate_asset, modes_of
    if not paths:
        raise UsageError("compare: give at least one asset")
    rows = []
    for p in paths:
        asset = read_asset(p) if not hasattr(p, "method") else p
        for mode in modes_of(asset):
            if log:
                log(f"evaluating {getattr(asset, 'path', None) or asset.name}"
                    + (f" ({MODE_LABELS[mode]})" if mode in MODE_LABELS else ""))
            res = evaluate_asset(asset, dataset, mode=mode)
            row = {k: res.get(k) for k in ("method", "k", "rmse", "rmse_preprocessed", "psnr", "relative_rmse",
                                            "bytes_on_disk", "input_coefficients")}
            row.update(mode_coefficients(asset, mode, res["coefficients"]))
            row["compression_ratio"] = row["input_coefficients"] / row["total"]
            row["mode"] = mode
            row["asset"] = pathlib.Path(asset.path).name if asset.path is not None else asset.name
            row["label"] = label(row)
            row["metrics"] = {k: res.get(k) for k in METRIC_KEYS}
            rows.append(row)
    return rows


def _fmt(v, digits=4) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.{digits}g}" if abs(v) < 1e5 else f"{v:,.0f}"
    if isinstance(v, int):
        return f"{v:,}"
    return str(v)


def markdown_table(rows: list[dict]) -> str:
    head = ("| Representation | asset | RMSE | RMSE (preprocessed) | PSNR (dB) | decoder / basis | maps | "
            "total coefficients | compression ratio | bytes on disk |")
    sep = "|" + "---|" * 10
    lines = [head, sep]
    for r in rows:
        lines.append("| " + " | ".join([
            r["label"], f"`{r['asset']}`", _fmt(r["rmse"]), _fmt(r["rmse_preprocessed"]),
            _fmt(r["psnr"], 3) if r["psnr"] is not None else "-", _fmt(r["decoder"]), _fmt(r["maps"]),
            _fmt(r["total"]), _fmt(round(r["compression_ratio"], 1)), _fmt(r["bytes_on_disk"])]) + " |")
    lines.append("")
    lines.append("Coefficients as the seed paper's Table 1: decoder (neural: both decoders) or basis + mean (PCA), "
                 "plus per texel k map values and 6 whitening statistics; a closure-mode row counts what closure "
                 "mode reads (the lobe decoder and the maps), a node-group row its tables (the cluster bases; "
                 "per texel the means, coefficients and cluster). RMSE in linear RGB over every sample of the "
                 "source; PSNR peak = the largest reference value.")
    return "\n".join(lines) + "\n"


def plot_tradeoff(rows: list[dict], path) -> pathlib.Path:
    """RMSE against compression ratio, one labelled point per row (matplotlib, Agg backend)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(6, 4), dpi=120)
    kinds = (("PCA", "s", lambda r: r["method"] == "pca"),
             ("Neural, exact key lights", "o", lambda r: r["method"] == "neural" and r.get("mode") == "asset"),
             ("Neural, closure mode", "^", lambda r: r.get("mode") == "closure"),
             ("Neural, closure node group", "v", lambda r: r.get("mode") == "nodes"))
    for name, marker, chosen in kinds:
        pts = [r for r in rows if chosen(r) and r["rmse"] is not None]
        if pts:
            ax.scatter([r["compression_ratio"] for r in pts], [r["rmse"] for r in pts], marker=marker,
                       label=name, s=40)
            for r in pts:
                ax.annotate(r["label"], (r["compression_ratio"], r["rmse"]), textcoords="offset points",
                            xytext=(5, 4), fontsize=8)
    ax.set_xscale("log")
    ax.xaxis.set_major_locator(matplotlib.ticker.LogLocator(subs=(1.0, 2.0, 5.0)))   # 20, 50, 100, ...:
    ax.xaxis.set_major_formatter(matplotlib.ticker.FormatStrFormatter("%g"))       # labels a decade
    ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())                # can hold
    ax.set_xlabel("compression ratio (input / stored coefficients)")
    ax.set_ylabel("RMSE (linear RGB)")
    ax.set_title("Error against compression")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    out = pathlib.Path(path)
    fig.savefig(out)
    plt.close(fig)
    return out
