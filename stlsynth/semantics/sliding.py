"""Sliding-window exponential sums without materialising the windows.

A temporal operator inside another one (``G[0,80] F[0,20] A``, ``F[0,40] G[0,20] p``)
reduces a signal ``[..., L + w - 1]`` over ``L`` overlapping windows of width ``w``. The
direct form builds the ``[..., L, w]`` windows and takes ``L * w`` exponentials (and, on the
CPU, a softmax over a short last dim, which vectorises badly): most of a long-horizon
training step. Here the signal is cut into blocks of ``w`` steps; each window starting in
block ``i`` lies inside blocks ``i, i+1``, so one stabiliser serves all of them, every
step's exponential is taken twice instead of ``w`` times, and the window sums are one banded
(Toeplitz) matrix product per block pair.

The stabiliser of a block is the lowest of its windows' largest logits, so every window's
sum holds a term of at least one; the other logits of the block pair may rise far above it.
So before summing, :func:`row_groups` bounds that rise per trajectory: within float32's
budget its sums run in the signal's dtype, within float64's in float64, and beyond both (an
untrained controller flying far away, or a large eta late in training) that trajectory
takes :func:`scan_logsumexp` where its windows are unweighted (a ``G``: a log-domain
prefix/suffix scan, exact at any range) and many enough to pay for it (:func:`scan_pays`),
and the direct form otherwise. No sum overflows or loses its leading terms, and the values
are the direct form's up to rounding.

``exp`` of an argument below about -87 (where float32 underflows) takes a scalar slow path,
about 15 times slower per element: the blocked sums floor their arguments
(:data:`_BUDGET`), which changes their sums by less than 1e-20 of themselves.
"""

from __future__ import annotations

import math

import torch

#: Windows at least this wide, with at least this many entries in the direct form's
#: ``[L, w]`` block of a row, take the blocked path. Measured (benchmarks/bench_step.py
#: --models): 1.3-1.6x on a trained step at 21 x 41 and 21 x 81 (the pendulum, patrol);
#: 0.92-1.00x at 11 x 16 and 15 x 16, where the direct form is already cheap.
MIN_WIDTH = 8
MIN_ENTRIES = 512
#: Per dtype: the most a block pair's largest logit may exceed its stabiliser, the most
#: the kernel's log range may be, and the floor of ``logit - stabiliser`` (fast ``exp``).
#: Within them no sum overflows, each window's sum is at least ``exp(-kernel range)``, and
#: what the floor adds is below ``2w exp(floor + kernel range)`` of it (< 1e-20).
_BUDGET = {torch.float32: (60.0, 30.0, -86.0), torch.float64: (600.0, 100.0, -700.0)}
#: Far-flung rows of unweighted windows take :func:`scan_logsumexp` when there are at least
#: this many windows per block of ``w`` steps (its cost grows with the padded signal, the
#: direct form's with windows times width). Measured forward and backward, one thread, at
#: 250-3000 rows: the scan wins 1.1-4.7x from 30 windows per block (L = 61, w = 241;
#: L = 181, w = 41; L = 121, w = 61), is 0.7-1.9x at 20 (L = 41, w = 241 or 81) and
#: 0.4-1.1x at 10 (L = 21, w = 241).
SCAN_MIN_WINDOWS_PER_BLOCK = 24


def logsumexp(x: torch.Tensor, dim: int) -> torch.Tensor:
    """``torch.logsumexp(x, dim)`` with every ``exp`` argument floored at the dtype's
    :data:`_BUDGET` floor, forward and backward (:class:`_FlooredLSE`): the same values and
    gradients (a floored term is below ``1e-37`` of the sum's leading term ``exp(0) = 1``,
    so under rounding it adds nothing; its gradient, below float32's normal range, is 0)
    without ``exp``'s slow path below the floor (a box's four faces at a step differ by
    hundreds of units times ``eta``: about 7x the time of the whole reduction at
    ``[4, 1000, 301]``). Plain ``torch.logsumexp`` under torch.compile and for other
    dtypes."""
    if x.dtype not in _BUDGET or _compiling():
        return torch.logsumexp(x, dim)
    return _FlooredLSE.apply(x, dim)


class _FlooredLSE(torch.autograd.Function):
    """:func:`logsumexp`'s value (``max + log(sum(exp(x - max)))``, as torch computes it)
    and gradient (``grad * exp(x - value)``, as torch's, 0 below the floor); written for
    torch.func too (``setup_context``, a generated vmap rule)."""

    generate_vmap_rule = True

    @staticmethod
    def forward(x: torch.Tensor, dim: int) -> torch.Tensor:
        floor = _BUDGET[x.dtype][2]
        top = x.amax(dim, keepdim=True)
        m = torch.where(torch.isfinite(top), top, 0.0)   # all -inf, or +inf: no shift
        out = torch.log(torch.exp((x - m).clamp(min=floor)).sum(dim)) + m.squeeze(dim)
        return torch.where(top.squeeze(dim) == -math.inf, -math.inf, out)

    @staticmethod
    def setup_context(ctx, inputs, output) -> None:
        x, dim = inputs
        ctx.save_for_backward(x, output)
        ctx.dim = dim

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        x, out = ctx.saved_tensors
        floor = _BUDGET[x.dtype][2]
        d = x - out.unsqueeze(ctx.dim)
        e = torch.where(d < floor, 0.0, torch.exp(d.clamp(min=floor)))
        return grad.unsqueeze(ctx.dim) * e, None


def _compiling() -> bool:
    """Whether torch.compile is tracing (``torch.compiler.is_compiling``, torch >= 2.3)."""
    check = getattr(getattr(torch, "compiler", None), "is_compiling", None)
    return bool(check()) if check is not None else False


def usable(width: int, length: int) -> bool:
    """Whether ``length`` windows of ``width`` steps should take the blocked path (not under
    torch.compile, whose graphs keep the direct form: the path picks dtypes from values)."""
    return (width >= MIN_WIDTH and length > 1 and width * length >= MIN_ENTRIES
            and not _compiling())


def _band(kernel: torch.Tensor, w: int) -> torch.Tensor:
    """``K [2w, w]`` with ``K[s, i] = kernel[s - i]`` for ``0 <= s - i < w``, else 0
    (differentiable in ``kernel [w]``)."""
    idx = torch.arange(2 * w, device=kernel.device)[:, None] - torch.arange(
        w, device=kernel.device)[None, :]
    inside = (idx >= 0) & (idx < w)
    return torch.where(inside, kernel[idx.clamp(0, w - 1)], kernel.new_zeros(()))


def _pairs(x: torch.Tensor, w: int, fill: float) -> torch.Tensor:
    """``x [..., L + w - 1]`` -> block pairs ``[..., blocks, 2w]`` (``blocks = ceil(L / w)``;
    block ``i`` holds steps ``i w .. i w + 2w - 1``), padded at the end with ``fill``."""
    n_in = x.shape[-1]
    blocks = -(-(n_in - w + 1) // w)
    return torch.nn.functional.pad(x, (0, blocks * w + w - n_in), value=fill).unfold(
        -1, 2 * w, w)


def _stabiliser(z: torch.Tensor, w: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Per block of windows, the lowest of the windows' largest logits, ``m [R, blocks, 1]``
    (every window's sum then holds a term of at least ``exp(0)`` times its kernel weight),
    and per row how far any logit of a block pair rises above it, ``over [R]``."""
    zd = z.detach()
    length = zd.shape[-1] - w + 1
    blocks = -(-length // w)
    top = torch.nn.functional.max_pool1d(zd.unsqueeze(-2), w, 1).squeeze(-2)   # [R, L]
    top = torch.nn.functional.pad(top, (0, blocks * w - length), value=math.inf)
    m = top.unflatten(-1, (blocks, w)).amin(-1, keepdim=True)                  # [R, blocks, 1]
    over = (_pairs(zd, w, -math.inf).amax(-1, keepdim=True) - m).amax(-1).amax(-1)
    return m, over


def row_groups(z: torch.Tensor, w: int, log_kernel_range: float, over: torch.Tensor | None = None
               ) -> list[tuple[torch.dtype | None, torch.Tensor | None]]:
    """Rows of logits ``z [R, L + w - 1]`` grouped by the dtype in which their blocked sums
    stay within :data:`_BUDGET`: ``[(dtype, rows)]`` with ``rows`` an index tensor, or None
    for every row; dtype None: the direct form. ``over``: :func:`_stabiliser`'s, if known."""
    if over is None:
        _, over = _stabiliser(z, w)

    def fits(dtype):
        budget = _BUDGET.get(dtype)
        if budget is None or log_kernel_range >= budget[1]:
            return torch.zeros_like(over, dtype=torch.bool)
        return over < budget[0]

    native = fits(z.dtype)
    if bool(native.all()):
        return [(z.dtype, None)]
    wide = fits(torch.float64) & ~native
    groups = [(z.dtype, native), (torch.float64, wide), (None, ~(native | wide))]
    return [(dtype, rows.nonzero().squeeze(1)) for dtype, rows in groups if bool(rows.any())]


def _by_rows(z: torch.Tensor, w: int, log_kernel_range: float, fast, direct) -> torch.Tensor:
    """``fast(rows, dtype, m) [r, L]`` on the rows whose sums are safe in ``dtype`` (``m``:
    their stabilisers), ``direct(rows) [r, L]`` on the others (``rows`` an index tensor, or
    None: all), reassembled in row order: ``[R, L]``."""
    m, over = _stabiliser(z, w)
    groups = row_groups(z, w, log_kernel_range, over)

    def part(dtype, rows):
        return direct(rows) if dtype is None else fast(rows, dtype, _rows(m, rows).to(dtype))

    if len(groups) == 1:
        return part(*groups[0])
    parts = [part(dtype, rows) for dtype, rows in groups]
    order = torch.cat([rows for _, rows in groups])
    return torch.cat(parts)[torch.argsort(order)]


def _rows(x: torch.Tensor, rows: torch.Tensor | None) -> torch.Tensor:
    """``x [R, ...]`` at ``rows`` (all when None); a ``[]`` x broadcasts."""
    return x if rows is None or x.ndim == 0 else x[rows]


def window_sums(z: torch.Tensor, w: int, kernel: torch.Tensor,
                values: torch.Tensor | None = None, m: torch.Tensor | None = None
                ) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor]:
    """For logits ``z [R, L + w - 1]`` and windows ``t = 0 .. L-1`` (steps ``t .. t+w-1``):
    ``den[r, t] = sum_j kernel[j] exp(z[t+j] - m[t])`` and, with ``values`` (the shape of
    ``z``), ``num[r, t] = sum_j kernel[j] exp(z[t+j] - m[t]) values[t+j]``; ``m [R, L]`` is
    the (detached) stabiliser of the window's block (:func:`_stabiliser`; pass its
    ``[R, blocks, 1]`` as ``m`` if known). Returns ``(den, num or None, m)``. ``z`` must be
    finite, ``kernel [w] >= 0`` with largest entry 1, and the dtype one whose
    :data:`_BUDGET` the row fits (:func:`row_groups`)."""
    n_in = z.shape[-1]
    length = n_in - w + 1
    if m is None:
        m, _ = _stabiliser(z, w)                                  # [R, blocks, 1]
    floor = _BUDGET[z.dtype][2]
    valid = _pairs(torch.ones(n_in, dtype=torch.bool, device=z.device), w, False)
    u = torch.exp((_pairs(z, w, 0.0) - m).clamp(min=floor)).masked_fill(~valid, 0.0)
    band = _band(kernel.to(z.dtype), w)                           # [2w, w]
    den = (u @ band).flatten(-2)[..., :length]                    # [R, L]
    num = None
    if values is not None:
        num = ((u * _pairs(values, w, 0.0)) @ band).flatten(-2)[..., :length]
    m = m.expand(*m.shape[:-1], w).flatten(-2)[..., :length]
    return den, num, m


def scan_logsumexp(z: torch.Tensor, w: int) -> torch.Tensor:
    """``log(sum_j exp(z[r, t+j]))`` over every window of ``w`` steps, ``[R, L+w-1] ->
    [R, L]``, at any range of ``z`` (finite): the signal cut into blocks of ``w`` steps, a
    window starting at offset ``o`` of block ``i`` is block ``i``'s suffix from ``o`` and
    (``o > 0``) block ``i+1``'s prefix up to ``o - 1``, both ``torch.logcumsumexp`` (van
    Herk / Gil-Werman in the log domain). Four scans over the signal instead of ``L w``
    exponentials. A scan's rounding grows with the terms it adds, so a float32 signal is
    scanned in float64 (the result is float32's rounding of the exact value); at
    ``[1000, 301]`` with ``w = 241`` it takes about a third of the direct form's time,
    forward and backward."""
    n = z.shape[-1]
    length, blocks = n - w + 1, -(-n // w)
    wide = torch.float64 if z.dtype == torch.float32 else z.dtype
    zb = torch.nn.functional.pad(z.to(wide), (0, blocks * w - n)).unflatten(-1, (blocks, w))
    prefix = torch.logcumsumexp(zb, -1).flatten(-2)                      # [R, blocks w]
    suffix = torch.logcumsumexp(zb.flip(-1), -1).flip(-1).flatten(-2)
    head, tail = suffix[..., :length], prefix[..., w - 1:w - 1 + length]
    whole = torch.arange(length, device=z.device) % w == 0   # window = one whole block
    return torch.where(whole, head, torch.logaddexp(head, tail)).to(z.dtype)


def scan_pays(length: int, w: int) -> bool:
    """Whether ``length`` windows of ``w`` steps are cheaper by :func:`scan_logsumexp` than
    by the direct form (:data:`SCAN_MIN_WINDOWS_PER_BLOCK`)."""
    return length >= SCAN_MIN_WINDOWS_PER_BLOCK * -(-(length + w - 1) // w)


def sliding_logsumexp(z: torch.Tensor, w: int, log_weights: torch.Tensor | None = None
                      ) -> torch.Tensor:
    """``log(sum_j exp(log_weights[j] + z[r, t+j]))`` for every window: ``[R, L+w-1] ->
    [R, L]`` (``log_weights [w]``; None: all zero)."""
    if log_weights is None:
        shift, kernel, spread = 0.0, z.new_ones(w), 0.0
    else:
        shift = log_weights.amax().detach()
        kernel = torch.exp(log_weights - shift)
        spread = float(shift - log_weights.detach().amin())

    def fast(rows, dtype, m):
        den, _, m = window_sums(_rows(z, rows).to(dtype), w, kernel.to(dtype), m=m)
        return (torch.log(den) + m).to(z.dtype) + shift

    def direct(rows):
        if log_weights is None and scan_pays(z.shape[-1] - w + 1, w):
            return scan_logsumexp(_rows(z, rows), w)
        logits = _rows(z, rows).unfold(-1, w, 1)                  # [r, L, w]
        return logsumexp(logits if log_weights is None else logits + log_weights, -1)

    return _by_rows(z, w, spread, fast, direct)


def sliding_boltzmann(v: torch.Tensor, w: int, beta: torch.Tensor, k: torch.Tensor
                      ) -> torch.Tensor:
    """``sum_j v[r, t+j] softmax_j(beta[j] + k v[r, t+j])`` for every window:
    ``[R, L+w-1] -> [R, L]``, ``beta [w]``, ``k`` ``[]`` or ``[R, 1]``."""
    top = beta.amax().detach()
    z = k * v

    def fast(rows, dtype, m):
        den, num, _ = window_sums(_rows(z, rows).to(dtype), w, torch.exp(beta - top).to(dtype),
                                  _rows(v, rows).to(dtype), m)
        return (num / den).to(v.dtype)

    def direct(rows):
        p = torch.softmax(beta + _rows(z, rows).unfold(-1, w, 1), -1)
        return (p * _rows(v, rows).unfold(-1, w, 1)).sum(-1)

    return _by_rows(z, w, float(top - beta.detach().amin()), fast, direct)


def until_choices(rw: torch.Tensor, prefix: torch.Tensor, a: int) -> torch.Tensor:
    """An until's choices in log space, ``[..., L, b-a+1]``: choice k is ``r`` at step
    ``t+k`` (``rw``, ``[..., L, b-a+1]``, times ``-eta``) with ``l`` over ``t .. t+k-1``
    (``prefix [..., L, b]``: the log-sum-exp of ``l``'s rows ``t .. t+j``), k = a..b."""
    if a >= 1:
        return torch.logaddexp(rw, prefix[..., a - 1:])
    return torch.cat([rw[..., :1], torch.logaddexp(rw[..., 1:], prefix)], -1)
