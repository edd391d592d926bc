"""The time-varying neural controller ``pi_theta(x_k, k)`` (the paper's eq. 3).

An MLP over ``[state, time]`` (time = the raw step index ``k`` times ``time_scale``; the
authors feed ``k = 0..H-1`` unscaled) with ``m`` linear outputs: the raw actions that the
dynamics plugin's fixed bounding layer maps to bounded controls.

With ``feedforward L`` (long horizons) the raw actions also get a learned open-loop term per
step, ``u_ff[min(k, L-1)]`` (a table ``feedforward [L, m]``, zeros at initialisation): a small
network of ``[x, t]`` cannot store the hundreds of distinct actions a long plan holds, while
the table holds them and leaves the network the feedback (a tracking law
``u[k] + K (x - ref[k])`` is ``(u[k] - K ref[k]) + K x``: a table plus a state feedback).

The forward pass has a functional form for per-sample gradients: ``params`` (names as in
``named_parameters()``) may be unbatched (``weight [out, in]``) or batched per sample
(``weight [N, out, in]``, ``bias [N, out]``), so a trainer can expand the parameters along
the batch and get every sample's gradient from one backward pass.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import torch
from torch import Tensor, nn

from stlsynth.checks import physical_memory
from stlsynth.errors import UsageError, arg

ACTIVATIONS = {
    "tanh": torch.tanh,
    "relu": torch.relu,
    "elu": nn.functional.elu,
    "softplus": nn.functional.softplus,
    "sigmoid": torch.sigmoid,
    "gelu": nn.functional.gelu,
}


def _check_config(n_states: int, n_controls: int, hidden: Sequence[int], activation: str) -> None:
    if activation not in ACTIVATIONS:
        raise UsageError(f'Unknown activation "{activation}". Choose one of: '
                         f"{', '.join(ACTIVATIONS)}.")
    if not all(_whole(v) for v in (n_states, n_controls)) or n_states < 1 or n_controls < 1:
        raise UsageError("A controller needs at least one state and one control, as whole "
                         f"numbers; got {n_states!r} and {n_controls!r}.")
    if isinstance(hidden, str | bytes) or not all(_whole(h) and h >= 1 for h in hidden):
        raise UsageError(f"Hidden layer sizes must be positive integers, got {hidden!r}. "
                         "Give sizes such as 5 or 16,16.")


def _whole(v: object) -> bool:
    """``v`` is a whole number (an int, or an integral finite float; not a bool)."""
    if isinstance(v, bool) or not isinstance(v, int | float):
        return False
    return isinstance(v, int) or (math.isfinite(v) and v.is_integer())


def parse_hidden(text: str) -> tuple[int, ...]:
    """``"5"`` or ``"16,16"`` (CLI form) -> hidden sizes; :class:`UsageError` if malformed."""
    try:
        sizes = tuple(int(t) for t in text.replace(" ", "").split(",") if t)
    except ValueError:
        sizes = ()
    if not sizes or any(h < 1 for h in sizes):
        raise UsageError(f'Bad hidden layer sizes "{text}": give positive integers separated by '
                         "commas, e.g. 5 or 16,16.")
    return sizes


class Controller(nn.Module):
    """``pi_theta``: ``(x [N, n], k) -> raw actions [N, m]``.

    Args:
        n_states: n, the state dimension.
        n_controls: m, the number of raw outputs (the plugin's controls).
        hidden: hidden layer sizes, e.g. ``(5,)`` (the paper's unicycle net [4,5,2,2]).
        activation: one of :data:`ACTIVATIONS`.
        time_scale: the time input is ``k * time_scale``.
        generator: seeds the initialisation (uniform ``+-1/sqrt(fan_in)``, PyTorch's
            default scale, or ``+-init_scale`` when given).
        init_scale: half-width of the uniform initialisation of every weight and bias.
        feedforward: L > 0 adds the per-step table ``feedforward [L, m]`` (zeros), added to
            the raw actions at step ``min(k, L - 1)``; 0 (default): none.
        dtype: parameter dtype.
    """

    def __init__(self, n_states: int, n_controls: int, hidden: Sequence[int] = (16,),
                 activation: str = "tanh", *, time_scale: float = 1.0,
                 generator: torch.Generator | None = None, init_scale: float | None = None,
                 feedforward: int = 0, dtype: torch.dtype = torch.float32):
        super().__init__()
        try:
            hidden = tuple(hidden)
        except TypeError:
            raise UsageError(f"Hidden layer sizes must be a sequence of positive integers such "
                             f"as (16, 16); got {hidden!r}.") from None
        _check_config(n_states, n_controls, hidden, activation)
        if not _whole(feedforward) or feedforward < 0:
            raise UsageError(f"feedforward must be a whole number >= 0 (the steps of the "
                             f"per-step table; 0: none), got {feedforward!r}.")
        hidden, self.feedforward = tuple(int(h) for h in hidden), int(feedforward)
        n_states, n_controls = int(n_states), int(n_controls)
        self.n_states, self.n_controls = n_states, n_controls
        if not math.isfinite(float(time_scale)):
            raise UsageError(f"time_scale must be a finite number, got {time_scale!r}: every "
                             "action depends on it (the time input is k * time_scale).")
        self.hidden, self.activation, self.time_scale = hidden, activation, float(time_scale)
        self._act = ACTIVATIONS[activation]
        shapes = self.param_shapes(self.config())
        table = shapes.pop("feedforward_table", None)
        count = sum(math.prod(v) for v in shapes.values())
        too_big = UsageError(f"A controller with hidden sizes {list(hidden)} has {count:,} "
                             "weights, more than this machine can allocate. Choose smaller "
                             f"hidden sizes, e.g. {arg('hidden', '16,16')}.")
        if count * torch.empty((), dtype=dtype).element_size() > physical_memory():
            raise too_big  # without asking the allocator, which can take seconds to refuse
        try:
            self.layers = nn.ModuleList(nn.Linear(w[1], w[0], dtype=dtype)
                                        for w in list(shapes.values())[::2])
        except (RuntimeError, MemoryError) as exc:
            if "alloc" not in str(exc) and not isinstance(exc, MemoryError):
                raise
            raise too_big from None
        if table is not None:
            self.feedforward_table = nn.Parameter(torch.zeros(table, dtype=dtype))
        self.reset_parameters(generator, init_scale)

    def reset_parameters(self, generator: torch.Generator | None = None,
                         init_scale: float | None = None) -> None:
        """Re-draw every weight and bias uniformly (seeded by ``generator``); the
        feed-forward table, if any, back to zeros (it draws nothing)."""
        with torch.no_grad():
            if self.feedforward:
                self.feedforward_table.zero_()
            for layer in self.layers:
                s = init_scale if init_scale is not None else layer.in_features ** -0.5
                for p in (layer.weight, layer.bias):
                    u = torch.rand(p.shape, generator=generator, dtype=torch.float64)
                    p.copy_((2.0 * u - 1.0) * s)

    def config(self) -> dict:
        """Plain-data constructor arguments (stored in model files; ``feedforward`` only
        when there is a table, so a controller without one has the config it always had)."""
        cfg = {"n_states": self.n_states, "n_controls": self.n_controls,
               "hidden": list(self.hidden), "activation": self.activation,
               "time_scale": self.time_scale}
        if self.feedforward:
            cfg["feedforward"] = self.feedforward
        return cfg

    @staticmethod
    def param_shapes(config: Mapping) -> dict[str, tuple[int, ...]]:
        """The ``state_dict`` shapes a controller built from ``config`` has (no allocation):
        ``layers.i.weight [out, in]`` and ``layers.i.bias [out]``, the time input included,
        then ``feedforward_table [L, m]`` with a table."""
        sizes = (int(config["n_states"]) + 1, *(int(h) for h in config["hidden"]),
                 int(config["n_controls"]))
        shapes: dict[str, tuple[int, ...]] = {}
        for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:], strict=True)):
            shapes[f"layers.{i}.weight"], shapes[f"layers.{i}.bias"] = (b, a), (b,)
        if int(config.get("feedforward", 0)):
            shapes["feedforward_table"] = (int(config["feedforward"]), int(config["n_controls"]))
        return shapes

    @classmethod
    def from_config(cls, config: Mapping, dtype: torch.dtype = torch.float32) -> Controller:
        """A controller built from :meth:`config` output (weights freshly initialised)."""
        return cls(int(config["n_states"]), int(config["n_controls"]), tuple(config["hidden"]),
                   str(config["activation"]), time_scale=float(config.get("time_scale", 1.0)),
                   feedforward=int(config.get("feedforward", 0)), dtype=dtype)

    def forward(self, x: Tensor, k: int | Tensor, params: Mapping[str, Tensor] | None = None
                ) -> Tensor:
        """Raw actions ``[N, m]`` for states ``x [N, n]`` at step ``k`` (int or ``[N]``).

        ``params`` overrides the module's parameters (names as in ``named_parameters()``);
        each may be unbatched or batched per sample (leading dimension N).
        """
        n_in = x.shape[1]
        last = len(self.layers) - 1
        h = x
        for i, layer in enumerate(self.layers):
            if params is None:
                w, b = layer.weight, layer.bias
            else:
                w = params.get(f"layers.{i}.weight", layer.weight)
                b = params.get(f"layers.{i}.bias", layer.bias)
            if i == 0:  # [x, t] @ W.T + b  ==  x @ W[:, :n].T + (b + t W[:, n])
                w, b = w[..., :n_in], self._time_bias(w[..., n_in], b, k, x)
            if w.dim() == 3:
                h = torch.baddbmm(b.unsqueeze(-1), w, h.unsqueeze(2)).squeeze(2)
            else:  # feature-major GEMM: much faster than h @ w.T for tall, thin h on CPU
                h = torch.addmm(b.unsqueeze(1) if b.dim() == 1 else b.t(), w, h.t()).t()
            if i < last:
                h = self._act(h)
        if self.feedforward:
            table = self.feedforward_table if params is None else \
                params.get("feedforward_table", self.feedforward_table)
            h = h + self._table_rows(table, k, x)
        return h

    def _table_rows(self, table: Tensor, k: int | Tensor, x: Tensor) -> Tensor:
        """The feed-forward rows at steps ``min(k, L-1)``: ``table [L, m]`` or per sample
        ``[N, L, m]`` -> ``[m]`` (scalar step, unbatched table) or ``[N, m]``."""
        last = self.feedforward - 1
        if isinstance(k, Tensor) and k.dim() > 0:
            idx = k.reshape(-1).long().clamp(0, last)
            if table.dim() == 3:
                idx = idx.expand(table.shape[0]) if idx.numel() == 1 else idx
                return table[torch.arange(table.shape[0], device=x.device), idx]
            return table[idx]
        row = min(max(int(k), 0), last)
        return table[..., row, :]

    def _time_bias(self, w_t: Tensor, b: Tensor, k: int | Tensor, x: Tensor) -> Tensor:
        """``b + (k * time_scale) * w_t``: ``[out]`` for a scalar step and unbatched
        parameters, else ``[N, out]``."""
        if isinstance(k, Tensor) and k.dim() > 0:
            t = (k.to(x.dtype) * self.time_scale).reshape(-1, 1)
            return b + t * w_t
        return b + (float(k) * self.time_scale) * w_t

    def expanded_params(self, n: int) -> dict[str, Tensor]:
        """Every parameter repeated along a new leading batch dim ``[n, *shape]``, as
        independent leaves with ``requires_grad`` (for per-sample gradients)."""
        return {name: p.detach().unsqueeze(0).expand(n, *p.shape).clone().requires_grad_()
                for name, p in self.named_parameters()}


def scale_output(ctrl: Controller, factor: float) -> None:
    """Multiply the controller's output layer (weights and bias) by ``factor`` in place, so
    a fresh controller starts with raw outputs near 0, where every bound responds."""
    if factor != 1.0:
        with torch.no_grad():
            last = ctrl.layers[-1]
            last.weight.mul_(factor)
            last.bias.mul_(factor)
