"""Closed-loop rollout: against a per-sample Python loop, gradients, chunking."""

from __future__ import annotations

import math

import pytest
import torch
from handmade_specs import quadrotor_spec, unicycle_spec

from stlsynth.controller import Controller
from stlsynth.dynamics.quadrotor import Quadrotor
from stlsynth.dynamics.unicycle import Unicycle
from stlsynth.errors import UsageError
from stlsynth.rollout import ALIGN, SCORE_STEPS, ChunkRunner, rollout, simulate_chunks
from stlsynth.sampling import sample_scenarios
from stlsynth.semantics.exact import exact_robustness

D64 = torch.float64


def _ctrl(dyn, seed=0, dtype=torch.float32, scale=None):
    return Controller(dyn.n_states, dyn.n_controls, dyn.default_hidden, dtype=dtype,
                      generator=torch.Generator().manual_seed(seed), init_scale=scale)


def test_unicycle_rollout_matches_a_scalar_loop():
    dyn = Unicycle()
    c = _ctrl(dyn, scale=1.0, dtype=D64)
    x0, p = sample_scenarios(unicycle_spec(), dyn, 0, 4, seed=2, dtype=D64)
    traj = rollout(dyn, c, x0, p, 20)
    assert traj.shape == (4, 21, 3)
    w1, b1 = c.layers[0].weight.tolist(), c.layers[0].bias.tolist()
    w2, b2 = c.layers[1].weight.tolist(), c.layers[1].bias.tolist()
    for i in range(4):
        x, y, th = x0[i].tolist()
        d = p["delta"][i].item()
        for k in range(20):
            inp = [x, y, th, float(k)]
            h = [math.tanh(sum(a * b for a, b in zip(row, inp, strict=True)) + bb)
                 for row, bb in zip(w1, b1, strict=True)]
            a1, a2 = (sum(a * b for a, b in zip(row, h, strict=True)) + bb
                      for row, bb in zip(w2, b2, strict=True))
            v, w = 1 / (1 + math.exp(-0.5 * a1)), 0.5 * math.tanh(0.5 * a2)
            x, y, th = ((1 + d) * x + v / w * (math.sin(th + w) - math.sin(th)),
                        (1 + d) * y + v / w * (math.cos(th) - math.cos(th + w)),
                        (1 + d) * th + w)
            assert traj[i, k + 1].tolist() == pytest.approx([x, y, th], rel=1e-9, abs=1e-9)


def test_rollout_gradcheck_through_controller_params():
    dyn = Quadrotor()
    c = _ctrl(dyn, dtype=D64, scale=1.0)
    x0, p = sample_scenarios(quadrotor_spec(), dyn, 0, 3, dtype=D64)
    names = [n for n, _ in c.named_parameters()]
    leaves = [q.detach().clone().requires_grad_() for q in c.parameters()]

    def f(*ps):
        return rollout(dyn, c, x0, p, 5, dict(zip(names, ps, strict=True)))[:, -1]

    assert torch.autograd.gradcheck(f, tuple(leaves))


def test_per_sample_controller_params_give_per_sample_gradients():
    dyn = Unicycle()
    c = _ctrl(dyn, scale=1.0)
    x0, p = sample_scenarios(unicycle_spec(), dyn, 0, 5)
    cp = c.expanded_params(5)
    loss = rollout(dyn, c, x0, p, 20, cp)[:, 1:, 0].sum(1)
    grads = torch.autograd.grad(loss.sum(), list(cp.values()))
    for i in (0, 3):
        c.zero_grad()
        rollout(dyn, c, x0[i:i + 1], {"delta": p["delta"][i:i + 1]}, 20)[:, 1:, 0].sum().backward()
        for g, q in zip(grads, c.parameters(), strict=True):
            assert torch.allclose(g[i], q.grad, rtol=1e-4, atol=1e-5)


def test_simulate_chunks_independent_of_chunk_size():
    dyn, spec = Unicycle(), unicycle_spec()
    c = _ctrl(dyn)
    whole = [ch.traj for ch in simulate_chunks(spec, dyn, c, 3000, seed=5, chunk_size=3000)]
    parts = list(simulate_chunks(spec, dyn, c, 3000, seed=5, chunk_size=700))  # runs as 1024
    assert [(ch.start, ch.stop) for ch in parts] == [(0, 1024), (1024, 2048), (2048, 3000)]
    assert parts[-1].stop == 3000 and not parts[-1].traj.requires_grad
    assert torch.allclose(torch.cat([ch.traj for ch in parts]), whole[0], atol=1e-6)
    x0, p = sample_scenarios(spec, dyn, 0, 3000, seed=5)
    assert torch.allclose(rollout(dyn, c, x0, p, 20).detach(), whole[0], atol=1e-6)
    tail = list(simulate_chunks(spec, dyn, c, 100, seed=5, start=2900))
    assert torch.allclose(tail[0].traj, whole[0][2900:], atol=1e-6)


@pytest.mark.parametrize("dyn_spec", [(Unicycle, unicycle_spec), (Quadrotor, quadrotor_spec)])
def test_rollout_with_and_without_gradients_is_bitwise_the_same(dyn_spec):
    dyn, spec = dyn_spec[0](), dyn_spec[1]()
    c = _ctrl(dyn, scale=1.0)
    x0, p = sample_scenarios(spec, dyn, 0, 2048, seed=4)
    grad = rollout(dyn, c, x0, p, 20)
    assert grad.requires_grad
    with torch.no_grad():
        plain = rollout(dyn, c, x0, p, 20)
    assert torch.equal(grad.detach(), plain)
    for traj in (grad, plain):  # state-major: each state's [N, H+1] slice is column-contiguous
        assert traj.shape == (2048, 21, dyn.n_states) and traj[:, :, 1].stride(0) == 1


def test_scores_on_row_slices_equal_scores_of_the_whole_batch():
    dyn, spec = Unicycle(), unicycle_spec()
    rob = exact_robustness(spec)
    rows = SCORE_STEPS // (spec.horizon + 1) // ALIGN * ALIGN
    n = 2 * rows + 2 * ALIGN  # three slices, the last one shorter
    ch = ChunkRunner(spec, dyn, _ctrl(dyn), seed=1, scores={"rob": rob}).chunk(0, n)
    assert torch.equal(ch.scores["rob"], rob(ch.traj))


def test_mismatched_controller_or_states():
    dyn = Unicycle()
    with pytest.raises(UsageError, match="controller built for this dynamics"):
        rollout(dyn, _ctrl(Quadrotor()), torch.zeros(2, 3), {"delta": torch.zeros(2)}, 3)
    with pytest.raises(UsageError, match=r"\[N, 3\]"):
        rollout(dyn, _ctrl(dyn), torch.zeros(2, 4), {"delta": torch.zeros(2)}, 3)


class _Faulty(Unicycle):
    """A unicycle whose step misbehaves at step 3 in the way ``mode`` names."""

    mode = "raise"

    def step(self, x, u, p, k):
        out = super().step(x, u, p, k)
        if k == 3:
            if self.mode == "raise":
                raise ValueError("bad step")
            if self.mode == "shape":
                return out[:, :2]
            if self.mode == "dtype":
                return out.double()
            if self.mode == "none":
                return None
        return out


@pytest.mark.parametrize("mode, message", [
    ("raise", r'"unicycle" failed in step\(\) at step 3: ValueError: bad step'),
    ("shape", r"step\(\) at step 3 returned a torch.float32 tensor of shape \[2, 2\]"),
    ("dtype", r"returned a torch.float64 tensor .* expected torch.float32 \[2, 3\]"),
    ("none", r"step\(\) at step 3 returned NoneType, not a tensor \[N, 3\]"),
])
def test_a_faulty_plugin_is_named_not_an_internal_error(mode, message):
    # these were "internal error ... a bug in stlsynth" from deep inside the rollout
    dyn = _Faulty()
    dyn.mode = mode
    with pytest.raises(UsageError, match=message):
        next(simulate_chunks(unicycle_spec(), dyn, _ctrl(dyn), 8))


def test_check_dynamics_passes_the_builtins():
    from stlsynth.rollout import check_dynamics

    for spec, dyn in ((unicycle_spec(), Unicycle()), (quadrotor_spec(), Quadrotor())):
        check_dynamics(spec, dyn, _ctrl(dyn, dtype=torch.float64))
