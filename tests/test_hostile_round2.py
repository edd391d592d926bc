"""Issue 33: hostile input, round 2. One regression test per reported example (and its
class): every output checked against every input and every other output, no internal
error, no silent nonsense, messages that quote the input faithfully."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from stlsynth.cli import app
from stlsynth.dynamics import registry
from stlsynth.errors import UsageError
from stlsynth.modelfile import save_model
from stlsynth.outputs import Output, check_outputs, in_folder
from stlsynth.simulate import fresh_controller
from stlsynth.spec import load_spec

ROOT = Path(__file__).resolve().parents[1]
UNI = ROOT / "specs" / "unicycle.stl"
#: A one-iteration training on the command line (the requirement stated, no compile).
_TINY = ("--rho", "0.3", "--iters", 1, "--no-compile")
FAST = dict(compile=False, batch=12, beta=0.9, val_samples=64, validation_samples=200,
            certify_samples=0, restarts=1)
runner = CliRunner()


def run(*args):
    res = runner.invoke(app, [str(a) for a in args])
    assert res.exception is None or isinstance(res.exception, SystemExit), res.output
    assert "Traceback" not in res.output and "internal error" not in res.output, res.output
    return res


def _model(path: Path) -> Path:
    return save_model(path, spec=load_spec(UNI),
                      controller=fresh_controller(registry.make("unicycle")))


def _copy_spec(path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(UNI.read_text())
    return path


# ------------------------------------------------------------ outputs against each other


def test_train_plot_folder_files_never_replace_the_spec(tmp_path):
    spec = _copy_spec(tmp_path / "plots" / "tradeoff.png")  # a spec may have any name
    before = spec.read_bytes()
    res = run("train", spec, *_TINY, "--plot", tmp_path / "plots",
              "--out", tmp_path / "m.pt")
    assert res.exit_code == 2 and "input of this command" in res.stderr, res.output
    assert spec.read_bytes() == before and not (tmp_path / "m.pt").exists()


def test_train_model_inside_the_plot_folder_is_refused(tmp_path):
    spec = _copy_spec(tmp_path / "u.stl")
    for name in ("tradeoff.png", "betas.png"):
        res = run("train", spec, *_TINY, "--plot", tmp_path / "p",
                  "--out", tmp_path / "p" / name)
        assert res.exit_code == 2 and "would both be written" in res.stderr, res.output
    assert not (tmp_path / "p").exists()  # nothing created before the refusal


@pytest.mark.parametrize("flags", [("--log", "--out"), ("--checkpoint", "--out"),
                                   ("--log", "--checkpoint")])
def test_train_two_outputs_on_one_file_are_refused(tmp_path, flags):
    spec = _copy_spec(tmp_path / "u.stl")
    target = tmp_path / "x.jsonl"
    args = ["train", spec, *_TINY, "--checkpoint-every", 1]
    for f in flags:
        args += [f, target]
    if "--out" not in flags:
        args += ["--out", tmp_path / "m.pt"]
    res = run(*args)
    assert res.exit_code == 2 and "would both be written" in res.stderr, res.output
    assert not target.exists()


def test_two_outputs_through_a_link_are_refused(tmp_path):
    (tmp_path / "a.png").write_bytes(b"x")
    (tmp_path / "b.npy").symlink_to(tmp_path / "a.png")
    with pytest.raises(UsageError, match="would both be written"):
        check_outputs([Output(tmp_path / "a.png", "the plot", (".png",)),
                       Output(tmp_path / "b.npy", "the trajectories", (".npy",))])
    res = run("simulate", UNI, "--n", 2, "--plot", tmp_path / "a.png",
              "--save", tmp_path / "b.npy")
    assert res.exit_code == 2 and "would both be written" in res.stderr
    assert (tmp_path / "a.png").read_bytes() == b"x"


def test_export_two_outputs_on_one_file_through_a_link(tmp_path):
    model = _model(tmp_path / "m.pt")
    (tmp_path / "c.pt").write_bytes(b"old")
    (tmp_path / "d.onnx").symlink_to(tmp_path / "c.pt")
    res = run("export", model, "--onnx", tmp_path / "d.onnx", "--torchscript",
              tmp_path / "c.pt")
    assert res.exit_code == 2 and "would both be written" in res.stderr, res.output
    assert (tmp_path / "c.pt").read_bytes() == b"old"


def test_train_plot_folder_that_cannot_be_created_fails_before_training(tmp_path):
    spec = _copy_spec(tmp_path / "u.stl")
    (tmp_path / "file").write_text("a file")
    res = run("train", spec, *_TINY, "--plot", tmp_path / "file" / "p",
              "--out", tmp_path / "m.pt")
    assert res.exit_code == 2 and "is a file, not a folder" in res.stderr, res.output
    assert not (tmp_path / "m.pt").exists()


def test_in_folder_outputs_in_a_missing_folder_are_accepted(tmp_path):
    paths = check_outputs(in_folder(tmp_path / "new" / "deeper", ["a.png", "b.png"], "a plot"))
    assert [p.name for p in paths] == ["a.png", "b.png"] and not (tmp_path / "new").exists()


def test_an_output_named_with_a_trailing_slash_is_refused(tmp_path):
    spec = _copy_spec(tmp_path / "u.stl")
    res = run("train", spec, *_TINY, "--out", f"{tmp_path}/newdir/")
    assert res.exit_code == 2 and "folder" in res.output, res.output
    assert not (tmp_path / "newdir").exists()
    with pytest.raises(UsageError, match="ending in"):
        check_outputs([Output(f"{tmp_path}/newdir/", "the model file")])


def test_sweep_names_of_close_values_are_distinct():
    from stlsynth.sweep import SweepRun

    assert SweepRun(0.1, 0).name == "rho0.1_seed0"  # unchanged where :g is exact
    assert SweepRun(0.1, 0).name != SweepRun(0.1000001, 0).name
    assert SweepRun(0.3, 1, 0.95).name != SweepRun(0.3, 1, 0.9500001).name


def test_sweep_refuses_a_spec_inside_its_own_folder_before_training(tmp_path):
    from stlsynth.sweep import run_sweep

    spec = _copy_spec(tmp_path / "sw" / "sweep.csv")
    with pytest.raises(UsageError, match="input of this command"):
        run_sweep(spec, "0.1", "0", tmp_path / "sw", risk_n=1000, train_options={"iters": 1})
    assert spec.read_text() == UNI.read_text()


@pytest.mark.parametrize("flag, value, named", [("--risk-seed", "-1", "--risk-seed"),
                                                ("--var-beta", "1", "--var-beta")])
def test_sweep_values_are_checked_before_any_run_with_their_own_flag(tmp_path, flag, value,
                                                                     named):
    res = run("sweep", UNI, "--out", tmp_path / "sw", "--rho", "0.1", "--seed", "0",
              "--iters", 1, flag, value)
    assert res.exit_code == 2 and named in res.stderr, res.output
    assert not (tmp_path / "sw" / "models").exists() or \
        not list((tmp_path / "sw" / "models").iterdir())


def test_sweep_resume_with_a_damaged_run_record_redoes_the_run(tmp_path):
    from stlsynth.sweep import SweepRun, _finished_row

    run_ = SweepRun(0.1, 0)
    (tmp_path / "models").mkdir()
    (tmp_path / "runs").mkdir()
    _model(tmp_path / "models" / f"{run_.name}.pt")
    for bad in ("[1, 2]", '{"row": [1]}', '{"row": {"run": "x"}}', "7"):
        (tmp_path / "runs" / f"{run_.name}.json").write_text(bad)
        assert _finished_row(tmp_path, run_, {}) is None


# ------------------------------------------------------------ the training log


def test_training_log_under_a_file_size_limit_keeps_the_old_log(tmp_path):
    prev = tmp_path / "prev.jsonl"
    prev.write_text('{"type": "header"}\n' + '{"type": "iter", "iteration": 1}\n' * 50)
    before = prev.read_bytes()
    code = f"""
import resource, sys
from pathlib import Path
from stlsynth.errors import UsageError
from stlsynth.train.log import TrainLog
resource.setrlimit(resource.RLIMIT_FSIZE, ({len(before) + 500}, {len(before) + 500}))
log = TrainLog(Path({str(prev)!r}), {{}}, append=True)
try:
    for i in range(100):
        log.write({{"iteration": i, "pad": "x" * 100}})
    log.close()
except UsageError as exc:
    print("refused:", exc)
    sys.exit(2)
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert out.returncode == 2 and "File too large" in out.stdout, out.stdout + out.stderr
    assert prev.read_bytes() == before
    assert os.listdir(tmp_path) == ["prev.jsonl"]  # no temporary left


def test_training_log_is_put_in_place_whole(tmp_path):
    from stlsynth.train.log import TrainLog

    prev = tmp_path / "prev.csv"
    prev.write_text("iteration,a\n1,2\n")
    log = TrainLog(prev, {}, append=True)
    log.write({"iteration": 2, "a": 3})
    assert prev.read_text() == "iteration,a\n1,2\n"  # unchanged until the log is closed
    log.close()
    log.close()
    assert prev.read_text() == "iteration,a\n1,2\n2,3\n"


# ------------------------------------------------------------ resume contradictions


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    from stlsynth.train import train

    ck = tmp_path_factory.mktemp("ck") / "ck.pt"
    train(load_spec(UNI), iters=4, rho=0.3, checkpoint=ck, checkpoint_every=4, **FAST)
    return ck


@pytest.mark.parametrize("given, named", [(dict(rho=0.5), "rho=0.5"),
                                          (dict(beta=0.99), "beta=0.99"),
                                          (dict(method="lagrangian"), "method=lagrangian")])
def test_resume_refuses_options_that_contradict_the_checkpoint(checkpoint, tmp_path, given,
                                                               named):
    from stlsynth.train import train

    with pytest.raises(UsageError, match=named):
        train(load_spec(UNI), resume=checkpoint, out=tmp_path / "m.pt", iters=8, **given)
    assert not (tmp_path / "m.pt").exists()


def test_resume_with_fewer_iters_than_done_is_refused(checkpoint, tmp_path):
    from stlsynth.train import train

    with pytest.raises(UsageError, match="already run 4 iterations"):
        train(load_spec(UNI), resume=checkpoint, out=tmp_path / "m.pt", iters=2)
    res = run("train", UNI, "--resume", checkpoint, "--out", tmp_path / "m.pt", "--rho", "0.7")
    assert res.exit_code == 2 and "--rho 0.7" in res.stderr, res.output


def test_resume_with_the_checkpoints_own_values_goes_on(checkpoint, tmp_path):
    from stlsynth.train import train

    r = train(load_spec(UNI), resume=checkpoint, out=tmp_path / "m.pt", iters=5, rho=0.3,
              **FAST)
    assert r.iterations == 5 and r.options["rho"] == 0.3


# ------------------------------------------------------------ path names


@pytest.mark.parametrize("cmd", ["check {long}.stl", "simulate {long}.pt --n 1",
                                 "simulate {uni} --n 1 --plot {long}.png",
                                 "risk {long}.pt --n 1000", "eval {uni} {long}.csv",
                                 "train {long}.stl", "export {long}.pt --torchscript x.pt",
                                 "train {uni} --rho 0.3 --iters 1 --no-compile --out {long}.pt",
                                 "sweep {long}.stl --out sw"])
def test_a_name_longer_than_the_file_system_allows_is_a_usage_error(tmp_path, cmd):
    args = cmd.format(long=tmp_path / ("a" * 300), uni=UNI).split()
    res = run(*args)
    assert res.exit_code == 2, res.output
    assert "too long" in res.stderr or "bytes long" in res.stderr, res.stderr


def test_check_outputs_is_silent_for_good_paths(tmp_path):
    got = check_outputs([Output(tmp_path / "m.pt", "the model file"), Output(None, "unused"),
                         Output(tmp_path / "l.jsonl", "the log", (".jsonl",))],
                        inputs=(UNI, None))
    assert got == [tmp_path / "m.pt", tmp_path / "l.jsonl"]
    assert json.dumps([str(p) for p in got])


# ------------------------------------------------------------ model file digests


def _edited(src: Path, dst: Path, edit) -> Path:
    import torch

    data = torch.load(src, weights_only=True)
    edit(data)
    torch.save(data, dst)
    return dst


@pytest.mark.parametrize("edit", [
    lambda d: d["controller_config"].update(activation="relu"),
    lambda d: d["controller_config"].update(time_scale=1.0),
    lambda d: d["metrics"].update(E_performance=99.0),
    lambda d: d["options"].update(rho=0.9),
    lambda d: d["cbf_config"].update(weights="softmax"),
    lambda d: d.update(seed=7),
    lambda d: d["extra"].update(note="x"),
])
def test_every_recorded_field_is_digested(tmp_path, edit):
    from stlsynth.errors import ModelFileError
    from stlsynth.modelfile import load_model
    from stlsynth.train import train

    m = tmp_path / "m.pt"
    train(load_spec(UNI), iters=2, out=m, **FAST)
    load_model(m)
    bad = _edited(m, tmp_path / "bad.pt", edit)
    with pytest.raises(ModelFileError, match="changed after training"):
        load_model(bad)
    res = run("simulate", bad, "--n", 2)
    assert res.exit_code == 2 and "changed after training" in res.stderr


@pytest.mark.parametrize("field, value", [("activation", "relu"), ("time_scale", 1.0),
                                          ("hidden", [5, 1])])
def test_a_shipped_old_digest_file_with_an_edited_config_is_refused(tmp_path, field, value):
    from stlsynth.errors import ModelFileError
    from stlsynth.modelfile import load_model

    src = ROOT / "models" / "unicycle_rho0.3.pt"
    load_model(src)  # the old (version 1) digest rule still loads the shipped models
    bad = _edited(src, tmp_path / "bad.pt", lambda d: d["controller_config"].update(
        {field: value}))
    with pytest.raises(ModelFileError, match="controller"):
        load_model(bad)


@pytest.mark.parametrize("field, value", [("hidden", [float("inf")]), ("n_states", float("inf")),
                                          ("hidden", [5.5]), ("n_controls", True),
                                          ("hidden", "5"), ("time_scale", float("inf")),
                                          ("activation", ["tanh"]), ("bogus", 1)])
def test_a_damaged_controller_config_is_a_model_file_error(tmp_path, field, value):
    res_path = _edited(ROOT / "models" / "unicycle_rho0.3.pt", tmp_path / "bad.pt",
                       lambda d: d["controller_config"].update({field: value}))
    res = run("simulate", res_path, "--n", 2)
    assert res.exit_code == 2 and "controller config" in res.stderr, res.output


def test_controller_refuses_fractional_and_infinite_sizes():
    from stlsynth.controller import Controller

    for hidden in ((5.5,), (float("inf"),), (True,), 5, "5"):
        with pytest.raises(UsageError, match="[Hh]idden"):
            Controller(3, 2, hidden)
    with pytest.raises(UsageError, match="state"):
        Controller(float("inf"), 2, (5,))
    assert Controller(3, 2, (5.0,)).hidden == (5,)


# ------------------------------------------------------------ the Python API


@pytest.mark.parametrize("kw, named", [
    (dict(rho="0.3"), "rho"), (dict(rho=True), "rho"), (dict(iters="5"), "iters"),
    (dict(iters=2.5), "iters"), (dict(hidden=5), "hidden"), (dict(hidden=(5.5,)), "hidden"),
    (dict(out=123), "out"), (dict(log=["l.jsonl"]), "log"), (dict(compile="no"), "compile"),
    (dict(betas=(0.9,)), "betas"), (dict(method=3), "method"),
])
def test_train_controller_names_the_keyword_of_a_wrong_type(tmp_path, kw, named):
    import stlsynth

    with pytest.raises(UsageError, match=rf"\b{named}\b"):
        stlsynth.train_controller(load_spec(UNI), **{**FAST, **kw})


def test_train_controller_with_a_path_says_to_load_the_spec():
    import stlsynth

    with pytest.raises(UsageError, match="load_spec"):
        stlsynth.train_controller(str(UNI), iters=1)


@pytest.mark.parametrize("kw, named", [(dict(betas=0.99), "betas"), (dict(betas="0.99"), "betas"),
                                       (dict(n="abc"), "n"), (dict(seed=1.5), "seed")])
def test_estimate_risk_names_the_keyword_of_a_wrong_type(kw, named):
    import stlsynth

    with pytest.raises(UsageError, match=rf"\b{named}\b"):
        stlsynth.estimate_risk(ROOT / "models" / "unicycle_rho0.3.pt", **{"n": 1000, **kw})
    with pytest.raises(UsageError, match="model"):
        stlsynth.estimate_risk(123, n=1000)


def test_simulate_and_load_model_refuse_a_non_path():
    import stlsynth

    for fn in (stlsynth.simulate_controller, stlsynth.load_model):
        with pytest.raises(UsageError, match="path"):
            fn(123)


@pytest.mark.parametrize("beta", ["1e-17", "1e-300", "5e-324"])
def test_risk_at_a_tiny_beta_is_no_math_error(beta):
    from stlsynth.risk import samples_needed

    assert samples_needed(float(beta), 0.95) == 1
    res = run("risk", ROOT / "models" / "unicycle_rho0.3.pt", "--n", 1000, "--beta", beta,
              "--json")
    assert res.exit_code == 0, res.output


# ------------------------------------------------------------ traces


MONITOR = ROOT / "specs" / "monitor_example.stl"


def _monitor_csv(tmp_path: Path, rows: list[str], header: str | None = None) -> Path:
    from stlsynth.spec import load_spec as load

    spec = load(MONITOR)
    head = header or ",".join(["trace", "step", *spec.states])
    p = tmp_path / "t.csv"
    p.write_text("\n".join([head, *rows]) + "\n")
    return p


def _rows(trace: str, value: float, steps: int, n_states: int) -> list[str]:
    return [",".join([trace, str(k), *[str(value)] * n_states]) for k in range(steps)]


def test_trace_ids_are_text_01_and_1_are_two_traces(tmp_path):
    from stlsynth.evaluate import evaluate_traces

    spec = load_spec(MONITOR)
    steps = spec.needed_steps + 1
    n = len(spec.states)
    p = _monitor_csv(tmp_path, _rows("01", 1.0, steps, n) + _rows("1", -50.0, steps, n))
    res = evaluate_traces(MONITOR, p)
    assert res.ids == ("01", "1") and res.n == 2


@pytest.mark.parametrize("bad", [",,,", "", "# a comment", "  "])
def test_an_empty_or_comment_row_among_the_data_is_refused_with_its_line(tmp_path, bad):
    spec = load_spec(MONITOR)
    steps = spec.needed_steps + 2
    rows = [",".join([str(k), *["1.0"] * len(spec.states)]) for k in range(steps)]
    rows.insert(3, bad if bad != ",,," else "," * len(spec.states))
    p = _monitor_csv(tmp_path, rows, header=",".join(["step", *spec.states]))
    res = run("eval", MONITOR, p)
    assert res.exit_code == 2 and "line 5" in res.stderr, res.output


def test_blank_lines_after_the_data_are_fine(tmp_path):
    spec = load_spec(MONITOR)
    rows = [",".join(["1.0"] * len(spec.states)) for _ in range(spec.needed_steps + 1)]
    p = _monitor_csv(tmp_path, [*rows, "", ""], header=",".join(spec.states))
    assert run("eval", MONITOR, p).exit_code == 0


# ------------------------------------------------------------ hangs and memory


@pytest.mark.parametrize("address", ["bogus:1", "127.0.0.1:1", "ray://bogus:1", "nope",
                                     "host:99999"])
def test_an_unreachable_ray_address_is_refused_at_once(address):
    pytest.importorskip("ray")
    import time

    t0 = time.perf_counter()
    res = run("risk", ROOT / "models" / "unicycle_rho0.3.pt", "--n", 1000, "--ray", address)
    assert res.exit_code == 2 and "ray" in res.stderr.lower(), res.output
    assert time.perf_counter() - t0 < 60


def test_simulate_counts_the_padding_and_refuses_a_huge_horizon_at_once(tmp_path):
    import time

    spec = tmp_path / "q.stl"
    text = (ROOT / "specs" / "quadrotor.stl").read_text()
    spec.write_text("\n".join("horizon 999999" if ln.startswith("horizon") else ln
                              for ln in text.splitlines()) + "\n")
    t0 = time.perf_counter()
    res = run("simulate", spec, "--n", 1)
    assert res.exit_code == 2 and "horizon" in res.stderr, res.output
    assert "report a bug" not in res.stderr
    assert time.perf_counter() - t0 < 60


def test_out_of_memory_in_a_built_in_plugin_is_not_blamed_on_it():
    import torch

    from stlsynth.rollout import _plugin_call

    plugin = registry.make("unicycle")

    def alloc(*a):
        raise RuntimeError("[enforce fail at alloc_cpu.cpp:114] DefaultCPUAllocator: can't "
                           "allocate memory: you tried to allocate 7400000000 bytes.")

    with pytest.raises(UsageError) as info:
        _plugin_call(plugin, "a rollout", alloc)
    assert "Out of memory" in str(info.value) and "report a bug" not in str(info.value)
    with pytest.raises(UsageError, match="Out of memory"):
        _plugin_call(plugin, "a rollout", lambda: (_ for _ in ()).throw(MemoryError()))
    assert torch.is_tensor(_plugin_call(plugin, "x", torch.zeros, 2))


# ------------------------------------------------------------ plugins


FAULTY_PLUGIN = '''
from stlsynth.dynamics.unicycle import Unicycle


class Faulty(Unicycle):
    mode = "{mode}"

    def step(self, x, u, p, k):
        out = super().step(x, u, p, k)
        if k == 3:
            if self.mode == "raise":
                raise ValueError("bad step")
            return out[:, :2]
        return out
'''


def _faulty_spec(tmp_path: Path, mode: str) -> Path:
    (tmp_path / "faulty.py").write_text(FAULTY_PLUGIN.replace("{mode}", mode))
    spec = tmp_path / "f.stl"
    spec.write_text(UNI.read_text().replace("dynamics unicycle", "dynamics faulty.py:Faulty"))
    return spec


@pytest.mark.parametrize("mode, message", [("raise", "ValueError: bad step"),
                                           ("shape", "shape [2, 2]")])
def test_train_names_a_faulty_plugin_as_simulate_does(tmp_path, mode, message):
    spec = _faulty_spec(tmp_path, mode)
    for cmd in (["simulate", spec, "--n", 2], ["train", spec, *_TINY,
                                               "--out", tmp_path / "m.pt"]):
        res = run(*cmd)
        assert res.exit_code == 2 and message in res.stderr and "step 3" in res.stderr, \
            res.output
    assert not (tmp_path / "m.pt").exists()


def test_a_plugin_raising_system_exit_on_import_is_a_usage_error(tmp_path):
    (tmp_path / "quits.py").write_text("raise SystemExit(0)\n")
    spec = tmp_path / "q.stl"
    spec.write_text(UNI.read_text().replace("dynamics unicycle", "dynamics quits.py:X"))
    for cmd in (["check", spec], ["simulate", spec, "--n", 2],
                ["train", spec, *_TINY, "--out", tmp_path / "m.pt"]):
        res = run(*cmd)
        assert res.exit_code == 2 and "SystemExit" in res.stderr, res.output


def test_simulate_of_a_folder_is_a_usage_error(tmp_path):
    (tmp_path / "dir").mkdir()
    res = run("simulate", tmp_path / "dir", "--n", 1)
    assert res.exit_code == 2 and "folder" in res.stderr, res.output


# ------------------------------------------------------------ one rule for NaN / inf


def _variant(tmp_path: Path, name: str, **lines: str) -> Path:
    text = UNI.read_text().splitlines()
    out = []
    for ln in text:
        key = ln.split(" ", 1)[0]
        if key in lines:
            if lines[key] is not None:
                out.append(lines.pop(key))
            continue
        if ln.startswith("    outside"):
            continue  # the E3 line's continuation
        out.append(ln)
    out += [v for v in lines.values() if v]
    p = tmp_path / name
    p.write_text("\n".join(out) + "\n")
    return p


def _episode(env, steps: int):
    import numpy as np

    env.reset(seed=0)
    info = {}
    for _ in range(steps):
        _, reward, term, _, info = env.step(np.zeros(2))
        assert np.isfinite(reward)
        if term:
            break
    return info


def test_gym_refuses_what_simulate_and_eval_refuse(tmp_path):
    pytest.importorskip("gymnasium")
    from stlsynth.gym import SpecEnv

    inf_region = _variant(tmp_path, "inf.stl", spec="spec G[1,20] in(Z)",
                          region="region Z = 1/(x-x)")
    assert run("simulate", inf_region, "--n", 2).exit_code == 2
    env = SpecEnv(inf_region)
    with pytest.raises(UsageError, match="robustness .* infinite"):
        _episode(env, 30)
    nan_reward = _variant(tmp_path, "nan.stl",
                          reward="reward log(-1 - x^2) discount 0.9 over [1, 20]")
    assert run("simulate", nan_reward, "--n", 2).exit_code == 2
    with pytest.raises(UsageError, match="performance .* NaN"):
        _episode(SpecEnv(nan_reward), 30)


def test_gym_on_a_constant_spec(tmp_path):
    pytest.importorskip("gymnasium")
    from stlsynth.gym import SpecEnv

    true = _variant(tmp_path, "true.stl", spec="spec true")
    with pytest.raises(UsageError, match="robustness_weight=0"):
        SpecEnv(true)
    info = _episode(SpecEnv(true, robustness_weight=0.0), 30)  # was NaN from 0 * inf
    assert info["satisfied"] is True


@pytest.mark.parametrize("edit, named", [
    (dict(region="region E1 = 1 - ((x-2)^2 + (y-8)^2)"), "region E1"),
    (dict(weights="weights softmax"), "weights"),
])
def test_eval_with_a_model_compares_the_whole_spec(tmp_path, edit, named):
    import numpy as np

    model = ROOT / "models" / "unicycle_rho0.3.pt"
    spec = load_spec(UNI)
    text = UNI.read_text()
    if "region" in edit:
        text = text.replace("region E1 = 1 - 2/3*((x-2)^2 + (y-8)^2)", edit["region"])
    else:
        text = text.replace("weights squared", edit["weights"])
    other = tmp_path / "other.stl"
    other.write_text(text)
    traces = tmp_path / "t.npy"
    np.save(traces, np.zeros((2, spec.horizon + 1, 3)))
    assert run("eval", UNI, traces, "--model", model).exit_code == 0
    res = run("eval", other, traces, "--model", model)
    assert res.exit_code == 2 and named in res.stderr, res.output


# ------------------------------------------------------------ messages


def test_the_nesting_limit_says_what_counts():
    from stlsynth.errors import SpecError
    from stlsynth.spec import spec_from_text

    spec_from_text("signals x\nhorizon 3\nspec " + "(" * 250 + "x > 0" + ")" * 250)  # accepted
    with pytest.raises(SpecError, match="parentheses are not"):
        spec_from_text("signals x\nhorizon 3\nspec " + "!" * 250 + "x > 0")


def test_train_on_a_spec_with_nan_robustness_says_nan(tmp_path):
    spec = _variant(tmp_path, "nan.stl", spec="spec G[1,20] in(Z)",
                    region="region Z = sqrt(-1 - x^2)")
    res = run("train", spec, *_TINY, "--out", tmp_path / "m.pt")
    assert res.exit_code == 2 and "NaN" in res.stderr, res.output
    assert "does not depend on the controller" not in res.stderr


def test_a_bad_dynamics_flag_is_blamed_not_the_stored_spec(tmp_path):
    res = run("simulate", ROOT / "models" / "unicycle_rho0.3.pt", "--n", 2,
              "--dynamics", tmp_path / "nothere.py:X")
    assert res.exit_code == 2 and "--dynamics" in res.stderr, res.output
    assert "no longer checks" not in res.stderr and "Restore" not in res.stderr


@pytest.mark.parametrize("name", ["c:skull:.stl", "[bold]x[red].stl", ":warning:.stl"])
def test_user_text_is_printed_faithfully_no_emoji_no_markup(tmp_path, monkeypatch, name):
    monkeypatch.chdir(tmp_path)
    res = run("check", name)
    assert res.exit_code == 2 and name in res.stderr, res.stderr
    spec = _copy_spec(tmp_path / "ok.stl")
    plot = name.replace(".stl", ".png")
    res = run("simulate", spec, "--n", 2, "--plot", plot)
    assert res.exit_code == 0 and plot in res.stdout, res.output


def test_simulate_takes_counts_as_risk_does():
    res = run("simulate", UNI, "--n", "1e1", "--json")
    assert res.exit_code == 0 and json.loads(res.stdout)["n"] == 10, res.output
    assert run("simulate", UNI, "--n", "1.5").exit_code == 2


def test_sweep_names_the_training_option_of_a_wrong_type(tmp_path):
    from stlsynth.sweep import run_sweep

    with pytest.raises(UsageError, match=r"\biters\b"):
        run_sweep(UNI, "0.1", "0", tmp_path / "sw", risk_n=1000, train_options={"iters": "5"})
    assert not (tmp_path / "sw").exists()


def test_library_paths_of_the_wrong_type_are_usage_errors(tmp_path):
    from stlsynth.outputs import check_output_path
    from stlsynth.simulate import save_trajectories, simulate

    with pytest.raises(UsageError, match="str or pathlib.Path"):
        load_spec(123)
    with pytest.raises(UsageError, match="str or pathlib.Path"):
        check_output_path(123, None, "a model file")
    with pytest.raises(UsageError, match="str or pathlib.Path"):
        save_trajectories(simulate(UNI, n=2), 4.5)
