"""Training (Algorithm 2): the switching rule, per-sample gradients against an independent
vmap(grad) oracle, a short seeded run, resume == uninterrupted, NaN handling, Ctrl-C,
the Lagrangian baseline, the primal-dual multiplier, logs and option errors. Eager mode
throughout (fast, no compile)."""

from __future__ import annotations

import json
import math

import pytest
import torch
from typer.testing import CliRunner

from stlsynth.cli import app
from stlsynth.errors import TrainingError, UsageError
from stlsynth.modelfile import load_model
from stlsynth.spec import load_spec
from stlsynth.train import (
    FlatLayout,
    Problem,
    make_options,
    make_step,
    switching_rule,
    train,
)
from stlsynth.train.ascent import initial_iterate

SPEC = "specs/unicycle.stl"
FAST = dict(compile=False, batch=12, beta=0.9, val_samples=64, validation_samples=200,
            val_every=10, certify_samples=100)


@pytest.fixture(scope="module")
def spec():
    return load_spec(SPEC)


# --------------------------------------------------------------------------- the rule


@pytest.mark.parametrize("j_now, j_after, rho, branch", [
    (0.1, 0.2, 0.3, 0),    # below the margin, the performance step raises J: take it
    (0.1, 0.1, 0.3, 0),    # ... or keeps it (>=)
    (0.1, 0.05, 0.3, 1),   # below, the performance step lowers J: the STL step
    (0.3, 0.0, 0.3, 1),    # at the margin counts as below (J <= rho)
    (0.31, 0.0, 0.3, 2),   # above the margin: the slow performance step
    (0.9, 5.0, 0.3, 2),
])
def test_switching_rule_branches(j_now, j_after, rho, branch):
    assert int(switching_rule(torch.tensor(j_now), torch.tensor(j_after), rho)) == branch


def _setup(spec, **kw):
    prob = Problem(spec, make_options(spec, **{**FAST, "method": "paper", **kw}))
    tr = initial_iterate(prob)
    x0, p = prob.draw(prob.opts.batch)
    xd, pd = prob.draw(1)
    return prob, tr, x0, p, xd, pd


def _oracle_grads(prob, theta, phi, x0, p):
    """Per-sample gradients by torch.func.vmap(grad) over single-sample functions."""
    P = prob.theta_layout.size

    def one(th, ph, x, pp, which):
        perf, J, _ = prob.evaluate(th[None], ph[None], x[None], {k: v[None] for k, v in
                                                                 pp.items()})
        return (perf if which == 0 else J)[0]

    g_perf = torch.func.vmap(torch.func.grad(lambda t, f, x, pp: one(t, f, x, pp, 0)),
                             in_dims=(None, None, 0, 0))(theta, phi, x0, p)
    g_stl = torch.func.vmap(torch.func.grad(lambda t, f, x, pp: one(t, f, x, pp, 1),
                                            argnums=(0, 1)), in_dims=(None, None, 0, 0))(
        theta, phi, x0, p)
    assert g_perf.shape == (x0.shape[0], P)
    return g_perf, torch.cat(g_stl, 1)


def _adam(d, t, o, betas):
    b1, b2 = betas
    m = (1 - b1) * d
    v = (1 - b2) * d * d
    if o.bias_correction:
        return (m / (1 - b1 ** t)) / torch.sqrt(v / (1 - b2 ** t) + o.eps)
    return m / torch.sqrt(v + o.eps)


@pytest.mark.parametrize("grad_perf, grad_stl, rho, expect", [
    ("max", "max", -1e9, {2}),                  # always above the margin: slow step
    ("mean", "violators", -1e9, {2}),
    ("max", "max", 1.0, {0, 1}),                # at the ceiling: perf or STL step
    ("mean", "mean", 1.0, {0, 1}),
])
def test_step_takes_the_candidate_of_its_branch(spec, grad_perf, grad_stl, rho, expect):
    prob, tr, x0, p, xd, pd = _setup(spec, grad_perf=grad_perf, grad_stl=grad_stl, rho=rho,
                                     decide="sample", tau=7.0, lr=0.03, lr_stl=0.02,
                                     cbf_every_step=False)
    o = prob.opts
    P = prob.theta_layout.size
    out = make_step(prob)(tr.theta, tr.phi, tr.m1, tr.v1, tr.m2, tr.v2, tr.w,
                          torch.tensor(1.0), x0, p, xd, pd)
    theta, phi, branch = out[0], out[1], int(out[7])
    assert bool(out[8]) and branch in expect
    G1, G2 = _oracle_grads(prob, tr.theta, tr.phi, x0, p)
    J = prob.evaluate(tr.theta[None].expand(len(x0), -1), tr.phi[None].expand(len(x0), -1),
                      x0, p)[1]

    def reduce(G, how):
        if how == "max":
            return G[G.norm(dim=1).argmax()]
        if how == "mean":
            return G.mean(0)
        mask = (J < rho).to(G.dtype)
        return (G * mask[:, None]).sum(0) / mask.sum().clamp_min(1)

    st1 = _adam(reduce(G1, grad_perf), 1.0, o, o.betas)
    st2 = _adam(reduce(G2, grad_stl), 1.0, o, o.betas)
    cand = {0: (tr.theta + o.lr * st1, tr.phi),
            1: (tr.theta + o.lr_stl * st2[:P], tr.phi + o.lr_stl * st2[P:]),
            2: (tr.theta + o.lr / o.tau * st1, tr.phi)}
    want_theta, want_phi = cand[branch]
    torch.testing.assert_close(theta, want_theta, rtol=1e-4, atol=1e-6)
    torch.testing.assert_close(phi, want_phi, rtol=1e-4, atol=1e-6)
    if branch in (0, 1):  # the branch agrees with J on the decision sample before / after
        def j_at(th):
            return prob.evaluate(th[None], tr.phi[None], xd, pd)[1][0]
        assert (j_at(cand[0][0]) >= j_at(tr.theta)) == (branch == 0)


def test_cbf_every_step_moves_phi_in_the_slow_branch(spec):
    prob, tr, x0, p, xd, pd = _setup(spec, rho=-1e9, cbf_every_step=True, grad_stl="mean")
    out = make_step(prob)(tr.theta, tr.phi, tr.m1, tr.v1, tr.m2, tr.v2, tr.w,
                          torch.tensor(1.0), x0, p, xd, pd)
    assert int(out[7]) == 2
    assert not torch.equal(out[1], tr.phi)


def test_flat_layout_round_trip():
    named = {"a": torch.arange(6.0).reshape(2, 3), "b": torch.tensor(7.0), "c": torch.ones(4)}
    lay = FlatLayout.of(named)
    flat = lay.flatten(named)
    assert flat.shape == (11,)
    back = lay.views(flat)
    for k, v in named.items():
        assert torch.equal(back[k], v)
    batched = lay.views(flat.expand(5, -1))
    assert batched["a"].shape == (5, 2, 3) and batched["b"].shape == (5,)


# --------------------------------------------------------------------------- runs


def test_short_run_raises_smooth_robustness_above_rho(spec):
    rho = 0.3
    prob = Problem(spec, make_options(spec, **FAST, seed=0))
    x0, p = prob.draw(200)
    n = len(x0)
    th = prob.theta_layout.flatten(dict(prob.controller.named_parameters()))
    ph = prob.phi_layout.flatten(dict(prob.cbf.named_parameters()))
    J0 = prob.evaluate(th.expand(n, -1), ph.expand(n, -1), x0, p)[1].mean().item()
    assert J0 < rho  # the random start violates the margin
    r = train(spec, iters=200, rho=rho, seed=0, method="paper", **FAST)
    assert r.metrics["E_J"] >= rho
    assert r.metrics["E_robustness"] >= r.metrics["E_J"] - 1e-6  # J is a lower bound
    assert r.metrics["satisfied"] > 0.95
    assert sum(r.branches.values()) == 200


@pytest.mark.parametrize("extra", [dict(method="paper", reset_every=15, restarts=1),
                                   dict(method="paper", reset_every=4, restarts=3,
                                        restart_iters=6),
                                   dict(method="primal-dual", dual_lr=3.0, reset_every=4,
                                        restarts=3, restart_iters=6)])
def test_resume_equals_uninterrupted(spec, tmp_path, extra):
    kw = dict(FAST, seed=3, **extra)
    full = train(spec, iters=40, **kw)
    ck = tmp_path / "ck.pt"
    first = train(spec, iters=20, checkpoint=ck, checkpoint_every=20, **kw)
    assert first.iterations == 20
    resumed = train(spec, iters=40, resume=ck, out=tmp_path / "m.pt")
    assert resumed.iterations == 40 and resumed.best_iteration == full.best_iteration
    for a, b in zip(full.controller.parameters(), resumed.controller.parameters(), strict=True):
        assert torch.equal(a, b)
    for a, b in zip(full.cbf.parameters(), resumed.cbf.parameters(), strict=True):
        assert torch.equal(a, b)
    assert resumed.branches == full.branches
    assert resumed.metrics["E_performance"] == full.metrics["E_performance"]


def test_resume_refuses_a_plain_model_and_another_spec(spec, tmp_path):
    out = tmp_path / "m.pt"
    train(spec, iters=3, out=out, **FAST)
    with pytest.raises(Exception, match="without training state"):
        train(spec, resume=out)
    ck = tmp_path / "ck.pt"
    train(spec, iters=4, checkpoint=ck, checkpoint_every=2, **FAST)
    other = load_spec("specs/quadrotor.stl")
    with pytest.raises(UsageError, match="different spec"):
        train(other, resume=ck)


def test_nan_stops_and_keeps_the_last_good_model(spec, tmp_path, monkeypatch):
    import stlsynth.train.problem as T

    real = T.performance
    calls = {"n": 0}

    def poisoned(s):
        f = real(s)

        def perf(traj):
            calls["n"] += 1
            v = f(traj)
            return v * float("nan") if calls["n"] > 12 else v
        return perf

    monkeypatch.setattr(T, "performance", poisoned)
    out = tmp_path / "m.pt"
    with pytest.raises(TrainingError, match="NaN or infinite") as info:
        train(spec, iters=50, out=out, keep_best=False, **{**FAST, "val_every": 1000})
    assert "last good model" in info.value.message
    assert "Lower lr / lr_stl, use dtype=float64" in info.value.message
    assert "Lower --lr / --lr-stl, use --dtype float64" in info.value.render_cli()
    model = load_model(out)
    for p in model.controller.parameters():
        assert torch.isfinite(p).all()
    assert model.metrics["stopped"] == "non-finite"
    assert 1 <= model.extra["iterations"] < 50


def test_ctrl_c_writes_a_usable_resumable_model(spec, tmp_path):
    out = tmp_path / "m.pt"

    def progress(d):
        if d["iteration"] >= 10:
            raise KeyboardInterrupt

    r = train(spec, iters=100, out=out, progress=progress, progress_every=5, **FAST)
    assert r.interrupted and r.iterations == 10
    model = load_model(out)
    assert model.metrics["interrupted"] is True
    more = train(spec, iters=12, resume=out)
    assert more.iterations == 12


def test_multistart_continues_the_best_candidate(spec, monkeypatch):
    import stlsynth.train.loop as T

    seen = []
    real = T.select

    def spy(search):
        it = real(search)  # after the last candidate: the best one's parameters
        seen.append((search.kept, torch.equal(it.theta, search.kept.iterate.theta)))
        return it

    monkeypatch.setattr(T, "select", spy)
    r = train(spec, iters=12, restarts=2, restart_iters=5, **FAST)
    (cand, same), = seen
    assert same and cand.start in (0, 1) and r.iterations == 12


def test_lagrangian_runs(spec):
    r = train(spec, iters=30, method="lagrangian", multiplier=5.0, **FAST)
    assert r.branches == {"perf": 0, "stl": 0, "slow": 0, "lagrangian": 30}
    assert math.isfinite(r.metrics["E_performance"])
    assert r.best_iteration == 30  # no keep-best for the baseline


@pytest.mark.parametrize("delta, want", [(1.0, 3.5), (0.25, 3.125), (-1.0, 2.5),
                                         (-100.0, 0.0)])
def test_primal_dual_step_moves_the_multiplier_by_the_margin(spec, delta, want):
    """w rises while the statistic is below rho, falls when above, never below 0; the primal
    step is the Lagrangian's with the current w (before the dual update)."""
    kw = dict(method="primal-dual", multiplier=3.0, dual_lr=0.5, seed=5, dtype="float64")
    prob, tr, x0, p, xd, pd = _setup(spec, **kw)
    n = len(x0)
    J = prob.evaluate(tr.theta[None].expand(n, -1), tr.phi[None].expand(n, -1), x0, p)[1]
    stat = torch.quantile(J, prob.opts.quantile).item()
    prob, tr, x0, p, xd, pd = _setup(spec, rho=stat + delta, **kw)
    assert tr.w.item() == 3.0
    out = make_step(prob)(tr.theta, tr.phi, tr.m1, tr.v1, tr.m2, tr.v2, tr.w,
                          torch.tensor(1.0), x0, p, xd, pd)
    assert bool(out[8]) and int(out[7]) == 0
    assert out[6].item() == pytest.approx(want, abs=1e-5)
    o, P = prob.opts, prob.theta_layout.size
    G1, G2 = _oracle_grads(prob, tr.theta, tr.phi, x0, p)
    st = _adam(torch.cat([G1.mean(0), G1.new_zeros(G2.shape[1] - P)]) + 3.0 * G2.mean(0),
               1.0, o, o.betas)
    torch.testing.assert_close(out[0], tr.theta + o.lr * st[:P], rtol=1e-4, atol=1e-6)
    torch.testing.assert_close(out[1], tr.phi + o.lr * st[P:], rtol=1e-4, atol=1e-6)


def test_primal_dual_runs_logs_the_multiplier_and_keeps_best(spec, tmp_path):
    jl = tmp_path / "log.jsonl"
    r = train(spec, iters=30, method="primal-dual", rho=0.3, dual_lr=2.0, restarts=1,
              log=jl, log_every=5, **FAST)
    assert r.branches == {"perf": 0, "stl": 0, "slow": 0, "primal-dual": 30}
    w = [x["multiplier"] for x in map(json.loads, jl.read_text().splitlines()[1:])]
    assert len(w) == 6 and all(x >= 0 for x in w) and w[0] > 10.0  # starts below the margin
    # keep-best (or, with no feasible iterate, its best effort) returns a validated iterate:
    # every val_every = 10 and every log record (5) validates
    assert r.best_iteration % 5 == 0 and r.best_iteration > 0
    assert r.options["multiplier"] is None and r.options["dual_lr"] == 2.0


def test_no_feasible_iterate_returns_the_best_effort(spec, tmp_path):
    # rho = 50 is out of reach: keep-best returns the best effort, not the last iterate:
    # the best validation performance among the iterates whose validated statistic (the
    # certified bound on the validation set) is >= 0, else the highest statistic. The
    # unmet statement names it.
    jl = tmp_path / "log.jsonl"
    r = train(spec, iters=60, rho=1.0, restarts=1, lr=0.3, log=jl, log_every=10, **FAST)
    recs = [json.loads(x) for x in jl.read_text().splitlines()[1:]]
    ok = [x for x in recs if x["val_stat"] >= 0]
    want = (max(ok, key=lambda x: x["val_performance"]) if ok
            else max(recs, key=lambda x: x["val_stat"]))
    assert r.best_iteration == want["iteration"]
    cert = r.metrics["certificate"]
    assert not cert["holds"] and not cert["feasible_found"]
    assert f"best effort there (iteration {r.best_iteration}:" in cert["statement"]
    last = train(spec, iters=60, rho=1.0, restarts=1, lr=0.3, keep_best=False, **FAST)
    assert last.best_iteration == 60


def test_paper_preset_sets_the_authors_settings(spec):
    o = make_options(spec, "paper")
    assert (o.method, o.lr, o.tau, o.batch, o.grad_perf, o.decide, o.bias_correction) == \
        ("paper", 0.1, 100.0, 60, "max", "sample", False)
    assert make_options(spec).method == "tail"  # the default
    q = make_options(load_spec("specs/quadrotor.stl"), "paper", tau=10.0)
    assert (q.lr, q.batch, q.betas_stl, q.reset_every, q.tau) == (0.01, 20, (0.5, 0.5), 400, 10.0)


def test_moment_reset_defaults_per_method_and_is_wired(spec):
    """``tail`` never resets Adam's moments by default (the first step after a reset is a
    full-lr sign step, docs/training.md); the per-sample methods keep the paper's 1000. A
    reset every 3 iterations changes training from iteration 4 on, not before."""
    assert make_options(spec).reset_every == 0
    for m in ("paper", "lagrangian", "primal-dual"):
        assert make_options(spec, method=m).reset_every == 1000
    kw = dict(method="tail", batch=20, beta=0.8, val_samples=32, validation_samples=64,
              val_every=100, certify_samples=100, restarts=1, seed=3, keep_best=False,
              compile=False)

    def theta(iters, reset):
        r = train(spec, iters=iters, reset_every=reset, **kw)
        return torch.cat([q.detach().flatten() for q in r.controller.parameters()])

    assert torch.equal(theta(3, 3), theta(3, 0))
    assert not torch.equal(theta(5, 3), theta(5, 0))


def test_logs_jsonl_and_csv(spec, tmp_path):
    from stlsynth.plots.training import plot_training, read_log

    jl = tmp_path / "log.jsonl"
    r = train(spec, iters=20, log=jl, log_every=5, method="paper", **FAST)
    header, recs = read_log(jl)
    assert [x["iteration"] for x in recs] == [5, 10, 15, 20]
    names = {d["name"] for d in header["cbf_params"]}
    assert set(recs[0]["params"]) == names and "beta1_F" in names
    assert all(x["branch"] in ("perf", "stl", "slow") for x in recs)
    assert len(r.history) == 4
    paths = plot_training(recs, tmp_path / "plots", header)
    assert [p.name for p in paths] == ["tradeoff.png", "betas.png"]
    assert all(p.stat().st_size > 1000 for p in paths)
    cv = tmp_path / "log.csv"
    train(spec, iters=10, log=cv, log_every=5, **FAST)
    lines = cv.read_text().splitlines()
    assert len(lines) == 3 and "beta1_F[6]" in lines[0].split(",")


@pytest.mark.parametrize("kw, match", [
    (dict(method="newton"), 'Invalid method "newton"'),
    (dict(decide="median"), "Must be one of"),
    (dict(rho=float("nan")), "^rho must"),
    (dict(tau=0.5), "^tau must"),
    (dict(lr=-1.0), "^lr must"),
    (dict(betas=(0.9, 1.0)), "^betas must"),
    (dict(quantile=1.5), "^quantile must"),
    (dict(method="primal-dual", dual_lr=-1.0), "^dual_lr must"),
    (dict(method="primal-dual", multiplier=20.0, multiplier_max=5.0), "^multiplier_max must"),
    (dict(learning_rate=0.1), 'Did you mean "lr_stl"|Unknown training option'),
])
def test_bad_options_raise_usage_errors(spec, kw, match):
    with pytest.raises(UsageError, match=match) as info:
        make_options(spec, **kw)
    assert "--" not in info.value.message  # the library names keywords, not CLI flags


def test_unknown_preset(spec):
    with pytest.raises(UsageError, match="Unknown preset"):
        make_options(spec, "papr")


# --------------------------------------------------------------------------- CLI

runner = CliRunner()


@pytest.mark.parametrize("args, match", [
    (["--rho", "nan"], "--rho"),
    (["--method", "sgd"], 'Invalid --method "sgd"'),
    (["--betas", "0.9"], "two decay rates"),
    (["--preset", "fast"], "Unknown preset"),
    (["--grad-perf", "median"], 'Invalid --grad-perf "median"'),
    (["--log", "x.txt"], ".jsonl or .csv"),
])
def test_cli_errors_exit_2(args, match, tmp_path):
    res = runner.invoke(app, ["train", SPEC, "--rho", "0.3", "--iters", "2", "--no-compile",
                              "--out", str(tmp_path / "m.pt"), *args])
    assert res.exit_code == 2, res.output
    assert match in res.output
    assert "Traceback" not in res.output


@pytest.mark.parametrize("flag, what", [("--log", "a training log"),
                                        ("--out", "a model file"),
                                        ("--checkpoint", "a checkpoint")])
def test_unwritable_output_paths_are_refused_before_training(flag, what, tmp_path,
                                                             monkeypatch):
    # --log /proc/l.jsonl was an internal error (FileNotFoundError), after the compile
    import stlsynth.train.loop as L

    def no_training(*a, **k):
        raise AssertionError("training started before the output paths were checked")

    monkeypatch.setattr(L, "_pipeline", no_training)
    name = "l.jsonl" if flag == "--log" else "m.pt"
    res = runner.invoke(app, ["train", SPEC, "--rho", "0.3", "--iters", "2", "--no-compile",
                              flag, str(tmp_path / "missing" / name)])
    assert res.exit_code == 2, res.output
    assert f"Cannot write {what}" in res.output and "does not exist" in res.output


def test_cli_missing_spec_exits_2(tmp_path):
    res = runner.invoke(app, ["train", str(tmp_path / "nope.stl")])
    assert res.exit_code == 2 and "not found" in res.output


def test_cli_json_summary(tmp_path):
    out = tmp_path / "m.pt"
    res = runner.invoke(app, ["train", SPEC, "--rho", "0.3", "--iters", "5", "--batch", "8",
                              "--beta", "0.8",
                              "--validation-samples", "50", "--certify-samples", "100",
                              "--out", str(out), "--json",
                              "--plot", str(tmp_path / "figs")])
    assert res.exit_code == 0, res.output
    s = json.loads(res.stdout)
    assert s["iterations"] == 5 and s["out"] == str(out)
    assert set(s["metrics"]) >= {"E_performance", "E_J", "E_robustness", "satisfied",
                                 "runtime_s", "iterations"}
    assert load_model(out).metrics["iterations"] == 5
    assert (tmp_path / "figs" / "tradeoff.png").exists()


def test_cli_accepts_primal_dual(tmp_path):
    out = tmp_path / "m.pt"
    res = runner.invoke(app, ["train", SPEC, "--rho", "0.3", "--iters", "4", "--batch", "8",
                              "--no-compile",
                              "--validation-samples", "50", "--out", str(out), "--json",
                              "--method", "primal-dual", "--multiplier", "4",
                              "--dual-lr", "0.5", "--multiplier-max", "50"])
    assert res.exit_code == 0, res.output
    s = json.loads(res.stdout)
    assert s["branches"]["primal-dual"] == 4
    assert (s["options"]["method"], s["options"]["multiplier"], s["options"]["dual_lr"],
            s["options"]["multiplier_max"]) == ("primal-dual", 4.0, 0.5, 50.0)
