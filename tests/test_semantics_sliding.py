"""Blocked sliding windows: the same smooth values and gradients as the direct forms (to
rounding), on tame and far-flung trajectories."""

from __future__ import annotations

import math

import pytest
import torch

from stlsynth.semantics import sliding
from stlsynth.semantics.smooth import SmoothCBF
from stlsynth.spec import spec_from_text
from stlsynth.spec.model import WEIGHT_FORMS

# each inner window is at least sliding.MIN_ENTRIES (width x windows) per row
NESTED = {
    "G_F": "G[0,40] F[0,15] (x > 1 & y < 2)",
    "F_G": "F[0,40] G[0,12] abs(x) < 0.5",
    "F_G_F": "F[0,30] G[0,16] F[0,16] (x > 0 | y > 1)",
}
STEPS = 71


def _spec(formula: str, weights: str):
    horizon = STEPS - 1
    return spec_from_text(f"signals x, y\nhorizon {horizon}\nweights {weights}\n"
                          f"spec {formula}\n")


def _pair(formula: str, weights: str, dtype, seed: int = 0):
    """A CBF evaluated blocked and one forced onto the direct forms, same parameters."""
    spec = _spec(formula, weights)
    gen = torch.Generator().manual_seed(seed)
    blocked = SmoothCBF(spec, generator=gen).to(dtype)
    with torch.no_grad():
        for p in blocked.parameters():
            p.add_(torch.randn(p.shape, generator=gen, dtype=dtype) * 0.5)
    saved = sliding.MIN_WIDTH
    sliding.MIN_WIDTH = 10**9
    try:
        direct = SmoothCBF(spec, generator=gen).to(dtype)
    finally:
        sliding.MIN_WIDTH = saved
    direct.load_state_dict(blocked.state_dict())
    return blocked, direct


def _value_and_grads(cbf, traj):
    traj = traj.clone().requires_grad_(True)
    J = cbf(traj)
    grads = torch.autograd.grad(J.sum(), [traj, *cbf.parameters()])
    return J.detach(), grads


def _close(a, b, dtype):
    tol = 1e-4 if dtype == torch.float32 else 1e-10
    scale = max(1.0, float(b.abs().max()))
    assert float((a - b).abs().max()) <= tol * scale, float((a - b).abs().max())


def _trajectories(n: int, dtype, wild: float = 0.0, seed: int = 1) -> torch.Tensor:
    """``[n, STEPS, 2]``: smooth random walks; rows ``0, 3, 6 ..`` scaled by ``wild`` too."""
    gen = torch.Generator().manual_seed(seed)
    steps = torch.randn(n, STEPS, 2, generator=gen, dtype=torch.float64) * 0.3
    traj = steps.cumsum(1)
    if wild:
        traj[::3] *= wild * torch.linspace(0, 1, STEPS, dtype=torch.float64)[:, None]
    return traj.to(dtype)


@pytest.mark.parametrize("form", list(WEIGHT_FORMS))
@pytest.mark.parametrize("name", list(NESTED))
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_blocked_windows_equal_the_direct_forms(form, name, dtype):
    blocked, direct = _pair(NESTED[name], form, dtype)
    traj = _trajectories(40, dtype)
    (Jb, gb), (Jd, gd) = _value_and_grads(blocked, traj), _value_and_grads(direct, traj)
    _close(Jb, Jd, dtype)
    for a, b in zip(gb, gd, strict=True):
        _close(a, b, dtype)


@pytest.mark.parametrize("form", ["boltzmann", "lse", "squared"])
@pytest.mark.parametrize("wild", [30.0, 3000.0])
@pytest.mark.parametrize("name", list(NESTED))
def test_far_flung_rows_take_float64_or_the_direct_form_row_by_row(form, wild, name):
    """In float32, rows beyond its safe range go to float64 or to the direct form: the
    result is about as close to a float64 evaluation as float32's own direct form is (both
    are limited by the float32 rounding of logits in the thousands). The errors are summed
    over four draws of trajectories: on one draw either form's rounding may happen to
    cancel (a sharpness gradient off by 1e-3 in one form and 1e-5 in the other, the same
    on average)."""
    blocked, direct = _pair(NESTED[name], form, torch.float32)
    _, truth = _pair(NESTED[name], form, torch.float64)
    truth.load_state_dict({k: v.double() for k, v in blocked.state_dict().items()})
    errors = []
    for seed in range(1, 5):
        traj = _trajectories(30, torch.float32, wild=wild, seed=seed)
        (Jb, gb), (Jd, gd) = _value_and_grads(blocked, traj), _value_and_grads(direct, traj)
        Jt, gt = _value_and_grads(truth, traj.double())
        for b, d, t in zip((Jb, *gb), (Jd, *gd), (Jt, *gt), strict=True):
            assert torch.isfinite(b).all()
            errors.append([float((b.double() - t).abs().max()),
                           float((d.double() - t).abs().max()),
                           3e-4 * max(1.0, float(t.abs().max()))])
    per = torch.tensor(errors).unflatten(0, (4, -1)).sum(0)    # [quantities, 3]
    for err_b, err_d, slack in per.tolist():
        assert err_b <= 4 * err_d + slack, (err_b, err_d)


def test_row_groups_split_by_range():
    z = torch.zeros(4, 40)
    z[1] = torch.linspace(0, 500, 40)       # beyond float32's budget, within float64's
    z[3] = torch.linspace(0, 50000, 40)     # beyond both
    z[2, ::7] = -1e4                        # far below the rest: no rise, float32
    groups = sliding.row_groups(z, 10, 0.0)
    by = {dtype: rows.tolist() for dtype, rows in groups}
    assert by == {torch.float32: [0, 2], torch.float64: [1], None: [3]}
    assert sliding.row_groups(z[[0, 2]], 10, 0.0) == [(torch.float32, None)]
    # the kernel's own log range counts against the same budget
    assert [d for d, _ in sliding.row_groups(z[[0, 2]], 10, 60.0)] == [torch.float64]


def test_per_trajectory_parameters_match_shared_ones_on_the_blocked_path():
    for form in ("boltzmann", "lse", "squared"):
        cbf, _ = _pair(NESTED["F_G_F"], form, torch.float64)
        traj = _trajectories(5, torch.float64)
        shared = cbf(traj)
        batched = cbf(traj, params={k: v.detach().expand(5, *v.shape).clone()
                                    for k, v in cbf.named_parameters()})
        assert torch.allclose(shared, batched, rtol=0, atol=1e-10)


def test_narrow_single_or_few_windows_keep_the_direct_form(monkeypatch):
    calls = []
    monkeypatch.setattr(sliding, "window_sums",
                        lambda *a, **k: calls.append(1) or (_ for _ in ()).throw(AssertionError))
    for formula in ("G[0,30] F[0,5] x > 1", "F[0,40] x > 1", "G[0,10] F[0,10] x > 1"):
        cbf = SmoothCBF(_spec(formula, "boltzmann"))
        cbf(_trajectories(3, torch.float32))
    assert not calls


def test_the_nested_cases_take_the_blocked_path(monkeypatch):
    """Every NESTED formula reaches window_sums (else the comparisons above test nothing)."""
    calls = []
    real = sliding.window_sums
    monkeypatch.setattr(sliding, "window_sums", lambda *a, **k: calls.append(1) or real(*a, **k))
    for formula in NESTED.values():
        calls.clear()
        SmoothCBF(_spec(formula, "boltzmann"))(_trajectories(3, torch.float32))
        assert calls, formula


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("dim", [0, -1])
def test_floored_logsumexp_is_torchs_in_value_and_gradient(dtype, dim):
    """Values bitwise torch's; gradients torch's except where ``exp``'s argument is below
    the floor (there torch's term is below ``exp(floor)``, here 0); -inf rows, +inf and NaN
    as torch has them."""
    from stlsynth.semantics.sliding import logsumexp

    gen = torch.Generator().manual_seed(3)
    x = (torch.randn(4, 50, 21, generator=gen, dtype=dtype) * 300).requires_grad_(True)
    g = torch.randn(x.sum(dim).shape, generator=gen, dtype=dtype)
    want, got = torch.logsumexp(x, dim), logsumexp(x, dim)
    assert torch.equal(want, got)
    gw, = torch.autograd.grad((want * g).sum(), x)
    gg, = torch.autograd.grad((got * g).sum(), x)
    below = math.exp(sliding._BUDGET[dtype][2]) * float(g.abs().max())
    assert float((gw - gg).abs().max()) <= below
    assert torch.equal(gw[gw.abs() > below], gg[gw.abs() > below])
    odd = torch.tensor([[-math.inf, -math.inf], [1.0, -math.inf], [math.inf, 2.0],
                        [math.nan, 1.0]], dtype=dtype, requires_grad=True)
    torch.testing.assert_close(logsumexp(odd, -1), torch.logsumexp(odd, -1), equal_nan=True)
    torch.testing.assert_close(torch.autograd.grad(logsumexp(odd, -1).sum(), odd)[0],
                               torch.autograd.grad(torch.logsumexp(odd, -1).sum(), odd)[0],
                               equal_nan=True)


@pytest.mark.parametrize("w, n", [(8, 8), (8, 30), (12, 37), (241, 301)])
def test_scan_logsumexp_is_exact_at_any_range(w, n):
    """The log-domain scan (the unweighted windows' form beyond both dtypes' budgets) gives
    float64's direct log-sum-exp, values and gradients, at logits spread over 1e5 (the
    blocked sums' budgets end at 60 and 600)."""
    gen = torch.Generator().manual_seed(3)
    z64 = torch.randn(6, n, generator=gen, dtype=torch.float64).cumsum(-1) * 3e3
    z64[0] = torch.linspace(-1e5, 1e5, n, dtype=torch.float64)
    weight = torch.rand(6, n - w + 1, generator=gen, dtype=torch.float64) - 0.3  # signs mix
    ref = z64.clone().requires_grad_(True)
    (torch.logsumexp(ref.unfold(-1, w, 1), -1) * weight).sum().backward()
    for dtype, tol in ((torch.float64, 1e-12), (torch.float32, 2e-7)):
        z = z64.detach().to(dtype).requires_grad_(True)
        out = sliding.scan_logsumexp(z, w)
        (out * weight.to(dtype)).sum().backward()
        exact = torch.logsumexp(z64.to(dtype).double().unfold(-1, w, 1), -1)
        assert out.shape == (6, n - w + 1)
        assert float(((out.detach().double() - exact).abs() / exact.abs().clamp(min=1)).max()) < tol
        assert float((z.grad.double() - ref.grad).abs().max()) < 1e3 * tol * w


def test_far_flung_unweighted_windows_take_the_scan_where_it_pays(monkeypatch):
    """Rows beyond float64's budget in a ``G`` window go to the scan when the windows are
    many per block (151 windows of 41 steps: 30 per block), not when they are few (the
    NESTED ``F_G``: 41 windows of 13 steps, 8 per block): the direct form is cheaper there.
    The scanned CBF's value and gradients match the direct form's to rounding."""
    assert sliding.scan_pays(151, 41) and not sliding.scan_pays(41, 13)
    calls = []
    real = sliding.scan_logsumexp
    monkeypatch.setattr(sliding, "scan_logsumexp",
                        lambda z, w: calls.append(z.shape[0]) or real(z, w))
    SmoothCBF(_spec(NESTED["F_G"], "boltzmann"))(_trajectories(30, torch.float32, wild=3000.0))
    assert not calls
    spec = spec_from_text("signals x, y\nhorizon 190\nspec F[0,150] G[0,40] abs(x) < 0.5\n")
    gen = torch.Generator().manual_seed(4)
    traj = torch.randn(12, 191, 2, generator=gen, dtype=torch.float64).cumsum(1)
    traj[::3] *= 3000.0 * torch.linspace(0, 1, 191, dtype=torch.float64)[:, None]
    cbf = SmoothCBF(spec).double()
    (J, grads) = _value_and_grads(cbf, traj)
    assert calls and calls[0] < 12            # only the far-flung rows
    saved = sliding.MIN_WIDTH
    sliding.MIN_WIDTH = 10**9                 # the direct form everywhere
    try:
        direct = SmoothCBF(spec).double()
    finally:
        sliding.MIN_WIDTH = saved
    direct.load_state_dict(cbf.state_dict())
    (Jd, gd) = _value_and_grads(direct, traj)
    _close(J, Jd, torch.float64)
    for a, b in zip(grads, gd, strict=True):
        _close(a, b, torch.float64)
