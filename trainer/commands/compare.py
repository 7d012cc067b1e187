"""A Table-1-style comparison of several assets on one source, as markdown and as a plot.

Each asset is evaluated (``trainer.fitting.evaluate.evaluate_asset``) at every sample
of the source; the table lists method, k, rmse, psnr, coefficients (decoder /
maps / total), compression ratio and bytes on disk; the plot shows rmse
against compression ratio (log x axis), one labelled point per asset.
"""

from __future__ import annotations

import pathlib

from ..core.asset import read_asset
from ..core.errors import UsageError

COLUMNS = ("asset", "method", "k", "rmse", "rmse_preprocessed", "psnr", "decoder", "maps", "total",
           "compression_ratio", "bytes_on_disk")


def label(row: dict) -> str:
    return f"{'Neural' if row['method'] == 'neural' else 'PCA'}({row['k']})"


def compare_assets(paths, dataset, log=None) -> list[dict]:
    """One row per asset: its evaluation on ``dataset`` (flattened coefficient counts)."""
    from ..fitting.evaluate import evaluate_asset
    if not paths:
        raise UsageError("compare: give at least one asset")
    rows = []
    for p in paths:
        asset = read_asset(p) if not hasattr(p, "method") else p
        if log:
            log(f"evaluating {getattr(asset, 'path', None) or asset.name}")
        res = evaluate_asset(asset, dataset)
        row = {k: res.get(k) for k in ("method", "k", "rmse", "rmse_preprocessed", "psnr", "relative_rmse",
                                        "compression_ratio", "bytes_on_disk", "input_coefficients")}
        row.update(res["coefficients"])
        row["asset"] = pathlib.Path(asset.path).name if asset.path is not None else asset.name
        row["label"] = label(row)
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
    lines.append("Coefficients as the seed paper's Table 1: decoder (neural) or basis + mean (PCA), "
                 "plus per texel k map values and 6 whitening statistics. RMSE in linear RGB over every "
                 "sample of the source; PSNR peak = the largest reference value.")
    return "\n".join(lines) + "\n"


def plot_tradeoff(rows: list[dict], path) -> pathlib.Path:
    """RMSE against compression ratio, one labelled point per asset (matplotlib, Agg backend)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(6, 4), dpi=120)
    for method, marker in (("pca", "s"), ("neural", "o")):
        pts = [r for r in rows if r["method"] == method and r["rmse"] is not None]
        if pts:
            ax.scatter([r["compression_ratio"] for r in pts], [r["rmse"] for r in pts], marker=marker,
                       label="PCA" if method == "pca" else "Neural", s=40)
            for r in pts:
                ax.annotate(r["label"], (r["compression_ratio"], r["rmse"]), textcoords="offset points",
                            xytext=(5, 4), fontsize=8)
    ax.set_xscale("log")
    ax.set_xlabel("compression ratio (input / stored coefficients)")
    ax.set_ylabel("RMSE (linear RGB)")
    ax.set_title("Error against compression")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    out = pathlib.Path(path)
    fig.savefig(out)
    plt.close(fig)
    return out
