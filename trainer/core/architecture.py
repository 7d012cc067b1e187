"""The decoder architecture and the training presets: defined once, read by NeuralConfig, LobeConfig, ``fit``'s
options and command line, and the add-on's presets (blender_addon/presets.py adds the figures measured with them).

    @dataclass Architecture: latent, layers, width, activation, lobe_layers, lobe_width, lobe_ramps
    DEFAULT: Architecture                      # fit's default: the paper's 4 x 106 decoder, k = 8; lobes 2 x 32
    @dataclass Preset: name, label, architecture, max_steps, lobe_steps, max_minutes, holdout (+ fit_options())
    PRESETS: {"fast", "balanced", "accurate"} -> Preset        # fit --preset NAME
    DEFAULT_HOLDOUT

Budgets are in steps, so a preset trains the same asset on any machine (``max_minutes`` is a safety cap); the
steps were sized from per-step times on this project's 2-core machine (blender_addon/presets.py). Pure
Python: Blender imports it.
"""

from __future__ import annotations

import dataclasses

# Held out by default, so that every asset can state its error on configurations it never saw (the panel,
# the manifest's summary); 5 % costs little accuracy and, on UBO2014 samplings, gives thousands of samples.
DEFAULT_HOLDOUT = 0.05


@dataclasses.dataclass(frozen=True)
class Architecture:
    """The paper's decoder (k latents -> ``layers`` x ``width`` MLP -> RGB) and closure mode's lobe decoder."""

    latent: int = 8                  # k: latents per texel (or PCA components)
    layers: int = 4                  # hidden layers of the decoder
    width: int = 106                 # units per hidden layer (4 x 106: the paper's decoder)
    activation: str = "relu"
    lobe_layers: int = 2
    lobe_width: int = 32             # 2 x 32: within 1.4 x the paper's decoder, below PCA(8) (bench_closure)
    lobe_ramps: int = 1

    @property
    def hidden(self) -> list[int]:
        return [int(self.width)] * int(self.layers)

    @property
    def lobe_hidden(self) -> list[int]:
        return [int(self.lobe_width)] * int(self.lobe_layers)


DEFAULT = Architecture()
ARCHITECTURE_KEYS = tuple(f.name for f in dataclasses.fields(Architecture))


@dataclasses.dataclass(frozen=True)
class Preset:
    """A named architecture with its step budgets."""

    name: str
    label: str
    architecture: Architecture
    max_steps: int                   # the paper decoder's step budget
    lobe_steps: int                  # closure mode's lobe decoder
    max_minutes: float               # safety cap of the whole fit (the lobe fit gets lobe_share of it)
    holdout: float = DEFAULT_HOLDOUT

    def fit_options(self) -> dict:
        """The ``fit`` options (FitOptions fields) this preset sets."""
        return {**dataclasses.asdict(self.architecture), "max_steps": self.max_steps, "lobe_steps": self.lobe_steps,
                "max_minutes": self.max_minutes, "holdout": self.holdout}


PRESETS: dict[str, Preset] = {
    "fast": Preset("fast", "Fast", Architecture(latent=8, layers=2, width=32, lobe_layers=2, lobe_width=16),
                   max_steps=1200, lobe_steps=600, max_minutes=2.0),
    "balanced": Preset("balanced", "Balanced", Architecture(latent=8, layers=3, width=64, lobe_layers=2,
                                                            lobe_width=32), max_steps=6000, lobe_steps=4000,
                       max_minutes=10.0),
    "accurate": Preset("accurate", "Accurate", Architecture(latent=8, layers=4, width=106, lobe_layers=2,
                                                            lobe_width=64, lobe_ramps=3), max_steps=3600,
                       lobe_steps=5000, max_minutes=30.0),
}
