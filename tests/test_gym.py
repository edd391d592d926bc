"""stlsynth.gym: the Gymnasium environments (single and vectorised) over a control spec."""

from __future__ import annotations

import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

gymnasium = pytest.importorskip("gymnasium")

from gymnasium.utils.env_checker import check_env  # noqa: E402

import stlsynth.gym as sg  # noqa: E402
from stlsynth.errors import UsageError  # noqa: E402
from stlsynth.modelfile import load_model  # noqa: E402
from stlsynth.rollout import rollout  # noqa: E402
from stlsynth.semantics.exact import exact_robustness  # noqa: E402
from stlsynth.semantics.reward import performance  # noqa: E402
from stlsynth.spec import load_spec  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
UNI = ROOT / "specs" / "unicycle.stl"
QUAD = ROOT / "specs" / "quadrotor.stl"


@pytest.mark.parametrize("spec", [UNI, QUAD], ids=["unicycle", "quadrotor"])
def test_check_env_passes(spec):
    env = sg.SpecEnv(spec)
    with warnings.catch_warnings():  # unbounded state and a raw (not [-1, 1]) action Box
        warnings.simplefilter("ignore", UserWarning)
        check_env(env)
    n = len(load_spec(spec).states)
    assert env.observation_space.shape == (n + 1,)
    assert env.action_space.shape == (env.episodes.n_controls,)


def test_registered_id_takes_the_spec_path():
    env = gymnasium.make(sg.ENV_ID, spec=str(UNI), robustness_weight=5.0)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (4,) and obs.dtype == np.float32 and obs[-1] == 0.0
    assert env.unwrapped.episodes.robustness_weight == 5.0
    vec = gymnasium.make_vec(sg.ENV_ID, num_envs=6, vectorization_mode="vector_entry_point",
                             spec=str(UNI))
    assert isinstance(vec, sg.SpecVectorEnv) and vec.reset(seed=0)[0].shape == (6, 4)


def _episode(env, seed, actions):
    obs, _ = env.reset(seed=seed)
    rewards, steps = [], [obs]
    for a in actions:
        obs, r, term, trunc, info = env.step(a)
        rewards.append(r)
        steps.append(obs)
    return np.array(steps), np.array(rewards), term, trunc, info


def test_episode_is_the_horizon_and_the_return_is_perf_plus_weighted_robustness():
    env = sg.SpecEnv(UNI, robustness_weight=7.0)
    acts = np.random.default_rng(0).uniform(-3, 3, (20, 2)).astype(np.float32)
    obs, rewards, term, trunc, info = _episode(env, 3, acts)
    assert term and not trunc and set(info) == {"robustness", "performance", "satisfied"}
    assert np.allclose(obs[:, -1], np.arange(21) / 20)
    traj = env.episodes.traj
    assert np.allclose(obs[:, :3], traj[0].numpy())
    spec = env.stl_spec
    rob = float(exact_robustness(spec)(traj)[0])
    perf = float(performance(spec)(traj)[0])
    assert info["robustness"] == pytest.approx(rob) and info["performance"] == pytest.approx(perf)
    assert info["satisfied"] == (rob >= 0)
    assert rewards.sum() == pytest.approx(perf + 7.0 * rob, rel=1e-5, abs=1e-5)
    x, y = traj[0, 20, :2].tolist()
    last = 10 * 0.9**20 * np.exp(-((x - 8) ** 2 + (y - 8) ** 2) / 36)
    assert rewards[-1] == pytest.approx(7.0 * rob + last, rel=1e-4)
    with pytest.raises(UsageError, match="reset"):
        env.step(acts[0])


def test_reset_is_seeded_and_draws_from_the_spec_sets():
    env = sg.SpecEnv(UNI)
    acts = np.zeros((20, 2), dtype=np.float32)
    a = _episode(env, 11, acts)
    b = _episode(env, 11, acts)
    c = _episode(env, 12, acts)
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
    assert not np.array_equal(a[0][0], c[0][0])
    starts = np.array([env.reset()[0] for _ in range(200)])  # unseeded: continues np_random
    assert len(np.unique(starts[:, 0])) == 200
    assert starts[:, :2].min() >= 0.6 and starts[:, :2].max() <= 1.4
    assert starts[:, 2].min() >= 2 * np.pi / 5 - 1e-6 and starts[:, 2].max() <= 3 * np.pi / 5 + 1e-6
    delta = env.episodes.params["delta"]
    assert delta.shape == (1,) and -0.01 <= float(delta[0]) <= 0.01


def test_vector_env_reproduces_the_library_rollout_of_a_trained_controller():
    model = load_model(ROOT / "models" / "unicycle_rho0.3_paper.pt")
    vec = sg.SpecVectorEnv(UNI, 257)
    obs, _ = vec.reset(seed=5)
    x0 = vec.episodes.x.clone()
    params = {k: v.clone() for k, v in vec.episodes.params.items()}
    for k in range(20):
        with torch.no_grad():
            raw = model.controller(torch.from_numpy(obs[:, :-1]), k)
        obs, rew, term, trunc, infos = vec.step(raw)
        assert term.all() == (k == 19) and not trunc.any()
    with torch.no_grad():
        ref = rollout(model.dynamics, model.controller, x0, params, 20)
    assert torch.equal(vec.episodes.traj, ref)
    rob = exact_robustness(model.spec)(ref).numpy()
    assert np.allclose(infos["robustness"], rob) and infos["_robustness"].all()
    assert np.array_equal(infos["satisfied"], rob >= 0)
    assert np.allclose(infos["performance"], performance(model.spec)(ref).numpy())
    assert rob.mean() > 0.3  # a trained controller: the env is not silently another problem
    # NEXT_STEP autoreset: fresh scenarios, reward 0, actions ignored
    obs2, rew2, term2, _, _ = vec.step(np.full((257, 2), np.nan))
    assert not term2.any() and not rew2.any() and np.all(obs2[:, -1] == 0)
    assert not np.allclose(obs2[:, :3], x0.numpy())


def test_vector_env_of_one_matches_the_single_env():
    single, vec = sg.SpecEnv(QUAD), sg.SpecVectorEnv(QUAD, 1)
    acts = np.random.default_rng(1).normal(0, 10, (20, 3)).astype(np.float32)
    a = _episode(single, 4, acts)
    b = _episode(vec, 4, acts[:, None, :])
    assert np.allclose(a[0], b[0][:, 0]) and np.allclose(a[1], b[1][:, 0], atol=1e-6)


def test_bad_inputs_are_named():
    vec = sg.SpecVectorEnv(UNI, 4)
    with pytest.raises(UsageError, match="reset"):
        vec.step(np.zeros((4, 2)))
    vec.reset(seed=0)
    with pytest.raises(UsageError, match=r"\[4, 2\]"):
        vec.step(np.zeros((4, 3)))
    with pytest.raises(UsageError, match="NaN"):
        vec.step(np.full((4, 2), np.inf))
    with pytest.raises(UsageError, match="num_envs"):
        sg.SpecVectorEnv(UNI, 0)
    with pytest.raises(UsageError, match="robustness_weight"):
        sg.SpecEnv(UNI, robustness_weight=float("nan"))
    with pytest.raises(UsageError, match="action_bound"):
        sg.SpecEnv(UNI, action_bound=0)
    with pytest.raises(UsageError, match="signals"):
        sg.SpecEnv(ROOT / "specs" / "monitor_example.stl")


def _python(code: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          cwd=ROOT, timeout=120)


def test_import_stlsynth_does_not_import_gymnasium():
    res = _python("import sys, stlsynth, stlsynth.cli; "
                  "print('gymnasium' in sys.modules, 'stlsynth.gym' in sys.modules)")
    assert res.returncode == 0, res.stderr
    assert res.stdout.split() == ["False", "False"]


def test_missing_gymnasium_names_the_extra():
    res = _python("import sys; sys.modules['gymnasium'] = None\n"
                  "try:\n    import stlsynth.gym\nexcept ImportError as e:\n    print(e)")
    assert res.returncode == 0, res.stderr
    assert "pip install 'stlsynth[gym]'" in res.stdout


def test_reward_window_from_step_zero_counts_the_initial_state():
    from stlsynth.semantics.reward import step_reward
    from stlsynth.spec import spec_from_text

    text = UNI.read_text().replace("over [1, 20]", "over [0, 20]")
    spec = spec_from_text(text, str(UNI), UNI.parent)
    env = sg.SpecEnv(spec, robustness_weight=0.0)
    _, rewards, _, _, info = _episode(env, 2, np.ones((20, 2), dtype=np.float32))
    assert rewards.sum() == pytest.approx(info["performance"], rel=1e-5)
    traj = env.episodes.traj
    term = step_reward(spec)
    assert rewards[0] == pytest.approx(float(term(traj[:, 0], 0)[0] + term(traj[:, 1], 1)[0]))
    assert float(step_reward(load_spec(UNI))(traj[:, 0], 0)[0]) == 0.0
    with pytest.raises(UsageError, match="columns"):
        term(traj[:, 0, :2], 1)
