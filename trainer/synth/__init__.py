"""Synthetic BTFs with closed-form ground truth: the project's embedded default data.

``make_synthetic(material, size, sampling, seed)`` returns a lazy ``SyntheticBTF``
(a ``trainer.core.dataset.Dataset``) of one of ``MATERIALS``: a woven ``fabric``, a
bumpy ``leather``, a shiny anisotropic ``satin`` with glints and a ``lambert``
reference. All are tileable, deterministic by seed and numpy-only. See
``generator`` for the reflectance model and conventions.
"""

from __future__ import annotations

from .generator import SAMPLE_TEXEL_MM, SyntheticBTF, make_synthetic
from .materials import DEFAULTS, MATERIALS

__all__ = ["DEFAULTS", "MATERIALS", "SAMPLE_TEXEL_MM", "SyntheticBTF", "make_synthetic"]
