"""The smooth CBF: soundness (Lemmas 1-2), limits, gradients, numerics, parameters."""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from stlsynth.errors import UsageError
from stlsynth.semantics import nnf
from stlsynth.semantics.exact import exact_robustness
from stlsynth.semantics.layout import cbf_layout
from stlsynth.semantics.smooth import SmoothCBF
from stlsynth.spec import ast
from stlsynth.spec.model import WEIGHT_FORMS
from tests import oracle
from tests.semantics_cases import STRATEGY_REGIONS, X, Y, num, unicycle_spec
from tests.strategies import STATES, atoms, formulas, intervals

FORMS = list(WEIGHT_FORMS)
SHARP_FORMS = [f for f, info in WEIGHT_FORMS.items() if info.sharpness]
SETTINGS = settings(max_examples=150, deadline=None,
                    suppress_health_check=[HealthCheck.too_slow])


def _cbf(f, **kw) -> SmoothCBF:
    """The CBF of a bare formula in float64; the paper's eq. (5) unless ``weights`` says."""
    kw.setdefault("weights", "squared")
    return SmoothCBF(f, states=STATES, regions=STRATEGY_REGIONS, **kw).double()


def _traj(draw, steps: int, n: int = 3, scale: float = 3.0) -> torch.Tensor:
    vals = draw(st.lists(st.floats(-scale, scale, allow_nan=False), min_size=n * steps * 2,
                         max_size=n * steps * 2))
    return torch.tensor(vals, dtype=torch.float64).reshape(n, steps, 2)


def _random_params(draw, cbf: SmoothCBF) -> dict[str, torch.Tensor]:
    out = {}
    for s in cbf.slots:
        if s.kind == "lambda":
            out[s.name] = torch.tensor(draw(st.floats(0.05, 30.0)) * draw(st.sampled_from([-1, 1])),
                                       dtype=torch.float64)
        elif s.kind == "sharpness":   # k = softplus(kappa) from about 0.05 to 30
            out[s.name] = torch.tensor(draw(st.floats(-3.0, 30.0)), dtype=torch.float64)
        else:
            vals = draw(st.lists(st.one_of(st.just(0.0), st.floats(-4, 4)), min_size=s.size,
                                 max_size=s.size))
            out[s.name] = torch.tensor(vals, dtype=torch.float64)
    return out


@SETTINGS
@given(f=formulas(max_leaves=6, with_bool=True), form=st.sampled_from(FORMS),
       per_op=st.booleans(), extra=st.integers(0, 2), data=st.data())
def test_smooth_never_exceeds_exact(f, form, per_op, extra, data):
    cbf = _cbf(f, weights=form, per_operator_lambda=per_op)
    traj = _traj(data.draw, cbf.horizon + 1 + extra)
    params = _random_params(data.draw, cbf)
    smooth = cbf(traj, params)
    exact = exact_robustness(f, states=STATES, regions=STRATEGY_REGIONS)(traj)
    assert not torch.isnan(smooth).any()
    slack = 1e-9 * (1 + exact.abs().nan_to_num(posinf=0.0))
    assert (smooth <= exact + slack).all(), (smooth, exact)


@SETTINGS
@given(f=formulas(max_leaves=6), form=st.sampled_from(FORMS),
       per_op=st.booleans(), data=st.data())
def test_batched_matches_the_algorithm_1_oracle(f, form, per_op, data):
    cbf = _cbf(f, weights=form, per_operator_lambda=per_op)
    traj = _traj(data.draw, cbf.horizon + 1, n=2)
    params = _random_params(data.draw, cbf)
    got = cbf(traj, params).tolist()
    lam_of = {s.path: s.name for s in cbf.slots if s.kind == "lambda" and s.path is not None}
    beta_of = {s.path: s.name for s in cbf.slots if s.kind == "beta"}
    k_of = {s.path: s.name for s in cbf.slots if s.kind == "sharpness"}
    plain = {n: v.tolist() for n, v in params.items()}
    for i, trace in enumerate(traj.tolist()):
        want = oracle.smooth_robustness(cbf.node, trace, 0, STATES, plain, lam_of, beta_of, form,
                                        k_of=k_of)
        assert math.isclose(got[i], want, rel_tol=1e-8, abs_tol=1e-8), (i, got[i], want)


def _conjunctive(max_leaves: int = 5):
    def extend(children):
        pair = st.lists(children, min_size=2, max_size=3).map(tuple)
        return st.one_of(
            st.builds(ast.And, pair),
            intervals().flatmap(lambda ab: st.builds(ast.Always, st.just(ab[0]),
                                                     st.just(ab[1]), children)))

    return st.recursive(atoms(), extend, max_leaves=max_leaves)


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(f=_conjunctive(), data=st.data())
def test_conjunctive_formulas_tend_to_exact_as_eta_grows(f, data):
    cbf = _cbf(f)
    traj = _traj(data.draw, cbf.horizon + 1)
    exact = exact_robustness(f, states=STATES, regions=STRATEGY_REGIONS)(traj)
    gaps = []
    for lam in (3.0, 30.0, 1000.0):
        smooth = cbf(traj, {"lam": torch.tensor(lam, dtype=torch.float64)})
        gaps.append((exact - smooth).max().item())
    # softmin of m values is within log(m)/eta of the min; nesting adds these up
    assert gaps[0] >= gaps[1] - 1e-12 >= gaps[2] - 2e-12 >= -1e-9
    assert gaps[2] < 1e-2


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(f=_conjunctive(), lam=st.floats(0.0, 20.0), data=st.data())
def test_conjunctive_looseness_is_at_most_the_softmin_depth_over_eta(f, lam, data):
    """J >= exact - A / eta with one eta, A = :func:`softmin_depth` (the bound that the
    trainer's eta escalation scales by)."""
    from stlsynth.semantics.smooth import softmin_depth

    cbf = _cbf(f)
    traj = _traj(data.draw, cbf.horizon + 1)
    exact = exact_robustness(f, states=STATES, regions=STRATEGY_REGIONS)(traj)
    smooth = cbf(traj, {"lam": torch.tensor(lam, dtype=torch.float64)})
    depth = softmin_depth(cbf.node)
    assert ((exact - smooth) <= depth / (lam ** 2 + 1) + 1e-9).all()


def test_softmin_depth_counts_the_softmins_on_the_deepest_path():
    """A: log of each conjunctive arity along the worst path; ``|`` and ``F`` add
    nothing; an until adds log(b + 1), a release log(b - a + 1); scale_eta divides by the
    ceiling (0 where it is unbounded)."""
    from stlsynth.semantics.smooth import scale_eta, softmin_depth

    t = nnf.TRUE
    node = nnf.Always(0, 9, nnf.And((t, nnf.Or((t, nnf.And((t, t)))), t)))
    assert softmin_depth(node) == pytest.approx(math.log(10) + math.log(3) + math.log(2))
    until = nnf.Until(0, 4, t, nnf.Eventually(0, 3, nnf.And((t, t))))
    assert softmin_depth(until) == pytest.approx(math.log(5) + math.log(2))
    release = nnf.Release(2, 4, nnf.And((t, t, t)), t)
    assert softmin_depth(release) == pytest.approx(math.log(3) + math.log(3))
    box = ast.And((ast.Compare(">", X, num(0)), ast.Compare("<", X, num(2))))
    assert scale_eta(nnf.resolve(ast.Always(0, 4, box), states=STATES)) == pytest.approx(
        (math.log(5) + math.log(2)) / 1.0)
    assert scale_eta(nnf.resolve(ast.Compare(">", X, num(0)), states=STATES)) == 0.0


def test_one_hot_squared_weights_select_exactly():
    f = ast.Or((ast.Eventually(0, 4, ast.Compare(">=", X, num(0))),
                ast.Compare(">", Y, num(1))))
    traj = torch.tensor([[[0.3, 0.0], [2.5, 0.0], [-1.0, 0.0], [1.0, 0.0], [0.7, 0.0]]],
                        dtype=torch.float64)
    cbf = _cbf(f)
    onehot = {"beta0_or": torch.tensor([0.0, 3.0]), "beta1_F": torch.tensor([0, 7.0, 0, 0, 0])}
    assert cbf(traj, onehot).item() == -1.0                   # y - 1 at step 0, exactly
    onehot["beta0_or"] = torch.tensor([-2.0, 0.0])
    assert cbf(traj, onehot).item() == 2.5                    # x at step 1 = the exact max
    assert exact_robustness(f, states=STATES)(traj).item() == 2.5


def test_hand_computed_operators():
    a, b = ast.Compare(">=", X, num(0)), ast.Compare(">=", Y, num(0))
    traj = torch.tensor([[[0.5, -1.0], [2.0, 3.0]]], dtype=torch.float64)
    eta = 1.5 ** 2 + 1
    lam = {"lam": torch.tensor(1.5, dtype=torch.float64)}
    got = _cbf(ast.And((a, b)))(traj, lam).item()
    assert got == pytest.approx(-math.log(math.exp(-eta * 0.5) + math.exp(eta)) / eta)
    sq = _cbf(ast.Or((a, b)), beta_init={"beta0_or": [1.0, 2.0]})(traj).item()
    assert sq == pytest.approx((1 * 0.5 + 4 * -1.0) / 5)
    soft = _cbf(ast.Or((a, b)), weights="softmax", beta_init={"beta0_or": [1.0, 2.0]})(traj)
    e1, e2 = math.exp(1), math.exp(2)
    assert soft.item() == pytest.approx((e1 * 0.5 + e2 * -1.0) / (e1 + e2))
    # all-zero squared betas: uniform weights, no NaN
    zero = _cbf(ast.Or((a, b)), beta_init=0.0)(traj).item()
    assert zero == pytest.approx(-0.25)


def _until_hand(xs, ys, a, b, eta, w):
    """Algorithm 1 for x >= 0 U[a,b] y >= 0 at step 0 with normalised weights w."""
    vals = []
    for k in range(a, b + 1):
        terms = [ys[k], *xs[:k]]
        vals.append(-math.log(sum(math.exp(-eta * v) for v in terms)) / eta)
    return sum(wi * v for wi, v in zip(w, vals, strict=True))


def _release_hand(xs, ys, a, b, eta, beta):
    vals = []
    for k in range(a, b + 1):
        ws = [beta[0] ** 2] + [bj ** 2 for bj in beta[1:k + 1]]
        vs = [ys[k], *xs[:k]]
        if sum(ws) == 0:
            ws = [1.0] * len(vs)
        vals.append(sum(wi * v for wi, v in zip(ws, vs, strict=True)) / sum(ws))
    return -math.log(sum(math.exp(-eta * v) for v in vals)) / eta


def test_until_and_release_follow_algorithm_1_and_its_dual():
    xs, ys = [0.4, -0.3, 1.2, 0.8, -0.5], [-1.0, 0.2, -0.6, 0.9, 0.1]
    traj = torch.tensor([list(zip(xs, ys, strict=True))], dtype=torch.float64)
    u = ast.Until(1, 3, ast.Compare(">=", X, num(0)), ast.Compare(">=", Y, num(0)))
    lam = torch.tensor(0.7, dtype=torch.float64)
    beta = torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64)
    got = _cbf(u)(traj, {"lam": lam, "beta0_U": beta}).item()
    w = (beta ** 2 / (beta ** 2).sum()).tolist()
    assert got == pytest.approx(_until_hand(xs, ys, 1, 3, 1.49, w))
    # !(!x U !y) is x R y
    rel = ast.Not(ast.Until(0, 3, ast.Compare("<", X, num(0)), ast.Compare("<", Y, num(0))))
    cbf = _cbf(rel)
    assert [s.name for s in cbf.slots] == ["lam", "beta0_R"]
    rbeta = torch.tensor([1.0, 0.5, -2.0, 1.5], dtype=torch.float64)
    got = cbf(traj, {"lam": lam, "beta0_R": rbeta}).item()
    assert got == pytest.approx(_release_hand(xs, ys, 0, 3, 1.49, rbeta.tolist()))
    zeros = torch.tensor([0.0, 0.0, 2.0, 0.0], dtype=torch.float64)  # k = 0, 1: uniform
    got = cbf(traj, {"lam": lam, "beta0_R": zeros}).item()
    assert got == pytest.approx(_release_hand(xs, ys, 0, 3, 1.49, zeros.tolist()))


def _gradcheck_case(f, **kw):
    cbf = _cbf(f, **kw)
    g = torch.Generator().manual_seed(3)
    traj = (torch.rand(3, cbf.horizon + 1, 2, generator=g, dtype=torch.float64) * 2 - 1)
    names = [s.name for s in cbf.slots]
    values = [getattr(cbf, n).detach() + 0.3 * torch.randn(
        getattr(cbf, n).shape, generator=g, dtype=torch.float64) for n in names]

    def fn(traj, *ps):
        return cbf(traj, dict(zip(names, ps, strict=True)))

    inputs = (traj.requires_grad_(), *[v.requires_grad_() for v in values])
    assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-5)


@pytest.mark.parametrize("form", FORMS)
def test_gradcheck_every_operator(form):
    p, q = ast.InRegion("A"), ast.Not(ast.InRegion("B"))
    f = ast.And((ast.Or((ast.Eventually(0, 2, p), ast.Until(1, 2, q, p))),
                 ast.Always(0, 1, ast.Not(ast.Until(0, 2, p, ast.Compare(">", X, Y))))))
    _gradcheck_case(f, weights=form)
    _gradcheck_case(f, weights=form, per_operator_lambda=True)


def test_gradcheck_unicycle():
    cbf = SmoothCBF(unicycle_spec(), generator=torch.Generator().manual_seed(5)).double()
    g = torch.Generator().manual_seed(4)
    traj = torch.rand(2, 21, 3, generator=g, dtype=torch.float64) * 10
    names = [s.name for s in cbf.slots]

    def fn(traj, *ps):
        return cbf(traj, dict(zip(names, ps, strict=True)))

    ps = [getattr(cbf, n).detach().clone().requires_grad_() for n in names]
    assert torch.autograd.gradcheck(fn, (traj.requires_grad_(), *ps), eps=1e-6, atol=1e-5)


@pytest.mark.parametrize("form", FORMS)
@pytest.mark.parametrize("lam", [0.0, 1.0, 100.0])       # eta = 1, 2, 1e4 + 1
@pytest.mark.parametrize("beta", [0.0, 1.0, 1e3])
def test_float32_stays_finite(form, lam, beta):
    p, q = ast.InRegion("A"), ast.InRegion("B")
    f = ast.And((ast.Or((ast.Eventually(0, 0, p), ast.Until(1, 3, q, p), ast.Always(2, 2, q))),
                 ast.Not(ast.Until(0, 3, p, q)), ast.Always(0, 3, ast.Eventually(1, 2, q))))
    cbf = SmoothCBF(f, states=STATES, regions=STRATEGY_REGIONS, weights=form, lam_init=lam,
                    beta_init=beta)
    g = torch.Generator().manual_seed(6)
    traj = ((torch.rand(64, cbf.horizon + 1, 2, generator=g) * 2 - 1) * 30).requires_grad_()
    value = cbf(traj)                                # region A's barrier reaches about -1e3
    # (the value-dependent forms are tighter, so their values stay nearer the exact ones)
    assert value.abs().max() > (1 if WEIGHT_FORMS[form].sharpness else 100)
    value.sum().backward()
    assert torch.isfinite(value).all()
    assert torch.isfinite(traj.grad).all()
    for _, prm in cbf.named_parameters():
        assert prm.grad is None or torch.isfinite(prm.grad).all()


def test_per_sample_parameters_match_individual_evaluations():
    spec = unicycle_spec()
    cbf = SmoothCBF(spec, generator=torch.Generator().manual_seed(1)).double()
    g = torch.Generator().manual_seed(2)
    traj = torch.rand(4, 21, 3, generator=g, dtype=torch.float64) * 10
    params = cbf.expand_params(4)
    with torch.no_grad():
        for name in params:
            params[name] += 0.1 * torch.randn(params[name].shape, generator=g,
                                              dtype=torch.float64)
    values = cbf(traj, params)
    values.sum().backward()
    for i in range(4):
        single = {n: p[i].detach().clone().requires_grad_() for n, p in params.items()}
        v = cbf(traj[i:i + 1], single)
        torch.testing.assert_close(v[0], values[i])
        v.sum().backward()
        for n in params:
            torch.testing.assert_close(single[n].grad, params[n].grad[i])


def test_state_dict_loads_into_a_fresh_module_and_layout_agrees():
    spec = unicycle_spec()
    a = SmoothCBF(spec, generator=torch.Generator().manual_seed(7))
    b = SmoothCBF(spec, generator=torch.Generator().manual_seed(8), **a.config())
    assert a.lam.item() != b.lam.item()
    b.load_state_dict(a.state_dict())
    traj = torch.rand(3, 21, 3) * 10
    torch.testing.assert_close(a(traj), b(traj))
    layout = cbf_layout(spec)
    assert [(n, s) for n, s, _ in layout] == [(n, p.numel()) for n, p in a.named_parameters()]
    assert layout[0][0] == "lam" and layout[1][:2] == ("beta0_or", 2)
    described = {d["name"]: d for d in a.describe()}
    assert described["beta1_F"]["entries"][6] == "F[1, 10] in(E1) step 7"
    assert described["beta0_or"]["formula"] == "F[1, 10] in(E1) | F[1, 10] in(E2)"
    assert a.eta.item() == pytest.approx(a.lam.item() ** 2 + 1)


def test_lambda_draw_is_seeded_and_in_range():
    spec = unicycle_spec()
    draws = [SmoothCBF(spec, generator=torch.Generator().manual_seed(s)).lam.item()
             for s in range(20)]
    assert all(-1 <= d <= 1 for d in draws) and len(set(draws)) == 20
    assert SmoothCBF(spec).lam.item() == SmoothCBF(spec).lam.item()
    assert SmoothCBF(spec).beta1_F.tolist() == [1.0] * 10


def test_per_operator_lambda_layout_and_eta():
    spec = unicycle_spec()
    cbf = SmoothCBF(spec, per_operator_lambda=True, lam_init=2.0, weights="softmax")
    rebuilt = SmoothCBF(spec, **cbf.config())
    rebuilt.load_state_dict(cbf.state_dict())
    traj = torch.rand(2, 21, 3) * 10
    torch.testing.assert_close(rebuilt(traj), cbf(traj))
    names = [s.name for s in cbf.slots]
    assert names == ["lam0_and", "beta0_or", "beta1_F", "beta2_F", "lam1_G"]
    assert cbf.eta.tolist() == [5.0, 5.0]
    nested = ast.Always(0, 2, ast.Eventually(1, 3, ast.Compare(">=", X, num(0))))
    entries = SmoothCBF(nested, states=STATES).describe()[1]["entries"]
    assert entries[0].endswith("step t+1")


def test_bad_options_and_parameters_raise_usage_errors():
    spec = unicycle_spec()
    with pytest.raises(UsageError, match="weight form"):
        SmoothCBF(spec, weights="cubic")
    cbf = SmoothCBF(spec)
    traj = torch.rand(2, 21, 3)
    with pytest.raises(UsageError, match="Unknown CBF parameter"):
        cbf(traj, {"beta9_F": torch.ones(3)})
    with pytest.raises(UsageError, match="shape"):
        cbf(traj, {"beta1_F": torch.ones(3)})
    with pytest.raises(UsageError, match="needs"):
        SmoothCBF(spec, beta_init={"beta0_or": [1.0, 2.0, 3.0]})
    with pytest.raises(UsageError, match="steps"):
        cbf(torch.rand(2, 20, 3))


def test_constant_formulas_and_nnf_nodes_are_accepted():
    traj = torch.zeros(2, 3, 2)
    assert SmoothCBF(ast.BoolConst(True), states=STATES)(traj).tolist() == [math.inf] * 2
    node = nnf.to_nnf(ast.Eventually(0, 2, ast.InRegion("A")), STRATEGY_REGIONS)
    assert SmoothCBF(node, states=STATES)(traj).shape == (2,)


def test_batched_parameters_over_a_two_dimensional_batch():
    spec = unicycle_spec()
    cbf = SmoothCBF(spec).double()
    g = torch.Generator().manual_seed(9)
    traj = torch.rand(2, 3, 21, 3, generator=g, dtype=torch.float64) * 10
    params = {n: p.detach().expand(2, 3, *p.shape).clone() for n, p in cbf.named_parameters()}
    params["beta1_F"][1, 2] = torch.arange(10.0)
    got = cbf(traj, params)
    assert got.shape == (2, 3)
    torch.testing.assert_close(got[0], cbf(traj[0]))
    alone = cbf(traj[1, 2], {"beta1_F": torch.arange(10.0, dtype=torch.float64)})
    torch.testing.assert_close(got[1, 2], alone)


@pytest.mark.parametrize("name,scale", [("unicycle.stl", 10.0), ("quadrotor.stl", 0.15)])
def test_shipped_specs_smooth_is_a_lower_bound(name, scale):
    from pathlib import Path

    from stlsynth.spec import load_spec

    spec = load_spec(Path(__file__).resolve().parents[1] / "specs" / name)
    g = torch.Generator().manual_seed(10)
    traj = torch.rand(300, spec.horizon + 1, len(spec.states), generator=g,
                      dtype=torch.float64) * scale
    exact = exact_robustness(spec)(traj)
    for seed in range(3):
        cbf = SmoothCBF(spec, generator=torch.Generator().manual_seed(seed)).double()
        with torch.no_grad():
            for prm in cbf.parameters():
                prm.copy_(torch.randn(prm.shape, generator=g, dtype=torch.float64) * 2)
        assert (cbf(traj) <= exact + 1e-12).all()
    assert SmoothCBF(spec).weights == spec.weights


@pytest.mark.parametrize("kw", [{"lam_init": float("nan")}, {"beta_init": float("inf")},
                                {"beta_init": {"beta1_F": [float("nan")] * 10}}])
def test_non_finite_initial_parameters_are_refused(kw):
    # lam_init=nan was accepted and made every smooth value NaN
    with pytest.raises(UsageError, match="not finite"):
        SmoothCBF(unicycle_spec(), **kw)


# --------------------------------------------------------------------------- value-dependent forms


def _softplus(x: float) -> float:
    return math.log1p(math.exp(x))


def test_value_dependent_forms_by_hand():
    a, b = ast.Compare(">=", X, num(0)), ast.Compare(">=", Y, num(0))
    traj = torch.tensor([[[0.5, -1.0]]], dtype=torch.float64)       # a = 0.5, b = -1
    kappa = 1.2
    k = _softplus(kappa)
    params = {"beta0_or": torch.tensor([1.0, 2.0], dtype=torch.float64),
              "kappa0_or": torch.tensor(kappa, dtype=torch.float64)}
    got = _cbf(ast.Or((a, b)), weights="boltzmann")(traj, params).item()
    wa, wb = math.exp(1 + k * 0.5), math.exp(2 - k)
    assert got == pytest.approx((wa * 0.5 - wb) / (wa + wb))
    got = _cbf(ast.Or((a, b)), weights="lse")(traj, params).item()
    pa, pb = math.exp(1) / (math.exp(1) + math.exp(2)), math.exp(2) / (math.exp(1) + math.exp(2))
    assert got == pytest.approx(math.log(pa * math.exp(k * 0.5) + pb * math.exp(-k)) / k)
    # equal betas: lse is LSE_k(v) - log(n)/k
    params["beta0_or"] = torch.zeros(2, dtype=torch.float64)
    got = _cbf(ast.Or((a, b)), weights="lse")(traj, params).item()
    assert got == pytest.approx(math.log(math.exp(k * 0.5) + math.exp(-k)) / k - math.log(2) / k)


@pytest.mark.parametrize("form", SHARP_FORMS)
def test_sharpness_moves_the_bound_between_the_prior_average_and_the_max(form):
    f = ast.Eventually(0, 4, ast.Compare(">=", X, num(0)))
    g = torch.Generator().manual_seed(8)
    traj = torch.randn(50, 5, 2, generator=g, dtype=torch.float64)
    cbf = _cbf(f, weights=form)
    exact = exact_robustness(f, states=STATES)(traj)
    prior = _cbf(f, weights="softmax")(traj)            # beta = 1: the uniform average
    values = [cbf(traj, {"kappa0_F": torch.tensor(kp, dtype=torch.float64)})
              for kp in (-8.0, 0.0, 3.0, 60.0)]
    torch.testing.assert_close(values[0], prior, atol=2e-3, rtol=0)   # k -> 0
    for lo, hi in zip(values, values[1:], strict=False):
        assert (lo <= hi + 1e-12).all()                  # monotone in k
    torch.testing.assert_close(values[-1], exact, atol=0.03, rtol=0)  # k -> inf: the max
    assert (values[-1] <= exact + 1e-12).all()


@pytest.mark.parametrize("form", SHARP_FORMS)
@pytest.mark.parametrize("k_init", [1e-2, 5.0, 1e3])
def test_value_dependent_forms_stay_finite_in_float32(form, k_init):
    p, q = ast.InRegion("A"), ast.InRegion("B")
    f = ast.And((ast.Or((p, ast.Until(1, 3, q, p), ast.Eventually(0, 3, q))),
                 ast.Not(ast.Until(0, 3, p, q))))
    cbf = SmoothCBF(f, states=STATES, regions=STRATEGY_REGIONS, weights=form, k_init=k_init,
                    beta_init=1e3)
    g = torch.Generator().manual_seed(6)
    traj = ((torch.rand(64, cbf.horizon + 1, 2, generator=g) * 2 - 1) * 30).requires_grad_()
    value = cbf(traj)
    assert value.abs().max() > 1
    value.sum().backward()
    assert torch.isfinite(value).all() and torch.isfinite(traj.grad).all()
    for _, prm in cbf.named_parameters():
        assert prm.grad is None or torch.isfinite(prm.grad).all()


def test_sharpness_parameters_are_described_and_laid_out():
    spec = unicycle_spec()
    cbf = SmoothCBF(spec, weights="boltzmann", k_init=5.0)
    rows = {r["name"]: r for r in cbf.describe()}
    assert [n for n in rows if n.startswith("kappa")] == ["kappa0_or", "kappa1_F", "kappa2_F"]
    r = rows["kappa1_F"]
    assert r["kind"] == "sharpness" and r["shape"] == [] and r["k"] == pytest.approx(5.0)
    assert r["formula"] == rows["beta1_F"]["formula"]
    assert "softplus(kappa1_F)" in r["description"] and "boltzmann" in r["description"]
    assert cbf.sharpness == pytest.approx({"kappa0_or": 5.0, "kappa1_F": 5.0, "kappa2_F": 5.0})
    layout = cbf_layout(spec, weights="boltzmann")
    assert [n for n, _, _ in layout] == [s.name for s in cbf.slots]
    assert "kappa0_or" not in {n for n, _, _ in cbf_layout(spec)}   # the spec's own form
    assert "kappa" not in "".join(r["name"] for r in SmoothCBF(spec).describe())
    fresh = SmoothCBF(spec, **cbf.config())
    fresh.load_state_dict(cbf.state_dict())


@pytest.mark.parametrize("form", SHARP_FORMS)
def test_per_sample_sharpness_matches_individual_evaluations(form):
    cbf = SmoothCBF(unicycle_spec(), weights=form).double()
    g = torch.Generator().manual_seed(2)
    traj = torch.rand(3, 21, 3, generator=g, dtype=torch.float64) * 10
    params = cbf.expand_params(3)
    with torch.no_grad():
        params["kappa1_F"].copy_(torch.tensor([-1.0, 0.5, 4.0]))
        params["beta1_F"][1] += 1.0
    got = cbf(traj, params)
    for i in range(3):
        one = {n: v[i] for n, v in params.items()}
        torch.testing.assert_close(got[i], cbf(traj[i:i + 1], one)[0])
    got.sum().backward()
    assert params["kappa1_F"].grad.abs().min() > 0


@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan"), float("inf"), "5"])
def test_bad_k_init_is_refused(bad):
    with pytest.raises(UsageError, match="k_init"):
        SmoothCBF(unicycle_spec(), weights="lse", k_init=bad)


def test_unknown_weight_form_names_every_form():
    with pytest.raises(UsageError) as err:
        SmoothCBF(unicycle_spec(), weights="boltzman")
    assert 'Did you mean "boltzmann"' in str(err.value)
    for name in WEIGHT_FORMS:
        assert name in str(err.value)


def test_every_dispatch_is_exhaustive():
    """A node type or form nobody handles raises in every walker instead of being lowered
    as another one (issue 12)."""
    from dataclasses import dataclass

    from stlsynth.semantics import layout, smooth

    @dataclass(frozen=True)
    class Next:      # a new temporal operator somebody forgot to lower
        arg: object
        label: str = "X a"

    with pytest.raises(TypeError, match="Next"):
        layout.roles(Next(nnf.TRUE))
    with pytest.raises(TypeError, match="Next"):
        layout._entries(Next(nnf.TRUE), False)
    with pytest.raises(TypeError, match="Next"):
        layout._summary(Next(nnf.TRUE), False)
    problem = nnf.resolve(ast.Compare(">=", X, num(0)), STATES, None, None)
    lowering = smooth._Lowering(problem, (), "squared")
    orig = nnf.children
    try:
        nnf.children = lambda n: () if isinstance(n, Next) else orig(n)
        with pytest.raises(TypeError,
                           match="no lowering for Next|does not handle formula node Next"):
            lowering.run(Next(nnf.TRUE), 0, 0, ())
    finally:
        nnf.children = orig
    v = torch.zeros(2, 3)
    with pytest.raises(ValueError, match="weight form 'mean'"):
        smooth.disjoin(v, torch.zeros(3), "mean", None)
    with pytest.raises(ValueError, match="mean"):
        smooth.weights_of(torch.zeros(3), "mean")
    with pytest.raises(ValueError, match="mean"):
        layout.param_layout(problem.node, weights="mean")
    slot = layout.ParamSlot("x", "temperature", (), None, "a", ())
    with pytest.raises(TypeError, match="temperature"):
        SmoothCBF._initial(slot, None, 1.0, torch.Generator(), 5.0)


@pytest.mark.parametrize("form", sorted(WEIGHT_FORMS))
@pytest.mark.parametrize("batched", [False, True])
def test_operands_first_reductions_equal_operands_last(form, batched):
    """The and/or nodes reduce over a leading operand dim (faster); every form gives the
    value of the operands-last layout, shared or per-trajectory parameters alike."""
    from stlsynth.semantics import smooth

    g = torch.Generator().manual_seed(3)
    v = torch.randn(5, 7, 4, generator=g, dtype=torch.float64)       # [batch, L, c]
    beta = (torch.randn(5, 1, 4, generator=g, dtype=torch.float64) if batched
            else torch.randn(4, generator=g, dtype=torch.float64))
    k = (torch.rand(5, generator=g, dtype=torch.float64) * 5 if batched
         else torch.tensor(3.0, dtype=torch.float64))
    sharp = k if WEIGHT_FORMS[form].sharpness else None
    last = smooth.disjoin(v, beta, form, sharp)
    first = smooth.disjoin(v.movedim(-1, 0), beta, form, sharp, dim=0)
    assert torch.allclose(last, first, atol=1e-12)
    eta = torch.rand(5, 1, dtype=torch.float64) + 1 if batched else torch.tensor(2.0)
    eta3 = eta[..., None] if batched else eta
    assert torch.allclose(smooth.softmin(v, eta3, eta), smooth.softmin(v.movedim(-1, 0), eta,
                                                                        eta, 0), atol=1e-12)


def test_finite_operands_skip_the_guards_with_the_same_value():
    """``never_infinite``: the static check behind skipping boltzmann's +-inf guards. It
    accepts polynomials and bounded functions, refuses division, exp, log, negative powers
    and the constants true / false; and the unguarded value equals the guarded one."""
    from stlsynth.semantics import smooth
    from stlsynth.spec.parser import parse_expr

    assert ast.FINITE_FUNCTIONS <= set(ast.FUNCTION_TABLE)   # a subset of the one table
    for text in ("x - 1", "2*x*y + y^2", "abs(x) - min(y, 3)", "sqrt(x^2 + 1) - cos(y)"):
        assert ast.never_infinite(parse_expr(text)), text
    for text in ("1/x", "exp(x)", "log(x)", "x^-1", "x^0.5", "tan(x)"):
        assert not ast.never_infinite(parse_expr(text)), text
    atom = nnf.Atom(parse_expr("x - 1"))
    assert smooth.never_infinite(nnf.make_or((atom, nnf.Atom(parse_expr("y")))))
    assert not smooth.never_infinite(nnf.Or((atom, nnf.TRUE)))
    assert not smooth.never_infinite(nnf.make_eventually(0, 2, nnf.Atom(parse_expr("1/x"))))
    g = torch.Generator().manual_seed(4)
    v = torch.randn(6, 3, 5, generator=g, dtype=torch.float64)
    beta, k = torch.randn(5, generator=g, dtype=torch.float64), torch.tensor(4.0)
    assert torch.equal(smooth.boltzmann(v, beta, k, finite=True), smooth.boltzmann(v, beta, k))
    inf = torch.tensor([[1.0, -math.inf, 2.0]])
    assert float(smooth.boltzmann(inf, torch.zeros(3), torch.tensor(1.0))) == pytest.approx(
        (math.e * 1 + math.e ** 2 * 2) / (math.e + math.e ** 2))
