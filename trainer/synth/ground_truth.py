"""The recipe of a synthetic source, kept beside it so its closed-form ground truth can be rebuilt.

``python -m trainer synth`` writes ``synthetic.json`` into an image folder (or
``NAME.synthetic.json`` beside a file); ``render_cmp.py`` and benchmarks read it
to evaluate the exact BTF at directions the file does not hold.
"""

from __future__ import annotations

import json
import pathlib

from ..core.errors import BTFFormatError


def sidecar_path(source) -> pathlib.Path:
    p = pathlib.Path(source)
    return p / "synthetic.json" if p.is_dir() else p.with_name(p.name + ".synthetic.json")


def write_sidecar(source, material: str, size: int, seed: int, texel_size_mm) -> pathlib.Path:
    path = sidecar_path(source)
    doc = {"material": material, "size": size, "seed": seed, "texel_size_mm": texel_size_mm}
    path.write_text(json.dumps(doc, indent=2) + "\n", encoding="utf-8")
    return path


def load_ground_truth(source, sampling):
    """The SyntheticBTF a source was made from, or None for measured data."""
    path = sidecar_path(source)
    if not path.is_file():
        return None
    try:
        meta = json.loads(path.read_text(encoding="utf-8"))
        material, size, seed = str(meta["material"]), int(meta["size"]), int(meta["seed"])
        texel = float(meta.get("texel_size_mm") or 0.1)
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise BTFFormatError(path, f"malformed synthetic recipe: {exc}") from None
    from . import make_synthetic
    return make_synthetic(material, size, sampling, seed=seed, texel_size_mm=texel)
