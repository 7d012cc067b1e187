# SPDX-License-Identifier: GPL-3.0-or-later
"""The trainer names the shader generators are written from, resolved once for all of ``osl`` (no bpy).

``osl`` is imported two ways: inside the extension package (Blender: ``bl_ext.REPO.neural_btf.osl``), whose
sibling is ``bl_ext.REPO.neural_btf.trainer``, and as the top-level package ``osl`` (the tests and
render_cmp.py; trainer/identity.py aliases the extension's ``osl`` and ``trainer`` to the top-level ones), whose
trainer is ``trainer``. Told apart by the package name, not by catching ImportError, so an import error inside
the trainer is raised as itself rather than taken for the other layout.
"""

from __future__ import annotations

import importlib

TRAINER = __package__.rpartition(".")[0] + ".trainer" if "." in __package__ else "trainer"

_decoder = importlib.import_module(f"{TRAINER}.core.decoder")
_preprocess = importlib.import_module(f"{TRAINER}.core.preprocess")
lobes = importlib.import_module(f"{TRAINER}.core.lobes")

ACTIVATIONS, LEAKY_SLOPE = _decoder.ACTIVATIONS, _decoder.LEAKY_SLOPE
DecoderWeights, normalize = _decoder.DecoderWeights, _decoder.normalize
LOG_EPS, LOG_MAX, LOG_MIN = _preprocess.LOG_EPS, _preprocess.LOG_MAX, _preprocess.LOG_MIN
inverse_log = _preprocess.inverse_log   # the one inverse log (osl.lights re-exports it)
