"""Issue 12: the trainer's errors name keyword arguments to library callers (``batch=16``)
and only the CLI spells them as its flags (``--batch 16``), each one a flag that ``train``
really takes."""

from __future__ import annotations

import re

import pytest
import typer
from typer.testing import CliRunner

import stlsynth.train
from stlsynth.cli import app
from stlsynth.errors import UsageError
from stlsynth.spec import load_spec
from stlsynth.train import make_options

SPEC = "specs/unicycle.stl"
FAST = dict(compile=False, val_samples=16, validation_samples=16, certify_samples=16)


@pytest.fixture(scope="module")
def spec():
    return load_spec(SPEC)


def _train_flags() -> set[str]:
    """Every flag of ``stlsynth train`` (both halves of the on/off pairs)."""
    cmd = typer.main.get_command(app).commands["train"]
    return {o for p in cmd.params for o in (*p.opts, *p.secondary_opts) if o.startswith("--")}


def test_library_batch_beta_error_names_keywords(spec, tmp_path):
    out = tmp_path / "m.pt"
    with pytest.raises(UsageError) as info:
        stlsynth.train.train(spec, batch=16, beta=0.99, iters=1, out=out, **FAST)
    msg = info.value.message
    assert msg.startswith("batch=16 is too small for beta=0.99:"), msg
    assert "Use batch=100 or more." in msg
    assert "--" not in msg and str(info.value) == msg
    assert not out.exists()


def test_cli_batch_beta_error_names_flags(tmp_path):
    out = tmp_path / "m.pt"
    res = CliRunner().invoke(app, ["train", SPEC, "--batch", "16", "--beta", "0.99",
                                   "--iters", "1", "--no-compile", "--out", str(out)])
    assert res.exit_code == 2, res.output
    text = " ".join(res.output.split())  # the console may wrap the paragraph
    assert "--batch 16 is too small for --beta 0.99:" in text
    assert "Use --batch 100 or more." in text
    assert "batch=" not in text and "Traceback" not in text
    assert not out.exists()


# Each makes check_options (or train's own checks) refuse one value; the keyword it must name.
BAD = [
    (dict(threads=-1), "threads"),
    (dict(robustness_weight=-1.0), "robustness_weight"),
    (dict(lr_final=2.0), "lr_final"),
    (dict(rho=float("inf")), "rho"),
    (dict(tau=0.5), "tau"),
    (dict(iters=-1), "iters"),
    (dict(lr_stl=0.0), "lr_stl"),
    (dict(betas_stl=(0.9, 1.5)), "betas_stl"),
    (dict(eps=0.0), "eps"),
    (dict(reset_every=-1), "reset_every"),
    (dict(decide="quantile", quantile=0.0), "quantile"),
    (dict(decide_samples=0), "decide_samples"),
    (dict(restarts=0), "restarts"),
    (dict(restart_iters=0), "restart_iters"),
    (dict(val_every=0), "val_every"),
    (dict(validation_samples=0), "validation_samples"),
    (dict(init_scale=0.0), "init_scale"),
    (dict(time_scale=-1.0), "time_scale"),
    (dict(seed=-1), "seed"),
    (dict(validation_seed=2**63 - 1), "validation_seed"),
    (dict(seed=5, certify_seed=5), "certify_seed"),
    (dict(certify_samples=-1), "certify_samples"),
    (dict(multiplier=-1.0), "multiplier"),
    (dict(dual_lr=-1.0), "dual_lr"),
    (dict(multiplier=3.0, multiplier_max=1.0), "multiplier_max"),
    (dict(hidden=(0,)), "hidden"),
    (dict(lr_schedule="step"), "lr_schedule"),
    (dict(grad_stl="median"), "grad_stl"),
]


@pytest.mark.parametrize("kw, name", BAD, ids=[n for _, n in BAD])
def test_option_errors_name_the_keyword_and_a_real_flag(spec, kw, name):
    with pytest.raises(UsageError) as info:
        make_options(spec, **kw)
    msg, cli = info.value.message, info.value.render_cli()
    assert "--" not in msg, msg
    assert re.search(rf"(?<![\w-]){name}(?![\w-])", msg), msg
    flag = "--" + name.replace("_", "-")
    assert re.search(rf"{flag}(?![\w-])", cli), cli
    assert set(re.findall(r"--[a-z][a-z0-9-]*", cli)) <= _train_flags(), cli


@pytest.mark.parametrize("kw, name", [
    (dict(log_every=0), "log_every"),
    (dict(checkpoint_every=-1), "checkpoint_every"),
    (dict(checkpoint_every=5), "checkpoint_every"),  # no checkpoint path
])
def test_train_own_errors_name_the_keyword_and_a_real_flag(spec, kw, name):
    with pytest.raises(UsageError) as info:
        stlsynth.train.train(spec, iters=1, **kw, **FAST)
    msg, cli = info.value.message, info.value.render_cli()
    assert msg.startswith(f"{name} ") and "--" not in msg, msg
    assert cli.startswith("--" + name.replace("_", "-") + " "), cli
    assert set(re.findall(r"--[a-z][a-z0-9-]*", cli)) <= _train_flags(), cli


def test_progress_every_is_named_as_a_keyword(spec):
    with pytest.raises(UsageError, match="^progress_every must be a positive integer"):
        stlsynth.train.train(spec, iters=1, progress_every=0, **FAST)
