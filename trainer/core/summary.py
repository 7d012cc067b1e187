"""Summaries of a BTF source: sizes, sampling, value statistics (``python -m trainer info``)."""

from __future__ import annotations

import numpy as np

from .dataset import Dataset
from .progress import progress

FULL_SCAN_LIMIT_BYTES = 2 << 30  # above this, statistics are estimated from random samples


def value_statistics(ds: Dataset, sample: int | None = None, seed: int = 0, show_progress: bool = True) -> dict:
    """Min/max/mean and counts of NaN, Inf and negative values.

    Streams texel bands so memory stays at one band. ``sample`` (or a source larger
    than FULL_SCAN_LIMIT_BYTES) estimates from that many random values instead.
    """
    if sample is None and ds.nbytes_expanded > FULL_SCAN_LIMIT_BYTES:
        sample = 1_000_000
    stats = {"count": 0, "nan": 0, "inf": 0, "negative": 0, "min": np.inf, "max": -np.inf, "sum": 0.0}

    def add(v: np.ndarray) -> None:
        finite = np.isfinite(v)
        stats["count"] += v.size
        stats["nan"] += int(np.isnan(v).sum())
        stats["inf"] += int(np.isinf(v).sum())
        fv = v[finite]
        if fv.size:
            stats["negative"] += int((fv < 0).sum())
            stats["min"] = min(stats["min"], float(fv.min()))
            stats["max"] = max(stats["max"], float(fv.max()))
            stats["sum"] += float(fv.sum(dtype=np.float64))

    if sample:
        rng = np.random.default_rng(seed)
        for start in progress(range(0, sample, 100_000), desc="sampling values", enabled=show_progress):
            add(ds.sample(min(100_000, sample - start), rng)[2])
    else:
        rows = max(1, int(64e6 // max(1, ds.width * ds.n_configs * 12)))
        bands = range(0, ds.height, rows)
        for y in progress(bands, total=len(bands), desc="scanning values", enabled=show_progress):
            add(ds.block(y, 0, min(rows, ds.height - y), ds.width))
    finite_count = stats["count"] - stats["nan"] - stats["inf"]
    return {
        "estimated_from_samples": int(sample) if sample else None,
        "values": stats["count"],
        "nan": stats["nan"], "inf": stats["inf"], "negative": stats["negative"],
        "min": stats["min"] if finite_count else None,
        "max": stats["max"] if finite_count else None,
        "mean": stats["sum"] / finite_count if finite_count else None,
    }


def describe(ds: Dataset, sample: int | None = None, show_progress: bool = True) -> dict:
    s = ds.sampling
    d = {
        "source": ds.source,
        "height": ds.height, "width": ds.width, "texels": ds.n_texels,
        "configurations": ds.n_configs,
        "sampling": {"name": s.name, "kind": "product" if s.is_product else "explicit",
                     "n_lights": s.n_lights, "n_views": s.n_views,
                     "max_theta_l_deg": float(np.degrees(s.light_theta.max())),
                     "max_theta_v_deg": float(np.degrees(s.view_theta.max()))},
        "cosine_included": ds.cosine_included,
        "texel_size_mm": ds.texel_size_mm,
        "expanded_bytes": ds.nbytes_expanded,
        "extra": ds.info.extra,
    }
    d["statistics"] = value_statistics(ds, sample=sample, show_progress=show_progress)
    return d


def human_bytes(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB", "TiB"):
        if abs(n) < 1024 or unit == "TiB":
            return f"{n:.1f} {unit}" if unit != "B" else f"{int(n)} B"
        n /= 1024
    return f"{n:.1f} TiB"


def format_description(d: dict) -> str:
    s = d["sampling"]
    st = d["statistics"]
    lines = [
        f"source:        {d['source']}",
        f"texels:        {d['width']} x {d['height']} ({d['texels']:,})",
        f"sampling:      {s['name']} ({s['kind']}"
        + (f", {s['n_lights']} lights x {s['n_views']} views" if s["kind"] == "product" else "")
        + f"), {d['configurations']:,} configurations",
        f"max theta:     light {s['max_theta_l_deg']:.1f} deg, view {s['max_theta_v_deg']:.1f} deg",
        f"cosine:        {'included (values are f * cos theta_l)' if d['cosine_included'] else 'not included'}",
        f"texel size:    {d['texel_size_mm']} mm" if d["texel_size_mm"] else "texel size:    unknown",
        f"expanded size: {human_bytes(d['expanded_bytes'])} as float32",
    ]
    est = f" (estimated from {st['estimated_from_samples']:,} samples)" if st["estimated_from_samples"] else ""
    if st["min"] is not None:
        lines.append(f"values{est}: min {st['min']:.6g}, max {st['max']:.6g}, mean {st['mean']:.6g}")
    lines.append(f"non-finite:    {st['nan']:,} NaN, {st['inf']:,} Inf; negative: {st['negative']:,}")
    return "\n".join(lines)
