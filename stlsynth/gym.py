"""Gymnasium environments from any control spec (the bridge to reinforcement learning).

    >>> import gymnasium as gym, stlsynth.gym
    >>> env = gym.make("stlsynth/Spec-v0", spec="specs/unicycle.stl")
    >>> obs, info = env.reset(seed=0)                  # obs [n+1] = (state, k/H), float32
    >>> vec = stlsynth.gym.SpecVectorEnv("specs/unicycle.stl", num_envs=100_000)

One episode is one scenario of the spec over its horizon ``H``: the initial state and the
uncertain parameters are drawn from the spec's sets (:func:`stlsynth.sampling.sample_batch`,
a torch generator seeded from the env's ``np_random``, so ``reset(seed=s)`` is
reproducible). The action is the controller's raw output ``a [m]`` (what an stlsynth
controller produces); the env passes it through the dynamics plugin's bounding layer before
the plugin's step, exactly as :func:`stlsynth.rollout.rollout` does. The reward of the step
``x_k -> x_{k+1}`` is the spec's discounted reward term at ``k+1`` (the step-0 term, if the
window starts at 0, is added to the first step), and the last step adds
``robustness_weight`` times the exact STL robustness of the whole trajectory. So the
undiscounted return of an episode is ``performance + robustness_weight * robustness``
(the library's :func:`~stlsynth.semantics.reward.performance` and
:func:`~stlsynth.semantics.exact.exact_robustness`; the final ``info`` reports both). The
episode terminates (``terminated=True``, not truncated) after ``H`` steps: the step index is
part of the observation, so the end is a state of the MDP, not a time limit.

Importing this module registers ``stlsynth/Spec-v0`` (``spec=`` the spec path) with a
``vector_entry_point`` for ``gymnasium.make_vec(..., vectorization_mode="vector_entry_point")``.
``import stlsynth`` never imports this module or gymnasium (the ``gym`` extra).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

try:
    import gymnasium
    from gymnasium import spaces
    from gymnasium.vector import AutoresetMode, VectorEnv
    from gymnasium.vector.utils import batch_space
except ModuleNotFoundError as _exc:  # pragma: no cover - exercised in a subprocess test
    if _exc.name != "gymnasium" and not str(_exc.name).startswith("gymnasium."):
        raise
    raise ModuleNotFoundError("stlsynth.gym needs gymnasium, which is not installed. Install the "
                              "extra: pip install 'stlsynth[gym]'.", name="gymnasium") from None

import numpy as np
import torch
from torch import Tensor

from stlsynth.checks import check_finite_scores
from stlsynth.errors import UsageError
from stlsynth.spec.model import Spec

ENV_ID = "stlsynth/Spec-v0"
__all__ = ["ENV_ID", "EpisodeBatch", "SpecEnv", "SpecVectorEnv"]


def _load(spec: Spec | str | Path) -> tuple[Spec, Any]:
    """The checked spec and its dynamics plugin."""
    from stlsynth.dynamics.registry import make
    from stlsynth.spec import load_spec

    if not isinstance(spec, Spec):
        spec = load_spec(spec)
    if spec.dynamics is None:
        raise UsageError("This spec declares signals, not dynamics, so it defines no control "
                         "problem to make an environment of. Give a spec with a dynamics line.")
    base = Path(spec.filename).parent if spec.filename else None
    return spec, make(spec.dynamics, base)


def _check_weight(robustness_weight: float) -> float:
    w = float(robustness_weight)
    if not np.isfinite(w) or w < 0:
        raise UsageError(f"robustness_weight must be a finite number >= 0, got "
                         f"{robustness_weight!r}.")
    return w


def _check_bound(action_bound: float) -> float:
    b = float(action_bound)
    if not b > 0:
        raise UsageError(f"action_bound must be > 0 (inf allowed), got {action_bound!r}.")
    return b


class EpisodeBatch:
    """``N`` episodes of a spec stepped as one tensor operation (the engine of both envs).

    Args:
        spec: a checked spec or a spec file path.
        robustness_weight: W, the weight of the terminal exact robustness.
        dtype, device: of the simulated states (float32 on the CPU by default, like
            ``stlsynth simulate``).

    State after :meth:`reset`: ``x [N, n]``, ``params {name: [N]}``, the trajectory so far
    ``traj [N, H+1, n]`` (steps ``0..k`` filled) and the step ``k``.
    """

    def __init__(self, spec: Spec | str | Path, robustness_weight: float = 10.0, *,
                 dtype: torch.dtype = torch.float32, device: torch.device | str = "cpu"):
        from stlsynth.semantics.exact import exact_robustness
        from stlsynth.semantics.reward import performance, step_reward
        from stlsynth.spec import format_formula
        from stlsynth.spec.nnf import constant_value

        self.spec, self.dynamics = _load(spec)
        self.robustness_weight = _check_weight(robustness_weight)
        self.horizon = int(self.spec.horizon)
        self.n_states, self.n_controls = self.dynamics.n_states, self.dynamics.n_controls
        self.dtype, self.device = dtype, torch.device(device)
        self._robustness = exact_robustness(self.spec)
        # the rule of simulate and eval: +-inf robustness only for a constant spec
        self._constant = constant_value(self.spec) is not None
        if self._constant and self.robustness_weight > 0:
            raise UsageError(f"The spec's formula is constant ({format_formula(self.spec.formula)}"
                             "), so its robustness is infinite on every trajectory and the "
                             "last step's reward (robustness_weight times it) would be too. "
                             "Use robustness_weight=0, or a formula over the states.")
        has_reward = self.spec.reward is not None
        if has_reward and self.spec.reward.controls:
            raise UsageError("This spec's reward names the controls "
                             f"({', '.join(self.spec.reward.controls)}); the gym environment "
                             "rewards each state as it is reached and does not price controls "
                             "yet. Train it with stlsynth train, or write the reward over the "
                             "states only.")
        self._reward = step_reward(self.spec) if has_reward else None
        self._performance = performance(self.spec) if has_reward else None
        self.k = 0
        self.traj: Tensor | None = None
        self._fine: list[Tensor] | None = None
        self.x: Tensor | None = None
        self.params: dict[str, Tensor] = {}
        self._k0_reward: Tensor | None = None

    def reset(self, n: int, seed: int) -> Tensor:
        """Draw ``n`` fresh scenarios (torch generator seeded with ``seed``); observation
        ``[n, n_states + 1]``."""
        from stlsynth.sampling import check_seed, sample_batch

        gen = torch.Generator().manual_seed(check_seed(seed))
        self.x, self.params = sample_batch(self.spec, self.dynamics, n, gen, dtype=self.dtype,
                                           device=self.device)
        self.traj = self.x.new_zeros((n, self.horizon + 1, self.n_states))
        self.traj[:, 0] = self.x
        self._fine = [self.x] if self.spec.substeps > 1 else None  # substeps: [N, n] each
        self.k = 0
        self._k0_reward = self._term(self.x, 0)
        return self.observation()

    def _term(self, x: Tensor, k: int) -> Tensor:
        return self._reward(x, k) if self._reward is not None else x.new_zeros(x.shape[0])

    def observation(self) -> Tensor:
        """``[N, n_states + 1]``: the state and ``k / H``."""
        t = self.x.new_full((self.x.shape[0], 1), self.k / self.horizon)
        return torch.cat((self.x, t), dim=1)

    @property
    def done(self) -> bool:
        return self.traj is None or self.k >= self.horizon

    def step(self, raw: Tensor) -> tuple[Tensor, Tensor]:
        """Apply raw actions ``[N, m]`` (bounded by the plugin); ``(observation [N, n+1],
        reward [N])``. The last step's reward includes ``W * robustness``."""
        if self.done:
            raise UsageError("The episode is over (or never started): call reset() first.")
        n = self.x.shape[0]
        if tuple(raw.shape) != (n, self.n_controls):
            raise UsageError(f"Actions must have shape [{n}, {self.n_controls}] (one raw output "
                             f"per control: {', '.join(self.dynamics.control_names)}), got "
                             f"{list(raw.shape)}.")
        raw = raw.to(dtype=self.dtype, device=self.device)
        if not bool(torch.isfinite(raw).all()):
            raise UsageError("Actions hold NaN or infinite values; give finite raw outputs.")
        u = self.dynamics.bound(raw)
        prev, self.x = self.x, self.dynamics.step(self.x, u, self.params, self.k)
        if self._fine is not None:
            from stlsynth.dynamics.base import intermediate_states

            self._fine += [*intermediate_states(self.dynamics, prev, u, self.params, self.k,
                                                self.spec.substeps, self.x), self.x]
        self.k += 1
        self.traj[:, self.k] = self.x
        reward = self._term(self.x, self.k)
        if self.k == 1:
            reward = reward + self._k0_reward
        if not bool(torch.isfinite(self.x).all()):
            raise UsageError(f"The dynamics reached a NaN or infinite state at step {self.k}; "
                             "the episode cannot go on. Reset, and check the actions and the "
                             "plugin.")
        if not bool(torch.isfinite(reward).all()):
            check_finite_scores(reward.detach().cpu().double().numpy(), "performance",
                                "episode")
        if self.k == self.horizon:
            rob = self.robustness()
            if self.robustness_weight:
                reward = reward + self.robustness_weight * rob
        return self.observation(), reward

    def robustness(self) -> Tensor:
        """Exact robustness ``[N]`` of the finished trajectories (with the spec's
        ``substeps``, of their refined paths); :class:`UsageError` where it is NaN, or
        infinite for a formula that is not constant (the rule of simulate and eval,
        :func:`stlsynth.checks.check_finite_scores`)."""
        path = torch.stack(self._fine, 1) if self._fine is not None else self.traj
        rob = self._robustness(path)
        check_finite_scores(rob.detach().cpu().double().numpy(), "robustness", "episode",
                            infinite_ok=self._constant)
        return rob

    def performance(self) -> Tensor | None:
        """Discounted reward over the spec's window ``[N]`` (None without a reward)."""
        return self._performance(self.traj) if self._performance is not None else None

    def spaces(self, action_bound: float) -> tuple[spaces.Box, spaces.Box]:
        """The single-episode observation and action spaces (float32)."""
        low = np.full(self.n_states + 1, -np.inf, dtype=np.float32)
        high = np.full(self.n_states + 1, np.inf, dtype=np.float32)
        low[-1], high[-1] = 0.0, 1.0
        obs = spaces.Box(low, high, dtype=np.float32)
        act = spaces.Box(-action_bound, action_bound, (self.n_controls,), dtype=np.float32)
        return obs, act


def _torch_seed(rng: np.random.Generator) -> int:
    return int(rng.integers(0, 2**63 - 1, dtype=np.int64))


def _numpy(t: Tensor, dtype: Any) -> np.ndarray:
    return t.detach().cpu().numpy().astype(dtype, copy=False)


class SpecEnv(gymnasium.Env):
    """One scenario of a control spec as a Gymnasium episode (see the module docstring).

    Args:
        spec: a spec file path (e.g. ``"specs/unicycle.stl"``) or a checked spec.
        robustness_weight: W: the last step's reward adds ``W * exact robustness``.
        action_bound: the action space is ``Box(-b, b, (m,))`` over the raw outputs (the
            bounding layer maps them to the plugin's control ranges); ``inf`` allowed.
            Actions outside the Box are used as given (not clipped): any finite raw output
            is a valid control after the bounding layer.
        dtype: simulation dtype (observations are float32 either way).

    Observation ``[n+1]`` float32: the state, then ``k / H``. Final ``info``:
    ``robustness``, ``performance`` (None without a reward) and ``satisfied``.
    """

    metadata = {"render_modes": []}

    def __init__(self, spec: Spec | str | Path, *, robustness_weight: float = 10.0,
                 action_bound: float = 10.0, dtype: torch.dtype = torch.float32,
                 render_mode: str | None = None):
        if render_mode is not None:
            raise UsageError(f'SpecEnv does not render (render_mode "{render_mode}"); plot '
                             "trajectories with stlsynth simulate --plot.")
        action_bound = _check_bound(action_bound)
        self.episodes = EpisodeBatch(spec, robustness_weight, dtype=dtype)
        self.stl_spec = self.episodes.spec  # (Env.spec is gymnasium's EnvSpec)
        self.observation_space, self.action_space = self.episodes.spaces(action_bound)
        self.render_mode = None

    def reset(self, *, seed: int | None = None, options: dict | None = None
              ) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        obs = self.episodes.reset(1, _torch_seed(self.np_random))
        return _numpy(obs[0], np.float32), {}

    def step(self, action) -> tuple[np.ndarray, float, bool, bool, dict]:
        raw = torch.as_tensor(np.asarray(action, dtype=np.float64)).reshape(1, -1)
        obs, reward = self.episodes.step(raw)
        terminated = self.episodes.done
        info: dict = {}
        if terminated:
            rob = float(self.episodes.robustness()[0])
            perf = self.episodes.performance()
            info = {"robustness": rob, "performance": None if perf is None else float(perf[0]),
                    "satisfied": rob >= 0}
        return _numpy(obs[0], np.float32), float(reward[0]), terminated, False, info


class SpecVectorEnv(VectorEnv):
    """``num_envs`` scenarios of a control spec stepped as one tensor operation.

    Same observation, action, reward and episode as :class:`SpecEnv`; all episodes start
    and end together (every episode lasts ``H`` steps). Autoreset mode ``NEXT_STEP``: the
    ``step`` after the last one draws fresh scenarios (its actions are ignored) and returns
    reward 0. ``step`` also accepts a torch tensor ``[num_envs, m]`` of actions. The last
    step's ``infos`` hold ``robustness``, ``performance`` and ``satisfied`` arrays
    ``[num_envs]`` (with gymnasium's ``_key`` masks).
    """

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": []}

    def __init__(self, spec: Spec | str | Path, num_envs: int, *,
                 robustness_weight: float = 10.0, action_bound: float = 10.0,
                 dtype: torch.dtype = torch.float32, device: torch.device | str = "cpu"):
        if not isinstance(num_envs, int | np.integer) or isinstance(num_envs, bool) \
                or num_envs < 1:
            raise UsageError(f"num_envs must be a whole number >= 1, got {num_envs!r}.")
        action_bound = _check_bound(action_bound)
        self.episodes = EpisodeBatch(spec, robustness_weight, dtype=dtype, device=device)
        self.stl_spec = self.episodes.spec
        self.num_envs = int(num_envs)
        self.single_observation_space, self.single_action_space = \
            self.episodes.spaces(action_bound)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.render_mode = None

    def reset(self, *, seed: int | None = None, options: dict | None = None
              ) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        return _numpy(self.episodes.reset(self.num_envs, _torch_seed(self.np_random)),
                      np.float32), {}

    def step(self, actions) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict]:
        n = self.num_envs
        no = np.zeros(n, dtype=bool)
        if self.episodes.traj is None:
            raise UsageError("Call reset() before step().")
        if self.episodes.done:  # NEXT_STEP autoreset
            obs, _ = self.reset()
            return obs, np.zeros(n), no, no.copy(), {}
        raw = actions if isinstance(actions, Tensor) else torch.from_numpy(np.asarray(actions))
        obs, reward = self.episodes.step(raw)
        infos: dict = {}
        done = self.episodes.done
        if done:
            rob = _numpy(self.episodes.robustness(), np.float64)
            perf = self.episodes.performance()
            infos["robustness"] = rob
            infos["satisfied"] = rob >= 0
            if perf is not None:
                infos["performance"] = _numpy(perf, np.float64)
            for key in list(infos):
                infos["_" + key] = np.ones(n, dtype=bool)
        return (_numpy(obs, np.float32), _numpy(reward, np.float64), np.full(n, done), no,
                infos)


if ENV_ID not in gymnasium.registry:
    gymnasium.register(ENV_ID, entry_point="stlsynth.gym:SpecEnv",
                       vector_entry_point="stlsynth.gym:SpecVectorEnv")
