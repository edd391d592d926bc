"""simulate(): specs and model files, reproducibility, saving, plots."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from stlsynth.errors import UsageError
from stlsynth.modelfile import is_model_file, save_model
from stlsynth.semantics.exact import exact_robustness
from stlsynth.semantics.reward import performance
from stlsynth.simulate import fresh_controller, save_trajectories, simulate
from stlsynth.spec import load_spec
from stlsynth.traces import read_traces

ROOT = Path(__file__).resolve().parents[1]
UNI = ROOT / "specs" / "unicycle.stl"
QUAD = ROOT / "specs" / "quadrotor.stl"


@pytest.fixture(scope="module")
def uni():
    return simulate(UNI, n=64, seed=1)


def test_result_shapes_and_scores_are_consistent(uni):
    assert uni.trajectories.shape == (64, 21, 3)
    assert uni.x0.shape == (64, 3) and uni.params["delta"].shape == (64,)
    assert np.array_equal(uni.trajectories[:, 0], uni.x0)
    traj = torch.from_numpy(uni.trajectories)
    spec = uni.spec
    assert np.allclose(uni.robustness, exact_robustness(spec)(traj).numpy(), atol=1e-5)
    assert np.allclose(uni.performance, performance(spec)(traj).numpy(), atol=1e-4)
    assert np.array_equal(uni.satisfied, uni.robustness >= 0)
    s = uni.summary
    assert s["n"] == 64 and s["reward_window"] == [1, 20]
    assert s["satisfied_fraction"] == pytest.approx(uni.satisfied.mean())
    assert s["robustness_min"] == pytest.approx(uni.robustness.min())


def test_seeded_and_chunk_independent(uni):
    again = simulate(UNI, n=64, seed=1, chunk_size=10)
    assert np.allclose(again.trajectories, uni.trajectories, atol=1e-6)
    other = simulate(UNI, n=64, seed=2)
    assert not np.allclose(other.x0, uni.x0)
    wider = simulate(UNI, n=64, seed=1, hidden=(7, 3))
    assert np.array_equal(wider.x0, uni.x0)
    assert wider.summary["source"]["hidden"] == [7, 3]


def test_model_file_simulates_its_controller(tmp_path, uni):
    spec = load_spec(UNI)
    from stlsynth.dynamics.unicycle import Unicycle

    ctrl = fresh_controller(Unicycle(), seed=1)
    path = save_model(tmp_path / "m.pt", spec=spec, controller=ctrl, seed=1)
    assert is_model_file(path) and not is_model_file(UNI)
    res = simulate(path, n=64, seed=1)
    assert res.summary["source"]["kind"] == "model"
    assert np.allclose(res.trajectories, uni.trajectories, atol=1e-6)
    renamed = tmp_path / "model.bin"
    path.rename(renamed)
    assert is_model_file(renamed)


def test_save_npy_and_csv_round_trip_through_eval_reader(tmp_path, uni):
    for name in ("t.npy", "t.csv"):
        p = save_trajectories(uni, tmp_path / name)
        back = read_traces(p, uni.spec).data
        assert back.shape == uni.trajectories.shape
        assert np.allclose(back, uni.trajectories, rtol=1e-7, atol=1e-7)
    with pytest.raises(UsageError, match=".npy or .csv"):
        save_trajectories(uni, tmp_path / "t.txt")


def test_errors():
    with pytest.raises(UsageError, match="at least 1"):
        simulate(UNI, n=0)
    with pytest.raises(UsageError, match="not found"):
        simulate("no/such/file.stl")
    if not torch.cuda.is_available():
        with pytest.raises(UsageError, match="CUDA is not available"):
            simulate(UNI, n=2, device="cuda")
    with pytest.raises(UsageError, match="Unknown device"):
        simulate(UNI, n=2, device="tpu9")
    with pytest.raises(UsageError, match="signals, not dynamics"):
        simulate(ROOT / "specs" / "monitor_example.stl")


def _png_ok(path: Path) -> None:
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20000


def test_plot_2d_and_3d(tmp_path, uni):
    from stlsynth.plots.trajectories import plot_trajectories

    _png_ok(plot_trajectories(uni, tmp_path / "u.png"))
    quad = simulate(QUAD, n=16)
    _png_ok(plot_trajectories(quad, tmp_path / "q.png", max_traj=8))
    with pytest.raises(UsageError, match=".png"):
        plot_trajectories(uni, tmp_path / "u.jpg2")


def _mixed(res, frac: float = 0.25):
    """``res`` with its lowest-robustness ``frac`` marked violating (the untrained controller
    violates everywhere; the plot only reads the flags)."""
    import dataclasses

    cut = np.quantile(res.robustness, frac)
    return dataclasses.replace(res, satisfied=res.robustness > cut)


def _line_layers(ax) -> dict:
    from matplotlib.collections import LineCollection

    return {c.get_label(): c for c in ax.collections if isinstance(c, LineCollection)
            and c.get_label() in ("satisfies", "violates")}


@pytest.fixture(scope="module")
def di_spec(tmp_path_factory):
    """A spec on the 1-position-state double integrator (the tests' user plugin)."""
    import shutil

    from test_simulate_cli import DI_SPEC

    from stlsynth.dynamics import registry

    d = tmp_path_factory.mktemp("di")
    (d / "plugins").mkdir()
    shutil.copy(ROOT / "tests" / "double_integrator.py", d / "plugins" / "di.py")
    (d / "di.stl").write_text(DI_SPEC)
    registry.lookup.cache_clear()
    return d / "di.stl"


@pytest.mark.parametrize("which", ["unicycle", "quadrotor", "double integrator"])
def test_violating_trajectories_are_drawn_on_top_in_every_panel(which, di_spec):
    from matplotlib.colors import to_rgba

    from stlsynth.plots.common import VIOLATED
    from stlsynth.plots.trajectories import trajectory_figure

    spec = {"unicycle": UNI, "quadrotor": QUAD, "double integrator": di_spec}[which]
    res = _mixed(simulate(spec, n=24, seed=3))
    n_bad = int((~res.satisfied).sum())
    assert 0 < n_bad < 24
    fig = trajectory_figure(res)
    fig.canvas.draw()  # a real draw: 3-D collections project their segments here
    panels = [ax for ax in fig.axes if ax.get_label() != "<colorbar>"]
    assert len(panels) == (4 if which == "quadrotor" else 1)
    for ax in panels:
        layers = _line_layers(ax)
        good, bad = layers["satisfies"], layers["violates"]
        assert len(bad.get_segments()) == n_bad
        assert len(good.get_segments()) == 24 - n_bad
        assert all(np.allclose(c, to_rgba(VIOLATED)) for c in bad.get_colors())
        assert bad.get_zorder() > good.get_zorder()
        # above the green bundle, region fills and outlines (and the initial set's
        # outline); only the initial-state dots and labels (zorder >= 5) may cover them
        below = [a for a in (*ax.collections, *ax.patches) if a is not bad
                 and a.get_zorder() < 5]
        assert good in below and len(below) >= 2
        assert all(a.get_zorder() < bad.get_zorder() for a in below), \
            [(type(a).__name__, a.get_zorder()) for a in below]
        if ax.name == "3d":
            assert not ax.computed_zorder  # depth sorting would undo the layer order
        assert bad.get_path_effects() and bad.get_linewidth()[0] > good.get_linewidth()[0]


def test_many_violating_trajectories_are_not_emphasised(uni):
    from stlsynth.plots.trajectories import (
        _EMPHASISE_MAX,
        Z_OUTLINE,
        Z_SATISFIED,
        trajectory_figure,
    )

    assert (~uni.satisfied).sum() == 64 > _EMPHASISE_MAX  # untrained: all violate
    (ax,) = [a for a in trajectory_figure(uni).axes if a.get_label() != "<colorbar>"]
    bad = _line_layers(ax)["violates"]
    assert not bad.get_path_effects()  # a white edge on each of many: a striped red mass
    # above where green ones go, below the region outlines: a red mass leaves them visible
    assert any(c.get_zorder() == Z_OUTLINE for c in ax.collections)
    assert Z_SATISFIED < bad.get_zorder() < Z_OUTLINE


def test_capped_plot_keeps_every_violating_trajectory():
    from stlsynth.plots.trajectories import drawn_subset

    sat = np.ones(1000, bool)
    sat[[3, 500, 501, 998]] = False
    keep = drawn_subset(sat, 10)
    assert keep.size == 10 and np.unique(keep).size == 10
    assert set(np.flatnonzero(~sat)) <= set(keep)
    assert np.array_equal(keep, np.sort(keep))
    assert np.array_equal(drawn_subset(sat, None), np.arange(1000))
    few = drawn_subset(sat, 3)  # more violators than room: evenly among them
    assert few.size == 3 and not sat[few].any()
    assert np.array_equal(drawn_subset(np.zeros(5, bool), 2), [0, 4])


def test_model_file_round_trips_the_smooth_cbf(tmp_path, uni):
    from stlsynth.dynamics.unicycle import Unicycle
    from stlsynth.modelfile import load_model
    from stlsynth.semantics.smooth import SmoothCBF

    spec = load_spec(UNI)
    cbf = SmoothCBF(spec, per_operator_lambda=True, generator=torch.Generator().manual_seed(4))
    with torch.no_grad():
        for p in cbf.parameters():
            p.add_(torch.rand(p.shape, generator=torch.Generator().manual_seed(5), dtype=p.dtype))
    path = save_model(tmp_path / "m.pt", spec=spec, controller=fresh_controller(Unicycle()),
                      cbf=cbf, cbf_config={"per_operator_lambda": True})
    m = load_model(path)
    traj = torch.from_numpy(uni.trajectories).double()
    assert torch.allclose(m.cbf(traj), cbf(traj))
    assert m.spec.source == spec.source and m.spec.filename == spec.filename


def test_plot_refuses_all_nan_trajectories(tmp_path):
    from stlsynth.plots.trajectories import plot_trajectories

    res = simulate(UNI, n=4)
    res.trajectories[:] = np.nan
    res.x0[:] = np.nan
    with pytest.raises(UsageError, match="NaN or infinite"):
        plot_trajectories(res, tmp_path / "nan.png")


def test_plot_box_finds_every_small_region():
    """Regression: a coarse grid missed the quadrotor's small E2 when trajectories spread."""
    from stlsynth.plots.trajectories import _Scene

    quad = simulate(QUAD, n=16)
    quad.trajectories[:, -1, 1] = 0.45  # stretch the trajectories along y
    scene = _Scene(quad, None)
    want = {"E1": (0.025, 0.1, 0.0), "E2": (0.1, 0.025, 0.0), "E3": (0.0625, 0.0625, 0.0)}
    for name, centre in want.items():
        assert np.allclose(scene.centres[name], centre, atol=1e-4)
        r = 0.00023438 ** 0.5
        assert (scene.lo <= np.array(centre) - r).all() and (np.array(centre) + r <= scene.hi).all()


def test_nan_states_are_refused_with_the_first_named(monkeypatch):
    from stlsynth.dynamics.unicycle import Unicycle

    step = Unicycle.step

    def nan_step(self, x, u, p, k):
        out = step(self, x, u, p, k)
        if k == 4:
            out = out.clone()
            out[3:5, 1] = float("nan")
        return out

    monkeypatch.setattr(Unicycle, "step", nan_step)
    with pytest.raises(UsageError, match=r'2 of 8 trajectories .* trajectory 3 at step 5, state '
                                         r'"y"'):
        simulate(UNI, n=8)


def test_nan_robustness_is_refused_not_averaged(tmp_path):
    spec = tmp_path / "sqrt.stl"
    spec.write_text(UNI.read_text().replace("spec (F[1,10]", "spec G[1,3] sqrt(x - 1) > 0 & "
                                                             "(F[1,10]"))
    with pytest.raises(UsageError, match=r"robustness of \d+ of 20 trajectories is NaN"):
        simulate(spec, n=20)


def test_too_many_trajectories_for_memory_are_refused_before_simulating(monkeypatch):
    import stlsynth.risk

    monkeypatch.setattr(stlsynth.risk, "memory_available", lambda device="cpu": 2**30)
    with pytest.raises(UsageError, match=r"n=100000000 keeps every trajectory .* Use n=\d+"):
        simulate(UNI, n=10**8)


@pytest.mark.parametrize("formula, roles", [
    ("(F[1,10] in(E1) | F[1,10] in(E2)) & G[1,20] !in(E3)",
     {"E1": "use", "E2": "use", "E3": "avoid"}),
    ("in(E1) -> G[0,5] !in(E2)", {"E1": "avoid", "E2": "avoid"}),
    ("!(in(E1) | !in(E2)) & (in(E3) U[0,4] !in(E3))", {"E1": "avoid", "E2": "use", "E3": "use"}),
])
def test_region_roles_follow_negation_polarity(formula, roles):
    from stlsynth.plots.trajectories import region_roles
    from stlsynth.spec import parse_formula

    assert region_roles(parse_formula(formula)) == roles


def test_plot_draws_a_capped_subset_and_says_so(uni):
    from stlsynth.plots.trajectories import _Scene, default_title

    scene = _Scene(uni, 10)
    assert scene.traj.shape[0] == scene.x0.shape[0] == 10  # x0 was drawn for all 64
    title = default_title(uni, len(scene.traj))
    assert title.startswith("unicycle.stl (untrained controller): 10 of 64 trajectories drawn "
                            "(10 of the 64 violating)")
    mixed = _mixed(uni)
    scene = _Scene(mixed, 20)
    assert (~scene.sat).sum() == (~mixed.satisfied).sum() == 16
    assert "20 of 64 trajectories drawn (all 16 violating)" in default_title(mixed, 20)
    assert scene.label("E3") == "E3 (avoid)" and scene.label("E1") == "E1"
