"""Batched closed-loop rollout: ``x_{k+1} = f(x_k, bound(pi_theta(x_k, k)), params)``.

:func:`rollout` is differentiable end to end (training). :class:`ChunkRunner` is the one
place that samples and simulates many scenarios without gradients, a chunk at a time, in
bounded memory: ``simulate`` (through :func:`simulate_chunks`) and ``risk`` both use it, so
they give bitwise the same trajectories and robustness for the same seed and scenario index.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field

import torch
from torch import Tensor

from stlsynth.controller import Controller
from stlsynth.dynamics.base import Dynamics, has_substates, intermediate_states
from stlsynth.errors import StlsynthError, UsageError, arg
from stlsynth.sampling import BLOCK, sample_scenarios
from stlsynth.semantics.substeps import judges_refined, steps_of
from stlsynth.spec.model import Spec

#: Default scenarios per chunk (one sampling block), for ``simulate`` and ``risk`` alike.
CHUNK = BLOCK
#: Every simulated batch is padded to a multiple of this many rows, so each scenario runs
#: through the same vectorised kernels whatever the chunk size (a batch whose length is not
#: a multiple of the SIMD width finishes in a scalar loop whose ``exp``/``tanh`` may differ
#: from the vector path in the last bit).
ALIGN = 1024


def padded_rows(m: int) -> int:
    """The rows a batch of ``m`` scenarios occupies once padded: ``m`` rounded up to a
    multiple of :data:`ALIGN`. A chunk size below it buys no memory, only more batches."""
    return -(-int(m) // ALIGN) * ALIGN
#: On the CPU, ``scores`` run on row slices of about this many trajectory steps (a multiple
#: of :data:`ALIGN` rows), so every intermediate signal of the formula stays in the cache;
#: the rows are independent, so the values do not change.
SCORE_STEPS = 2**17


def resolve_device(device: torch.device | str | None) -> torch.device:
    """``"cpu"``, ``"cuda"``, ``"cuda:1"``... checked against what this machine has."""
    if device is None:
        return torch.device("cpu")
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError):
        raise UsageError(f'Unknown device "{device}". Use cpu, cuda or cuda:N.') from None
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise UsageError(f'Device "{device}" asked for, but CUDA is not available here '
                             f"(no GPU, or a CPU-only torch build). Use {arg('device', 'cpu')}.")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise UsageError(f'Device "{device}" does not exist: this machine has '
                             f"{torch.cuda.device_count()} CUDA device(s).")
    elif dev.type != "cpu":
        raise UsageError(f'Device "{device}" is not supported. Use cpu, cuda or cuda:N.')
    return dev


def rollout(dynamics: Dynamics, controller: Controller, x0: Tensor, params: Mapping[str, Tensor],
            horizon: int, controller_params: Mapping[str, Tensor] | None = None,
            with_controls: bool = False, substeps: int = 1) -> Tensor | tuple[Tensor, Tensor]:
    """Closed-loop trajectories ``[N, H+1, n]`` from ``x0 [N, n]`` with ``params {name: [N]}``;
    with ``with_controls``, also the bounded controls applied at steps ``0..H-1``,
    ``[N, H, m]`` (what a reward naming controls prices); with ``substeps K > 1`` the
    refined trajectories ``[N, H*K+1, n]`` (the steps bitwise the plain rollout's, the
    plugin's intermediate states or straight lines between them).

    ``controller_params`` is passed to the controller's functional form (unbatched or
    batched per sample), so gradients flow to it; otherwise to the module's parameters.
    With ``substeps K > 1`` the result is the refined trajectory ``[N, H*K+1, n]``: row
    ``k*K`` is step k, rows ``k*K+1 .. k*K+K-1`` its intermediate states under the held
    control (:func:`~stlsynth.dynamics.base.intermediate_states`), what a spec with
    ``substeps K`` is judged on (:mod:`stlsynth.semantics.substeps`).

    Layout: states are kept state-major (:func:`~stlsynth.dynamics.base.columns`): the
    controller and the plugin get ``x [N, n]`` whose columns are contiguous, and the result
    is a ``[N, H+1, n]`` view of a ``[H+1, n, N]`` buffer, so every per-state or per-step
    slice is contiguous and the elementwise kernels vectorise. Without gradients the steps
    are written in place into that buffer; with gradients they are stacked into it at the
    end (the same values either way).
    """
    if x0.dim() != 2 or x0.shape[1] != dynamics.n_states:
        raise UsageError(f"Initial states must be [N, {dynamics.n_states}] for dynamics "
                         f'"{dynamics.name}", got {list(x0.shape)}.')
    if controller.n_states != dynamics.n_states or controller.n_controls != dynamics.n_controls:
        raise UsageError(f"The controller maps {controller.n_states} states to "
                         f"{controller.n_controls} controls but dynamics \"{dynamics.name}\" has "
                         f"{dynamics.n_states} states and {dynamics.n_controls} controls. "
                         "Use a controller built for this dynamics.")
    if substeps > 1:
        return _rollout_substeps(dynamics, controller, x0, params, horizon, controller_params,
                                 substeps, with_controls)
    us: list[Tensor] = []  # [N, m] each, with_controls only
    if not torch.is_grad_enabled():
        buf = x0.new_empty((horizon + 1, x0.shape[1], x0.shape[0]))  # [H+1, n, N]
        buf[0].copy_(x0.t())
        for k in range(horizon):
            x = buf[k].t()
            u = dynamics.bound(controller(x, k, controller_params))
            if with_controls:
                us.append(u)
            buf[k + 1].copy_(dynamics.step(x, u, params, k).t())
        traj = buf.permute(2, 0, 1)
    else:
        xs = [x0.t().contiguous()]  # [n, N] each
        for k in range(horizon):
            x = xs[-1].t()
            u = dynamics.bound(controller(x, k, controller_params))
            if with_controls:
                us.append(u)
            xs.append(dynamics.step(x, u, params, k).t().contiguous())
        traj = torch.stack(xs).permute(2, 0, 1)
    if not with_controls:
        return traj
    U = torch.stack(us, dim=1) if us else x0.new_zeros((x0.shape[0], 0, dynamics.n_controls))
    return traj, U


def is_out_of_memory(exc: BaseException) -> bool:
    """Whether ``exc`` is an allocation failure (``MemoryError``, torch's "out of memory" /
    "can't allocate"), as opposed to a fault of the code that raised it."""
    if isinstance(exc, MemoryError):
        return True
    text = str(exc).lower()
    return isinstance(exc, RuntimeError) and ("out of memory" in text or "alloc" in text)


def _rollout_substeps(dynamics: Dynamics, controller: Controller, x0: Tensor,
                      params: Mapping[str, Tensor], horizon: int,
                      controller_params: Mapping[str, Tensor] | None, K: int,
                      with_controls: bool = False) -> Tensor | tuple[Tensor, Tensor]:
    """:func:`rollout` with ``substeps K > 1``: ``[N, H*K+1, n]`` (and the controls
    ``[N, H, m]`` with ``with_controls``). The steps are the plain rollout's, bitwise (the
    same loop); the intermediate states are computed after it, each step's ``K - 1`` at once
    (straight lines: all steps in one operation)."""
    xs = [x0.t().contiguous()]  # [n, N] each
    us = []
    for k in range(horizon):
        x = xs[-1].t()
        u = dynamics.bound(controller(x, k, controller_params))
        xs.append(dynamics.step(x, u, params, k).t().contiguous())
        us.append(u)
    steps = torch.stack(xs)                                          # [H+1, n, N]
    if has_substates(dynamics):
        subs = torch.stack([intermediate_states(dynamics, xs[k].t(), us[k], params, k, K,
                                                xs[k + 1].t()).transpose(-1, -2)
                            for k in range(horizon)])                # [H, K-1, n, N]
    else:
        w = torch.arange(1, K, dtype=steps.dtype, device=steps.device) / K
        subs = torch.lerp(steps[:-1, None], steps[1:, None], w.reshape(-1, 1, 1))
    fine = torch.cat((steps[:-1, None], subs), 1).flatten(0, 1)      # [H*K, n, N]
    traj = torch.cat((fine, steps[-1:])).permute(2, 0, 1)
    if not with_controls:
        return traj
    U = torch.stack(us, dim=1) if us else x0.new_zeros((x0.shape[0], 0, dynamics.n_controls))
    return traj, U


def _plugin_call(dynamics: Dynamics, what: str, fn, *args):
    """``fn(*args)``, a plugin method; its own exceptions become a :class:`UsageError`
    that names the plugin and the method (``--debug`` shows the original traceback)."""
    try:
        return fn(*args)
    except StlsynthError:
        raise
    except Exception as exc:  # noqa: BLE001 - user code: any failure is the plugin's
        if is_out_of_memory(exc):  # the size of the run, not the plugin
            first = (str(exc).splitlines() or [""])[0][:160]
            raise UsageError(f"Out of memory in {what} of dynamics \"{dynamics.name}\" "
                             f"({type(exc).__name__}: {first}): the "
                             "batch of trajectories is too large for this machine. Simulate "
                             "fewer scenarios at once (a smaller n or chunk) or a shorter "
                             "horizon.") from None
        raise UsageError(f'Dynamics plugin "{dynamics.name}" failed in {what}: '
                         f"{type(exc).__name__}: {exc}. Fix the plugin (stlsynth --debug shows "
                         "the traceback); for a built-in plugin, report a bug.") from exc


def _expect(dynamics: Dynamics, what: str, out, like: Tensor, cols: int) -> None:
    if not isinstance(out, Tensor):
        raise UsageError(f'Dynamics plugin "{dynamics.name}": {what} returned '
                         f"{type(out).__name__}, not a tensor [N, {cols}].")
    if tuple(out.shape) != (like.shape[0], cols) or out.dtype != like.dtype \
            or out.device != like.device:
        raise UsageError(f'Dynamics plugin "{dynamics.name}": {what} returned a '
                         f"{out.dtype} tensor of shape {list(out.shape)} on {out.device}; "
                         f"expected {like.dtype} [{like.shape[0]}, {cols}] on {like.device} "
                         "(the dtype and device of its input).")


def check_dynamics(spec: Spec, dynamics: Dynamics, controller: Controller,
                   device: torch.device | str | None = None,
                   dtype: torch.dtype | None = None) -> None:
    """Run two seeded scenarios over the whole horizon, calling the plugin's ``bound`` and
    ``step`` one at a time, so a faulty plugin (an exception, a wrong shape, dtype or
    device) is reported as its own fault, by name and step, before a long computation.
    Call it once before :func:`rollout` loops (the loop itself stays check-free, so it
    compiles)."""
    ref = next(controller.parameters())
    device = ref.device if device is None else torch.device(device)
    dtype = ref.dtype if dtype is None else dtype
    with torch.no_grad():
        x, params = sample_scenarios(spec, dynamics, 0, 2, seed=0, dtype=dtype, device=device)
        for k in range(spec.horizon):
            raw = controller(x, k)
            u = _plugin_call(dynamics, f"bound() at step {k}", dynamics.bound, raw)
            _expect(dynamics, f"bound() at step {k}", u, x, dynamics.n_controls)
            nxt = _plugin_call(dynamics, f"step() at step {k}", dynamics.step, x, u, params, k)
            _expect(dynamics, f"step() at step {k}", nxt, x, dynamics.n_states)
            if spec.substeps > 1 and has_substates(dynamics):
                _check_substates(spec, dynamics, x, u, params, k, nxt)
            x = nxt


def _check_substates(spec: Spec, dynamics: Dynamics, x: Tensor, u: Tensor,
                     params: Mapping[str, Tensor], k: int, nxt: Tensor) -> None:
    """The plugin's ``substates`` at step ``k``: K - 1 tensors like ``x``."""
    what = f"substates() at step {k}"
    out = _plugin_call(dynamics, what, intermediate_states, dynamics, x, u, params, k,
                       spec.substeps, nxt)
    K = spec.substeps
    if out.ndim != 3 or out.shape[0] != K - 1:
        raise UsageError(f'Dynamics plugin "{dynamics.name}": {what} returned shape '
                         f"{list(out.shape)}; the spec's substeps {K} needs {K - 1} states "
                         f"[{K - 1}, N, {dynamics.n_states}] (the fractions 1/K .. (K-1)/K of "
                         "the step).")
    for s in out:
        _expect(dynamics, what, s, x, dynamics.n_states)


@dataclass(frozen=True)
class Chunk:
    """Scenarios ``start .. stop-1``: ``x0 [M, n]``, ``params {name: [M]}``,
    trajectories ``traj [M, H+1, n]`` and the runner's ``scores {name: [M]}``."""

    start: int
    stop: int
    x0: Tensor
    params: dict[str, Tensor]
    traj: Tensor
    scores: dict[str, Tensor] = field(default_factory=dict)
    #: With the spec's ``substeps K > 1``: the refined trajectories ``[M, H*K+1, n]``.
    fine: Tensor | None = None


class ChunkRunner:
    """Samples and simulates scenario ranges of one closed loop, without gradients.

    Scenario ``i`` depends only on ``(seed, i)``. Every batch is padded to a multiple of
    :data:`ALIGN` rows (copies of its first scenario) and, on the CPU, run on one torch
    thread (restored afterwards): with several, torch splits a batch at sizes that depend on
    its length, and a split that is not a multiple of the SIMD width puts some scenarios
    through a scalar loop whose ``exp``/``tanh`` can differ in the last bit. So trajectories
    and ``scores`` (functions ``traj [B, H+1, n] -> [B]``, evaluated on the padded batch) are
    bitwise the same for any chunk size, range split or process. The plugin is checked once
    (:func:`check_dynamics`) on construction.

    Args:
        spec, dynamics, controller: the closed loop; the controller is copied when it must
            move to ``device``/``dtype`` (default: its own), never changed.
        seed: scenario seed.
        chunk_size: scenarios per batch in :meth:`chunks`, rounded up to
            :func:`padded_rows` (a smaller batch is padded to that many rows anyway).
        scores: named per-trajectory functions, e.g. ``{"robustness": exact_robustness(spec)}``;
            one with a true ``needs_controls`` attribute (:func:`~stlsynth.semantics.reward.
            performance` of a reward naming controls) is called as ``f(traj, controls)``;
            with the spec's ``substeps K > 1`` one that judges refined trajectories
            (:func:`~stlsynth.semantics.substeps.judges_refined`) gets the chunk's ``fine``.
    """

    def __init__(self, spec: Spec, dynamics: Dynamics, controller: Controller, *, seed: int = 0,
                 chunk_size: int = CHUNK, device: torch.device | str | None = None,
                 dtype: torch.dtype | None = None,
                 scores: Mapping[str, Callable[[Tensor], Tensor]] | None = None):
        if isinstance(chunk_size, bool) or not isinstance(chunk_size, int) or chunk_size < 1:
            raise UsageError(f"chunk_size must be a whole number >= 1; got {chunk_size!r}.")
        ref = next(controller.parameters())
        self.device = ref.device if device is None else torch.device(device)
        self.dtype = ref.dtype if dtype is None else dtype
        if ref.device != self.device or ref.dtype != self.dtype:
            controller = copy.deepcopy(controller).to(device=self.device, dtype=self.dtype)
        self.spec, self.dynamics, self.controller = spec, dynamics, controller
        self.seed, self.chunk_size = seed, padded_rows(chunk_size)
        self.scores = dict(scores or {})
        self.need_controls = any(getattr(f, "needs_controls", False)
                                 for f in self.scores.values())
        check_dynamics(spec, dynamics, controller, self.device, self.dtype)

    def chunk(self, start: int, stop: int) -> Chunk:
        """Scenarios ``start .. stop-1`` (one batch, padded to :data:`ALIGN`)."""
        x0, params = sample_scenarios(self.spec, self.dynamics, start, stop, seed=self.seed,
                                      dtype=self.dtype, device=self.device)
        m = stop - start
        pad = padded_rows(m) - m
        xp, pp = x0, params
        if pad:
            xp = torch.cat((x0, x0[:1].expand(pad, -1)))
            pp = {k: torch.cat((v, v[:1].expand(pad))) for k, v in params.items()}
        threads = torch.get_num_threads()
        one = self.device.type == "cpu" and threads != 1
        if one:
            torch.set_num_threads(1)
        try:
            with torch.no_grad():
                K = self.spec.substeps
                out = _plugin_call(self.dynamics, "a rollout", rollout, self.dynamics,
                                   self.controller, xp, pp, self.spec.horizon, None,
                                   self.need_controls, K)
                fine, U = out if self.need_controls else (out, None)
                traj = fine if K == 1 else steps_of(fine, K).contiguous()
                scores = {k: self._score(f, fine if judges_refined(f) else traj, U)[:m]
                          for k, f in self.scores.items()}
        finally:
            if one:
                torch.set_num_threads(threads)
        return Chunk(start, stop, x0, params, traj[:m], scores,
                     None if K == 1 else fine[:m])

    def _score(self, f: Callable[..., Tensor], traj: Tensor, U: Tensor | None) -> Tensor:
        """``f(traj) [B]`` (``f(traj, U)`` for a score with ``needs_controls``, ``U [B, H, m]``);
        on the CPU from row slices of ``traj [B, H+1, n]`` (each a multiple of
        :data:`ALIGN` rows, as ``B`` is)."""
        rows = max(ALIGN, SCORE_STEPS // traj.shape[1] // ALIGN * ALIGN)
        if not getattr(f, "needs_controls", False):
            U = None

        def g(a: int, b: int) -> Tensor:
            return f(traj[a:b]) if U is None else f(traj[a:b], U[a:b])
        if self.device.type != "cpu" or traj.shape[0] <= rows:
            return g(0, traj.shape[0])
        return torch.cat([g(a, a + rows) for a in range(0, traj.shape[0], rows)])

    def chunks(self, start: int, stop: int) -> Iterator[Chunk]:
        """Scenarios ``start .. stop-1``, ``chunk_size`` at a time."""
        for a in range(start, stop, self.chunk_size):
            yield self.chunk(a, min(a + self.chunk_size, stop))


def simulate_chunks(spec: Spec, dynamics: Dynamics, controller: Controller, n: int,
                    seed: int = 0, chunk_size: int = CHUNK,
                    device: torch.device | str | None = None, dtype: torch.dtype | None = None,
                    start: int = 0,
                    scores: Mapping[str, Callable[[Tensor], Tensor]] | None = None
                    ) -> Iterator[Chunk]:
    """Sample and simulate scenarios ``start .. start+n-1`` with a :class:`ChunkRunner`
    (seeded, chunk-size independent), yielding one :class:`Chunk` at a time.

    ``device``/``dtype`` default to the controller's; the controller is not moved.
    """
    if n < 0 or chunk_size < 1:
        raise UsageError(f"Need n >= 0 and chunk_size >= 1, got n={n}, chunk_size={chunk_size}.")
    if n == 0:
        return
    runner = ChunkRunner(spec, dynamics, controller, seed=seed, chunk_size=chunk_size,
                         device=device, dtype=dtype, scores=scores)
    yield from runner.chunks(start, start + n)
