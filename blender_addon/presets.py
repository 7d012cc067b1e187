# SPDX-License-Identifier: GPL-3.0-or-later
"""Training presets Fast / Balanced / Accurate, their step budgets and the figures measured with them (bpy-free).

Budgets are in steps (``max_steps`` for the neural fit, ``lobe_steps`` for closure mode's lobe decoder),
so an asset trained with a preset is the same on any machine with the same thread count; ``max_minutes``
is only a safety cap (fit gives the lobe fit ``lobe_share`` = 0.3 of it, and warns when a cap cuts a step
budget short). The steps are sized from per-step times measured on this project's 2-core machine while it
was nearly idle (load ~1: decoder 2 x 32 or 3 x 64 ~0.055 s per step, 4 x 106 ~0.26 s; lobe decoder 2 x 32
~0.03 s, 2 x 64 with 3 ramps ~0.08 s): each stage at about 70-80 % of its share of the minutes (Fast's
lobe fit, 2 x 16, measured 0.03-0.06 s per step, nearer its 36 s). On a busy
machine a step takes 2-4 x longer: ``train_s`` is the measured wall time, with the load it ran under.
``HOLDOUT`` of the configurations is held out (fit's default), so every trained asset states its error.

Every figure below was measured with the preset's own budget by one command; a figure that was not
measured is None, and the tooltip says so instead of quoting one:

    .venv/bin/python benchmarks/bench_presets.py --presets FAST BALANCED ACCURATE --cap-minutes 60

* ``psnr_db``, ``closure_psnr_db``, ``nodes_psnr_db``, ``train_s``: the preset's own training command
  (``runner.fit_command``, as Train runs it) on the default fabric (the panel's embedded Synthetic
  Fabric: 32 x 32 texels, ubo2014:every=3, seed 0): the held-out PSNR of the exact key-light decoder, of
  closure mode and of the closure node group from the asset's manifest (``summary``), and the fit's
  wall-clock seconds;
* ``closure_x_principled``, ``key_x_principled``, ``nodes_x_principled``: the same command's render
  columns (for each preset ``benchmarks/bench_closure_render.py --lights 1 --samples 4 36 --rounds 3
  --lobe-hidden W W --ramps R --key-hidden ...`` with its decoders: render cost per camera sample against a
  Principled BSDF in the same interleaved rounds, one sun, 2 threads, ``benchmarks/render_cost.py``'s
  method; closure mode and exact key lights under OSL, the node group against Principled under SVM); they
  vary between runs (Balanced's closure mode: 1.78 x in a run of 2026-12-24, 2.30 x in this one).

All three in one run on 2 idle cores (load average 0.1 before, 1.8 after, 2026-12-25), every budget run
whole (``max_steps``), the 60-minute cap not reached (Accurate: 558 s). Balanced's exact key-light decoder
measured 31.13 dB in a run of 2026-12-17 and 29.77 dB in this one, same seed and steps (its closure mode
27.88 and 27.89 dB): the figure is this run's.

Update the dict, not the UI: ``tooltip()`` and the
panel read it.
"""

from __future__ import annotations

from ..trainer.core.architecture import DEFAULT_HOLDOUT
from ..trainer.core.architecture import PRESETS as TRAINER_PRESETS

HOLDOUT = DEFAULT_HOLDOUT   # fit's default validation split, which every preset keeps

# The figures measured with each preset's own budget (see above); None: not measured (the tooltip says so).
MEASURED: dict[str, dict] = {
    # bench_presets.py --presets FAST BALANCED ACCURATE --cap-minutes 60, 2 idle cores, 2026-12-25: every
    # budget ran whole (1,200 + 600, 6,000 + 4,000, 3,600 + 5,000 steps)
    "FAST": {"psnr_db": 28.56, "closure_psnr_db": 27.40, "nodes_psnr_db": 27.31, "train_s": 55,
             "closure_x_principled": 1.54, "key_x_principled": 0.98, "nodes_x_principled": 1.42},
    "BALANCED": {"psnr_db": 29.77, "closure_psnr_db": 27.89, "nodes_psnr_db": 27.81, "train_s": 299,
                 "closure_x_principled": 2.30, "key_x_principled": 2.38, "nodes_x_principled": 1.42},
    "ACCURATE": {"psnr_db": 31.86, "closure_psnr_db": 30.96, "nodes_psnr_db": 30.41, "train_s": 558,
                 "closure_x_principled": 4.26, "key_x_principled": 6.05, "nodes_x_principled": 2.02},
}

# The panel's presets: the trainer's (architecture and budgets, trainer/core/architecture.py: `fit --preset NAME`)
# with their measured figures; ``name`` is what the runner passes to fit.
PRESETS: dict[str, dict] = {
    name.upper(): {"name": name, "label": p.label, **p.fit_options(), **MEASURED[name.upper()]}
    for name, p in TRAINER_PRESETS.items()
}
DEFAULT_PRESET = "BALANCED"
STEREO_INPUTS = 4  # light and view directions, stereographically projected: 2 + 2 decoder inputs
MEASURED_ON = "the default fabric, 5 % held out, 2 CPU cores"


def decoder_weights(p: dict) -> int:
    """Weights and biases of the decoder MLP (latent + 4 direction inputs -> layers x width -> RGB)."""
    n_in, w, n = p["latent"] + STEREO_INPUTS, p["width"], p["layers"]
    return (n_in * w + w) + (n - 1) * (w * w + w) + (w * 3 + 3)


def budget_text(p: dict) -> str:
    return (f"{p['max_steps']:,} + {p['lobe_steps']:,} lobe steps (at most {p['max_minutes']:g} min)"
            if p.get("max_steps") else f"at most {p['max_minutes']:g} min")


def tooltip(key: str) -> str:
    """One line for the preset enum's description: architecture, budget and the figures measured with it."""
    p = PRESETS[key]
    parts = [f"{p['latent']} latents, decoder {p['layers']} x {p['width']} ({decoder_weights(p):,} weights)",
             budget_text(p)]
    if p.get("lobe_layers"):
        lobe = (f"closures: lobe decoder {p['lobe_layers']} x {p['lobe_width']}, {p['lobe_ramps']} ramp"
                f"{'s' if p['lobe_ramps'] != 1 else ''} + GGX")
        if p.get("closure_x_principled") is not None:
            lobe += f", ~{p['closure_x_principled']:.1f} x a Principled BSDF's render cost"
        parts.append(lobe)
    if p.get("key_x_principled") is not None:
        parts.append(f"exact key lights ~{p['key_x_principled']:.1f} x Principled (one light)")
    if p.get("nodes_x_principled") is not None:
        parts.append(f"GPU/EEVEE node group ~{p['nodes_x_principled']:.1f} x Principled (SVM)")
    if p.get("closure_x_principled") is None and p.get("key_x_principled") is None:
        parts.append("render cost not measured")
    if p.get("psnr_db") is not None:
        text = f"held-out PSNR {p['psnr_db']:.1f} dB"
        modes = [f"{p[k]:.1f} dB {what}" for k, what in (("closure_psnr_db", "in closure mode"),
                                                          ("nodes_psnr_db", "as the node group"))
                 if p.get(k) is not None]
        if modes:
            text += f" ({', '.join(modes)})"
        parts.append(f"{text} on {MEASURED_ON}")
    else:
        parts.append("held-out PSNR with this budget not measured (benchmarks/bench_presets.py)")
    return "; ".join(parts)


def short_line(key: str) -> str:
    """The panel's line under the preset: architecture, budget and the measured held-out PSNR."""
    p = PRESETS[key]
    text = f"{p['latent']} latents, {p['layers']} x {p['width']}, {budget_text(p)}"
    if p.get("psnr_db") is not None:
        text += f", ~{p['psnr_db']:.1f} dB"
    return text


# Train for This Scene: the preset a shot's screen coverage needs (pixels of the material per frame, at most).
# A sample that covers a few thousand pixels shows no difference between Fast's and Balanced's 1.2 dB of
# held-out PSNR that a viewer could see at that size; Accurate pays only on close-ups.
SUGGEST_PIXELS = (("FAST", 64 * 64), ("BALANCED", 512 * 512))


def screen_pixels(req) -> float:
    """Pixels of the shot that show the material, per frame: the share of the analysis rays that hit it times
    the render's pixels (a requirements file of trainer.core.focus: ``hits``, ``scene`` resolution, rays, frames)."""
    scene = getattr(req, "scene", None) or {}
    rays = int(scene.get("rays_per_side") or 0)
    frames = max(len(scene.get("frames") or [0]), 1)
    res = scene.get("resolution") or [0, 0]
    if rays <= 0 or not res:
        return 0.0
    return float(req.hits) / (rays * rays * frames) * float(res[0]) * float(res[1])


def suggest_preset(req) -> tuple[str, float]:
    """(preset key, screen pixels) for a shot: the cheapest preset whose pixel limit the coverage is under."""
    pixels = screen_pixels(req)
    for key, limit in SUGGEST_PIXELS:
        if pixels <= limit:
            return key, pixels
    return "ACCURATE", pixels


def enum_items() -> list[tuple[str, str, str]]:
    return [(key, p["label"], tooltip(key)) for key, p in PRESETS.items()]
