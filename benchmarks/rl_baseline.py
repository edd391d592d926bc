"""PPO (stable-baselines3) on the stlsynth Gymnasium environment against ``stlsynth train``.

    python benchmarks/rl_baseline.py run --problem unicycle --seed 0 --multiples 0.25,0.5,1,2,5,10
    python benchmarks/rl_baseline.py report    # markdown tables, docs/figures/rl_baseline.png
    python benchmarks/rl_baseline.py bench-env # seconds for 1e5 scenarios x H steps

``run`` trains PPO with stable-baselines3's default hyperparameters (MlpPolicy 64x64,
n_steps 2048, batch 64, 10 epochs, lr 3e-4) except ``gamma = 1`` (the spec's reward already
carries its discount; REFERENCE.md's measurement used the same), 8 environments, one torch
thread, on :class:`stlsynth.gym.SpecVectorEnv` with 8 episodes stepped as one tensor op
(:class:`SB3Adapter`: the same MDP as 8 :class:`stlsynth.gym.SpecEnv`, without 8 Python
round trips per step). The training clock stops while the policy is evaluated: at each
multiple of the budget (``--budget``, default the ``runtime_s`` recorded in the problem's
shipped model, i.e. the wall clock of the ``stlsynth train`` that produced it) the
deterministic policy runs on ``--eval-n`` fresh scenarios (seed ``EVAL_SEED``, the same
scenarios for every run and for the stlsynth controller). PPO's schedule does not depend on
the total budget (constant learning rate), so the 1x point of a 10x run is a 1x run.

``report`` evaluates the shipped models (models/*.pt) on the same scenarios through the same
vector env (their raw outputs unclipped, as in ``stlsynth simulate``), reads every run file,
prints the tables of docs/rl-baseline.md and draws satisfied fraction against wall time.
For timings give it a core of its own
(e.g. ``taskset -c 1 python benchmarks/rl_baseline.py run ...``).
"""

from __future__ import annotations

import argparse
import json
import math
import re
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parent.parent
RUNS = ROOT / "docs" / "rl_baseline_runs"
FIGURE = ROOT / "docs" / "figures" / "rl_baseline.png"
EVAL_SEED = 20261215
#: Wall clock [s] of a default ``stlsynth train`` when these runs were made (stlsynth at
#: commit 6cc61b5: primal-dual, one thread, this 2-core machine): the mean over seeds 0-2 in
#: docs/training.md of then (128/125/125 s unicycle rho 0.3, 71/70/68 s quadrotor rho 0.1
#: with --iters 10000). A primal-dual model trained into
#: docs/rl_baseline_runs/<problem>_primal-dual_seed0.pt is evaluated beside the shipped one;
#: its runtime_s (measured under whatever load the machine had then) is reported, not 1x.
DEFAULT_TRAIN_S = {"unicycle": 126.0, "quadrotor": 70.0}
PROBLEMS = {  # spec, the shipped stlsynth model it is compared with, raw-action bound
    "unicycle": ("specs/unicycle.stl", "models/unicycle_rho0.3_paper.pt", 10.0),
    "quadrotor": ("specs/quadrotor.stl", "models/quadrotor_rho0.1_paper.pt", 30.0),
}


def _sb3():
    try:
        import stable_baselines3
        from stable_baselines3.common.vec_env import VecEnv
    except ModuleNotFoundError:
        raise SystemExit("benchmarks/rl_baseline.py needs stable-baselines3: "
                         "pip install 'stlsynth[rl]'.") from None
    return stable_baselines3, VecEnv


def make_adapter(spec: str, num_envs: int, robustness_weight: float, action_bound: float):
    """An SB3 ``VecEnv`` over :class:`stlsynth.gym.SpecVectorEnv` (SB3's autoreset: the
    terminal observation goes to ``infos[i]["terminal_observation"]``)."""
    from stlsynth.gym import SpecVectorEnv

    _, VecEnv = _sb3()

    class SB3Adapter(VecEnv):
        def __init__(self):
            self.venv = SpecVectorEnv(spec, num_envs, robustness_weight=robustness_weight,
                                      action_bound=action_bound)
            super().__init__(num_envs, self.venv.single_observation_space,
                             self.venv.single_action_space)
            self._actions = None

        def reset(self):
            seed = self._seeds[0] if getattr(self, "_seeds", None) else None
            obs, _ = self.venv.reset(seed=seed)
            self._reset_seeds()
            return obs

        def step_async(self, actions):
            self._actions = np.asarray(actions, dtype=np.float32)

        def step_wait(self):
            obs, reward, term, trunc, info = self.venv.step(self._actions)
            dones = term | trunc
            infos = [{} for _ in range(self.num_envs)]
            if dones.all():
                for i in range(self.num_envs):
                    infos[i] = {"terminal_observation": obs[i], "TimeLimit.truncated": False,
                                "robustness": float(info["robustness"][i])}
                obs, _ = self.venv.reset()
            return obs, reward.astype(np.float32), dones, infos

        def close(self):
            pass

        def get_attr(self, attr_name, indices=None):
            return [getattr(self.venv, attr_name)] * len(self._idx(indices))

        def set_attr(self, attr_name, value, indices=None):
            setattr(self.venv, attr_name, value)

        def env_method(self, method_name, *args, indices=None, **kwargs):
            return [getattr(self.venv, method_name)(*args, **kwargs)] * len(self._idx(indices))

        def env_is_wrapped(self, wrapper_class, indices=None):
            return [False] * len(self._idx(indices))

        def _idx(self, indices):
            if indices is None:
                return range(self.num_envs)
            return [indices] if isinstance(indices, int) else list(indices)

    return SB3Adapter()


def evaluate(policy, spec: str, n: int, robustness_weight: float, action_bound: float,
             seed: int = EVAL_SEED, chunk: int = 100_000) -> dict:
    """Run ``policy(obs [M, n+1] float32, k) -> raw actions [M, m]`` on ``n`` scenarios of the
    vector env (``chunk`` at a time, chunk c reset with seed ``seed + c``); satisfied
    fraction, E[perf], E[robustness] and -VaR_0.99 (stlsynth.risk, exact)."""
    from stlsynth.gym import SpecVectorEnv
    from stlsynth.risk import RiskAccumulator, tail_capacity, var_cvar

    acc = RiskAccumulator(tail_capacity(n, [0.99], 0.95))
    perf, rob = [], []
    t0 = time.perf_counter()
    for c, start in enumerate(range(0, n, chunk)):
        m = min(chunk, n - start)
        env = SpecVectorEnv(spec, m, robustness_weight=robustness_weight,
                            action_bound=action_bound)
        obs, _ = env.reset(seed=seed + c)
        for k in range(env.episodes.horizon):
            with torch.no_grad():
                obs, _, _, _, info = env.step(policy(obs, k))
        rob.append(info["robustness"])
        perf.append(info["performance"])
        acc.update(info["robustness"])
    rob_all, perf_all = np.concatenate(rob), np.concatenate(perf)
    risk = var_cvar(acc, [0.99])[0]
    return {"n": n, "satisfied": float((rob_all >= 0).mean()),
            "E_performance": float(perf_all.mean()), "E_robustness": float(rob_all.mean()),
            "rob_var_0.99": float(risk.rob_var), "robustness_min": float(rob_all.min()),
            "eval_s": time.perf_counter() - t0}


def ppo_policy(model):
    return lambda obs, k: model.predict(obs, deterministic=True)[0]


def stlsynth_policy(controller):
    return lambda obs, k: controller(torch.from_numpy(obs[:, :-1]), k)


def run(args) -> None:
    sb3, _ = _sb3()
    from stable_baselines3.common.callbacks import BaseCallback

    from stlsynth.modelfile import load_model

    torch.set_num_threads(1)
    spec, model_path, bound = PROBLEMS[args.problem]
    bound = args.action_bound or bound
    source = Path(args.budget_model) if args.budget_model else ROOT / model_path
    budget = args.budget or float(load_model(source).metrics["runtime_s"])
    marks = sorted(float(m) for m in args.multiples.split(","))
    out = Path(args.out or RUNS / f"{args.problem}_seed{args.seed}.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    record = {"problem": args.problem, "seed": args.seed, "budget_s": budget,
              "budget_from": "--budget" if args.budget else str(source.relative_to(ROOT)),
              "robustness_weight": args.robustness_weight, "action_bound": bound,
              "num_envs": args.num_envs, "gamma": 1.0, "eval_n": args.eval_n,
              "eval_seed": EVAL_SEED, "sb3": sb3.__version__, "torch": torch.__version__,
              "points": []}

    class Budget(BaseCallback):
        def __init__(self):
            super().__init__()
            self.start = time.perf_counter()
            self.paused = 0.0
            self.next = 0

        def _on_step(self) -> bool:
            elapsed = time.perf_counter() - self.start - self.paused
            if elapsed < marks[self.next] * budget:
                return True
            t = time.perf_counter()
            res = evaluate(ppo_policy(self.model), ROOT / spec, args.eval_n,
                           args.robustness_weight, bound)
            res.update(multiple=marks[self.next], train_s=elapsed,
                       env_steps=int(self.num_timesteps))
            record["points"].append(res)
            out.write_text(json.dumps(record, indent=1))
            print(json.dumps(res), flush=True)
            self.paused += time.perf_counter() - t
            self.next += 1
            return self.next < len(marks)

    venv = make_adapter(str(ROOT / spec), args.num_envs, args.robustness_weight, bound)
    model = sb3.PPO("MlpPolicy", venv, gamma=1.0, seed=args.seed, device="cpu", verbose=0)
    model.learn(total_timesteps=10**12, callback=Budget())
    print(f"wrote {out}")


def _stlsynth_rows(problem: str, spec: str, model_path: str, bound: float, weight: float,
                   eval_n: int) -> list[dict]:
    """The shipped model and (if trained) the primal-dual model of ``problem``, each
    evaluated on the PPO evaluation scenarios."""
    from stlsynth.modelfile import load_model

    rows = []
    for label, path in (("shipped", ROOT / model_path),
                        ("retrained", RUNS / f"{problem}_primal-dual_seed0.pt"),
                        ("retrained", RUNS / f"{problem}_tail_seed0.pt")):
        if not path.exists():
            continue
        trained = load_model(path)
        res = evaluate(stlsynth_policy(trained.controller), ROOT / spec, eval_n, weight, bound)
        res.update(label=label, path=str(path.relative_to(ROOT)),
                   method=trained.options.get("method"), seed=trained.seed,
                   runtime_s=float(trained.metrics["runtime_s"]),
                   iterations=trained.metrics.get("iterations"),
                   version=trained.versions.get("stlsynth"), created=trained.created,
                   rho=trained.options.get("rho"))
        rows.append(res)
    return rows


def report(args) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    torch.set_num_threads(1)
    runs = []
    for p in sorted(RUNS.glob("*.json")):  # <problem>_seed<S>[_<tag>].json
        m = re.fullmatch(r"[a-z]+_seed(\d+)(?:_(\w+))?\.json", p.name)
        if m:
            runs.append(json.loads(p.read_text()))
            runs[-1]["label"] = f"seed {m[1]}" + (f" ({m[2]})" if m[2] else "")
    fig, axes = plt.subplots(3, 2, figsize=(11, 10), sharex="col")
    markers = {"paper": ("D", "tab:gray"), "primal-dual": ("*", "k"), "tail": ("P", "tab:red")}
    for col, (problem, (spec, model_path, bound)) in enumerate(PROBLEMS.items()):
        mine = [r for r in runs if r["problem"] == problem]
        weight = mine[0]["robustness_weight"] if mine else args.robustness_weight
        ref = _stlsynth_rows(problem, spec, model_path, bound, weight, args.eval_n)
        base = DEFAULT_TRAIN_S[problem]
        print(f"\n### {problem} (1x = {base:.0f} s, the wall clock of the default "
              "stlsynth train at 6cc61b5, primal-dual)\n")
        print("| method | seed | wall s | x default train | iterations / env steps | "
              "satisfied | E[perf] | E[rob] | -VaR_0.99 |\n|---|---|---|---|---|---|---|---|---|")
        for r in ref:
            print(f"| stlsynth train --method {r['method']} ({r['label']}: {r['path']}, "
                  f"stlsynth {r['version']}) | {r['seed']} | {r['runtime_s']:.0f} | "
                  f"{r['runtime_s'] / base:.2f} | {r['iterations']} it | "
                  f"{r['satisfied']:.3%} | {r['E_performance']:.2f} | "
                  f"{r['E_robustness']:.3f} | {r['rob_var_0.99']:.3f} |")
        for r in mine:
            for p in r["points"]:
                print(f"| PPO | {r['label']} | {p['train_s']:.0f} | {p['train_s'] / base:.2f} | "
                      f"{p['env_steps']:,} steps | {p['satisfied']:.3%} | "
                      f"{p['E_performance']:.2f} | {p['E_robustness']:.3f} | "
                      f"{p['rob_var_0.99']:.3f} |")
        for row, key in enumerate(("satisfied", "E_performance", "rob_var_0.99")):
            ax = axes[row, col]
            for r in mine:
                ax.plot([p["train_s"] for p in r["points"]], [p[key] for p in r["points"]],
                        "o-", alpha=0.8, label=f"PPO {r['label']}")
            for r in ref:
                m, c = markers.get(r["method"], ("s", "tab:brown"))
                ax.plot([r["runtime_s"]], [r[key]], m, color=c, ms=12 if m == "*" else 8,
                        label=f"stlsynth train --method {r['method']}")
            ax.axvline(base, color="k", lw=0.6, ls=":")
            ax.axvline(10 * base, color="k", lw=0.6, ls=":")
            ax.set_xscale("log")
            ax.xaxis.set_major_formatter(matplotlib.ticker.ScalarFormatter())
            ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
            ax.grid(alpha=0.3, which="both")
            ax.set_ylabel((f"satisfied fraction ({args.eval_n:,} scenarios)",
                           "E[perf] (reward over steps 1..20)",
                           "-VaR_0.99 (1% quantile of robustness)")[row])
            if row == 0:
                rho = ref[0]["rho"] if ref else ""
                ax.set_title(f"{problem} (stlsynth rho {rho}); dotted: 1x and 10x budget")
                ax.legend(fontsize=7, loc="best")
            if row == 2:
                ax.set_xlabel("training wall time [s] (1 CPU thread, shared machine)")
    fig.tight_layout()
    FIGURE.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(FIGURE, dpi=120)
    print(f"\nwrote {FIGURE}")


def bench_env(args) -> None:
    """Time :class:`stlsynth.gym.SpecVectorEnv`: reset + H steps of ``--n`` scenarios
    (median of ``--repeats``) with (a) random raw actions (normal, sd = bound / 3: states
    wander far, where the spec's exp() terms underflow to subnormal floats, the slow case on
    CPUs) and (b) the shipped stlsynth controller in the loop (its forward pass included),
    against the library's own :func:`stlsynth.rollout.simulate_chunks` of that controller
    (the same sampling, bounding and dynamics, without the env's reward and robustness)."""
    torch.set_num_threads(1)
    for problem, (spec, model_path, bound) in PROBLEMS.items():
        rand_s, ctrl_s, lib_s = _bench_problem(spec, model_path, bound, args.n, args.repeats)
        print(f"{problem}: SpecVectorEnv {args.n:,} scenarios x H steps (reset, reward, "
              f"robustness): random actions {rand_s:.3f} s, shipped controller in the loop "
              f"{ctrl_s:.3f} s; simulate_chunks of that controller (no reward, no "
              f"robustness) {lib_s:.3f} s")


def _bench_problem(spec: str, model_path: str, bound: float, n: int, repeats: int):
    from stlsynth.gym import SpecVectorEnv
    from stlsynth.modelfile import load_model
    from stlsynth.rollout import simulate_chunks

    env = SpecVectorEnv(ROOT / spec, n, action_bound=bound)
    trained = load_model(ROOT / model_path)
    gen = torch.Generator().manual_seed(0)
    acts = [torch.randn(n, env.episodes.n_controls, generator=gen) * bound / 3
            for _ in range(env.episodes.horizon)]

    def random_actions(r):
        env.reset(seed=r)
        for a in acts:
            env.step(a)

    def controller(r):
        obs, _ = env.reset(seed=r)
        with torch.no_grad():
            for k in range(env.episodes.horizon):
                obs = env.step(trained.controller(torch.from_numpy(obs[:, :-1]), k))[0]

    def library(r):
        for _ in simulate_chunks(trained.spec, trained.dynamics, trained.controller, n,
                                 seed=r, chunk_size=n):
            pass

    def median_time(fn) -> float:
        times = []
        for r in range(repeats):
            t = time.perf_counter()
            fn(r)
            times.append(time.perf_counter() - t)
        return float(np.median(times))

    return median_time(random_actions), median_time(controller), median_time(library)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run", help="train PPO on one problem and seed, evaluating at budgets")
    r.add_argument("--problem", choices=sorted(PROBLEMS), required=True)
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--budget", type=float, default=None,
                   help="1x wall clock [s] (default: the shipped model's recorded runtime_s)")
    r.add_argument("--budget-model", default=None,
                   help="take the 1x budget from this model file's recorded runtime_s")
    r.add_argument("--multiples", default="0.25,0.5,1",
                   help="evaluate at these multiples of the budget; stop at the last")
    r.add_argument("--robustness-weight", type=float, default=10.0)
    r.add_argument("--action-bound", type=float, default=None)
    r.add_argument("--num-envs", type=int, default=8)
    r.add_argument("--eval-n", type=int, default=100_000)
    r.add_argument("--out", default=None)
    p = sub.add_parser("report", help="evaluate the shipped models; tables and the figure")
    p.add_argument("--eval-n", type=int, default=100_000)
    p.add_argument("--robustness-weight", type=float, default=10.0)
    b = sub.add_parser("bench-env", help="time the vector env on 1e5 scenarios")
    b.add_argument("--n", type=int, default=100_000)
    b.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    if args.cmd == "bench-env":
        bench_env(args)
    elif args.cmd == "run":
        if not math.isfinite(args.robustness_weight):
            raise SystemExit("--robustness-weight must be finite")
        run(args)
    else:
        report(args)


if __name__ == "__main__":
    main()
