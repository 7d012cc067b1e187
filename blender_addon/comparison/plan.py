# SPDX-License-Identifier: GPL-3.0-or-later
"""Which renders a comparison makes: one per requested mode and asset that has it, a skip entry otherwise."""

from __future__ import annotations

from .config import MODE_NAMES, SKIP_REASONS


def plan(cfg) -> list[dict]:
    """One item per render; a requested mode that no asset has is one ``skip`` item (listed, not rendered)."""
    items = []
    for m in cfg["methods"]:
        before = len(items)
        if m == "closure":   # closure mode: the neural assets' lobe decoders, lit by Cycles
            for a in cfg["assets"]:
                if a.method == "neural" and a.lobe_decoder is not None:
                    items.append({"method": m, "label": f"closure({a.latents.shape[-1]}) {a.name}", "asset": a})
        elif m == "closure_nodes":   # the same material without OSL: its closure node group (GPU, EEVEE)
            for a in cfg["assets"]:
                if a.method == "neural" and getattr(a, "closure_tables", None) is not None:
                    items.append({"method": m, "label": f"closure nodes({a.latents.shape[-1]}) {a.name}",
                                  "asset": a})
        elif m in ("neural", "pca"):
            for a in cfg["assets"]:
                if a.method == m:
                    k = a.latents.shape[-1] if a.latents is not None else a.pca_coeffs.shape[-1]
                    items.append({"method": m, "label": f"{m}({k}) {a.name}", "asset": a})
        else:
            items.append({"method": m, "label": m})
        if len(items) == before:
            why = SKIP_REASONS[m] + (" (--no-fit and no --asset)" if cfg.get("no_fit") and not cfg["assets"] else "")
            items.append({"method": m, "label": MODE_NAMES[m], "skip": why})
    for i, it in enumerate(items):
        it["file"] = f"{i:02d}_{it['method']}"
        it["mode"] = MODE_NAMES[it["method"]]
    return items
