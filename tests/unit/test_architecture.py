"""One architecture (trainer/core/architecture.py) feeds NeuralConfig, LobeConfig, fit's options and command line,
the presets (`fit --preset NAME`) and the add-on's presets."""

from __future__ import annotations

import pytest

from trainer.commands.cli import build_parser
from trainer.commands.cli_fit import FitOptions, options_from_args
from trainer.core import architecture
from trainer.core.architecture import DEFAULT, PRESETS


def _options(*args):
    return options_from_args(build_parser().parse_args(["fit", "src", "out.nbtf", *args]))


def test_every_default_is_the_one_architecture():
    torch = pytest.importorskip("torch")   # noqa: F841  (NeuralConfig lives in the torch module)
    from trainer.training.lobes_torch import LobeConfig
    from trainer.training.models import DEFAULT_HIDDEN
    from trainer.training.neural import NeuralConfig

    assert NeuralConfig().hidden == DEFAULT.hidden and NeuralConfig().latent_dim == DEFAULT.latent
    assert list(DEFAULT_HIDDEN) == DEFAULT.hidden == [106] * 4             # the paper's decoder
    lobe = LobeConfig()
    assert lobe.hidden == DEFAULT.lobe_hidden and lobe.ramps == DEFAULT.lobe_ramps
    for o in (FitOptions(), _options()):
        got = {k: getattr(o, k) for k in architecture.ARCHITECTURE_KEYS}
        assert got == {k: getattr(DEFAULT, k) for k in architecture.ARCHITECTURE_KEYS}
        assert o.max_steps is None and o.holdout == architecture.DEFAULT_HOLDOUT and o.max_minutes == 10.0


@pytest.mark.parametrize("name", list(PRESETS))
def test_fit_preset_sets_the_architecture_and_budgets_and_options_override_it(name):
    p = PRESETS[name]
    o = _options("--preset", name.upper())
    assert {k: getattr(o, k) for k in p.fit_options()} == p.fit_options() and o.preset == name
    o = _options("--preset", name, "--width", "7", "--max-steps", "12")
    assert (o.width, o.max_steps, o.layers) == (7, 12, p.architecture.layers)


def test_unknown_preset_is_refused(capsys):
    from trainer.commands.cli import run
    assert run(["fit", "src", "out.nbtf", "--preset", "ultra"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and "ultra" in err[0]
