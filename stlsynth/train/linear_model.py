"""Affine models of a plant for the mixed-integer planner (:mod:`stlsynth.train.milp`):
the exact model where the dynamics are affine in the state and the bounded control
(checked numerically at every step), else the tangent model where they are nearly so, and
the raw controls whose bound is a planned control."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

#: The relative error up to which a step counts as affine.
_AFFINE_TOL = 1e-6
#: errors are 0.2-1: no model).
_NEAR_AFFINE_TOL = 1e-3
#: control box's half width.
_TANGENT_STEP = 1e-4


@dataclass(frozen=True)
class LinearModel:
    """``x[t+1] = A[t] x[t] + B[t] u[t] + c[t]`` with bounded controls ``u``:
    ``A [H, n, n]``, ``B [H, n, m]``, ``c [H, n]`` (float64 numpy)."""

    A: np.ndarray
    B: np.ndarray
    c: np.ndarray


@dataclass(frozen=True)
class Between:
    """The real steps of a coarse model (:func:`coarse_model`): the real-step model
    ``fine`` (``A [H, n, n]`` ...) of a coarse one whose step ``t`` holds its control over
    real steps ``t c .. t c + c - 1``."""

    fine: LinearModel
    c: int


class Held:
    """A plugin's ``c`` steps under one held control, as one step (the coarse planner's
    model: ``step(x [N, n], u [N, m], p, k)`` is steps ``k c .. k c + c - 1``)."""

    def __init__(self, dyn, c: int):
        self.dyn, self.c = dyn, c

    def step(self, x: Tensor, u: Tensor, p: dict[str, Tensor], k: int) -> Tensor:
        for j in range(self.c):
            x = self.dyn.step(x, u, p, k * self.c + j)
        return x


def coarse_model(dyn, x0: Tensor, p: dict[str, Tensor], H: int, c: int, lo: Tensor,
                 hi: Tensor, spread: Tensor, seed: int
                 ) -> tuple[LinearModel | None, Between | None]:
    """:func:`linear_model` of ``dyn`` with controls held ``c`` steps (:class:`Held`;
    ``ceil(H / c)`` steps; ``c = 1``: the real step) and, for ``c > 1``, the real-step
    model between its steps (None where there is none); draws seeded by ``seed``."""
    model = linear_model(dyn if c == 1 else Held(dyn, c), x0, p, -(-H // c), lo, hi, spread,
                         torch.Generator().manual_seed(seed))
    if c == 1 or model is None:
        return model, None
    fine = linear_model(dyn, x0, p, H, lo, hi, spread, torch.Generator().manual_seed(seed + 1))
    return model, Between(fine, c) if fine is not None else None


def linear_model(dyn, x0: Tensor, p: dict[str, Tensor], H: int, lo: Tensor, hi: Tensor,
                 spread: Tensor, gen: torch.Generator) -> LinearModel | None:
    """The affine model of ``dyn`` at every step ``k < H`` (parameters ``p {name: [1]}``):
    finite differences of unit steps from ``x0 [n]`` and the control box's middle
    (``lo, hi [m]``), checked at 8 random points per step (states ``x0 + spread * N(0, 1)``,
    ``spread [n]``; controls uniform in the box) to a relative ``1e-6``. Where that check
    fails, the tangent model there (:func:`tangent_model`) if the dynamics are nearly
    affine; else None."""
    exact = _unit_model(dyn, x0, p, H, lo, hi, spread, gen)
    if exact is not False:
        return exact
    return tangent_model(dyn, x0, p, H, lo, hi, spread, gen)


def tangent_model(dyn, x0: Tensor, p: dict[str, Tensor], H: int, lo: Tensor, hi: Tensor,
                  spread: Tensor, gen: torch.Generator) -> LinearModel | None:
    """The tangent model of ``dyn`` at ``x0 [n]`` and the control box's middle (central
    differences of steps :data:`_TANGENT_STEP` times the states' ``spread`` and the box's
    half width), or None where its relative error at 8 random points per step (as in
    :func:`linear_model`) exceeds :data:`_NEAR_AFFINE_TOL`."""
    n, m = x0.shape[-1], lo.shape[-1]
    dt = torch.float64
    x0, lo, hi, spread = x0.to(dt), lo.to(dt), hi.to(dt), spread.to(dt)
    mid = 0.5 * (lo + hi)
    h = _TANGENT_STEP * torch.cat([spread, 0.5 * (hi - lo)]).clamp_min(1e-12)
    base = torch.cat([x0, mid])
    A, B, c = np.zeros((H, n, n)), np.zeros((H, n, m)), np.zeros((H, n))
    q = n + m
    for k in range(H):
        rx = x0 + spread * torch.randn((8, n), generator=gen, dtype=dt)
        ru = lo + (hi - lo) * torch.rand((8, m), generator=gen, dtype=dt)
        z = torch.cat([base.unsqueeze(0), base + torch.diag(h), base - torch.diag(h),
                       torch.cat([rx, ru], 1)])
        f = _steps(dyn, z, n, p, k)
        if f is None or not bool(torch.isfinite(f).all()):
            return None
        J = ((f[1:1 + q] - f[1 + q:1 + 2 * q]) / (2 * h[:, None])).T   # [n, n+m]
        off = f[0] - J @ base
        pred = z[1 + 2 * q:] @ J.T + off
        if bool(((pred - f[1 + 2 * q:]).abs() > _NEAR_AFFINE_TOL
                 * (1 + f[1 + 2 * q:].abs())).any()):
            return None
        A[k], B[k], c[k] = J[:, :n].numpy(), J[:, n:].numpy(), off.numpy()
    return LinearModel(A, B, c)


def _steps(dyn, z: Tensor, n: int, p: dict[str, Tensor], k: int) -> Tensor | None:
    """``dyn.step`` at the rows of ``z [N, n+m]`` (states, then controls), float64; None
    where the plugin fails on them (one that cannot take float64 or this batch)."""
    N = z.shape[0]
    pk = {name: v.reshape(-1)[:1].to(z.dtype).expand(N).contiguous() for name, v in p.items()}
    try:
        with torch.no_grad():
            return dyn.step(z[:, :n].contiguous(), z[:, n:].contiguous(), pk, k).to(z.dtype)
    except Exception:  # noqa: BLE001 - any plugin failure: no model
        return None


def _unit_model(dyn, x0: Tensor, p: dict[str, Tensor], H: int, lo: Tensor, hi: Tensor,
                spread: Tensor, gen: torch.Generator) -> LinearModel | None | bool:
    """:func:`linear_model`'s exact check: the model, None (the plugin fails or is not
    finite: no model at all) or False (finite but not affine: try the tangent model)."""
    n, m = x0.shape[-1], lo.shape[-1]
    dt = torch.float64
    x0, lo, hi, spread = x0.to(dt), lo.to(dt), hi.to(dt), spread.to(dt)
    mid = 0.5 * (lo + hi)
    eye = torch.eye(n + m, dtype=dt)
    A, B, c = np.zeros((H, n, n)), np.zeros((H, n, m)), np.zeros((H, n))
    for k in range(H):
        rx = x0 + spread * torch.randn((8, n), generator=gen, dtype=dt)
        ru = lo + (hi - lo) * torch.rand((8, m), generator=gen, dtype=dt)
        base = torch.cat([x0, mid])
        z = torch.cat([base.unsqueeze(0), base + eye, torch.cat([rx, ru], 1)])
        f = _steps(dyn, z, n, p, k)
        if f is None:
            return None
        if not torch.isfinite(f).all():
            return False   # e.g. tan beyond the box's unit steps: the tangent model may do
        J = (f[1:1 + n + m] - f[0]).T  # [n, n+m]
        off = f[0] - J @ base
        pred = z[1 + n + m:] @ J.T + off
        err = (pred - f[1 + n + m:]).abs()
        if bool((err > _AFFINE_TOL * (1 + f[1 + n + m:].abs())).any()):
            return False
        A[k], B[k], c[k] = J[:, :n].numpy(), J[:, n:].numpy(), off.numpy()
    return LinearModel(A, B, c)


def invert_bound(dyn, u: Tensor, steps: int = 200) -> Tensor | None:
    """Raw controls ``[H, m]`` whose bound is ``u [H, m]`` (L-BFGS from 0), or None when
    the bound does not reach ``u`` to 1e-5 of its scale."""
    raw = torch.zeros_like(u, dtype=torch.float64, requires_grad=True)
    target = u.to(torch.float64)
    opt = torch.optim.LBFGS([raw], lr=1.0, max_iter=steps, tolerance_grad=1e-14,
                            tolerance_change=1e-16, line_search_fn="strong_wolfe")

    def closure():
        opt.zero_grad()
        loss = ((dyn.bound(raw) - target) ** 2).sum()
        loss.backward()
        return loss

    with torch.enable_grad():
        opt.step(closure)
    unit = float(target.abs().max()) + 1e-12
    with torch.no_grad():
        err = (dyn.bound(raw) - target).abs().max()
    if not torch.isfinite(raw).all() or float(err) > 1e-5 * unit:
        # One L-BFGS over every row at once stalls where a few rows are near saturation
        # (300 pendulum torques at 99.9% of the bound): rows are independent, so Newton
        # row by row.
        raw = _newton_invert(dyn, target, 1e-6 * unit)
        with torch.no_grad():
            err = (dyn.bound(raw) - target).abs().max()
        if not torch.isfinite(raw).all() or float(err) > 1e-5 * unit:
            return None
    return raw.detach()


def _newton_invert(dyn, target: Tensor, tol: float, steps: int = 60) -> Tensor:
    """Raw controls ``[H, m]`` with ``bound(raw) ~ target [H, m]`` (float64), by damped
    Newton steps on every row at once (each row's ``m x m`` Jacobian; a step halved up to
    20 times until the row's residual falls), from 0; stops once every residual is below
    ``tol``."""
    H, m = target.shape
    raw = torch.zeros_like(target)
    for _ in range(steps):
        with torch.enable_grad():
            r = raw.clone().requires_grad_(True)
            y = dyn.bound(r)
            J = torch.stack([torch.autograd.grad(y[:, i].sum(), r, retain_graph=i < m - 1)[0]
                             for i in range(m)], 1)  # [H, m, m]
        res = (y - target).detach()
        size = res.abs().amax(-1)
        if float(size.max()) <= tol:
            break
        delta = torch.linalg.lstsq(J.detach(), res.unsqueeze(-1)).solution[..., 0]
        t = torch.ones(H, 1, dtype=target.dtype)
        new = raw
        for _ in range(20):
            new = raw - t * delta
            with torch.no_grad():
                worse = (dyn.bound(new) - target).abs().amax(-1) >= size
            if not worse.any():
                break
            t = torch.where(worse.unsqueeze(-1), 0.5 * t, t)
        raw = torch.where(torch.isfinite(new), new, raw)
    return raw


def control_box(dyn, raw: Tensor) -> tuple[Tensor, Tensor]:
    """The coordinatewise range ``lo, hi [m]`` of the dynamics' bounded controls (the bound
    at raw controls of -30 and 30, like ``raw [H, m]``)."""
    ends = dyn.bound(torch.stack([torch.full_like(raw[0], -30.0),
                                  torch.full_like(raw[0], 30.0)]))  # [2, m]
    return ends.amin(0), ends.amax(0)


def lqr_gains(dyn, u: Tensor, ref: Tensor, p: dict[str, Tensor], scale: Tensor,
              half: Tensor) -> Tensor:
    """Time-varying LQR gains ``K [N, H, m, n]`` along ``N`` paths at once: bounded
    controls ``u [N, H, m]``, their states ``ref [N, H+1, n]``, parameters ``p {name: [N]}``;
    the dynamics linearised in the state and the bounded control at every step (one
    backward pass per state), state cost ``diag(1 / scale^2)`` (``scale [n]``), control
    cost ``diag(1 / half^2)`` (``half [m]``, the control box's half widths). A path whose
    gains are not finite gets zeros (open loop)."""
    N, H, m = u.shape
    n = ref.shape[-1]
    dt = torch.float64
    AB = [jacobians(dyn, ref[:, k], u[:, k], p, k) for k in range(H)]
    A = torch.stack([a for a, _ in AB])  # [H, N, n, n]
    B = torch.stack([b for _, b in AB])  # [H, N, n, m]
    Q = torch.diag(1.0 / scale.to(dt) ** 2)
    R = torch.diag(1.0 / torch.where(half > 0, half, torch.ones_like(half)).to(dt) ** 2)
    P = Q.expand(N, n, n).clone()
    K = torch.zeros((N, H, m, n), dtype=dt, device=u.device)
    for k in reversed(range(H)):
        Bt = B[k].transpose(1, 2)
        BtP = Bt @ P
        K[:, k] = -torch.linalg.solve(R + BtP @ B[k], BtP @ A[k])
        P = Q + A[k].transpose(1, 2) @ P @ (A[k] + B[k] @ K[:, k])
        P = 0.5 * (P + P.transpose(1, 2))
    ok = torch.isfinite(K).flatten(1).all(1)
    return torch.where(ok.view(N, 1, 1, 1), K, torch.zeros_like(K)).to(u.dtype)


def jacobians(dyn, x: Tensor, u: Tensor, p: dict[str, Tensor], k: int
              ) -> tuple[Tensor, Tensor]:
    """The step's Jacobians ``A [N, n, n]`` (in the state) and ``B [N, n, m]`` (in the
    bounded control) at states ``x [N, n]``, controls ``u [N, m]``, parameters
    ``p {name: [N]}``, step ``k`` (float64; one backward pass per state: rows are
    independent)."""
    n, m, dt = x.shape[-1], u.shape[-1], torch.float64
    A = torch.zeros((x.shape[0], n, n), dtype=dt, device=x.device)
    B = torch.zeros((x.shape[0], n, m), dtype=dt, device=x.device)
    with torch.enable_grad():
        xg = x.detach().clone().requires_grad_(True)
        ug = u.detach().clone().requires_grad_(True)
        y = dyn.step(xg, ug, p, k)
        for i in range(n):
            gx, gu = torch.autograd.grad(y[:, i].sum(), (xg, ug), retain_graph=i < n - 1,
                                         allow_unused=True)
            if gx is not None:
                A[:, i] = gx.to(dt)
            if gu is not None:
                B[:, i] = gu.to(dt)
    return A, B
