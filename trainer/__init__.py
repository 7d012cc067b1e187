"""Neural BTF trainer: bpy-free data layer (numpy) and fitting (torch, imported lazily).

Only the modules that train import torch, so Blender can read BTF sources and
assets with its bundled numpy. Subpackages, each importing only those before it:

    core/      numpy only (Blender imports it): errors, sampling, dataset, the asset format, decoder, exr, ...
    formats/   the BTF readers and writers          synth/   the synthetic BTF generator
    fitting/   PCA, training arrays, focus plans, evaluation (no torch)
    training/  torch: the neural and lobe fits
    commands/  the CLI, ``python -m trainer`` (imports all of the above)

``identity`` (the package identity the add-on sets up first) stays here; tests/unit/test_trainer_layout.py
checks the direction.
"""

from __future__ import annotations

import pathlib
import re


def _read_version() -> str:
    # The version lives in blender_manifest.toml only (one place for the extension and the trainer).
    manifest = pathlib.Path(__file__).resolve().parent.parent / "blender_manifest.toml"
    try:
        m = re.search(r'^version\s*=\s*"([^"]+)"', manifest.read_text(encoding="utf-8"), re.M)
    except OSError:
        m = None
    return m.group(1) if m else "0+unknown"


__version__ = _read_version()
__all__ = ["__version__"]
