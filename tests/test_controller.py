"""The neural controller: shapes, seeding, activations, the per-sample functional form."""

from __future__ import annotations

import pytest
import torch

from stlsynth.controller import ACTIVATIONS, Controller
from stlsynth.errors import UsageError


def _ctrl(seed=0, **kw):
    return Controller(3, 2, kw.pop("hidden", (5,)), generator=torch.Generator().manual_seed(seed),
                      **kw)


def test_shapes_and_paper_layout():
    c = _ctrl()
    assert [tuple(p.shape) for p in c.parameters()] == [(5, 4), (5,), (2, 5), (2,)]
    assert c(torch.zeros(7, 3), 4).shape == (7, 2)


def test_seeded_init_is_reproducible_and_seed_dependent():
    a, b, c = _ctrl(1), _ctrl(1), _ctrl(2)
    assert all(torch.equal(p, q) for p, q in zip(a.parameters(), b.parameters(), strict=True))
    assert not torch.equal(a.layers[0].weight, c.layers[0].weight)
    bound = 4 ** -0.5
    assert a.layers[0].weight.abs().max() <= bound
    big = _ctrl(1, init_scale=1.0)
    assert big.layers[1].weight.abs().max() <= 1.0


def test_time_input_is_the_raw_step_index():
    c = _ctrl()
    x = torch.randn(4, 3, generator=torch.Generator().manual_seed(0))
    w, b = c.layers[0].weight, c.layers[0].bias
    h = torch.tanh(torch.cat((x, torch.full((4, 1), 7.0)), 1) @ w.T + b)
    want = h @ c.layers[1].weight.T + c.layers[1].bias
    assert torch.allclose(c(x, 7), want, atol=1e-6)
    assert torch.allclose(c(x, torch.full((4,), 7)), want, atol=1e-6)
    assert not torch.allclose(c(x, 0), want)


@pytest.mark.parametrize("name", sorted(ACTIVATIONS))
def test_every_activation_runs(name):
    out = _ctrl(activation=name, hidden=(4, 3))(torch.ones(2, 3), 1)
    assert out.shape == (2, 2) and torch.isfinite(out).all()


def test_bad_activation_lists_choices():
    with pytest.raises(UsageError, match="tanh, relu, elu, softplus, sigmoid, gelu"):
        _ctrl(activation="swish")
    with pytest.raises(UsageError, match="positive integers"):
        _ctrl(hidden=(0,))


def test_unbatched_params_override_equals_module():
    c = _ctrl()
    x = torch.randn(5, 3, generator=torch.Generator().manual_seed(3))
    params = {n: p.detach() * 2 for n, p in c.named_parameters()}
    d = _ctrl()
    with torch.no_grad():
        for p in d.parameters():
            p.mul_(2)
    assert torch.allclose(c(x, 2, params), d(x, 2))


def test_batched_params_give_per_sample_gradients():
    c = _ctrl(hidden=(5, 4))
    n = 6
    x = torch.randn(n, 3, generator=torch.Generator().manual_seed(4))
    params = c.expanded_params(n)
    out = c(x, 3, params)
    assert torch.allclose(out, c(x, 3), atol=1e-6)
    loss = (out**2).sum(1)
    grads = torch.autograd.grad(loss.sum(), list(params.values()))
    for i in range(n):
        c.zero_grad()
        (c(x[i:i + 1], 3) ** 2).sum().backward()
        for g, p in zip(grads, c.parameters(), strict=True):
            assert torch.allclose(g[i], p.grad, atol=1e-6)


def test_config_round_trip():
    c = _ctrl(hidden=(7, 3), activation="elu", time_scale=0.05)
    d = Controller.from_config(c.config())
    d.load_state_dict(c.state_dict())
    x = torch.randn(3, 3)
    assert torch.equal(c(x, 5), d(x, 5))


def test_hidden_sizes_too_large_to_allocate_give_a_usage_error():
    with pytest.raises(UsageError, match="more than this machine can allocate"):
        Controller(3, 2, (10**8, 10**8))


def test_param_shapes_match_the_built_state_dict():
    c = Controller(3, 2, (5, 4))
    assert Controller.param_shapes(c.config()) == {k: tuple(v.shape)
                                                   for k, v in c.state_dict().items()}
