# SPDX-License-Identifier: GPL-3.0-or-later
"""One Cycles render to an EXR (timed, its peak memory read), and the EXRs read back (``trainer.core.exr``)."""

from __future__ import annotations

import pathlib
import re
import resource
import time

import bpy
import numpy as np

from ...trainer.core import exr
from .config import AOVS


class StatsProbe:
    """Cycles' own peak memory, read from the render_stats handler strings."""

    def __init__(self):
        self.peak_mb = 0.0

    def __call__(self, stats, *_):
        m = re.search(r"Peak[: ]+([\d.]+)\s*([MG])", str(stats))
        if m:
            self.peak_mb = max(self.peak_mb, float(m.group(1)) * (1024 if m.group(2) == "G" else 1))

    def __enter__(self):
        bpy.app.handlers.render_stats.append(self)
        return self

    def __exit__(self, *exc):
        if self in bpy.app.handlers.render_stats:
            bpy.app.handlers.render_stats.remove(self)


def render_to_exr(scene, path: pathlib.Path, samples: int, multilayer: bool = False) -> dict:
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
    with StatsProbe() as probe:
        t0 = time.perf_counter()
        bpy.ops.render.render(write_still=True)
        seconds = time.perf_counter() - t0
    rss1 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return {"seconds": seconds, "seconds_per_sample": seconds / samples, "samples": samples,
            "cycles_peak_mb": probe.peak_mb or None, "process_peak_rss_mb": rss1 / 1024,
            "process_peak_growth_mb": (rss1 - rss0) / 1024}


def read_rgba(path: pathlib.Path) -> np.ndarray:
    """A render as float32 (H, W, 4); an RGB image gets alpha 1."""
    img = exr.read_rgba(path)
    return img if img.shape[-1] == 4 else np.concatenate([img, np.ones_like(img[..., :1])], axis=-1)


def read_aov(path: pathlib.Path) -> dict[str, np.ndarray]:
    """The AOV pass of :func:`scene.aov_material`: pass name (``uv``...) -> float32 (H, W, 4) RGBA, from the
    multilayer EXR's layers (``ViewLayer.uv``...)."""
    layers = {name.rpartition(".")[2]: px for name, px in exr.read_layers(path, order="RGBA").items()}
    return {name: layers[name] for name in AOVS if name in layers}
