"""``stlsynth export``: a trained controller as ONNX and/or TorchScript."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from stlsynth.cli.app import app
from stlsynth.cli.common import console, emit_json, handle_errors, output_file


@app.command()
def export(
    model: Annotated[Path, typer.Argument(help="A model file written by stlsynth train.")],
    onnx: Annotated[Path | None, typer.Option("--onnx", help="Write an ONNX graph (.onnx) "
                                              "for ONNX Runtime (needs the onnx extra).",
                                              parser=output_file)]
    = None,
    torchscript: Annotated[Path | None, typer.Option(
        "--torchscript", help="Write a TorchScript module (.pt) for libtorch.",
        parser=output_file)] = None,
    opset: Annotated[int, typer.Option(help="ONNX operator set version.")] = 17,
    json_out: Annotated[bool, typer.Option("--json", help="Print the result as JSON.")] = False,
) -> None:
    """Export the bounded controller: inputs x [N, n] float32 and step k [N] or [1] int64,
    output u [N, m] (the dynamics' bounding layer applied), with the states, controls,
    horizon and spec as metadata. Each export is checked against the torch controller."""
    with handle_errors():
        from stlsynth.errors import UsageError
        from stlsynth.export import (
            ONNX_SUFFIXES,
            TORCHSCRIPT_SUFFIXES,
            export_onnx,
            export_torchscript,
            require_onnx,
        )
        from stlsynth.modelfile import load_model
        from stlsynth.outputs import Output, check_outputs

        if onnx is None and torchscript is None:
            raise UsageError("Nothing to export: give --onnx controller.onnx and/or "
                             "--torchscript controller.pt.")
        check_outputs([Output(onnx, "the ONNX controller", ONNX_SUFFIXES),
                       Output(torchscript, "the TorchScript controller", TORCHSCRIPT_SUFFIXES)],
                      inputs=(model,))
        if onnx is not None:
            require_onnx()
        trained = load_model(model)
        results = []
        if onnx is not None:
            results.append(export_onnx(trained, onnx, opset=opset))
        if torchscript is not None:
            results.append(export_torchscript(trained, torchscript))
        if json_out:
            emit_json({"model": str(model), "exports": [r.to_json() for r in results]})
            return
        _print(model, results)


def _print(model: Path, results) -> None:
    from rich.markup import escape
    from rich.table import Table

    meta = results[0].metadata
    t = Table(title=f"export: {escape(str(model))}")
    for col in ("format", "file", "size", "max |u - torch|", "seconds"):
        t.add_column(col)
    for r in results:
        t.add_row(r.format, escape(str(r.path)), f"{r.bytes:,} B",
                  f"{r.max_abs_diff:.2g} ({r.checked:,} inputs)", f"{r.seconds:.2f}")
    console.print(t)
    console.print(f"inputs  {escape(meta['inputs'])}\noutputs {escape(meta['outputs'])}",
                  soft_wrap=True, highlight=False)
