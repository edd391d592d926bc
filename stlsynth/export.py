"""A trained controller out of stlsynth: ONNX (ONNX Runtime) or TorchScript (libtorch).

    >>> export_onnx("models/unicycle_rho0.3.pt", "controller.onnx")
    >>> export_torchscript("models/unicycle_rho0.3.pt", "controller.pt")

The exported graph is :class:`DeployedController`: inputs ``x`` float32 ``[N, n]`` (the
states, in the spec's order) and ``k`` int64 ``[N]`` or ``[1]`` (the step index
``0..H-1``; one value is broadcast to every row), output ``u`` float32 ``[N, m]``: the
*bounded* control, i.e. the controller's raw outputs through the dynamics plugin's bounding
layer, what the plant receives. It is the model's own :class:`~stlsynth.controller.Controller`
and plugin ``bound`` traced, so the time input ``k * time_scale`` is the controller's.

Metadata (the ONNX model's ``metadata_props``; in TorchScript the extra file
``stlsynth.json``), every value a string: ``states`` and ``controls`` (JSON lists, in
order), ``horizon``, ``time_scale``, ``dynamics``, ``spec`` (the spec text),
``stlsynth_version``, ``inputs``/``outputs`` (what the tensors are), and the training
``method``, ``seed`` and ``created`` of the model file.

Every export is checked before it is written: the exported graph (onnxruntime, or the
loaded TorchScript module) is run on seeded states from the spec's initial set, spread
out, at every step, against the torch controller; the largest difference is returned.
Files are written atomically (a temporary file beside the target, renamed over it).
"""

from __future__ import annotations

import copy
import importlib.util
import io
import json
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from stlsynth import __version__
from stlsynth.errors import UsageError
from stlsynth.modelfile import TrainedModel, load_model
from stlsynth.outputs import atomic_write, check_output_path

#: Differences above this (float32 graphs) make an export fail instead of being written.
TOLERANCE = 1e-5
#: The ONNX operator set the graph is exported with (ONNX Runtime >= 1.17 runs it), and
#: the range accepted: the graph needs opset 13's Slice/Gemm forms, and torch's
#: TorchScript-based exporter writes at most opset 20.
OPSET = 17
MIN_OPSET, MAX_OPSET = 13, 20
METADATA_FILE = "stlsynth.json"


class DeployedController(nn.Module):
    """``(x [N, n] float32, k [N] or [1] int64) -> u [N, m]`` float32: a trained
    controller and its plugin's bounding layer (a float32 copy; the model is not changed)."""

    def __init__(self, model: TrainedModel):
        super().__init__()
        self.controller = copy.deepcopy(model.controller).float().eval()
        self.dynamics = model.dynamics

    def forward(self, x: Tensor, k: Tensor) -> Tensor:
        return self.dynamics.bound(self.controller(x, k.reshape(-1)))


@dataclass(frozen=True)
class ExportResult:
    """What :func:`export_onnx` / :func:`export_torchscript` wrote.

    Attributes:
        path: the file written; format: ``"onnx"`` or ``"torchscript"``.
        seconds: wall time of tracing, checking and writing.
        max_abs_diff: largest ``|u_exported - u_torch|`` over the check inputs.
        checked: how many (state, step) pairs were compared.
        bytes: size of the file.
        metadata: the metadata stored with the graph.
    """

    path: Path
    format: str
    seconds: float
    max_abs_diff: float
    checked: int
    bytes: int
    metadata: dict[str, str]

    def to_json(self) -> dict:
        return {"path": str(self.path), "format": self.format, "seconds": self.seconds,
                "max_abs_diff": self.max_abs_diff, "checked": self.checked,
                "bytes": self.bytes, "metadata": dict(self.metadata)}


def require_onnx() -> None:
    """:class:`UsageError` naming the ``onnx`` extra when onnx or onnxruntime is missing."""
    missing = [m for m in ("onnx", "onnxruntime") if _missing(m)]
    if missing:
        raise UsageError(f"ONNX export needs {' and '.join(missing)}, which "
                         f"{'is' if len(missing) == 1 else 'are'} not installed. Install the "
                         "extra: pip install 'stlsynth[onnx]'.")


def _missing(module: str) -> bool:
    try:
        return importlib.util.find_spec(module) is None
    except (ImportError, ValueError):  # a module set to None in sys.modules, a broken one
        return True


def metadata(model: TrainedModel) -> dict[str, str]:
    """The metadata stored with an exported controller (all values strings)."""
    c = model.controller
    states, controls = list(model.spec.states), list(model.dynamics.control_names)
    return {
        "format": "stlsynth-controller",
        "stlsynth_version": str(__version__),
        "dynamics": str(model.spec.dynamics),
        "states": json.dumps(states),
        "controls": json.dumps(controls),
        "horizon": str(model.spec.horizon),
        "time_scale": repr(float(c.time_scale)),
        "inputs": (f"x: float32 [N, {len(states)}] states ({', '.join(states)}); k: int64 [N] "
                   f"or [1], the step 0..{model.spec.horizon - 1} (network time input = "
                   f"k * {float(c.time_scale)!r}"
                   + (f"; plus the feed-forward table's row min(k, {c.feedforward - 1})"
                      if c.feedforward else "") + ")"),
        "outputs": (f"u: float32 [N, {len(controls)}] bounded controls ({', '.join(controls)}), "
                    "the dynamics' bounding layer applied"),
        "spec": model.spec.source,
        "method": str(model.options.get("method", "")),
        "seed": str(model.seed),
        "created": str(model.created),
    }


#: The file names each export writes.
ONNX_SUFFIXES = (".onnx",)
TORCHSCRIPT_SUFFIXES = (".pt", ".pth", ".ts", ".torchscript")


def _load(model: TrainedModel | str | Path) -> TrainedModel:
    if isinstance(model, TrainedModel):
        return model
    return load_model(model)


def _check_target(path: str | Path, suffixes: tuple[str, ...], what: str,
                  model: TrainedModel) -> Path:
    return check_output_path(path, suffixes, what, inputs=[model.path])


def check_inputs(net: DeployedController, model: TrainedModel, n: int = 256, seed: int = 0
                 ) -> tuple[Tensor, Tensor]:
    """Seeded check inputs ``x [2 n H, n_states]`` float32, ``k [2 n H]`` int64: the
    closed-loop states ``x_k`` of ``n`` scenarios of the spec at their steps ``k = 0..H-1``
    (what a deployed controller sees), and the same pairs with the states perturbed by a
    unit-scale noise (so the check covers more than the trained model's reach)."""
    from stlsynth.rollout import rollout
    from stlsynth.sampling import sample_scenarios

    x0, params = sample_scenarios(model.spec, model.dynamics, 0, n, seed=seed)
    H = model.spec.horizon
    with torch.no_grad():
        traj = rollout(model.dynamics, net.controller, x0, params, H)[:, :H]
    x = traj.reshape(n * H, -1).double()
    gen = torch.Generator().manual_seed(seed)
    spread = x.abs().amax(0).clamp_min(1e-3)
    noisy = x + spread * torch.randn(x.shape, generator=gen, dtype=torch.float64)
    k = torch.arange(H, dtype=torch.int64).repeat(n)
    return torch.cat((x, noisy)).float(), torch.cat((k, k))


def _reference(net: DeployedController, x: Tensor, k: Tensor) -> Tensor:
    with torch.no_grad():
        return net(x, k)


def _untranslatable(fmt: str, model: TrainedModel, exc: Exception) -> UsageError:
    first = (str(exc).strip().splitlines() or [type(exc).__name__])[0][:300]
    return UsageError(f'The {fmt} exporter cannot translate the controller of "{model.path}" '
                      f'(dynamics "{model.spec.dynamics}"): {type(exc).__name__}: {first} The '
                      "bounding layer of the dynamics plugin likely uses an operation it does "
                      "not support; write bound() with plain tensor operations (stlsynth "
                      "--debug shows the traceback).")


def _verify(diff: float, fmt: str, path: Path) -> None:
    if not diff <= TOLERANCE:
        raise UsageError(f'The {fmt} export of "{path}" differs from the torch controller by '
                         f"{diff:.3g} (tolerance {TOLERANCE:g}), so it was not written. The "
                         "dynamics plugin's bounding layer probably uses an operation the "
                         "exporter does not translate faithfully; report it.")


def export_onnx(model: TrainedModel | str | Path, path: str | Path, *,
                opset: int = OPSET) -> ExportResult:
    """Write the bounded controller of ``model`` (a model file or a loaded model) as an
    ONNX graph ``(x [N, n], k [N] or [1]) -> u [N, m]`` with :func:`metadata`.

    Raises:
        UsageError: onnx/onnxruntime missing (the ``onnx`` extra), a bad output path (the
            model itself, a missing or read-only folder), or an export that does not match
            the torch controller to :data:`TOLERANCE`.
        ModelFileError: the model file cannot be loaded.
    """
    require_onnx()
    if isinstance(opset, bool) or not isinstance(opset, int) \
            or not MIN_OPSET <= opset <= MAX_OPSET:
        raise UsageError(f"opset must be a whole number from {MIN_OPSET} to {MAX_OPSET} (the "
                         f"default {OPSET} runs on ONNX Runtime 1.17 and later), got {opset!r}.")
    t0 = time.perf_counter()
    model = _load(model)
    out = _check_target(path, ONNX_SUFFIXES, "an ONNX controller", model)
    import onnx
    import onnxruntime as ort

    net = DeployedController(model)
    n = model.dynamics.n_states
    example = (torch.zeros(2, n), torch.zeros(2, dtype=torch.int64))
    buf = io.BytesIO()
    try:
        with warnings.catch_warnings():  # the TorchScript-based exporter's deprecation notice
            warnings.simplefilter("ignore")
            torch.onnx.export(net, example, buf, dynamo=False, input_names=["x", "k"],
                              output_names=["u"], opset_version=opset,
                              dynamic_axes={"x": {0: "N"}, "k": {0: "K"}, "u": {0: "N"}})
    except Exception as exc:  # noqa: BLE001 - the exporter raises many kinds for one fault
        raise _untranslatable("ONNX", model, exc) from exc
    proto = onnx.load_from_string(buf.getvalue())
    meta = metadata(model)
    proto.doc_string = f"stlsynth {__version__} controller for {model.spec.dynamics}"
    for key, value in meta.items():
        proto.metadata_props.add(key=key, value=value)
    onnx.checker.check_model(proto)
    data = proto.SerializeToString()
    session = ort.InferenceSession(data, providers=["CPUExecutionProvider"])
    x, k = check_inputs(net, model)
    got = torch.from_numpy(session.run(["u"], {"x": x.numpy(), "k": k.numpy()})[0])
    diff = float((got - _reference(net, x, k)).abs().max())
    _verify(diff, "ONNX", model.path or out)
    with atomic_write(out, "an ONNX controller") as fh:
        fh.write(data)
    return ExportResult(out, "onnx", time.perf_counter() - t0, diff, int(x.shape[0]),
                        out.stat().st_size, meta)


def export_torchscript(model: TrainedModel | str | Path, path: str | Path) -> ExportResult:
    """Write the bounded controller of ``model`` as a TorchScript module (``torch.jit``,
    loadable from libtorch) ``(x [N, n], k [N] or [1]) -> u [N, m]``, with :func:`metadata`
    as the extra file ``stlsynth.json``.

    Raises:
        UsageError: a bad output path, or an export that does not match the torch
            controller to :data:`TOLERANCE`.
        ModelFileError: the model file cannot be loaded.
    """
    t0 = time.perf_counter()
    model = _load(model)
    out = _check_target(path, TORCHSCRIPT_SUFFIXES, "a TorchScript controller",
                        model)
    net = DeployedController(model)
    n = model.dynamics.n_states
    example = (torch.zeros(2, n), torch.zeros(2, dtype=torch.int64))
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            traced = torch.jit.trace(net, example, check_trace=False)
    except Exception as exc:  # noqa: BLE001 - tracing user plugin code: any failure
        raise _untranslatable("TorchScript", model, exc) from exc
    meta = metadata(model)
    buf = io.BytesIO()
    with warnings.catch_warnings():  # torch.jit's deprecation notice (libtorch still loads it)
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.jit.save(traced, buf, _extra_files={METADATA_FILE: json.dumps(meta, indent=1)})
        data = buf.getvalue()
        loaded = torch.jit.load(io.BytesIO(data))
    x, k = check_inputs(net, model)
    with torch.no_grad():
        diff = float((loaded(x, k) - _reference(net, x, k)).abs().max())
    _verify(diff, "TorchScript", model.path or out)
    with atomic_write(out, "a TorchScript controller") as fh:
        fh.write(data)
    return ExportResult(out, "torchscript", time.perf_counter() - t0, diff, int(x.shape[0]),
                        out.stat().st_size, meta)


def read_metadata(path: str | Path) -> dict[str, Any]:
    """The metadata of an exported controller (``.onnx`` or TorchScript), as stored."""
    p = Path(path)
    if p.suffix.lower() == ".onnx":
        require_onnx()
        import onnx

        return {e.key: e.value for e in onnx.load(str(p)).metadata_props}
    extra = {METADATA_FILE: ""}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.jit.load(str(p), _extra_files=extra)
    return json.loads(extra[METADATA_FILE])
