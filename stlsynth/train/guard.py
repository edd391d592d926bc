"""Checks of a training run's arguments made before any work: the files it will write
(:func:`train_outputs`, checked together by :func:`stlsynth.outputs.check_outputs`) and
what a resume may and may not change (:func:`resume_options`)."""

from __future__ import annotations

import math
import types
from pathlib import Path
from typing import Any

from stlsynth.errors import UsageError, arg
from stlsynth.outputs import Output

#: The log suffixes :class:`~stlsynth.train.log.TrainLog` writes.
LOG_SUFFIXES = (".jsonl", ".csv")


def train_outputs(out: str | Path | None, checkpoint: str | Path | None,
                  log: str | Path | None) -> list[Output]:
    """The files :func:`stlsynth.train.train` writes (None: not written)."""
    return [Output(out, "a model file"), Output(checkpoint, "a checkpoint"),
            Output(log, "a training log", LOG_SUFFIXES)]


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, list | tuple) and isinstance(b, list | tuple):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, float | int) and isinstance(b, float | int) and \
            not isinstance(a, bool) and not isinstance(b, bool):
        return a == b or (math.isnan(a) and math.isnan(b))
    return a == b


def resume_options(path: str | Path, saved: dict, given: dict, done: int,
                   preset: str | None) -> dict:
    """The options of a resumed run: the checkpoint's ``saved`` options with ``iters`` from
    ``given`` (the caller's options). :class:`UsageError` when ``given`` sets any other
    option to a value other than the checkpoint's (a resume continues that run; it cannot
    change it), names a ``preset``, or asks for fewer ``iters`` than the ``done``
    iterations."""
    if preset is not None:
        raise UsageError(f'{arg("preset")} does not apply to a resume: checkpoint "{path}" '
                         "continues with the options it was started with. Leave out "
                         f"{arg('preset')}.")
    clash = [k for k, v in given.items() if k != "iters" and k in saved
             and not _same(v, saved[k])]
    unknown = [k for k in given if k != "iters" and k not in saved]
    if clash or unknown:
        parts = [f"{arg(k, _show(given[k]))} (the checkpoint's: {_show(saved[k])})"
                 for k in clash] + [f"{arg(k)} (not recorded in the checkpoint)"
                                    for k in unknown]
        names = " and ".join(arg(k) for k in clash + unknown)
        raise UsageError(f'Checkpoint "{path}" continues a run with its own options, but '
                         f"{', '.join(parts)} would change them. A resume can change only "
                         f"{arg('iters')}: leave out {names}, or start a new run.")
    out = dict(saved)
    if "iters" in given:
        iters = given["iters"]
        if isinstance(iters, int) and not isinstance(iters, bool) and iters < done:
            raise UsageError(f'Checkpoint "{path}" has already run {done} iterations, more '
                             f"than {arg('iters', iters)}: give {arg('iters')} of at least "
                             f"{done} (the run's total, not the iterations still to do).")
        out["iters"] = iters
    return out


def _show(v: Any) -> str:
    if isinstance(v, list | tuple):
        return ",".join(_show(x) for x in v)
    return f"{v:g}" if isinstance(v, float) else str(v)


def spec_files(spec: Any) -> list[Path]:
    """The files a checked spec was read from: the spec file and, for a file plugin
    (``dynamics path/to/file.py:Class``), the plugin file (both places it may resolve)."""
    files = [] if spec.filename is None else [Path(spec.filename)]
    where = (spec.dynamics or "").rpartition(":")[0]
    if where.endswith(".py") or "/" in where or "\\" in where:
        if spec.filename is not None and not Path(where).is_absolute():
            files.append(Path(spec.filename).parent / where)
        files.append(Path(where))
    return files


def check_call(spec: Any, paths: dict[str, Any], options: dict[str, Any]) -> None:
    """The arguments of :func:`stlsynth.train.train` of the right types, else
    :class:`UsageError` naming the keyword: ``spec`` a checked
    :class:`~stlsynth.spec.model.Spec` (not a path), each of ``paths`` (keyword -> value) a
    str, Path or None, and each option of its :class:`~stlsynth.train.TrainOptions` type
    (:func:`check_option_types`)."""
    from stlsynth.spec.model import Spec

    if not isinstance(spec, Spec):
        hint = (f" Load it first: train(load_spec({str(spec)!r}), ...)."
                if isinstance(spec, str | Path) else "")
        raise UsageError(f"spec must be a checked Spec (stlsynth.load_spec(path)); got "
                         f"{type(spec).__name__} {_short(spec)}.{hint}")
    for name, value in paths.items():
        if value is not None and not isinstance(value, str | Path):
            raise UsageError(f"{arg(name)} must be a file path (str or pathlib.Path) or None; "
                             f"got {type(value).__name__} {_short(value)}.")
    check_option_types(options)


def _short(v: Any) -> str:
    text = repr(v)
    return text if len(text) <= 60 else text[:57] + "..."


def check_option_types(options: dict[str, Any]) -> None:
    """Each of ``options`` (name -> value) of the type its
    :class:`~stlsynth.train.TrainOptions` field declares (an int for ``int``: not 2.5, not
    True, not "5"; a number for ``float``; True/False for ``bool``; text for ``str``;
    a sequence of the element type for ``tuple[...]``; None where the field allows it),
    else :class:`UsageError` naming the keyword. Names that are no field are left to
    :func:`~stlsynth.train.make_options`, which names the fault."""
    import dataclasses
    import typing

    from stlsynth.train.options import TrainOptions

    hints = typing.get_type_hints(TrainOptions)
    names = {f.name for f in dataclasses.fields(TrainOptions)}
    for name, value in options.items():
        if name not in names or _fits(value, hints[name]):
            continue
        raise UsageError(f"{arg(name)} must be {_describe(hints[name])}; got "
                         f"{type(value).__name__} {_short(value)}.")


def _fits(value: Any, hint: Any) -> bool:
    import typing

    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        return any(_fits(value, a) for a in args)
    if hint is type(None):
        return value is None
    if hint is bool:
        return isinstance(value, bool)
    if hint is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if hint is float:
        return isinstance(value, int | float) and not isinstance(value, bool)
    if hint is str:
        return isinstance(value, str)
    if origin is tuple:
        if not isinstance(value, list | tuple):
            return False
        if len(args) == 2 and args[1] is Ellipsis:
            return all(_fits(v, args[0]) for v in value)
        return len(value) == len(args) and all(_fits(v, a) for v, a in zip(value, args,
                                                                            strict=True))
    if origin is typing.Literal:
        return value in args
    return True  # a type this check does not know: make_options judges the value


def _describe(hint: Any) -> str:
    import typing

    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_describe(a) for a in args)
    if hint is type(None):
        return "None"
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            each = "whole numbers" if args[0] is int else "numbers"
            return f"a sequence of {each} such as (16, 16)"
        return f"a sequence of {len(args)} numbers such as (0.95, 0.95)"
    return {bool: "True or False", int: "a whole number (int)", float: "a number",
            str: "text (str)"}.get(hint, str(hint))


def check_plugin(spec: Any) -> None:
    """Simulate two scenarios with a fresh controller as ``simulate`` does (the plugin
    checked by :func:`stlsynth.rollout.check_dynamics`, the robustness by
    :func:`stlsynth.checks.check_finite_scores`), so a plugin that raises or returns the
    wrong shape, or a spec whose robustness is NaN, is named before training builds
    anything."""
    if spec.dynamics is None:
        return  # training refuses a signals-only spec with its own message
    from stlsynth.checks import check_finite_scores
    from stlsynth.dynamics.registry import make
    from stlsynth.rollout import simulate_chunks
    from stlsynth.semantics.exact import exact_robustness
    from stlsynth.simulate import fresh_controller
    from stlsynth.spec.nnf import constant_value

    plugin = make(spec.dynamics, Path(spec.filename).parent if spec.filename else None)
    chunk = next(simulate_chunks(spec, plugin, fresh_controller(plugin), 2,
                                 scores={"robustness": exact_robustness(spec)}))
    check_finite_scores(chunk.scores["robustness"].double().numpy(), "robustness",
                        infinite_ok=constant_value(spec) is not None)
