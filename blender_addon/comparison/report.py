# SPDX-License-Identifier: GPL-3.0-or-later
"""What a comparison leaves: report.json and report.md (rewritten after every render, atomically), the markdown
table, the PNGs of each render and its signed error, the contact sheet and the speed / accuracy plot."""

from __future__ import annotations

import json
import os
import pathlib

import numpy as np

from ...trainer.core import atomic


def rmse(a: np.ndarray, b: np.ndarray, mask: np.ndarray) -> float:
    d = (a[..., :3] - b[..., :3])[mask]
    return float(np.sqrt(np.mean(d ** 2))) if d.size else float("nan")


def _light_text(light: dict) -> str:
    if light.get("kind", "sun") == "sun" and light.get("default_scene", True):
        return f"key sun at theta {light['theta_deg']} deg, strength {light['strength']}"
    return f"key {light['kind']} light {light.get('name', '')!r}, strength {light['strength']}"


def write_report(out: pathlib.Path, report: dict) -> None:
    atomic.atomic_write_text(out / "report.json", json.dumps(report, indent=2))   # a kill never leaves half
    env = report.get("env")
    env_text = (f", constant white environment {env['strength']} (BTF materials: {env['directions']} directions; "
                "reference: 512 over the sphere)") if env else ""
    lines = [f"# Render comparison: {report['source']}", "",
             f"{report['resolution'][0]} x {report['resolution'][1]} px, {report['samples']} samples, "
             f"{_light_text(report['light'])}" + env_text + "; direct light only.", "",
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


# matplotlib and PIL are imported where they draw: Blender's own Python may lack them, and a run that fails
# early should not pay for them.
def srgb_png(path: pathlib.Path, rgb: np.ndarray, alpha: np.ndarray | None = None) -> None:
    from PIL import Image  # noqa: PLC0415
    x = np.clip(np.nan_to_num(rgb[..., :3]), 0.0, 1.0)
    x = np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)
    img = (x * 255 + 0.5).astype(np.uint8)
    if alpha is not None:
        img = np.concatenate([img, (np.clip(alpha, 0, 1)[..., None] * 255 + 0.5).astype(np.uint8)], axis=-1)
    Image.fromarray(img).save(path)


def error_png(path: pathlib.Path, err: np.ndarray, scale: float) -> None:
    """Signed error of the luminance as a diverging colour map (blue = too dark, red = too bright)."""
    import matplotlib  # noqa: PLC0415
    matplotlib.use("Agg")
    from matplotlib import colormaps  # noqa: PLC0415
    from PIL import Image  # noqa: PLC0415
    lum = err[..., :3] @ np.array([0.2126, 0.7152, 0.0722])
    rgba = colormaps["RdBu_r"](np.clip(0.5 + 0.5 * lum / max(scale, 1e-12), 0, 1))
    Image.fromarray((rgba[..., :3] * 255 + 0.5).astype(np.uint8)).save(path)


def contact_sheet(out: pathlib.Path, renders: list[dict]) -> str | None:
    import matplotlib  # noqa: PLC0415
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415
    from PIL import Image  # noqa: PLC0415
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
    import matplotlib  # noqa: PLC0415
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415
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
