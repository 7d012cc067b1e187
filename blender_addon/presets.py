# SPDX-License-Identifier: GPL-3.0-or-later
"""Training presets Fast / Balanced / Accurate and the measured numbers behind them (bpy-free).

The numbers come from the sweep benchmark (``benchmarks/sweep.py --minutes 1.0``,
docs/sweep.md): synthetic fabric 32 x 32 texels at 51 x 51 UBO2014 directions,
20 % of the configurations held out, one minute of training each, 2 CPU cores.
``psnr_db`` is the held-out PSNR; ``osl_us_per_eval`` the render cost per camera
sample of the real asset's OSL material on a plane with one sun (one decoder
evaluation per sample), measured in the same run as a Principled BSDF (1.26 us);
render figures vary about +-30 % between runs. All three lie on the sweep's Pareto
front of render cost against held-out error; Balanced is the default: within
1.1 dB of Accurate at about a quarter of its render cost, 2.1 dB above Fast.
Closure mode (the default lighting) renders each preset's lobe decoder
(``lobe_layers`` x ``lobe_width``, ``lobe_ramps`` diffuse ramps + GGX), chosen by
``benchmarks/bench_closure.py`` (held-out RMSE on the synthetic fabric, 24 x 24
texels, ubo2014:every=3, 20 % held out; 1.5 min of lobe training on a 2.5 min
Neural(8) 3 x 64) and ``benchmarks/bench_closure_render.py --samples 4 36
--repeats 2`` (``closure_x_principled``: render cost per camera sample against
a Principled BSDF under OSL, one sun, same run):

* Fast 2 x 16, 1 ramp: 1.51 x the paper decoder's held-out RMSE, 1.06 x PCA(8); 2.2 x Principled;
* Balanced 2 x 32, 1 ramp (fit's default): 1.39 x, 0.98 x PCA(8); 3.4 x Principled;
* Accurate 2 x 64, 3 ramps: 0.96 x, 0.70 x PCA(8); 7.7 x Principled.

Update the dict, not the UI: ``tooltip()`` and the panel read it.
"""

from __future__ import annotations

PRESETS: dict[str, dict] = {
    "FAST": {
        "label": "Fast",
        "latent": 8, "layers": 2, "width": 32, "max_minutes": 2.0,
        "lobe_layers": 2, "lobe_width": 16, "lobe_ramps": 1, "closure_x_principled": 2.2,
        "osl_us_per_eval": 0.41, "psnr_db": 24.43, "train_minutes": 1.0,   # sweep: N(8) 2x32
    },
    "BALANCED": {
        "label": "Balanced",
        "latent": 8, "layers": 3, "width": 64, "max_minutes": 10.0,
        "lobe_layers": 2, "lobe_width": 32, "lobe_ramps": 1, "closure_x_principled": 3.4,
        "osl_us_per_eval": 4.75, "psnr_db": 26.54, "train_minutes": 1.0,   # sweep: N(8) 3x64
    },
    "ACCURATE": {
        "label": "Accurate",
        "latent": 8, "layers": 4, "width": 106, "max_minutes": 30.0,
        "lobe_layers": 2, "lobe_width": 64, "lobe_ramps": 3, "closure_x_principled": 7.7,
        "osl_us_per_eval": 17.56, "psnr_db": 27.66, "train_minutes": 1.0,  # sweep: N(8) 4x106, the paper's size
    },
}
DEFAULT_PRESET = "BALANCED"
STEREO_INPUTS = 4  # light and view directions, stereographically projected: 2 + 2 decoder inputs


def decoder_weights(p: dict) -> int:
    """Weights and biases of the decoder MLP (latent + 4 direction inputs -> layers x width -> RGB)."""
    n_in, w, n = p["latent"] + STEREO_INPUTS, p["width"], p["layers"]
    return (n_in * w + w) + (n - 1) * (w * w + w) + (w * 3 + 3)


def tooltip(key: str) -> str:
    """One line for the preset enum's description: architecture, budget and the measured numbers."""
    p = PRESETS[key]
    parts = [f"{p['latent']} latents, decoder {p['layers']} x {p['width']} ({decoder_weights(p):,} weights)",
             f"at most {p['max_minutes']:g} min training"]
    if p.get("lobe_layers"):
        parts.append(f"closures: lobe decoder {p['lobe_layers']} x {p['lobe_width']}, {p['lobe_ramps']} ramp"
                     f"{'s' if p['lobe_ramps'] != 1 else ''} + GGX, ~{p['closure_x_principled']:g} x a Principled "
                     "BSDF's render cost")
    parts.append(f"render ~{p['osl_us_per_eval']:g} us per decoder evaluation (OSL, 2 threads)"
                 if p.get("osl_us_per_eval") is not None else "render cost not measured yet")
    if p.get("psnr_db") is not None:
        parts.append(f"{p['psnr_db']:.1f} dB held-out PSNR on the default fabric")
    if p.get("train_minutes") is not None:
        parts.append(f"after {p['train_minutes']:.1f} min of training")
    if p.get("psnr_db") is None:
        parts.append("accuracy not measured yet by the sweep")
    return "; ".join(parts)


def enum_items() -> list[tuple[str, str, str]]:
    return [(key, p["label"], tooltip(key)) for key, p in PRESETS.items()]
