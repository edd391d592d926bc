"""The model file: what ``stlsynth train`` writes and ``simulate``/``risk`` read.

A ``torch.save`` of one dict holding plain types (str, int, float, bool, None, lists, tuples,
dicts) and tensors only, so it loads with ``torch.load(weights_only=True)``: a file that
needs any other object (a pickle whose ``__reduce__`` would run code) is refused before
anything in it runs. Keys (format version 1):

=====================  =============================================================
``format``             ``"stlsynth-model"``
``format_version``     ``1``
``spec_text``          the spec source (re-checked on load)
``spec_filename``      where it came from (or None); ``spec_dir``: its absolute folder
``dynamics``           the plugin name as written in the spec
``controller_config``  ``Controller.config()``; ``controller_state``: its state_dict
``cbf_config``         keyword arguments of ``SmoothCBF(spec, **cbf_config)``;
                       ``cbf_state``: its state_dict (both None without a CBF)
``options``            training options; ``seed``; ``metrics``; ``extra`` (free-form)
``versions``           stlsynth, torch, python, numpy; ``created``: ISO time (UTC)
``digest``             SHA-256 of ``spec_text`` (``spec``), of the stored weights
                       (``weights``) and (digest ``version`` 2) of every other field
                       (``record``: controller and CBF config, options, metrics, seed,
                       extra, ...), checked on load. Files written before the ``record``
                       digest (no ``version``) load with their controller config checked
                       strictly and against their recorded options; files written before
                       digests were recorded have none
=====================  =============================================================

What loading runs: nothing from the file. Tensors load with ``weights_only=True``, and the
stored spec's ``dynamics`` line may name only a built-in or installed plugin: a spec that
names a module or a file (``helper.py:Foo``) is refused unless the caller names the plugin
(``dynamics=``) or trusts the file's code (``trust_plugins=True``). See docs/security.md.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import math
import pickle
import platform
import re
import warnings
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from stlsynth import __version__
from stlsynth.checks import MAX_SPEC_BYTES, check_input_file
from stlsynth.controller import Controller
from stlsynth.dynamics.base import Dynamics
from stlsynth.errors import (
    ModelFileError,
    StlsynthError,
    UntrustedCodeError,
    UsageError,
    arg,
)
from stlsynth.outputs import atomic_write, check_output_path
from stlsynth.spec.model import Spec

FORMAT = "stlsynth-model"
FORMAT_VERSION = 1
#: First bytes of a torch zip archive and of a legacy torch pickle.
MAGIC = (b"PK\x03\x04", b"\x80")
_REQUIRED = ("spec_text", "spec_filename", "dynamics", "controller_config", "controller_state",
             "cbf_config", "cbf_state", "options", "seed", "metrics", "versions", "created")


@dataclass
class TrainedModel:
    """A loaded model file: the re-checked spec, its dynamics, the trained controller and CBF."""

    spec: Spec
    dynamics: Dynamics
    controller: Controller
    cbf: Any | None
    options: dict = field(default_factory=dict)
    seed: int | None = None
    metrics: dict = field(default_factory=dict)
    versions: dict = field(default_factory=dict)
    created: str = ""
    extra: dict = field(default_factory=dict)
    path: Path | None = None
    #: the ``dynamics``/``trust_plugins`` it was loaded with (to load it again the same way)
    load_options: dict = field(default_factory=dict)


def package_versions() -> dict[str, str]:
    """Versions recorded in model files."""
    return {"stlsynth": str(__version__), "torch": str(torch.__version__),
            "python": platform.python_version(), "numpy": str(np.__version__)}


def _check_plain(obj: Any, where: str) -> None:
    if obj is None or type(obj) in (bool, int, float, str) or isinstance(obj, torch.Tensor):
        return
    if isinstance(obj, list | tuple):
        for i, v in enumerate(obj):
            _check_plain(v, f"{where}[{i}]")
        return
    if isinstance(obj, Mapping):
        for k, v in obj.items():
            if not isinstance(k, str | int):
                raise TypeError(f"model file field {where}: key {k!r} is not a str or int")
            _check_plain(v, f"{where}[{k!r}]")
        return
    raise TypeError(f"model file field {where} holds a {type(obj).__name__}; only plain types "
                    "and tensors may be stored (weights_only loading)")


def spec_digest(text: str) -> str:
    """SHA-256 (hex) of a spec text, as recorded in model files."""
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def weights_digest(controller_state: Mapping, cbf_state: Mapping | None) -> str:
    """SHA-256 (hex) over the names, dtypes, shapes and bytes of the stored weights."""
    h = hashlib.sha256()
    for part, state in (("controller", controller_state), ("cbf", cbf_state or {})):
        for name in sorted(state):
            t = state[name].detach().cpu().contiguous().reshape(-1)
            h.update(f"{part}/{name}/{t.dtype}/{tuple(t.shape)}\n".encode())
            h.update(t.view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


#: Digest version 2 adds ``record`` (every field other than the spec text and weights).
DIGEST_VERSION = 2
#: The fields the spec and weights digests cover (the record digest covers the rest).
_OWN_DIGESTS = ("digest", "spec_text", "controller_state", "cbf_state")


def _feed(h: Any, obj: Any) -> None:
    """Add plain data or tensors to hash ``h`` in an unambiguous, type-tagged encoding
    (lists and tuples alike: a tuple may come back from a file as either)."""
    if obj is None or isinstance(obj, bool):
        h.update(b"N" if obj is None else b"T" if obj else b"F")
    elif isinstance(obj, int):
        h.update(b"i%d;" % obj)
    elif isinstance(obj, float):
        h.update(b"f" + obj.hex().encode() + b";")
    elif isinstance(obj, str):
        b = obj.encode("utf-8", "surrogatepass")
        h.update(b"s%d:" % len(b) + b)
    elif isinstance(obj, torch.Tensor):
        t = obj.detach().cpu().contiguous().reshape(-1)
        h.update(f"t{t.dtype}{tuple(obj.shape)}:".encode())
        h.update(t.view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    elif isinstance(obj, list | tuple):
        h.update(b"l%d:" % len(obj))
        for v in obj:
            _feed(h, v)
    elif isinstance(obj, Mapping):
        items = sorted(obj.items(), key=lambda kv: (type(kv[0]).__name__, str(kv[0])))
        h.update(b"d%d:" % len(items))
        for k, v in items:
            _feed(h, k)
            _feed(h, v)
    else:
        raise TypeError(f"cannot digest a {type(obj).__name__}")


def record_digest(data: Mapping) -> str:
    """SHA-256 (hex) of every field of a model file's dict but the spec text and weights
    (which have their own digests) and the digest itself: what the model does (controller
    and CBF config) and what it reports (metrics, options, seed, extra, versions)."""
    h = hashlib.sha256()
    _feed(h, {k: v for k, v in data.items() if k not in _OWN_DIGESTS})
    return h.hexdigest()


def save_model(path: str | Path, *, spec: Spec, controller: Controller, cbf: Any | None = None,
               cbf_config: Mapping | None = None, options: Mapping | None = None,
               seed: int | None = None, metrics: Mapping | None = None,
               extra: Mapping | None = None) -> Path:
    """Write a model file atomically (:func:`stlsynth.outputs.atomic_write`), never over
    the spec file it was trained on.

    ``cbf`` is H2's ``SmoothCBF`` (its ``state_dict`` is stored) and ``cbf_config`` the
    keyword arguments that rebuild it from the spec (default: ``cbf.config()`` if it has one).
    """
    path = check_output_path(path, None, "a model file", inputs=(spec.filename,))
    if cbf is not None and cbf_config is None:
        cbf_config = cbf.config() if hasattr(cbf, "config") else {}
    data = {
        "format": FORMAT, "format_version": FORMAT_VERSION,
        "spec_text": spec.source, "spec_filename": spec.filename,
        "spec_dir": (str(Path(spec.filename).resolve().parent) if spec.filename else None),
        "dynamics": spec.dynamics,
        "controller_config": controller.config(),
        "controller_state": {k: v.detach().cpu() for k, v in controller.state_dict().items()},
        "cbf_config": dict(cbf_config) if cbf is not None else None,
        "cbf_state": ({k: v.detach().cpu() for k, v in cbf.state_dict().items()}
                      if cbf is not None else None),
        "options": dict(options or {}), "seed": seed, "metrics": dict(metrics or {}),
        "extra": dict(extra or {}), "versions": package_versions(),
        "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
    }
    _check_plain(data, "model")
    data["digest"] = {"version": DIGEST_VERSION, "spec": spec_digest(data["spec_text"]),
                      "weights": weights_digest(data["controller_state"], data["cbf_state"]),
                      "record": record_digest(data)}
    with atomic_write(path, "a model file") as fh:
        torch.save(data, fh)
    return path


def _read(path: Path, map_location: Any) -> dict:
    if not path.exists():
        raise ModelFileError(f'Model file "{path}" not found. Give the path of a file written '
                             "by stlsynth train.")
    if path.is_dir():
        raise ModelFileError(f'"{path}" is a folder, not a model file.')
    check_input_file(path, "Model file", expansion=2.0)
    if path.stat().st_size == 0:
        raise ModelFileError(f'Model file "{path}" is empty (0 bytes): it was never written '
                             "completely. Retrain, or copy the file again.")
    with path.open("rb") as fh:
        head = fh.read(4)
    if not head.startswith(MAGIC):
        raise ModelFileError(f'"{path}" is not a model file: it is no torch archive (stlsynth '
                             "train writes one). Give a .pt file written by stlsynth train.")
    try:
        with warnings.catch_warnings():  # torch warns about foreign pickle protocols
            warnings.simplefilter("ignore", UserWarning)
            data = torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as exc:
        lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()] or [type(exc).__name__]
        first = next((ln for ln in lines if "unsupported" in ln.lower()), lines[0])
        raise ModelFileError(
            f'Refused to load "{path}": it is not a stlsynth model file, or it holds Python '
            "objects other than tensors and plain data (loading them could run code, so "
            f"nothing in it was executed). Detail: {first[:300]}") from None
    except (RuntimeError, EOFError, OSError, ValueError, KeyError, IndexError,
            AttributeError, TypeError) as exc:
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
        first = re.split(r"\. (?=This |If you )", first)[0].rstrip(". ") or "empty file"
        raise ModelFileError(
            f'Cannot read model file "{path}": it is truncated, corrupt or not a torch file '
            f"({type(exc).__name__}: {first[:200]}). Retrain, or copy the file again.") from None
    if not isinstance(data, dict) or "format" not in data:
        hint = ""
        if isinstance(data, Mapping) and data and all(isinstance(v, torch.Tensor)
                                                      for v in data.values()):
            hint = " It looks like a plain state_dict."
        raise ModelFileError(f'"{path}" is not a stlsynth model file (no format tag).{hint} '
                             "Give a file written by stlsynth train.")
    if data["format"] != FORMAT:
        raise ModelFileError(f'"{path}" is a "{data["format"]}" file, not a stlsynth model '
                             "file. Give a file written by stlsynth train.")
    version = data.get("format_version")
    if type(version) is not int or version > FORMAT_VERSION or version < 1:  # not True
        raise ModelFileError(f'"{path}" has model format version {version!r}; this stlsynth '
                             f"({__version__}) reads version {FORMAT_VERSION}. Use the stlsynth "
                             "that wrote it, or retrain.")
    missing = [k for k in _REQUIRED if k not in data]
    if missing:
        raise ModelFileError(f'Model file "{path}" lacks {", ".join(missing)}: it is damaged or '
                             "was not written by stlsynth train. Retrain.")
    for key, (types, expected) in _FIELD_TYPES.items():
        value = data.get(key)
        if isinstance(value, bool) and bool not in types or not isinstance(value, types):
            raise ModelFileError(f'Model file "{path}": field "{key}" should be {expected} but '
                                 f"is of type {type(value).__name__}; the file is damaged or was "
                                 "not written by stlsynth train. Retrain.")
    for key in ("controller_state", "cbf_state"):
        _check_weights(path, key, data[key] or {})
    return data


#: Field -> (accepted types, what belongs there), checked on load.
_FIELD_TYPES: dict[str, tuple[tuple[type, ...], str]] = {
    "spec_text": ((str,), "the spec text"),
    "spec_filename": ((str, type(None)), "a file name or None"),
    "spec_dir": ((str, type(None)), "a folder name or None"),
    "dynamics": ((str, type(None)), "a dynamics name"),
    "controller_config": ((Mapping,), "a mapping of controller options"),
    "controller_state": ((Mapping,), "a mapping of weight tensors"),
    "cbf_config": ((Mapping, type(None)), "a mapping of CBF options or None"),
    "cbf_state": ((Mapping, type(None)), "a mapping of CBF parameter tensors or None"),
    "options": ((Mapping,), "a mapping of training options"),
    "seed": ((int, type(None)), "an integer seed or None"),
    "metrics": ((Mapping,), "a mapping of metrics"),
    "extra": ((Mapping, type(None)), "a mapping or None"),
    "versions": ((Mapping,), "a mapping of package versions"),
    "created": ((str,), "a time stamp"),
    "digest": ((Mapping, type(None)), "a mapping of SHA-256 digests"),
}


def _check_weights(path: Path, key: str, state: Mapping) -> None:
    """Every entry of a stored state_dict is a finite real floating-point tensor."""
    what = "controller weights" if key == "controller_state" else "CBF parameters"
    for name, t in state.items():
        if not isinstance(t, torch.Tensor) or not t.is_floating_point():
            kind = t.dtype if isinstance(t, torch.Tensor) else type(t).__name__
            raise ModelFileError(f'Model file "{path}": the {what} entry "{name}" is {kind}, '
                                 "not a real floating-point tensor; the file is damaged. "
                                 "Retrain.")
        if not bool(torch.isfinite(t).all()):
            raise ModelFileError(f'Model file "{path}": the {what} entry "{name}" holds NaN or '
                                 "infinite values, so every number computed from it would be "
                                 "meaningless. Retrain (or use an earlier checkpoint).")


def _check_digests(path: Path, data: dict) -> None:
    """The recorded digests (if any) match the stored spec text and weights."""
    digest = data.get("digest")
    if digest is None:
        return  # written before digests were recorded
    if digest.get("spec") != spec_digest(data["spec_text"]):
        raise ModelFileError(f'Model file "{path}": its spec text was changed after training '
                             "(the SHA-256 recorded at save time differs), so the stored "
                             "controller and metrics describe another problem. Restore the "
                             "file, or retrain on the edited spec.")
    if digest.get("weights") != weights_digest(data["controller_state"], data["cbf_state"]):
        raise ModelFileError(f'Model file "{path}": its weights were changed after training '
                             "(the SHA-256 recorded at save time differs), so the stored "
                             "metrics do not describe them. Restore the file, or retrain.")
    version = digest.get("version")
    if version is None:
        return  # digest version 1 (no record digest): see _check_old_record
    if type(version) is not int or version != DIGEST_VERSION or \
            digest.get("record") != _safe_record_digest(data):
        raise ModelFileError(f'Model file "{path}": its controller configuration, options, '
                             "metrics or other recorded fields were changed after training "
                             "(the SHA-256 recorded at save time differs), so the model would "
                             "not act or report as trained. Restore the file, or retrain.")


def _safe_record_digest(data: Mapping) -> str | None:
    try:
        return record_digest(data)
    except (TypeError, ValueError, RuntimeError):
        return None


def _check_controller_config(path: Path, cfg: Mapping) -> None:
    """The stored controller config holds exactly the fields ``Controller.config()`` writes,
    each of its type: whole numbers >= 1 (not 5.5, not inf), a known activation, a finite
    positive time scale; :class:`ModelFileError` naming the field otherwise."""
    from stlsynth.controller import ACTIVATIONS

    def whole(v: Any) -> bool:
        return type(v) is int and v >= 1

    hidden = cfg.get("hidden")
    scale = cfg.get("time_scale", 1.0)
    faults = [f"unknown field {k!r}" for k in cfg if k not in _CONTROLLER_FIELDS]
    faults += [f"{k} must be a whole number >= 1, got {cfg.get(k)!r}" for k in ("n_states",
                                                                               "n_controls")
               if not whole(cfg.get(k))]
    if not isinstance(hidden, list | tuple) or not hidden or not all(map(whole, hidden)):
        faults.append(f"hidden must be a list of whole numbers >= 1, got {hidden!r}")
    if not isinstance(cfg.get("activation"), str) or cfg["activation"] not in ACTIVATIONS:
        faults.append(f"activation must be one of {', '.join(ACTIVATIONS)}, got "
                      f"{cfg.get('activation')!r}")
    if isinstance(scale, bool) or not isinstance(scale, int | float) or \
            not (math.isfinite(scale) and scale > 0):
        faults.append(f"time_scale must be a finite number > 0, got {scale!r}: every action "
                      "depends on it")
    if "feedforward" in cfg and not whole(cfg["feedforward"]):
        faults.append(f"feedforward must be a whole number >= 1 (the table's steps), got "
                      f"{cfg['feedforward']!r}")
    if faults:
        raise ModelFileError(f'Model file "{path}": its controller config is damaged '
                             f"({'; '.join(faults)}). Retrain.")


#: The fields of ``Controller.config()``.
_CONTROLLER_FIELDS = ("n_states", "n_controls", "hidden", "activation", "time_scale",
                      "feedforward")


def _check_old_record(path: Path, data: Mapping, spec: Spec) -> None:
    """A file without a record digest (digest version 1): its controller config must agree
    with the training options it records (activation, hidden sizes, time scale, which is
    ``1 / horizon`` when the options leave it unset)."""
    if (data.get("digest") or {}).get("version") is not None:
        return
    cfg, opts = data["controller_config"], data["options"]
    faults = []
    if "activation" in opts and opts["activation"] != cfg["activation"]:
        faults.append(f"activation {cfg['activation']!r}, trained with "
                      f"{opts['activation']!r}")
    if opts.get("hidden") is not None and list(opts["hidden"]) != list(cfg["hidden"]):
        faults.append(f"hidden {list(cfg['hidden'])}, trained with {list(opts['hidden'])}")
    if "time_scale" in opts:
        want = opts["time_scale"] if opts["time_scale"] is not None else \
            1.0 / max(spec.horizon, 1)
        if cfg.get("time_scale", 1.0) != want:
            faults.append(f"time_scale {cfg.get('time_scale', 1.0)!r}, trained with {want!r}")
    if faults:
        raise ModelFileError(f'Model file "{path}": its controller config was changed after '
                             f"training ({'; '.join(faults)}), so the model would not act as "
                             "trained. Restore the file, or retrain.")


def _declared_dynamics(specfile: Any) -> str | None:
    from stlsynth.spec import ast

    names = [d.name for d in specfile.decls if isinstance(d, ast.DynamicsDecl)]
    return names[0] if names else None


def _recheck_spec(path: Path, data: dict, base_dir: Path | None, dynamics: str | None,
                  trust_plugins: bool) -> Spec:
    """The stored spec text, parsed and checked again, with its plugin vetted: only an
    installed plugin loads unless the caller named one (``dynamics``) or ``trust_plugins``."""
    from stlsynth.dynamics.registry import UntrustedPluginError
    from stlsynth.spec import check_spec, parse_spec

    text, filename = data["spec_text"], data["spec_filename"]
    if len(text) > MAX_SPEC_BYTES:
        raise ModelFileError(f'Model file "{path}": its spec text is {len(text):,} characters, '
                             f"more than the {MAX_SPEC_BYTES:,} a spec file may have; the file "
                             "is damaged or hostile. Retrain.")
    try:
        specfile = parse_spec(text, filename)
        declared = _declared_dynamics(specfile)
        if data["dynamics"] != declared:
            raise ModelFileError(
                f'Model file "{path}": its "dynamics" field says {data["dynamics"]!r} but its '
                f"spec text declares {declared!r}; the file was edited or damaged. Retrain.")
        return check_spec(specfile, text, filename, base_dir, allow_code=trust_plugins,
                          dynamics=dynamics)
    except UntrustedPluginError as exc:
        raise UntrustedCodeError(path, exc.name) from None
    except StlsynthError as exc:
        if isinstance(exc, ModelFileError):
            raise
        raise ModelFileError(f'The spec stored in model file "{path}" no longer checks:\n'
                             f"{exc.render()}\nRestore what it refers to (e.g. a dynamics "
                             "plugin file), or retrain.") from None


def _build_cbf(spec: Spec, config: Mapping) -> Any:
    """``SmoothCBF(spec, **config)`` (H2's smooth semantics)."""
    from stlsynth.semantics.smooth import SmoothCBF

    return SmoothCBF(spec, **dict(config))


def load_model(path: str | Path, map_location: Any = "cpu", *, dynamics: str | None = None,
               trust_plugins: bool = False) -> TrainedModel:
    """Load and validate a model file (always ``weights_only=True``); runs no code from it.

    Args:
        path: the model file.
        map_location: where the tensors load (``torch.load``'s argument).
        dynamics: the dynamics plugin to use instead of the one the stored spec names (any
            form :func:`stlsynth.dynamics.registry.lookup` takes, relative paths from the
            working directory); needed when that one is a module or file.
        trust_plugins: let the stored spec's ``dynamics`` line import the module or file it
            names (only for files you trust: that code runs).

    Raises:
        ModelFileError: missing, truncated, foreign, wrong-version, hostile or edited file,
            a stored spec naming code that was not allowed, or one whose stored spec /
            weights no longer fit together.
    """
    if not isinstance(path, str | Path):
        raise UsageError(f"A model file path must be a str or pathlib.Path; got "
                         f"{type(path).__name__}.")
    path = Path(path)
    if dynamics is not None:  # the caller's plugin: its faults are the caller's, named so
        from stlsynth.dynamics.registry import lookup

        try:
            lookup(dynamics, None)
        except StlsynthError as exc:
            raise UsageError(f"{arg('dynamics', dynamics)} cannot be used: {exc.message}"
                             ) from None
    data = _read(path, map_location)
    base_dir = None
    for cand in (data.get("spec_dir"), str(path.resolve().parent)):
        if cand and Path(cand).is_dir():
            base_dir = Path(cand)
            break
    spec = _recheck_spec(path, data, base_dir, dynamics, trust_plugins)
    if spec.dynamics is None:
        raise ModelFileError(f'The spec stored in "{path}" names no dynamics; a model needs one.')
    from stlsynth.dynamics.registry import make

    try:  # already looked up (and vetted) by the check: this only constructs it
        plugin = make(spec.dynamics, None if dynamics is not None else base_dir,
                      allow_code=trust_plugins or dynamics is not None)
    except StlsynthError as exc:
        raise ModelFileError(f'Model file "{path}": its dynamics cannot be loaded: '
                             f"{exc.message}") from None
    state = data["controller_state"]
    try:
        cfg = data["controller_config"]
        _check_controller_config(path, cfg)
        shapes = {k: tuple(v.shape) for k, v in state.items()}
        if shapes != Controller.param_shapes(cfg):  # before allocating what cfg asks for
            raise ValueError(f"config {dict(cfg)} does not match the stored shapes {shapes}")
        dtype = next(iter(state.values())).dtype if state else torch.float32
        controller = Controller.from_config(cfg, dtype=dtype)
        controller.load_state_dict(state)
    except ModelFileError:
        raise
    except (KeyError, TypeError, ValueError, RuntimeError, OverflowError, StlsynthError) as exc:
        raise ModelFileError(f'Model file "{path}": the controller weights do not fit its '
                             f"config ({type(exc).__name__}: {exc}). The file is damaged; "
                             "retrain.") from None
    if (controller.n_states, controller.n_controls) != (plugin.n_states, plugin.n_controls):
        raise ModelFileError(f'Model file "{path}": the controller has {controller.n_states} '
                             f"inputs and {controller.n_controls} outputs, but dynamics "
                             f'"{spec.dynamics}" has {plugin.n_states} states and '
                             f"{plugin.n_controls} controls. Retrain for this dynamics.")
    cbf = None
    if data["cbf_state"] is not None:
        try:
            cbf = _build_cbf(spec, data["cbf_config"] or {})
            cbf.load_state_dict(data["cbf_state"])
        except (KeyError, TypeError, ValueError, RuntimeError) as exc:
            raise ModelFileError(f'Model file "{path}": the stored CBF parameters do not fit '
                                 f"its spec ({type(exc).__name__}: {exc}). Retrain.") from None
    _check_digests(path, data)  # last: a damaged file gets the more specific message above
    _check_old_record(path, data, spec)
    return TrainedModel(spec=spec, dynamics=plugin, controller=controller.eval(), cbf=cbf,
                        options=data["options"], seed=data["seed"], metrics=data["metrics"],
                        versions=data["versions"], created=data["created"],
                        extra=data.get("extra") or {}, path=path,
                        load_options={"dynamics": dynamics, "trust_plugins": trust_plugins})


def is_model_file(path: str | Path) -> bool:
    """Whether ``path`` looks like a model file (by suffix, else by its first bytes)."""
    p = Path(path)
    if p.suffix == ".stl":
        return False
    if p.suffix in (".pt", ".pth"):
        return True
    if not p.is_file():
        return False
    try:
        with open(p, "rb") as fh:
            head = fh.read(4)
    except OSError:
        return False
    return head.startswith(MAGIC)


def load_model_or_spec(target: TrainedModel | Spec | str | Path, *, dynamics: str | None = None,
                       trust_plugins: bool = False) -> TrainedModel | Spec:
    """A loaded model (:func:`load_model` with ``dynamics`` and ``trust_plugins``) or a
    checked spec from a path, or the object itself."""
    if isinstance(target, TrainedModel | Spec):
        return target
    if not isinstance(target, str | Path):
        raise UsageError(f"Give a model file or spec file path (str or pathlib.Path), a "
                         f"TrainedModel or a Spec; got {type(target).__name__}.")
    p = Path(target)
    if not p.exists():
        raise UsageError(f'"{p}" not found. Give a model file (.pt) or a spec file (.stl).')
    if p.is_dir():
        raise UsageError(f'"{p}" is a folder. Give a model file (.pt) or a spec file (.stl).')
    if is_model_file(p):
        return load_model(p, dynamics=dynamics, trust_plugins=trust_plugins)
    from stlsynth.spec import load_spec

    if p.suffix.lower() != ".stl":
        check_input_file(p, "Input file", MAX_SPEC_BYTES, expansion=0)
        try:
            p.read_bytes().decode("utf-8")
        except UnicodeDecodeError:
            raise UsageError(f'"{p}" is neither a model file (a torch archive written by '
                             "stlsynth train) nor a spec file (.stl text). Give one of those."
                             ) from None
    return load_spec(p)
