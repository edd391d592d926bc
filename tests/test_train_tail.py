"""The default training method (``tail``): its step against a brute-force oracle, the
multiplier through resume, the certification statement against a hand-computed order
statistic, ``--strict`` exit codes, and the regression tests of issue 11's training items
(signals, exit 130, the log, seeds, sizes, a spec the controller cannot influence)."""

from __future__ import annotations

import json
import math
import os
import signal
import threading

import pytest
import torch
from scipy.stats import binom
from typer.testing import CliRunner

from stlsynth.cli import app
from stlsynth.errors import UsageError
from stlsynth.modelfile import load_model
from stlsynth.spec import load_spec, spec_from_text
from stlsynth.train import Problem, make_options, make_step, train
from stlsynth.train.ascent import Clock, initial_iterate, tail_controls
from stlsynth.train.certify import certified_bound, certify
from stlsynth.train.tail import tail_count, tail_mean

SPEC = "specs/unicycle.stl"
FAST = dict(compile=False, batch=20, beta=0.8, val_samples=64, validation_samples=200,
            val_every=10, certify_samples=300, restarts=1)
runner = CliRunner()


@pytest.fixture(scope="module")
def spec():
    return load_spec(SPEC)


# --------------------------------------------------------------------------- the step


def test_tail_mean_is_the_mean_of_the_worst_k():
    J = torch.tensor([0.5, -1.0, 2.0, 0.1, -0.3, 0.9])
    assert tail_count(6, 0.5) == 4  # 6 - ceil(3) + 1: VaR is the 4th largest loss
    assert tail_mean(J, 2).item() == pytest.approx((-1.0 - 0.3) / 2)


@pytest.mark.parametrize("tail_set", ["hinge", "cvar"])
@pytest.mark.parametrize("rho, w0, kappa", [(1.0, 0.5, 0.0), (-100.0, 0.5, 0.0),
                                            (-100.0, 0.0, 0.0), (1.0, 0.5, 0.7),
                                            ("mid", 0.5, 0.0)])
def test_tail_step_matches_a_brute_force_oracle(spec, rho, w0, kappa, tail_set):
    """One sample at a time: its own gradients of perf and J; the k worst J by sorting;
    the ascent direction mean(G_perf) / s_perf + w' * mean over the pushed samples of
    G_J / s_J (``cvar``: the k worst; ``hinge``: those and every J below rho),
    w' = clamp(w + dual_lr (rho - tail) / v_J, 0, cap); then the Adam step. ``rho="mid"``:
    between the batch's k-th and last-but-one J, so hinge pushes more than k, not all."""
    mid = rho == "mid"
    if mid:  # the same batch (same seeds) through a first problem, to place rho
        first = Problem(spec, make_options(spec, **FAST, rho=0.0, seed=4, dtype="float64"))
        x0, p = first.draw(first.opts.batch)
        th, ph = first.initial_flat(0)
        Js = sorted(first.evaluate(first.plain(th), ph, x0, p)[1].tolist())
        k = tail_count(first.opts.batch, first.opts.beta)
        rho = (Js[k] + Js[-2]) / 2
    o = make_options(spec, **FAST, rho=rho, multiplier=w0, dual_lr=0.7, dtype="float64",
                     seed=4, robustness_weight=kappa, tail_set=tail_set)
    prob = Problem(spec, o)
    tr = initial_iterate(prob)
    x0, p = prob.draw(o.batch)
    out = make_step(prob)(tr.theta, tr.phi, tr.m1, tr.v1, tr.m2, tr.v2, tr.w,
                          torch.tensor(1.0, dtype=torch.float64), x0, p, x0[:1],
                          {k: v[:1] for k, v in p.items()})
    perfs, Js, gperf, gJ = [], [], [], []
    for i in range(o.batch):
        th = tr.theta.clone().requires_grad_(True)
        ph = tr.phi.clone().requires_grad_(True)
        perf, J, _ = prob.evaluate(prob.plain(th), ph, x0[i:i + 1],
                                   {k: v[i:i + 1] for k, v in p.items()})
        g = torch.autograd.grad(perf[0], (th, ph), allow_unused=True, retain_graph=True)
        gperf.append(torch.cat([g[0], torch.zeros_like(tr.phi) if g[1] is None else g[1]]))
        gJ.append(torch.cat(torch.autograd.grad(J[0], (th, ph))))
        perfs.append(perf.item())
        Js.append(J.item())
    k = tail_count(o.batch, o.beta)
    worst = sorted(range(o.batch), key=lambda i: Js[i])[:k]
    tail = sum(Js[i] for i in worst) / k
    pushed = (worst if tail_set == "cvar"
              else sorted(set(worst) | {i for i in range(o.batch) if Js[i] < rho}))
    if mid:  # the case where hinge pushes more than the k worst, not all
        assert k < len([i for i in range(o.batch) if Js[i] < rho]) < o.batch
    s_perf, s_J, v_J = prob.scales()
    w = min(max(w0 + o.dual_lr * (rho - tail) / v_J, 0.0), o.multiplier_max)
    d = (torch.stack(gperf).mean(0) / s_perf + w * torch.stack([gJ[i] for i in pushed]).mean(0)
         / s_J + kappa * torch.stack(gJ).mean(0) / s_J)
    m = (1 - o.betas[0]) * d
    v = (1 - o.betas[1]) * d * d
    st = (m / (1 - o.betas[0])) / torch.sqrt(v / (1 - o.betas[1]) + o.eps)
    P = prob.theta_layout.size
    assert bool(out.ok)
    assert out.w.item() == pytest.approx(w, rel=1e-9, abs=1e-12)
    assert out.stat.item() == pytest.approx(tail, rel=1e-9)
    torch.testing.assert_close(out.theta, tr.theta + o.lr * st[:P], rtol=1e-7, atol=1e-9)
    torch.testing.assert_close(out.phi, tr.phi + o.lr * st[P:], rtol=1e-7, atol=1e-9)
    if rho > tail:
        assert w > w0  # below the margin: the multiplier rises
    else:
        assert w < w0 or w == 0.0


@pytest.mark.parametrize("rho", [0.6, 1.0])  # 1 (the ceiling): none feasible, best effort kept
def test_tail_multiplier_through_resume_bit_for_bit(spec, tmp_path, rho):
    kw = dict(FAST, seed=2, restarts=2, restart_iters=6, reset_every=5, dual_lr=2.0,
              rho=rho, robustness_first=False, plan_iters=40, plan_population=32)
    full_log, part_log = tmp_path / "full.jsonl", tmp_path / "part.jsonl"
    full = train(spec, iters=24, log=full_log, log_every=2, **kw)
    ck = tmp_path / "ck.pt"

    def stop_at_14(d):
        if d["iteration"] == 14:
            raise KeyboardInterrupt

    part = train(spec, iters=24, out=ck, progress=stop_at_14, progress_every=2, log=part_log,
                 log_every=2, **kw)
    assert part.interrupted and part.iterations == 14
    state = load_model(ck).extra["train_state"]
    assert state["w"].dtype == torch.float32 and state["w"].dim() == 0
    resumed = train(spec, iters=24, resume=ck, log=part_log, log_every=2)
    assert resumed.metrics["multiplier"] == full.metrics["multiplier"]
    assert resumed.best_iteration == full.best_iteration
    for a, b in zip(full.controller.parameters(), resumed.controller.parameters(), strict=True):
        assert torch.equal(a, b)

    def multipliers(path):
        return [json.loads(x)["multiplier"] for x in path.read_text().splitlines()[1:]]

    assert multipliers(full_log) == multipliers(part_log)
    if rho < 1:
        assert len(set(multipliers(full_log))) > 3  # it moved
    else:
        recs = [json.loads(x) for x in full_log.read_text().splitlines()[1:]]
        # keep-best sees the scheduled validations (every val_every, the last), not the
        # log's extra ones
        recs = [x for x in recs if x["iteration"] % FAST["val_every"] == 0
                or x["iteration"] == 24]
        ok = [x for x in recs if x["val_stat"] >= 0]  # the best effort's order
        want = (max(ok, key=lambda x: x["val_performance"]) if ok
                else max(recs, key=lambda x: x["val_stat"]))
        assert full.best_iteration == want["iteration"]
        assert not full.metrics["certificate"]["feasible_found"]


#: The unicycle asked to end in a 4 cm box: ceiling 0.02, so at the default eta (1 to 2)
#: J is far looser than any margin it can have.
_SMALL_BOX = """
dynamics unicycle
horizon 20
init x in [0.6, 1.4], y in [0.6, 1.4], theta in [2*pi/5, 3*pi/5]
param delta in [-0.01, 0.01]
formula box = abs(x - 5) <= 0.02 & abs(y - 5) <= 0.02
reward -0.01*((x - 5)^2 + (y - 5)^2) over [1, 20]
spec F[10,20] box & G[1,20] x <= 9
"""


def test_escalation_reruns_the_multistart_at_the_scale_eta(tmp_path, monkeypatch):
    """No candidate meets rho and eta is below A / ceiling: a second round of the
    multi-start starts every eta at A / ceiling and adds restarts * restart_iters
    iterations; the first round is the same as without escalation; it resumes bit for bit
    across the escalation; a given lam_init or --no-escalate keeps one round."""
    from stlsynth.cli.cmd_train import _multistart_text
    from stlsynth.semantics.smooth import scale_eta
    from stlsynth.spec import nnf
    from stlsynth.train.problem import Problem

    spec = spec_from_text(_SMALL_BOX, "box.stl")
    starts = []
    real = Problem.initial_flat

    def spy(self, start, plan=False):
        theta, phi = real(self, start, plan)
        lam = [v.item() for k, v in self.phi_layout.views(phi).items() if k.startswith("lam")]
        starts.append((self.escalated_eta, lam))
        return theta, phi

    monkeypatch.setattr(Problem, "initial_flat", spy)
    kw = dict(FAST, seed=1, restarts=2, restart_iters=4, rho=0.01, warm_start="random",
              log_every=2)
    esc = train(spec, iters=16, log=tmp_path / "a.jsonl", **kw)
    eta = scale_eta(nnf.resolve(spec))
    assert eta > 100
    ms = esc.metrics["multistart"]
    assert ms["rounds"] == 2 and esc.iterations == 24
    assert ms["escalation"]["iteration"] == 8 and ms["escalation"]["eta"] == pytest.approx(eta)
    assert ms["continued_round"] in (1, 2)
    round2 = [lam for e, lam in starts if e is not None]
    assert len(round2) == 3  # its two candidates and the step's scales: lambda = sqrt(eta - 1)
    assert all(v == pytest.approx(math.sqrt(eta - 1)) for lam in round2 for v in lam)
    assert f"then 2 more with every eta started at {eta:.3g}" in \
        esc.metrics["certificate"]["statement"]
    assert (f"2 starts met no requirement, so 2 more ran with every eta started at {eta:.3g}"
            in _multistart_text(ms))

    ck = tmp_path / "ck.pt"

    def stop_at_12(d):
        if d["iteration"] == 12:
            raise KeyboardInterrupt

    part = train(spec, iters=16, out=ck, progress=stop_at_12, progress_every=2, **kw)
    assert part.interrupted and part.iterations == 12
    resumed = train(spec, iters=16, resume=ck, log_every=2)  # the same validations
    assert resumed.iterations == 24 and resumed.best_iteration == esc.best_iteration
    for a, b in zip(esc.controller.parameters(), resumed.controller.parameters(), strict=True):
        assert torch.equal(a, b)

    one = train(spec, iters=16, log=tmp_path / "b.jsonl", escalate=False, **kw)
    assert one.metrics["multistart"]["rounds"] == 1 and one.iterations == 16
    assert _multistart_text(one.metrics["multistart"]).startswith("2 starts; continued from")

    def recs(name):
        return [json.loads(x) for x in (tmp_path / name).read_text().splitlines()[1:]]

    first = [(r["iteration"], r["val_J"]) for r in recs("a.jsonl") if r["iteration"] <= 8]
    assert first == [(r["iteration"], r["val_J"]) for r in recs("b.jsonl")
                     if r["iteration"] <= 8]
    given = train(spec, iters=16, lam_init=0.5, **kw)
    assert given.metrics["multistart"]["rounds"] == 1 and given.iterations == 16


def test_until_feasible_escalates_after_its_first_failed_candidate(tmp_path):
    """Under ``until-feasible`` (every candidate costs time in proportion to the horizon) a
    first candidate that misses the requirement at an eta below A / ceiling ends the first
    round: the second begins there, the budget grows by the one candidate run, the
    certificate and the summary say how many starts the first round had, and a run
    interrupted before or after the escalation resumes bit for bit."""
    from stlsynth.cli.cmd_train import _multistart_text

    spec = spec_from_text(_SMALL_BOX, "box.stl")
    kw = dict(FAST, seed=1, restarts=2, restart_iters=4, rho=0.01, warm_start="random",
              multistart="until-feasible", iters=16, val_every=1)  # as the progress stop
    whole = train(spec, **kw)
    ms = whole.metrics["multistart"]
    assert ms["rounds"] == 2 and ms["escalation"]["iteration"] == 4
    assert ms["escalation"]["first_round_starts"] == 1
    assert whole.iterations == 16 + 4  # the refinement as long as without the escalation
    assert _multistart_text(ms).startswith("1 start met no requirement, so 2 more ran")
    cert = whole.metrics["certificate"]
    assert cert["holds"] or "Tried: 1 start(s), then 2 more with every eta" in cert["statement"]
    for at in (3, 6):
        cut = tmp_path / f"cut{at}.pt"

        def stop(d, at=at):
            if d["iteration"] == at:
                raise KeyboardInterrupt

        part = train(spec, out=cut, progress=stop, progress_every=1, **kw)
        assert part.interrupted and part.iterations == at
        more = train(spec, resume=cut)
        assert more.iterations == whole.iterations
        assert more.metrics["multistart"]["escalation"] == ms["escalation"]
        for a, b in zip(whole.controller.parameters(), more.controller.parameters(),
                        strict=True):
            assert torch.equal(a, b)


def test_escalation_needs_no_feasible_candidate_and_an_eta_below_the_scale():
    """The trigger: the kept candidate infeasible and its largest eta below A / ceiling
    (about 184 here); escalate=False never."""
    from stlsynth.semantics.smooth import scale_eta
    from stlsynth.spec import nnf

    spec = spec_from_text(_SMALL_BOX, "box.stl")
    opts = dict(FAST, restarts=2, restart_iters=4, rho=0.01, warm_start="random")
    from stlsynth.train.explore import escalation_eta
    from stlsynth.train.select import Candidate, SearchState

    prob = Problem(spec, make_options(spec, **opts))
    it = initial_iterate(prob)
    eta = scale_eta(nnf.resolve(spec))
    for score, kept, want in (([0.0, -1.0], eta - 1, eta), ([0.0, -1.0], eta + 1, None),
                              ([1.0, -0.5], 2.0, None)):
        search = SearchState(kept=Candidate(score, 0, 1, False, kept, it))
        assert escalation_eta(prob, search) == want
    prob = Problem(spec, make_options(spec, **opts, escalate=False))
    assert escalation_eta(prob, SearchState(kept=Candidate([0.0, -1.0], 0, 1, False, 2.0,
                                                           it))) is None


def test_a_planned_candidate_warms_up_and_drops_the_performance_term(spec):
    """A candidate fitted to a plan: its step size rises linearly over ``plan_warmup``
    steps, and its robustness-first phase weighs the performance by
    ``plan_first_perf_weight``; a random candidate has neither."""
    prob = Problem(spec, make_options(spec, **{**FAST, "plan_warmup": 40,
                                               "plan_first_perf_weight": 0.02}))
    tr, clock = initial_iterate(prob), Clock()
    clock.set_budget(prob.opts)
    tr.planned, tr.lr_base, tr.t = True, 0.2, 10
    c = tail_controls(prob.opts, tr, clock)
    assert c["lr_scale"] == pytest.approx(0.2 * 10 / 40) and c["first_weight"] == 0.02
    tr.t = 41
    assert tail_controls(prob.opts, tr, clock)["lr_scale"] == pytest.approx(0.2)
    tr.planned, tr.lr_base = False, 1.0
    assert tail_controls(prob.opts, tr, clock) == {
        "first": not tr.perf_on, "lr_scale": 1.0, "first_weight": prob.opts.first_perf_weight}
    with pytest.raises(UsageError, match="plan_warmup"):
        make_options(spec, plan_warmup=-1)
    with pytest.raises(UsageError, match="plan_first_perf_weight"):
        make_options(spec, plan_first_perf_weight=-0.1)


def test_the_cosine_waits_for_the_requirement(spec):
    """The step size anneals from the refinement's start, or from the first scheduled
    validation meeting the requirement where that came later; until it has held, the full
    step. A run whose logging adds validations trains to, and returns, the same
    parameters."""
    prob = Problem(spec, make_options(spec, **FAST))
    o, tr = prob.opts, initial_iterate(prob)
    clock = Clock(iteration=60, total=110, refine_start=10)

    def scale(ff):
        clock.first_feasible = ff
        return tail_controls(o, tr, clock)["lr_scale"]

    def cosine(frac):
        return o.lr_final + (1 - o.lr_final) * 0.5 * (1 + math.cos(math.pi * frac))

    assert scale(None) == 1.0  # never met: not annealed
    assert scale(5) == pytest.approx(cosine(50 / 100))  # met before the refinement
    assert scale(60) == 1.0 and scale(35) == pytest.approx(cosine(25 / 75))
    clock.iteration = 110
    assert scale(60) == pytest.approx(o.lr_final)
    # di_reach_avoid meets rho 0.1 after its single start began; the log's extra
    # validations (every iteration) see it before the scheduled ones (every 20) and must
    # move neither the schedule's start nor keep-best
    ra = load_spec("benchmarks/suite/di_reach_avoid.stl")
    kw = dict(FAST, rho=0.1, beta=0.95, batch=100, iters=100, val_every=20, threads=1)
    quiet = train(ra, **kw)
    chatty = train(ra, log_every=1, **kw)
    seen = next(r["iteration"] for r in chatty.history if r["val_stat"] >= 0.1)
    assert seen % 20 != 0  # the log saw the requirement first
    for r in (quiet, chatty):
        assert r.metrics["first_feasible"]["iteration"] % 20 == 0
    assert quiet.best_iteration == chatty.best_iteration
    for a, b in ((quiet.controller, chatty.controller), (quiet.cbf, chatty.cbf)):
        assert all(torch.equal(x, y) for x, y in zip(a.parameters(), b.parameters(),
                                                     strict=True))
    last = train(ra, **kw, keep_best=False), train(ra, log_every=1, **kw, keep_best=False)
    assert all(torch.equal(a, b) for a, b in zip(last[0].controller.parameters(),
                                                 last[1].controller.parameters(), strict=True))


def test_the_compiled_step_cache_tells_seeds_apart(spec):
    """A compiled step holds its problem (input normalisation, the tail step's scales),
    which depend on the seed: another seed in the same process must not reuse it."""
    from stlsynth.train.method import step_key

    a, b, a2 = (Problem(spec, make_options(spec, **{**FAST, "seed": s})) for s in (0, 1, 0))
    assert not torch.equal(a.in_shift, b.in_shift) or a.scales() != b.scales()
    assert step_key(a) != step_key(b) and step_key(a) == step_key(a2)


# --------------------------------------------------------------------------- certification


def test_certified_bound_is_the_hand_computed_order_statistic():
    rob = torch.linspace(-1.0, 1.0, 1000)[torch.randperm(1000, generator=torch.Generator()
                                                          .manual_seed(0))]
    beta, conf = 0.99, 0.95
    # by hand: the largest m with P(Binomial(1000, 0.01) < m) <= 0.05
    m = max(j for j in range(1, 50) if binom.cdf(j - 1, 1000, 0.01) <= 0.05)
    r, rank, n = certified_bound(rob, beta, conf)
    assert (rank, n) == (m, 1000) and m == 5
    assert r == pytest.approx(sorted(rob.tolist())[m - 1])
    r2, rank2, _ = certified_bound(rob[:200], beta, conf)  # below samples_needed (299)
    assert (r2, rank2) == (-math.inf, 0)


@pytest.mark.parametrize("rho, holds", [(-1e6, True), (1.0, False)])
def test_certificate_statement(spec, rho, holds):
    o = make_options(spec, **FAST, rho=rho)
    prob = Problem(spec, o)
    theta, phi = prob.initial_flat(0)
    theta = prob.plain(theta)
    c = certify(prob, theta, phi)
    assert c["holds"] is holds and c["samples"] == 300 and c["seed"] == o.certify_seed
    from stlsynth.sampling import sample_scenarios

    x0, p = sample_scenarios(spec, prob.dynamics, 0, 300, seed=o.certify_seed)
    rob = prob.rob_fn(prob.evaluate(theta, phi, x0, p)[2]).double()
    m = max(j for j in range(1, 300) if binom.cdf(j - 1, 300, 1 - o.beta) <= 0.05)
    assert c["rank"] == m and c["bound"] == pytest.approx(sorted(rob.tolist())[m - 1])
    assert c["below_rho"] == int((rob < rho).sum())
    assert c["statement"].startswith("Certified" if holds else "NOT certified")
    assert holds or c["statement"].endswith("(No trajectory of this formula can have "
                                            "robustness above 1, whatever the controller.)")
    if not holds:
        assert "Tried:" in c["statement"]
        J = prob.evaluate(theta, phi, x0, p)[1].double()
        gap = float((rob - J).mean())
        eta = float(prob.phi_layout.views(phi)["lam"]) ** 2 + 1
        assert (f"averages {gap:.3g} below the exact robustness here, more than rho (eta = "
                f"{eta:.3g})" in c["statement"]) is (gap > rho)
    else:
        assert "averages" not in c["statement"]


def test_normalisation_is_folded_into_the_saved_controller(spec, tmp_path):
    from stlsynth.rollout import rollout
    from stlsynth.sampling import sample_scenarios

    out = tmp_path / "m.pt"
    r = train(spec, iters=5, out=out, **FAST)
    prob = Problem(spec, make_options(spec, **FAST))
    assert prob.in_scale is not None and bool((prob.in_scale != 1).any())
    model = load_model(out)
    x0, p = sample_scenarios(spec, prob.dynamics, 0, 50, seed=9)
    with torch.no_grad():
        traj = rollout(prob.dynamics, model.controller, x0, p, spec.horizon)
        rob = prob.rob_fn(traj)
    # the plain controller in the file, simulated on its own, gives the validated numbers
    theta = prob.theta_layout.flatten(dict(model.controller.named_parameters()))
    phi = prob.phi_layout.flatten(dict(model.cbf.named_parameters()))
    torch.testing.assert_close(prob.rob_fn(prob.evaluate(theta, phi, x0, p)[2]), rob)
    assert r.metrics["E_robustness"] == model.metrics["E_robustness"]


def test_default_certification_size_comes_from_the_order_statistic(spec):
    from stlsynth.risk import samples_needed
    from stlsynth.train.certify import certification_samples

    o = make_options(spec, beta=0.999)
    assert certification_samples(o) == max(10_000, 10 * samples_needed(0.999, 0.95))


@pytest.mark.parametrize("rho, strict, code", [(-1e6, True, 0), (1.0, True, 1),
                                              (1.0, False, 0)])
def test_strict_exit_codes(tmp_path, rho, strict, code):
    out = tmp_path / "m.pt"
    args = ["train", SPEC, "--iters", "3", "--batch", "20", "--beta", "0.8", "--restarts", "1",
            "--validation-samples", "50", "--certify-samples", "300", "--rho", str(rho),
            "--out", str(out), "--json", *(["--strict"] if strict else [])]
    res = runner.invoke(app, args)
    assert res.exit_code == code, res.output
    s = json.loads(res.stdout)
    assert s["requirement_met"] is (rho < 0) and s["certificate"]["holds"] is (rho < 0)
    assert load_model(out).metrics["certificate"]["holds"] is (rho < 0)


def test_cli_options_are_the_dataclass_fields():
    from dataclasses import fields

    from stlsynth.train.options import OPTION_HELP, TrainOptions

    assert set(OPTION_HELP) == {f.name for f in fields(TrainOptions)}
    res = runner.invoke(app, ["train", "--help"], env={"COLUMNS": "200"})
    for f in fields(TrainOptions):
        if f.type != "bool":
            assert f"--{f.name.replace('_', '-')}" in res.stdout, f.name


# --------------------------------------------------------------------------- issue 11


def test_sigterm_is_handled_like_ctrl_c_and_writes_the_model(spec, tmp_path):
    out = tmp_path / "m.pt"

    def progress(d):
        if d["iteration"] == 6:
            os.kill(os.getpid(), signal.SIGTERM)

    before = signal.getsignal(signal.SIGTERM)
    r = train(spec, iters=200, out=out, progress=progress, progress_every=2, **FAST)
    assert r.interrupted and r.iterations in (6, 7)
    assert load_model(out).metrics["interrupted"] is True
    assert signal.getsignal(signal.SIGTERM) is before  # restored


def test_a_signal_during_the_first_step_stops_cleanly_after_it(spec, tmp_path, monkeypatch):
    # SIGINT during torch.compile aborted in C++: the first signal only asks the loop to stop
    import stlsynth.train.loop as L

    real = L.compiled_step

    def slow_compile(prob):
        step, flag = real(prob)

        def first(*args, **kw):
            signal.raise_signal(signal.SIGINT)  # arrives "inside the compiler"
            return step(*args, **kw)
        return first, flag

    monkeypatch.setattr(L, "compiled_step", slow_compile)
    r = train(spec, iters=50, out=tmp_path / "m.pt", **FAST)
    assert r.interrupted and r.iterations == 1


def test_cli_interrupt_exits_130_with_the_model_written(tmp_path, monkeypatch):
    import stlsynth.train.observer as O

    real = O.quick_validate

    def interrupting(prob, val, theta, phi):
        interrupting.calls += 1
        if interrupting.calls >= 2:
            signal.raise_signal(signal.SIGINT)
        return real(prob, val, theta, phi)

    interrupting.calls = 0
    monkeypatch.setattr(O, "quick_validate", interrupting)
    out = tmp_path / "m.pt"
    res = runner.invoke(app, ["train", SPEC, "--rho", "0.3", "--iters", "100", "--batch",
                              "20", "--beta", "0.8", "--val-every", "2", "--restarts", "1",
                              "--validation-samples", "50", "--certify-samples", "300",
                              "--out", str(out), "--json"])
    assert res.exit_code == 130, res.output
    assert load_model(out).metrics["interrupted"] is True


def test_a_failed_run_leaves_an_existing_log_alone(tmp_path):
    log = tmp_path / "old.jsonl"
    log.write_text("precious\n")
    bad = tmp_path / "const.stl"
    bad.write_text(open(SPEC).read().replace(
        "spec (F[1,10] in(E1) | F[1,10] in(E2)) & G[1,20] !in(E3)", "spec x > 0"))
    res = runner.invoke(app, ["train", str(bad), "--rho", "0.3", "--log", str(log), "--out",
                              str(tmp_path / "m.pt")])
    assert res.exit_code == 2
    assert log.read_text() == "precious\n"
    assert not (tmp_path / "m.pt").exists()


@pytest.mark.parametrize("formula", ["true", "1 > 0", "x > 0", "false", "G[0,0] x < 5"])
def test_a_spec_the_controller_cannot_influence_is_refused(spec, formula):
    text = spec.source.replace("spec (F[1,10] in(E1) | F[1,10] in(E2)) & G[1,20] !in(E3)",
                               f"spec {formula}")
    with pytest.raises(UsageError, match="does not depend on the controller"):
        train(spec_from_text(text), iters=2, **FAST)


@pytest.mark.parametrize("args, match", [
    (["--seed", str(2**70)], "--seed must be a whole number from 0 to"),
    (["--validation-samples", "0"], "--validation-samples must be at least 1"),
    (["--hidden", "30000,30000", "--batch", "1000"], "needs about"),
    (["--batch", "50", "--beta", "0.99"], "--batch 50 is too small for --beta 0.99"),
    (["--certify-seed", "0"], "--certify-seed 0 must differ"),
])
def test_bad_training_inputs_exit_2_before_anything_is_written(tmp_path, args, match):
    out = tmp_path / "m.pt"
    out.write_bytes(b"keep me")
    res = runner.invoke(app, ["train", SPEC, "--rho", "0.3", "--out", str(out), "--log",
                              str(tmp_path / "l.jsonl"), *args])
    assert res.exit_code == 2, res.output
    assert match in " ".join(res.output.split()), res.output
    assert "Traceback" not in res.output
    assert out.read_bytes() == b"keep me" and not (tmp_path / "l.jsonl").exists()


def test_signal_handlers_are_not_installed_off_the_main_thread(spec):
    box = {}

    def run():
        box["r"] = train(spec, iters=2, **FAST)

    t = threading.Thread(target=run)
    t.start()
    t.join()
    assert box["r"].iterations == 2


def test_robustness_first_holds_the_multiplier_until_the_tail_is_met(spec, tmp_path):
    log = tmp_path / "l.jsonl"
    r = train(spec, iters=12, rho=1.0, multiplier=2.5, log=log, log_every=3, **FAST)
    assert [json.loads(x)["multiplier"] for x in log.read_text().splitlines()[1:]] == [2.5] * 4
    assert r.metrics["multiplier"] == 2.5
    r = train(spec, iters=12, rho=1.0, multiplier=2.5, robustness_first=False, **FAST)
    assert r.metrics["multiplier"] > 2.5  # without the phase the dual ascent starts at once


@pytest.mark.parametrize("beta, batch", [(0.9, 1000), (0.99, 1000), (0.999, 10000),
                                         (0.9999, 100000)])
def test_default_batch_keeps_ten_scenarios_in_the_tail(spec, beta, batch):
    o = make_options(spec, beta=beta)
    assert o.batch == batch and tail_count(o.batch, beta) >= 10
    assert make_options(spec, beta=beta, method="paper").batch == 60


def test_training_runs_on_one_thread_and_restores_the_count(spec, monkeypatch):
    import stlsynth.train.loop as L

    seen = []
    real = L._pipeline

    def spy(*a, **kw):
        seen.append(torch.get_num_threads())
        return real(*a, **kw)

    monkeypatch.setattr(L, "_pipeline", spy)
    before = torch.get_num_threads()
    train(spec, iters=2, **FAST)
    assert seen == [1] and torch.get_num_threads() == before
    with pytest.raises(UsageError, match="^threads must"):
        make_options(spec, threads=-1)
