# SPDX-License-Identifier: GPL-3.0-or-later
"""Training presets Fast / Balanced / Accurate and the measured numbers behind them (bpy-free).

The numbers come from the sweep benchmark (render cost per decoder evaluation:
the OSL measurements in docs cycles-osl.md, 256x256 plane, 2 CPU threads;
accuracy and training time: the trainer's architecture sweep on the synthetic
default fabric). A value of None means the sweep has not measured it yet; the
tooltip then says so instead of inventing a number. Update the dict, not the UI:
``tooltip()`` and the panel read it.
"""

from __future__ import annotations

PRESETS: dict[str, dict] = {
    "FAST": {
        "label": "Fast",
        "latent": 8, "layers": 2, "width": 32, "max_minutes": 2.0,
        # measured: decoder 12 -> 32 -> 32 -> 3 (~1.6k weights) in an OSL emission shader
        "osl_us_per_eval": 1.4,
        "psnr_db": None, "train_minutes": None,  # from the sweep benchmark once it ran
    },
    "BALANCED": {
        "label": "Balanced",
        "latent": 10, "layers": 2, "width": 64, "max_minutes": 10.0,
        # measured: decoder 14 -> 64 -> 64 -> 3 (~5.3k weights)
        "osl_us_per_eval": 4.0,
        "psnr_db": None, "train_minutes": None,
    },
    "ACCURATE": {
        "label": "Accurate",
        "latent": 8, "layers": 4, "width": 106, "max_minutes": 30.0,
        # measured: decoder 12 -> 106 x4 -> 3 (~35.7k weights, the paper's size)
        "osl_us_per_eval": 13.0,
        "psnr_db": None, "train_minutes": None,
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
    parts.append(f"render ~{p['osl_us_per_eval']:g} us per decoder evaluation (OSL, 2 threads)"
                 if p.get("osl_us_per_eval") is not None else "render cost not measured yet")
    if p.get("psnr_db") is not None:
        parts.append(f"{p['psnr_db']:.1f} dB PSNR on the default fabric")
    if p.get("train_minutes") is not None:
        parts.append(f"trained in {p['train_minutes']:.1f} min")
    if p.get("psnr_db") is None:
        parts.append("accuracy not measured yet by the sweep")
    return "; ".join(parts)


def enum_items() -> list[tuple[str, str, str]]:
    return [(key, p["label"], tooltip(key)) for key, p in PRESETS.items()]
