"""Seeded scenario sampling: sets, parameters, reproducibility across chunkings."""

from __future__ import annotations

import math
from types import MappingProxyType
from unittest import mock

import pytest
import torch
from handmade_specs import quadrotor_spec, unicycle_spec
from hypothesis import given, settings
from hypothesis import strategies as st

from stlsynth import sampling
from stlsynth.dynamics.quadrotor import Quadrotor
from stlsynth.dynamics.unicycle import Unicycle
from stlsynth.errors import UsageError
from stlsynth.sampling import BLOCK, sample_batch, sample_scenarios
from stlsynth.spec.model import BallSet, BoxSet, ParamRange


def test_box_and_delta_ranges():
    x0, p = sample_scenarios(unicycle_spec(), Unicycle, 0, 5000, seed=1)
    assert x0.shape == (5000, 3) and x0.dtype == torch.float32
    assert 0.6 <= x0[:, :2].min() and x0[:, :2].max() <= 1.4
    assert 2 * math.pi / 5 - 1e-6 <= x0[:, 2].min() and x0[:, 2].max() <= 3 * math.pi / 5 + 1e-6
    assert set(p) == {"delta"} and p["delta"].abs().max() <= 0.01
    # roughly uniform: mean near the middle, spread of U[0.6, 1.4]
    assert abs(x0[:, 0].mean().item() - 1.0) < 0.02
    assert abs(x0[:, 0].std().item() - 0.8 / math.sqrt(12)) < 0.01


def test_fixed_values_fixed_params_and_defaults():
    spec = unicycle_spec(init=(BoxSet(("x", "y"), (0.5, 2.0), (0.5, 3.0)),
                               BoxSet(("theta",), (1.0,), (1.0,))),
                         params=(), fixed_params=MappingProxyType({"delta": 0.004}))
    x0, p = sample_scenarios(spec, Unicycle, 0, 100, dtype=torch.float64)
    assert (x0[:, 0] == 0.5).all() and (x0[:, 2] == 1.0).all()
    assert (p["delta"] == 0.004).all()
    _, p = sample_scenarios(unicycle_spec(params=()), Unicycle, 0, 10)
    assert (p["delta"] == 0.0).all()


def test_ball_uniform_in_volume_and_surface():
    spec = quadrotor_spec()
    x0, _ = sample_scenarios(spec, Quadrotor, 0, 20000, seed=3, dtype=torch.float64)
    r = (x0 - torch.tensor([0.025, 0.025, 0, 0, 0, 0], dtype=torch.float64)).norm(dim=1)
    assert r.max() <= 0.0125 * (1 + 1e-12)
    # in 6-D a uniform-in-volume point lies within half the radius with probability 1/64
    frac = (r < 0.0125 / 2).double().mean().item()
    assert abs(frac - 1 / 64) < 0.005
    assert abs((r < 0.0125 * 0.9).double().mean().item() - 0.9**6) < 0.02
    surf = quadrotor_spec(init=(BallSet(("x", "y", "z", "vx", "vy", "vz"),
                                        (0, 0, 0, 0, 0, 0), 0.00625, surface=True),))
    x0, _ = sample_scenarios(surf, Quadrotor, 0, 1000, dtype=torch.float64)
    assert torch.allclose(x0.norm(dim=1), torch.full((1000,), 0.00625, dtype=torch.float64))
    # directions are isotropic: every coordinate has mean ~0
    assert x0.mean(0).abs().max() < 0.00625 * 0.1


def test_reproducible_across_chunkings_and_runs():
    spec = unicycle_spec()
    n = BLOCK * 2 + 1234
    whole, pw = sample_scenarios(spec, Unicycle, 0, n, seed=7)
    cuts = [0, 1, 999, BLOCK, BLOCK + 5, 2 * BLOCK + 1000, n]
    parts = [sample_scenarios(spec, Unicycle, a, b, seed=7) for a, b in zip(cuts, cuts[1:],
                                                                           strict=False)]
    assert torch.equal(whole, torch.cat([x for x, _ in parts]))
    assert torch.equal(pw["delta"], torch.cat([p["delta"] for _, p in parts]))
    again, _ = sample_scenarios(spec, Unicycle, 100, 200, seed=7)
    assert torch.equal(again, whole[100:200])
    other, _ = sample_scenarios(spec, Unicycle, 100, 200, seed=8)
    assert not torch.equal(other, again)
    empty, pe = sample_scenarios(spec, Unicycle, 5, 5)
    assert empty.shape == (0, 3) and pe["delta"].shape == (0,)


def test_sample_batch_advances_its_generator():
    spec = unicycle_spec()
    g = torch.Generator().manual_seed(0)
    a, _ = sample_batch(spec, Unicycle, 60, g)
    b, _ = sample_batch(spec, Unicycle, 60, g)
    assert a.shape == (60, 3) and not torch.equal(a, b)
    c, _ = sample_batch(spec, Unicycle, 60, torch.Generator().manual_seed(0))
    assert torch.equal(a, c)


def test_errors_name_the_fault():
    with pytest.raises(UsageError, match='Did you mean "delta"'):
        sample_scenarios(unicycle_spec(params=(ParamRange("delt", 0, 1),)), Unicycle, 0, 3)
    with pytest.raises(UsageError, match="do not match"):
        sample_scenarios(unicycle_spec(), Quadrotor, 0, 3)
    with pytest.raises(UsageError, match="does not cover state"):
        sample_scenarios(unicycle_spec(init=(BoxSet(("x", "y"), (0, 0), (1, 1)),)),
                         Unicycle, 0, 3)
    with pytest.raises(UsageError, match="no initial set"):
        sample_scenarios(unicycle_spec(init=()), Unicycle, 0, 3)
    for seed in (-1, 2**64, True):  # 2**64 was an internal overflow error in the CLI
        with pytest.raises(UsageError, match="seed must be a whole number from 0 to 2"):
            sample_scenarios(unicycle_spec(), Unicycle, 0, 3, seed=seed)


@settings(max_examples=40, deadline=None)
@given(cuts=st.lists(st.integers(0, 3000), min_size=1, max_size=5), seed=st.integers(0, 2**40))
def test_any_chunking_gives_the_same_scenarios(cuts, seed):
    spec = quadrotor_spec()
    bounds = sorted({0, 3000, *cuts})
    # blocks of 512 (not 2^16): cuts then cross block boundaries, and each draw is cheap
    with mock.patch.object(sampling, "BLOCK", 512):
        whole, pw = sample_scenarios(spec, Quadrotor, 0, 3000, seed=seed, dtype=torch.float64)
        parts = [sample_scenarios(spec, Quadrotor, a, b, seed=seed, dtype=torch.float64)
                 for a, b in zip(bounds[:-1], bounds[1:], strict=True)]
    assert torch.equal(torch.cat([x for x, _ in parts]), whole)
    assert torch.equal(torch.cat([p["delta"] for _, p in parts]), pw["delta"])
    r = (whole - torch.tensor([0.025, 0.025, 0, 0, 0, 0], dtype=torch.float64)).norm(dim=1)
    assert r.max() <= 0.0125 * (1 + 1e-12)
