# SPDX-License-Identifier: GPL-3.0-or-later
"""What a comparison is made of: its modes, AOV passes, default source, cache versioning, and its one error."""

from __future__ import annotations

import pathlib
import sys

ROOT = pathlib.Path(__file__).resolve().parents[2]   # the checkout: the trainer runs from here
ENTRY = "render_cmp.py"                                # the script at ROOT that runs a comparison
METHODS = ("reference", "closure", "closure_nodes", "neural", "pca", "lambert")
AOVS = ("uv", "normal", "tangent", "incoming", "position")
MODE_NAMES = {"reference": "reference", "closure": "closure mode (OSL)", "closure_nodes": "closure node group",
              "neural": "exact key lights", "pca": "raw-BTF PCA", "lambert": "Lambertian"}
ASSET_KIND = {"closure": "neural", "closure_nodes": "neural", "neural": "neural", "pca": "pca"}
SKIP_REASONS = {"closure": "no neural asset with a lobe decoder", "closure_nodes": "no neural asset with closure "
                "tables", "neural": "no neural asset", "pca": "no PCA asset"}
DEFAULT_SOURCE = {"material": "fabric", "size": 32, "sampling": "ubo2014:every=3", "seed": 0}
FIT_VERSION = 1          # part of every cache key: bump when what a fit means changes
STALE_TMP_S = 6 * 3600   # a .tmp-* folder in the cache older than this is a killed run's: removed


class CmpError(Exception):
    """A problem found before rendering: printed as one line, exit status 2."""


def say(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)
