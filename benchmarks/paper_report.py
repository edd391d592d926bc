"""reproduce_paper.py, last stage: the tables (Table I, Table III, the Lagrangian baseline)
and results.md, from the entries the stages computed."""

from __future__ import annotations

import os
import shlex
from pathlib import Path

from paper_setup import ROOT, ROWS, UNTRAINED_FIGURE, Settings

from stlsynth.evaluate import training_options

# ------------------------------------------------------------------------------- tables

def _f(x: float | None, d: int = 4) -> str:
    return "n/a" if x is None else f"{x:.{d}f}"


def _cmp(mine: float, paper: float, d: int = 4) -> str:
    diff = mine - paper
    return f"meets ({diff:+.{d}f})" if diff >= 0 else f"**behind** ({diff:+.{d}f})"


def _net(entry: dict) -> str:
    from stlsynth.dynamics.registry import make

    dyn = make(entry["dynamics"])
    sizes = [dyn.n_states + 1, *entry["hidden"], dyn.n_controls, dyn.n_controls]
    return f"[{','.join(map(str, sizes))}] {entry['activation']}"


def _runtime(entry: dict) -> float | None:
    m = entry.get("recorded_metrics") or {}
    return m.get("runtime_s")


def _iters(entry: dict) -> int | None:
    m = entry.get("recorded_metrics") or {}
    return m.get("iterations", entry["options"].get("iters"))


def table_one(entries: list[dict]) -> list[str]:
    lines = [
        "| example | rho | source | net | iters | training time | E[perf] | E[J] | "
        "E[robustness] | satisfied | vs paper |",
        "|---|---|---|---|---|---|---|---|---|---|---|"]
    for e in entries:
        v, p = e["validation"], e.get("paper")
        label = e["dynamics"]
        if e["method"] == "lagrangian":
            label += f" (Lagrangian, w = {e['options'].get('multiplier') or 1.0:g})"
        elif e["method"] == "paper":
            label += " (--method paper: the paper's Algorithm 2)"
        if p:
            lines.append(f"| {label} | {e['rho']:g} | paper | {p['net']} | {p['iters']} | "
                         f"{p['runtime_s']} s | {p['E_performance']:.4f} | {p['E_J']:.4f} | "
                         f"{p['E_robustness']:.4f} | not given | |")
        verdict = ""
        if p:
            verdict = (f"perf {_cmp(v['E_performance'], p['E_performance'], 2)}; "
                       f"rob {_cmp(v['E_robustness'], p['E_robustness'])}")
        rt = _runtime(e)
        rt_text = "n/a" if rt is None else f"{rt:.0f} s"
        if rt and p:
            ratio = p["runtime_s"] / rt
            rt_text += f" ({ratio:.1f}x faster)" if ratio >= 1 else f" ({1 / ratio:.1f}x slower)"
        lines.append(f"| {label} | {e['rho']:g} | stlsynth | {_net(e)} | {_iters(e)} | "
                     f"{rt_text} | {v['E_performance']:.4f} | "
                     f"{v['E_J']:.4f} | {v['E_robustness']:.4f} | {v['satisfied']:.2%} | "
                     f"{verdict} |")
    return lines


def table_three(e: dict) -> list[str]:
    lines = [f"**{e['name']}** ({e['risk']['n']:,} scenarios, seed {e['risk']['seed']}, "
             f"{e['risk']['seconds']:.1f} s)", "",
             "| beta | paper -VaR | stlsynth -VaR | paper -CVaR | stlsynth -CVaR | "
             f"-VaR bound ({e['risk']['confidence']:g} conf.) | vs paper (-VaR / -CVaR) |",
             "|---|---|---|---|---|---|---|"]
    paper = e.get("paper_risk") or {}
    for lv in e["risk"]["levels"]:
        pr = paper.get(str(lv["beta"]))
        pv, pc = (pr["rob_var"], pr["rob_cvar"]) if pr else (None, None)
        verdict = (f"{_cmp(lv['rob_var'], pv, 3)} / {_cmp(lv['rob_cvar'], pc, 3)}"
                   if pr else "")
        lines.append(f"| {lv['beta']:g} | {_f(pv, 3)} | {lv['rob_var']:.3f} | {_f(pc, 3)} | "
                     f"{lv['rob_cvar']:.3f} | {_f(lv['rob_var_bound'], 3)} | {verdict} |")
    viol = e["risk"]["violation"]
    lines += ["", f"P(robustness < 0) = {viol['p']:.3g} ({viol['count']:,} of {viol['n']:,}; "
              f"{viol['confidence']:g} Clopper-Pearson [{viol['ci_low']:.3g}, "
              f"{viol['ci_high']:.3g}]); robustness mean {e['risk']['robustness_mean']:.4f}, "
              f"min {e['risk']['robustness_min']:.4f}."]
    return lines


def _compare(base: dict, lag: dict) -> tuple[str, bool]:
    """How a baseline compares with Algorithm 2: a phrase, and whether it matches or beats
    Algorithm 2 on both safety (-VaR at every beta, violation probability) and performance."""
    b_levels = {x["beta"]: x["rob_var"] for x in base["risk"]["levels"]}
    l_levels = {x["beta"]: x["rob_var"] for x in lag["risk"]["levels"]}
    common = [b for b in b_levels if b in l_levels]
    worse = [b for b in common if l_levels[b] < b_levels[b]]
    bp, lp = base["risk"]["violation"]["p"], lag["risk"]["violation"]["p"]
    dperf = lag["validation"]["E_performance"] - base["validation"]["E_performance"]
    if len(worse) == len(common) and lp >= bp:
        safety = "less safe at every beta"
    elif not worse and lp <= bp:
        safety = "at least as safe at every beta"
    else:
        safety = (f"less safe at beta {', '.join(f'{b:g}' for b in worse)}, not at the others"
                  if worse else "as safe by -VaR but with a higher violation probability")
    matches = not worse and lp <= bp and dperf >= 0
    return f"{safety}, E[perf] {dperf:+.2f}", matches


def lagrangian_verdict(base: dict, lags: list[dict]) -> list[str]:
    """What the baselines show, from the numbers: does some fixed multiplier match Algorithm 2
    on safety and performance at once (then the paper's claim fails on this run)?"""
    bv = base["validation"]
    rho = base["rho"]
    qkey = next((k for k in bv if k.startswith("J_q")), None)
    cols = [base] + lags
    head = ["Algorithm 2"] + [f"Lagrangian, w = {e['options'].get('multiplier') or 1.0:g}"
                              for e in lags]
    lines = [
        f"Same options, seed and budget ({_iters(base)} iterations) as {base['name']}, but the "
        "fixed-multiplier objective E[perf] + w * E[J] of eq. (9), one Adam optimiser; the "
        "returned iterate is chosen by the same keep-best rule.", "",
        "| | " + " | ".join(head) + " |", "|---" * (len(cols) + 1) + "|"]

    def row(label: str, fn) -> None:
        lines.append(f"| {label} | " + " | ".join(fn(e) for e in cols) + " |")

    row("E[perf]", lambda e: f"{e['validation']['E_performance']:.3f}")
    row(f"E[J] (margin rho = {rho:g})", lambda e: f"{e['validation']['E_J']:.4f}")
    if qkey and all(qkey in e["validation"] for e in cols):
        row(qkey.replace("J_q", "J quantile "), lambda e: f"{e['validation'][qkey]:.4f}")
    row("E[robustness]", lambda e: f"{e['validation']['E_robustness']:.4f}")
    row("satisfied", lambda e: f"{e['validation']['satisfied']:.2%}")
    row(f"P(violation), {base['risk']['n']:,} scenarios",
        lambda e: f"{e['risk']['violation']['p']:.3g}")
    for i, lv in enumerate(base["risk"]["levels"]):
        row(f"-VaR {lv['beta']:g} / -CVaR {lv['beta']:g}",
            lambda e, i=i: f"{e['risk']['levels'][i]['rob_var']:.3f} / "
                           f"{e['risk']['levels'][i]['rob_cvar']:.3f}")
    verdicts = [(e, *_compare(base, e)) for e in lags]
    summary = "; ".join(f"w = {e['options'].get('multiplier') or 1.0:g}: {text}"
                        for e, text, _ in verdicts)
    winners = [e for e, _, m in verdicts if m]
    if winners:
        ws = ", ".join(f"{e['options'].get('multiplier') or 1.0:g}" for e in winners)
        verdict = (f"**The paper's claim does not hold on this run**: the Lagrangian with "
                   f"w = {ws} is at least as safe at every beta and at least as performant "
                   f"as Algorithm 2 ({summary}).")
    else:
        verdict = ("**The paper's claim holds on this run**: no fixed multiplier tried gives "
                   "a controller at least as safe (-VaR at every beta, violation probability) "
                   f"and at least as performant as Algorithm 2 ({summary}).")
    caveat = ("One seed per row, on stlsynth's trainer (multi-start, keep-best and Adam "
              "shared by both methods), not the authors' code.")
    return lines + ["", verdict + " " + caveat]


def command_line(s: Settings) -> str:
    return " ".join(["python benchmarks/reproduce_paper.py", *map(shlex.quote, s.argv)])


def write_markdown(s: Settings, mach: dict, entries: list[dict], started: str,
                   seconds: float) -> Path:
    by = {e["name"]: e for e in entries}
    cmd = command_line(s)
    L = ["# stlsynth vs the paper: Table I, Table III and the figures", "",
         "Generated by `benchmarks/reproduce_paper.py` (do not edit by hand; rerun it). "
         "Paper: Hashemi et al., *Risk-Awareness in Learning Neural Controllers for Temporal "
         "Logic Objectives*; its numbers are quoted from its Table I and Table III.", ""]
    if s.quick:
        L += ["> **Quick run**: reduced budget (iterations and samples); these numbers are a "
              "smoke test of the pipeline, not the reproduction.", ""]
    earlier = {}
    for e in entries:
        made = e.get("made_by") or {}
        if made and made["command"] != cmd:
            earlier.setdefault((made["command"], made["generated"]), []).append(e["name"])
    L += ["## How this was made", "",
          f"- command: `{cmd}` ({started}, {seconds:.0f} s in all)"]
    L += [f"- rows {', '.join(names)} kept from an earlier run: `{c}` ({when})"
          for (c, when), names in earlier.items()]
    L += [
          f"- machine: {mach['nproc']} cores (`nproc`), {mach['cpu']}, "
          f"{mach['memory_gib']} GiB; {mach['platform']}",
          f"- software: stlsynth {mach['stlsynth']}, torch {mach['torch']} "
          f"({mach['torch_threads']} threads), numpy {mach['numpy']}, "
          f"Python {mach['python']}",
          f"- validation: {s.n_val:,} fresh seeded samples per model (the library's final "
          "validation seed, independent of training); risk: "
          f"{s.n_risk:,} scenarios, seed {s.risk_seed}; figures: {s.n_traj} trajectories, "
          f"seed {s.traj_seed}",
          "- E[perf] is the discounted reward over steps 1..20 (the spec's `over [1, 20]`, as "
          "in the authors' code; the paper's eq. (2) says 0..H). Satisfied: robustness >= 0.",
          ""]
    L += ["Each row on its own, with the CLI:", "", "```"]
    for e in entries:
        src = e["model"]
        L.append(train_command(e))
        L.append(f"stlsynth risk {src} --n {s.n_risk} --seed {s.risk_seed}")
        L.append(f"stlsynth simulate {src} --n {s.n_traj} --seed {s.traj_seed} --plot "
                 f"{e['name']}.png")
    L += ["```", ""]
    L += ["## Table I: training and validation", ""] + table_one(entries) + [""]
    if any(not e["trained_here"] for e in entries):
        L += ["Training times of models used as they are (`--skip-train`) are the ones recorded "
              "in the model files.", ""]
    L += ["Training times: wall-clock, stlsynth on the machine above (when other jobs share "
          "its cores they are upper bounds), the paper's on the authors' machine (MATLAB). "
          "Multi-start runs spend their first restarts x restart_iters iterations on several "
          "initialisations and return the best validated iterate (keep-best); see the "
          "options in `results.json`.", ""]
    L += ["## Table III: risk (lower bounds on robustness)", "",
          "-VaR_beta: at least a fraction beta of the scenarios have robustness >= -VaR; "
          "-CVaR: the mean robustness of the worst (1 - beta) fraction. The bound column is "
          "distribution-free: with the stated confidence, the *true* P(robustness >= bound) "
          "is at least beta.", ""]
    for e in entries:
        L += table_three(e) + [""]
    lags = [e for e in entries if e.get("baseline_of") == "unicycle_rho0.3_paper"]
    if lags and "unicycle_rho0.3_paper" in by:
        L += ["## The Lagrangian baseline (eq. 9) against Algorithm 2", ""]
        L += lagrangian_verdict(by["unicycle_rho0.3_paper"], lags)
        L += [""]
    L += ["## Figures", ""]
    out_dir = s.out.resolve()
    for e in entries:
        f = e["figures"]
        for kind, caption in (
                ("untrained", f"{e['dynamics']}, untrained controller "
                 f"({UNTRAINED_FIGURE.get(e['dynamics'], '')})"),
                ("trajectories", f"{e['name']} after training "
                 f"({ROWS[e['name']].figure or 'baseline'})"),
                ("tradeoff", f"{e['name']}: performance vs robustness over training "
                 f"({ROWS[e['name']].tradeoff_figure or 'baseline'}; log axis)"),
                ("betas", f"{e['name']}: disjunction weights over training "
                 f"({ROWS[e['name']].betas_figure or 'not in the paper'})"),
                ("risk", f"{e['name']}: robustness histogram of the risk run with -VaR/-CVaR"),
                ("distributions", "unicycle, rho 0.3 vs 0.5: distributions of performance "
                 "and robustness (Fig. 6)")):
            if kind == "distributions" and e["name"] != "unicycle_rho0.5":
                continue
            restarts = int(e["options"].get("restarts", 1) or 1)
            if kind in ("tradeoff", "betas") and restarts > 1:
                r_it = int(e["options"]["restart_iters"])
                caption += (f". Iterations 1..{restarts * r_it} are {restarts} starts of "
                            f"{r_it} iterations each (multi-start); the best one continues")
            best = (e.get("recorded_metrics") or {}).get("best_iteration")
            if kind == "tradeoff" and best is not None and best != _iters(e):
                caption += (f". The model is the iterate of iteration {best} (keep-best: the "
                            "best validated one that keeps the margin), not the last")
            if kind in f:
                L += [f"**{caption}**", "",
                      f"![{caption}]({os.path.relpath(ROOT / f[kind], out_dir)})", ""]
            elif f"{kind}_missing" in f:
                L += [f"**{caption}**: not drawn: {f[kind + '_missing']}.", ""]
    L += ["## Where stlsynth stands", ""] + standing(entries) + [""]
    path = s.out / "results.md"
    path.write_text("\n".join(L), encoding="utf-8")
    return path


def standing(entries: list[dict]) -> list[str]:
    """One bullet per row: which paper numbers stlsynth meets and where it is behind."""
    out = []
    for e in entries:
        p, v = e.get("paper"), e["validation"]
        if not p:
            continue
        behind = [k for k, mine, ref in (
            ("E[perf]", v["E_performance"], p["E_performance"]),
            ("E[robustness]", v["E_robustness"], p["E_robustness"])) if mine < ref]
        pr = e.get("paper_risk") or {}
        rb = [f"-VaR {lv['beta']:g}" for lv in e["risk"]["levels"]
              if str(lv["beta"]) in pr and lv["rob_var"] < pr[str(lv["beta"])]["rob_var"]]
        rb += [f"-CVaR {lv['beta']:g}" for lv in e["risk"]["levels"]
               if str(lv["beta"]) in pr and lv["rob_cvar"] < pr[str(lv["beta"])]["rob_cvar"]]
        if not behind and not rb:
            out.append(f"- {e['name']}: meets or beats every paper number of Table I and "
                       "Table III.")
        else:
            n_all = 2 + 2 * sum(str(lv["beta"]) in pr for lv in e["risk"]["levels"])
            rest = "; meets the rest." if len(behind + rb) < n_all else " (every number compared)."
            out.append(f"- {e['name']}: **behind the paper** on {', '.join(behind + rb)}{rest}")
    return out


def train_command(e: dict) -> str:
    """The ``stlsynth train`` command line for a row's options (those the CLI exposes and
    that differ from the library defaults)."""
    from stlsynth.train import TrainOptions

    defaults = TrainOptions()
    opts = training_options(e["options"])
    flags = {"fresh_batch": ("--fresh-batch", "--fixed-batch"),
             "bias_correction": ("--bias-correction", "--no-bias-correction"),
             "keep_best": ("--keep-best", "--keep-last"), "compile": ("--compile",
                                                                      "--no-compile")}
    cli = {"rho", "tau", "iters", "batch", "lr", "lr_stl", "betas", "betas_stl", "reset_every",
           "grad_perf", "grad_stl", "decide", "quantile", "hidden", "activation", "weights",
           "method", "multiplier", "seed", "device", "dtype", "validation_samples"}
    parts = ["stlsynth", "train", e["spec"]]
    other = []
    for k in sorted(opts):
        v, d = opts[k], getattr(defaults, k)
        if v == d and k not in ("rho", "seed", "iters"):
            continue
        if k in flags:
            parts.append(flags[k][0] if v else flags[k][1])
        elif k in cli and v is not None:
            text = ",".join(f"{x:g}" if isinstance(x, float) else str(x) for x in v) \
                if isinstance(v, tuple) else (f"{v:g}" if isinstance(v, float) else str(v))
            parts += [f"--{k.replace('_', '-')}", text]
        else:
            other.append(f"{k}={v!r}")
    parts += ["--out", e["model"], "--log", f"{Path(e['model']).stem}.jsonl"]
    line = " ".join(shlex.quote(p) for p in parts)
    return line + (f"   # library-only options: {', '.join(other)}" if other else "")


