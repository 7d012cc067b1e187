"""The torch decoder equals the numpy reference decoder; the encoder handles any configuration count."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from trainer.core import decoder as ref
from trainer.core.decoder import DecoderWeights
from trainer.core.sampling import AngularSampling, directions_from_angles
from trainer.training.models import Decoder, Encoder, abrdf_order, direction_features, stereographic


def _random_weights(rng, latent_dim, hidden, activation, scale=1.0) -> DecoderWeights:
    widths = [latent_dim + 4, *hidden, 3]
    ws = [(rng.normal(size=(b, a)) * scale / np.sqrt(a)).astype(np.float32) for a, b in zip(widths[:-1], widths[1:])]
    bs = [(rng.normal(size=b) * 0.1).astype(np.float32) for b in widths[1:]]
    return DecoderWeights(latent_dim, ws, bs, activation)


def _directions(rng, n):
    """Random upper-hemisphere directions plus the awkward ones: normal, grazing, below the horizon."""
    theta = np.arccos(rng.uniform(0.0, 1.0, size=n))
    phi = rng.uniform(-np.pi, np.pi, size=n)
    d = directions_from_angles(theta, phi)
    special = np.array([[0, 0, 1], [1, 0, 0], [0, -1, 1e-9], [0.6, 0.8, -1e-7], [0.3, 0.2, -0.9],
                        [0, 0, -1], [1, 1, 0], [2.0, 0.0, 0.5]], dtype=np.float64)
    return np.concatenate([d, special])


@pytest.mark.parametrize("latent_dim,hidden,activation", [
    (8, [106, 106, 106, 106], "relu"),
    (8, [2], "relu"),
    (4, [512, 512], "leaky_relu"),
    (2, [2, 2, 2], "tanh"),
    (16, [], "relu"),
    (1, [64, 32], "tanh"),
])
def test_torch_decoder_matches_numpy_reference(rng, latent_dim, hidden, activation):
    dec = _random_weights(rng, latent_dim, hidden, activation)
    module = Decoder.from_weights(dec)
    wi = _directions(rng, 40)
    wo = _directions(rng, 40)[::-1].copy()
    latents = rng.normal(size=(wi.shape[0], latent_dim)).astype(np.float32)
    expected = ref.evaluate(dec, latents, wi, wo)
    with torch.no_grad():
        got = module.decode(torch.from_numpy(latents), torch.from_numpy(wi).float(), torch.from_numpy(wo).float())
    assert np.all(np.isfinite(got.numpy()))
    np.testing.assert_allclose(got.numpy(), expected, rtol=1e-5, atol=1e-5)


def test_precomputed_direction_features_match_reference(rng):
    wi, wo = _directions(rng, 30), _directions(rng, 30)
    feats = direction_features(wi, wo).numpy()
    np.testing.assert_allclose(feats[:, :2], ref.stereographic(wi), atol=1e-7)
    np.testing.assert_allclose(feats[:, 2:], ref.stereographic(wo), atol=1e-7)
    assert np.all(np.linalg.norm(feats[:, :2], axis=1) <= 1.0 + 1e-6)  # closed unit disc, also below horizon


def test_stereographic_torch_is_finite_for_garbage():
    d = torch.tensor([[0.0, 0.0, 0.0], [float("nan"), 0.0, 1.0], [0.0, 0.0, -1.0]], dtype=torch.float64)
    out = stereographic(d)
    assert torch.isfinite(out).all()
    np.testing.assert_allclose(out.numpy(), ref.stereographic(d.numpy()), atol=1e-12)


def test_weights_round_trip_and_layout(rng):
    module = Decoder(8, [5, 7], "leaky_relu")
    dec = module.to_weights()
    assert dec.hidden_widths == [5, 7] and dec.latent_dim == 8 and dec.activation == "leaky_relu"
    assert [w.shape for w in dec.weights] == [(5, 12), (7, 5), (3, 7)]
    assert dec.n_parameters == module.n_parameters
    again = Decoder.from_weights(dec).to_weights()
    for a, b in zip(dec.weights + dec.biases, again.weights + again.biases):
        np.testing.assert_array_equal(a, b)


def test_decoder_rejects_unknown_activation():
    with pytest.raises(ValueError, match="activation"):
        Decoder(8, [4], "gelu")


def test_abrdf_order_sorts_by_light_then_view_angles():
    s = AngularSampling.ubo2014()
    idx = np.arange(0, s.n_configs, 97)
    order = abrdf_order(s.light_dirs[idx], s.view_dirs[idx])
    assert sorted(order.tolist()) == list(range(idx.size))
    deg = s.degrees()[idx][order]
    deg[:, [1, 3]] = np.where(np.isclose(deg[:, [1, 3]], -180.0), 180.0, deg[:, [1, 3]])  # azimuths in (-180, 180]
    keys = [tuple(np.round(r, 3)) for r in deg]
    assert keys == sorted(keys)


@pytest.mark.parametrize("n_configs", [1, 3, 37, 2000])
def test_encoder_any_configuration_count(n_configs):
    torch.manual_seed(0)
    enc = Encoder(n_configs, latent_dim=5, channels=[4, 8])
    out = enc(torch.randn(3, n_configs, 3))
    assert out.shape == (3, 5) and torch.isfinite(out).all()
    enc.eval()
    assert enc(torch.randn(1, n_configs, 3)).shape == (1, 5)


@pytest.mark.parametrize("activation", ["relu", "leaky_relu", "tanh"])
def test_in_place_activations_give_the_reference_gradients(rng, activation):
    dec = _random_weights(rng, 3, [8, 8], activation)
    module = Decoder.from_weights(dec)
    x = torch.from_numpy(rng.normal(size=(50, 7)).astype(np.float32))
    module(x).square().sum().backward()
    params = [torch.tensor(a, requires_grad=True) for pair in zip(dec.weights, dec.biases) for a in pair]
    act = {"relu": torch.relu, "leaky_relu": lambda t: torch.nn.functional.leaky_relu(t, ref.LEAKY_SLOPE),
           "tanh": torch.tanh}[activation]
    h = x
    for i in range(3):
        h = torch.nn.functional.linear(h, params[2 * i], params[2 * i + 1])
        h = act(h) if i < 2 else h
    h.square().sum().backward()
    got = [g for layer in module.layers for g in (layer.weight.grad, layer.bias.grad)]
    for a, b in zip(got, params):
        np.testing.assert_allclose(a.numpy(), b.grad.numpy(), rtol=1e-5, atol=1e-5)
