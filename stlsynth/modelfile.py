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
=====================  =============================================================
"""

from __future__ import annotations

import datetime as _dt
import os
import pickle
import platform
import re
import tempfile
import warnings
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from stlsynth import __version__
from stlsynth.controller import Controller
from stlsynth.dynamics.base import Dynamics
from stlsynth.errors import ModelFileError, StlsynthError
from stlsynth.outputs import check_output_path, write_error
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


def _umask() -> int:
    """The process umask (read without changing it for longer than the call)."""
    mask = os.umask(0)
    os.umask(mask)
    return mask


def save_model(path: str | Path, *, spec: Spec, controller: Controller, cbf: Any | None = None,
               cbf_config: Mapping | None = None, options: Mapping | None = None,
               seed: int | None = None, metrics: Mapping | None = None,
               extra: Mapping | None = None) -> Path:
    """Write a model file atomically (temporary file in the same folder + ``os.replace``).

    ``cbf`` is H2's ``SmoothCBF`` (its ``state_dict`` is stored) and ``cbf_config`` the
    keyword arguments that rebuild it from the spec (default: ``cbf.config()`` if it has one).
    """
    path = check_output_path(path, None, "a model file")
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
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as exc:
        raise write_error(path, "a model file", exc) from None
    try:
        with os.fdopen(fd, "wb") as fh:
            torch.save(data, fh)
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; give what open() would
        os.replace(tmp, path)
    except OSError as exc:
        Path(tmp).unlink(missing_ok=True)
        raise write_error(path, "a model file", exc) from None
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def _read(path: Path, map_location: Any) -> dict:
    if not path.exists():
        raise ModelFileError(f'Model file "{path}" not found. Give the path of a file written '
                             "by stlsynth train.")
    if path.is_dir():
        raise ModelFileError(f'"{path}" is a folder, not a model file.')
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
    if not isinstance(version, int) or version > FORMAT_VERSION or version < 1:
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


def _recheck_spec(text: str, filename: str | None, base_dir: Path | None) -> Spec:
    """The stored spec text, parsed and checked again (H1's front end)."""
    from stlsynth.spec import spec_from_text

    return spec_from_text(text, filename, base_dir)


def _build_cbf(spec: Spec, config: Mapping) -> Any:
    """``SmoothCBF(spec, **config)`` (H2's smooth semantics)."""
    from stlsynth.semantics.smooth import SmoothCBF

    return SmoothCBF(spec, **dict(config))


def load_model(path: str | Path, map_location: Any = "cpu") -> TrainedModel:
    """Load and validate a model file (always ``weights_only=True``).

    Raises:
        ModelFileError: missing, truncated, foreign, wrong-version or hostile file, or one
            whose stored spec / weights no longer fit together.
    """
    path = Path(path)
    data = _read(path, map_location)
    base_dir = None
    for cand in (data.get("spec_dir"), str(path.resolve().parent)):
        if cand and Path(cand).is_dir():
            base_dir = Path(cand)
            break
    try:
        spec = _recheck_spec(data["spec_text"], data["spec_filename"], base_dir)
    except StlsynthError as exc:
        raise ModelFileError(f'The spec stored in model file "{path}" no longer checks:\n'
                             f"{exc.render()}\nRestore what it refers to (e.g. a dynamics "
                             "plugin file), or retrain.") from None
    if spec.dynamics is None:
        raise ModelFileError(f'The spec stored in "{path}" names no dynamics; a model needs one.')
    from stlsynth.dynamics.registry import make

    try:
        dynamics = make(spec.dynamics, base_dir)
    except StlsynthError as exc:
        raise ModelFileError(f'Model file "{path}": its dynamics cannot be loaded: '
                             f"{exc.message}") from None
    state = data["controller_state"]
    try:
        cfg = data["controller_config"]
        shapes = {k: tuple(v.shape) for k, v in state.items()}
        if shapes != Controller.param_shapes(cfg):  # before allocating what cfg asks for
            raise ValueError(f"config {dict(cfg)} does not match the stored shapes {shapes}")
        dtype = next(iter(state.values())).dtype if state else torch.float32
        controller = Controller.from_config(cfg, dtype=dtype)
        controller.load_state_dict(state)
    except (KeyError, TypeError, ValueError, RuntimeError, StlsynthError) as exc:
        raise ModelFileError(f'Model file "{path}": the controller weights do not fit its '
                             f"config ({type(exc).__name__}: {exc}). The file is damaged; "
                             "retrain.") from None
    if (controller.n_states, controller.n_controls) != (dynamics.n_states, dynamics.n_controls):
        raise ModelFileError(f'Model file "{path}": the controller has {controller.n_states} '
                             f"inputs and {controller.n_controls} outputs, but dynamics "
                             f'"{spec.dynamics}" has {dynamics.n_states} states and '
                             f"{dynamics.n_controls} controls. Retrain for this dynamics.")
    cbf = None
    if data["cbf_state"] is not None:
        try:
            cbf = _build_cbf(spec, data["cbf_config"] or {})
            cbf.load_state_dict(data["cbf_state"])
        except (KeyError, TypeError, ValueError, RuntimeError) as exc:
            raise ModelFileError(f'Model file "{path}": the stored CBF parameters do not fit '
                                 f"its spec ({type(exc).__name__}: {exc}). Retrain.") from None
    return TrainedModel(spec=spec, dynamics=dynamics, controller=controller.eval(), cbf=cbf,
                        options=data["options"], seed=data["seed"], metrics=data["metrics"],
                        versions=data["versions"], created=data["created"],
                        extra=data.get("extra") or {}, path=path)
