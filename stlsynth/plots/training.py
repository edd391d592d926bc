"""Training figures: performance vs robustness over training (the paper's Fig. 1 and 2) and
the evolution of the beta weights (Fig. 5), both on a log iteration axis, from the records of
a training log (:func:`read_log`) or :attr:`stlsynth.train.TrainResult.history`."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

from stlsynth.errors import UsageError
from stlsynth.plots.common import PERFORMANCE, ROBUSTNESS, new_figure, save_figure


def read_log(path: str | Path) -> tuple[dict, list[dict]]:
    """A JSONL training log -> ``(header, records)``; :class:`UsageError` if unreadable."""
    p = Path(path)
    try:
        lines = p.read_text(encoding="utf-8").splitlines()
    except OSError as exc:
        raise UsageError(f'Cannot read training log "{p}": {exc.strerror or exc}.') from None
    header: dict = {}
    records: list[dict] = []
    for i, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            raise UsageError(f'Training log "{p}" line {i} is not JSON; give a .jsonl log '
                             "written by stlsynth train --log.") from None
        if rec.get("type") == "header":
            header = rec
        elif rec.get("type") == "iter":
            records.append(rec)
    if not records:
        raise UsageError(f'Training log "{p}" holds no iteration records.')
    return header, records


def _series(records: Sequence[dict], key: str) -> tuple[list[int], list[float]]:
    xs, ys = [], []
    for r in records:
        if r.get(key) is not None:
            xs.append(int(r["iteration"]))
            ys.append(float(r[key]))
    return xs, ys


def plot_tradeoff(records: Sequence[dict], path: str | Path, title: str = "") -> Path:
    """Validation performance (left axis) and J / exact robustness (right axis) against the
    iteration on a log axis; ``records`` need ``iteration``, ``val_performance``, ``val_J``,
    ``val_robustness``."""
    if not records:
        raise UsageError("No training records to plot.")
    fig = new_figure(7.5, 4.5)
    ax = fig.add_subplot(1, 1, 1)
    x, y = _series(records, "val_performance")
    ax.plot(x, y, color=PERFORMANCE, label="E[performance]")
    ax.set_xscale("log")
    ax.set_xlabel("iteration")
    ax.set_ylabel("performance", color=PERFORMANCE)
    ax2 = ax.twinx()
    x, y = _series(records, "val_J")
    ax2.plot(x, y, color=ROBUSTNESS, label="E[J] (smooth)")
    x, y = _series(records, "val_robustness")
    ax2.plot(x, y, color=ROBUSTNESS, linestyle="--", label="E[robustness]")
    ax2.set_ylabel("robustness", color=ROBUSTNESS)
    lines = ax.get_lines() + ax2.get_lines()
    ax.legend(lines, [ln.get_label() for ln in lines], loc="lower right")
    ax.set_title(title or "performance vs robustness over training")
    return save_figure(fig, path)


def plot_betas(records: Sequence[dict], path: str | Path, header: dict | None = None,
               title: str = "") -> Path:
    """Every beta weight against the iteration (log axis), one panel per beta vector,
    labelled by the sub-formula it weighs (from the log header's ``cbf_params``)."""
    if not records or "params" not in records[0]:
        raise UsageError("The training records hold no CBF parameters to plot.")
    names = [k for k in records[0]["params"] if not k.startswith("lam")]
    if not names:
        raise UsageError("The CBF has no beta weights (the formula has no disjunction or "
                         "eventually), so there is nothing to plot.")
    described = {d["name"]: d for d in (header or {}).get("cbf_params", [])}
    fig = new_figure(7.5, 2.6 * len(names))
    its = [int(r["iteration"]) for r in records]
    for row, name in enumerate(names, 1):
        ax = fig.add_subplot(len(names), 1, row)
        values = [r["params"][name] for r in records]
        width = len(values[0]) if isinstance(values[0], list) else 1
        entries = described.get(name, {}).get("entries") or [f"{name}[{i}]" for i in
                                                            range(width)]
        for i in range(width):
            ax.plot(its, [v[i] if isinstance(v, list) else v for v in values],
                    label=entries[i] if i < len(entries) else f"{name}[{i}]")
        ax.set_xscale("log")
        ax.set_ylabel(name)
        formula = described.get(name, {}).get("formula")
        if formula:
            ax.set_title(formula, fontsize=9)
        ax.legend(fontsize=6, ncol=2 if width > 6 else 1, loc="best")
    fig.axes[-1].set_xlabel("iteration")
    if title:
        fig.suptitle(title)
    return save_figure(fig, path)


#: The files :func:`plot_training` may write into its folder.
FIGURES = ("tradeoff.png", "betas.png")


def plot_training(records: Sequence[dict], folder: str | Path, header: dict | None = None
                  ) -> list[Path]:
    """Both figures into ``folder`` (created if missing): ``tradeoff.png``, ``betas.png``
    (the latter only when the CBF has beta weights)."""
    d = Path(folder)
    try:
        d.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UsageError(f'Cannot create plot folder "{d}": {exc.strerror or exc}.') from None
    tradeoff, betas = FIGURES
    out = [plot_tradeoff(records, d / tradeoff)]
    if records and any(not k.startswith("lam") for k in records[0].get("params", {})):
        out.append(plot_betas(records, d / betas, header))
    return out
