"""Fuzz the CLI with hostile inputs for a bounded time (issue 11).

Mutates spec texts, trace files, model files and options at random (seeded), runs each case
through the real CLI (``typer.testing.CliRunner`` in a child forked from this process, killed
after ``--case-timeout`` seconds) and checks the promises of docs/security.md:

* no traceback, no "internal error" (exit status 1), no exception escaping the CLI;
* exit status 0, 2 (bad input) or 130 (interrupt) only;
* no case runs past ``--case-timeout`` seconds;
* no input file changes (SHA-256 before and after);
* no code from a model file runs: model files name a dynamics module and a plugin file
  that each leave a marker when imported; the marker must never appear;
* no two outputs of one run on one file (``--plot``/``--save`` through a link, ``train
  --log X --out X``, a spec inside ``train --plot DIR``): such a run exits 2;
* a model file whose config, options or metrics were edited without recomputing its digest
  is refused (exit 2);
* no silent nonsense: ``eval --json`` counts every distinct trace id (``01`` and ``1`` are
  two), a CSV with an empty row among its data is refused, no emoji code is rendered from
  a file name, and a command that succeeds prints something (a plugin raising SystemExit on
  import must not end it silently).

    python benchmarks/fuzz_cli.py --seconds 180 --seed 1 --out /tmp/fuzz

Prints a table of cases by command and outcome, writes every failing case (command line and
input files) under ``--out``, and exits 1 if any case failed. On a shared machine give it
a core of its own (e.g. ``taskset -c 1``). ``--train`` adds a few tiny training runs.
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import json
import os
import random
import resource
import shutil
import signal
import sys
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

MARKER = "CODE_RAN"
#: Plugins that misbehave: SystemExit on import, a step that raises / returns a wrong shape.
BAD_PLUGINS = {
    "quits.py": "raise SystemExit(0)\n",
    "faulty.py": """
from stlsynth.dynamics.unicycle import Unicycle


class Raises(Unicycle):
    def step(self, x, u, p, k):
        if k == 3:
            raise ValueError("bad step")
        return super().step(x, u, p, k)


class Shape(Unicycle):
    def step(self, x, u, p, k):
        out = super().step(x, u, p, k)
        return out[:, :2] if k == 3 else out
""",
}
EVIL_PLUGIN = f"""
import pathlib
pathlib.Path(__file__).with_name({MARKER!r}).write_text("imported")
from stlsynth.dynamics.unicycle import Unicycle as Evil
"""

#: Fragments spliced into spec texts.
SPEC_SNIPPETS = [
    "G[0,1000000000]", "F[5,2]", "U[0,3]", "^", "^2^2^2^2^2^2", "1/(x-x)", "log(-1)", "\t",
    "\x1b[31m", "\u202e", "\x00", "((((((((((", "))", "in(", "!in(E9)", "1e308*1e308", "nan",
    "inf", "-0", "2**70", "9" * 400, "formula f = f & f", "const c = c", "region R = x",
    "dynamics this:Foo", "dynamics helper.py:Evil", "dynamics ../../etc/passwd:X", "horizon 0",
    "horizon 99999999", "signals x, x", "param delta in [1, -1]", "init x in [nan, 1]",
    "weights bogus", "reward 1/0 discount 2 over [0, 99]", "spec true", "spec false",
    "sqrt(x - 100)", "exp(1000)", "min()", "max(x)", "\r\n", "\ufeff", "é", "# comment",
    "G[0,1] G[0,1] G[0,1] G[0,1] G[0,1] x > 0",
    "horizon 999999", "dynamics quits.py:X", "dynamics faulty.py:Raises",
    "dynamics faulty.py:Shape", "region Z = sqrt(-1 - x^2)", "spec G[1,5] in(Z)",
    "(" * 250 + "x > 0" + ")" * 250, ":skull:",
]
#: Hostile option values by option.
OPTION_VALUES = {
    "--n": ["0", "-1", "1.5", "1e19", "1e20", "nan", "abc", "3", "2000", str(2**70), "1e3"],
    "--seed": ["-1", str(2**63), str(2**70), "0", "abc", "1.5"],
    "--chunk": ["0", "1", "1e12", "abc", "1024"],
    "--workers": ["0", "-3", "2", "abc"],
    "--beta": ["0", "1", "0.5", "nan", "-1", "2", "0.999999999", "1e-17", "1e-300",
               "5e-324"],
    "--confidence": ["0", "1", "nan", "0.95"],
    "--device": ["cuda", "cuda:7", "tpu", "cpu", "\x1b[1m"],
    "--dtype": ["float16", "float64", "int8", ""],
    "--hidden": ["0", "-5", "30000,30000", "a,b", "", "5"],
    "--activation": ["bogus", "relu", ""],
    "--rows": ["-1", "0", "3"],
    "--dynamics": ["unicycle", "helper.py:Evil", "this:Foo", "nope", "quadrotor",
                   "nothere.py:X", "faulty.py:Raises"],
    "--ray": ["bogus:1", "127.0.0.1:1", "ray://bogus:1", "nope"],
}
COMMAND_OPTIONS = {
    "check": [],
    "eval": ["--rows"],
    "simulate": ["--n", "--seed", "--device", "--hidden", "--activation", "--dynamics"],
    "risk": ["--n", "--seed", "--chunk", "--workers", "--beta", "--confidence", "--device",
             "--dtype", "--dynamics", "--ray"],
    "export": [],
}


@dataclass
class Outcome:
    command: str
    exit_code: int | None
    problem: str | None = None
    seconds: float = 0.0
    args: list[str] = field(default_factory=list)


def _digest(path: Path) -> str | None:
    try:
        return hashlib.sha256(path.read_bytes()).hexdigest()
    except OSError:
        return None


class Fuzzer:
    def __init__(self, rng: random.Random, work: Path, case_timeout: float, train: bool):
        self.rng, self.work, self.case_timeout, self.train = rng, work, case_timeout, train
        self.specs = [p.read_text() for p in sorted((ROOT / "specs").glob("*.stl"))]
        self.base = work / "base"
        self.base.mkdir(parents=True, exist_ok=True)
        (self.base / "helper.py").write_text(EVIL_PLUGIN)
        (self.base / "fuzz_evil_mod.py").write_text(EVIL_PLUGIN)
        sys.path.insert(0, str(self.base))  # so `dynamics fuzz_evil_mod:Evil` is importable
        self.models = self._base_models()
        import torch
        import typer.testing  # noqa: F401 - imported once here, inherited by every fork

        import stlsynth.cli  # noqa: F401

        torch.set_num_threads(1)  # a forked child must not wait on the parent's thread pool
        # import and warm up every command here once, so each forked case starts warm
        from typer.testing import CliRunner

        from stlsynth.cli import app

        specs = ROOT / "specs"
        for warm in (["check", str(specs / "unicycle.stl")],
                     ["eval", str(specs / "monitor_example.stl"),
                      str(specs / "monitor_example.csv"), "--smooth"],
                     ["simulate", str(self.base / "unicycle.pt"), "--n", "3"],
                     ["risk", str(self.base / "unicycle.pt"), "--n", "2000", "--beta", "0.9"]):
            CliRunner().invoke(app, warm)

    # ---------------------------------------------------------------- building inputs
    def _base_models(self) -> list[dict]:
        import torch

        from stlsynth.dynamics.registry import make
        from stlsynth.modelfile import save_model
        from stlsynth.simulate import fresh_controller
        from stlsynth.spec import load_spec

        out = []
        for name in ("unicycle", "quadrotor"):
            spec = load_spec(ROOT / "specs" / f"{name}.stl")
            p = save_model(self.base / f"{name}.pt", spec=spec,
                           controller=fresh_controller(make(name), seed=0))
            out.append(torch.load(p, weights_only=True))
        return out

    def mutate_text(self, text: str) -> str:
        lines = text.splitlines()
        for _ in range(self.rng.randint(1, 4)):
            op = self.rng.choice((0, 0, 1, 1, 2, 3, 4, 4, 5))  # 5 (doubling) rarely
            i = self.rng.randrange(len(lines) + 1)
            if op == 0 or not lines:
                lines.insert(i, self.rng.choice(SPEC_SNIPPETS))
            elif op == 1:
                line = lines[min(i, len(lines) - 1)]
                j = self.rng.randrange(len(line) + 1)
                lines[min(i, len(lines) - 1)] = line[:j] + self.rng.choice(SPEC_SNIPPETS) + \
                    line[j:]
            elif op == 2:
                del lines[min(i, len(lines) - 1)]
            elif op == 3:
                lines.insert(i, lines[min(i, len(lines) - 1)])
            elif op == 4:  # a number replaced by an extreme
                k = min(i, len(lines) - 1)
                lines[k] = _replace_number(lines[k], self.rng)
            else:  # doubling named formulas
                lines[-1:] = ["formula f0 = x > 0"] + [
                    f"formula f{j} = f{j - 1} & f{j - 1}" for j in range(1, 30)] + lines[-1:]
        return "\n".join(lines) + self.rng.choice(["\n", "", "\n\n"])

    def spec_file(self, case: Path) -> Path:
        p = case / self.rng.choice(["s.stl", "s\x1b[1m.stl", "s.txt", "s", "s:skull:.stl",
                                    "s[bold].stl", "s" + "a" * 300 + ".stl"])
        if len(p.name) > 255:  # a name no file system holds: the command must say so
            return p
        text = self.rng.choice(self.specs)
        self.last_spec = text
        if self.rng.random() < 0.6:
            text = self.mutate_text(text)
        p.write_text(text, encoding="utf-8", errors="surrogateescape")
        return p

    def trace_file(self, case: Path) -> Path:
        self.trace_ids = self.empty_row = None
        kind = self.rng.choice(["npy", "npy", "csv", "csv", "other"])
        n_states = self.rng.choice([1, 2, 3, 12])
        steps = self.rng.choice([0, 1, 11, 21, 31])
        if self.rng.random() < 0.5:  # the shape the last spec wants
            spec = getattr(self, "last_spec", "")
            n_states = 2 if "signals speed, gap" in spec else 12 if "quadrotor" in spec else 3
            steps = 11 if "horizon 10" in spec else 21
        arr = np.random.default_rng(self.rng.randrange(2**32)).normal(
            size=(self.rng.choice([0, 1, 5, 5]), steps, n_states))
        if self.rng.random() < 0.15 and arr.size:
            arr.flat[self.rng.randrange(arr.size)] = self.rng.choice(
                [np.nan, np.inf, -np.inf, 1e308])
        if kind == "npy":
            p = case / "t.npy"
            dtype = self.rng.choice([np.float64] * 6 + [np.float32, bool, np.complex64,
                                                        np.int8, object])
            with np.errstate(all="ignore"):  # nan/inf cast to int8 on purpose
                np.save(p, arr.astype(dtype), allow_pickle=True)
            if self.rng.random() < 0.1:
                data = p.read_bytes()
                p.write_bytes(data[:self.rng.randrange(len(data) + 1)])
            if self.rng.random() < 0.08:  # a header claiming a huge shape
                with open(p, "wb") as fh:
                    np.lib.format.write_array_header_1_0(
                        fh, {"descr": "<f8", "fortran_order": False,
                             "shape": (10**self.rng.randint(6, 15), 21, 3)})
                    fh.write(b"\0" * 80)
            return p
        p = case / ("t.csv" if kind == "csv" else "t.dat")
        names = (["speed", "gap"] if "speed, gap" in getattr(self, "last_spec", "")
                 and self.rng.random() < 0.7 else
                 self.rng.choice([["speed", "gap"], ["x", "y", "theta"], ["a"]]))
        rows = ["trace,step," + ",".join(names)]
        ids = self.rng.sample(["0", "00", "01", "1", "1.0", " 1", "a"], self.rng.randint(0, 3))
        if self.rng.random() < 0.5:
            ids = [str(t) for t in range(len(ids))]
        for t in ids:
            for k in range(self.rng.choice([0, 11, 21])):
                vals = [self.rng.choice(["1", "-2.5", "nan", "inf", "x", "", "1e400"])
                        if self.rng.random() < 0.05 else f"{self.rng.uniform(-9, 9):.3f}"
                        for _ in names]
                rows.append(f"{t},{k}," + ",".join(vals))
        self.trace_ids = len({t.strip() for t in ids})
        self.empty_row = False
        if len(rows) > 3 and self.rng.random() < 0.2:  # a row dropped would shift the steps
            rows.insert(self.rng.randrange(2, len(rows) - 1),
                        self.rng.choice(["," * (len(names) + 1), "", "# a comment", "  "]))
            self.empty_row = True
        text = "\n".join(rows)
        if self.rng.random() < 0.4:
            text = self.mutate_text(text)
            self.trace_ids = self.empty_row = None  # no longer known
        p.write_text(text)
        return p

    def monitor_traces(self, case: Path) -> Path:
        """A CSV for specs/monitor_example.stl (11 steps of speed, gap) whose trace ids are
        text that reads as the same number (``01``, ``1``, ``1.0``), sometimes with an empty
        row among the data: eval must count every id, and refuse the empty row."""
        ids = self.rng.sample(["0", "00", "01", "1", "1.0", "+1", "a"], self.rng.randint(1, 4))
        rows = ["trace,step,speed,gap"]
        for t in ids:
            rows += [f"{t},{k},{self.rng.uniform(0, 40):.2f},{self.rng.uniform(0, 30):.2f}"
                     for k in range(11)]
        self.trace_ids, self.empty_row = len(set(ids)), False
        if self.rng.random() < 0.3:
            rows.insert(self.rng.randrange(2, len(rows) - 1),
                        self.rng.choice([",,,", "", "# note", " ", ",,"]))
            self.empty_row = True
        p = case / "t.csv"
        p.write_text("\n".join(rows) + self.rng.choice(["\n", "\n\n", ""]))
        return p

    def model_file(self, case: Path) -> Path:
        import torch

        from stlsynth.modelfile import record_digest, spec_digest

        self.tampered = False  # config / options / metrics edited, record digest stale
        data = {k: v for k, v in self.rng.choice(self.models).items()}
        data["controller_state"] = {k: v.clone() for k, v in data["controller_state"].items()}
        for _ in range(self.rng.randint(0, 3)):
            op = self.rng.randrange(12)
            if op == 0 and isinstance(data.get("spec_text"), str):
                data["spec_text"] = self.mutate_text(data["spec_text"])
            elif op == 1:  # the plugin names code; the digest recomputed, as an attacker would
                target = self.rng.choice(["helper.py:Evil", "fuzz_evil_mod:Evil", "this:Foo",
                                          f"{self.base}/helper.py:Evil"])
                spec_text = data["spec_text"] if isinstance(data.get("spec_text"), str) else ""
                text = "\n".join(f"dynamics {target}" if ln.startswith("dynamics") else ln
                                 for ln in spec_text.splitlines())
                data["spec_text"], data["dynamics"] = text, target
                old = data.get("digest") if isinstance(data.get("digest"), dict) else {}
                data["digest"] = {**old, "spec": spec_digest(text)}
                with contextlib.suppress(TypeError, ValueError, RuntimeError):
                    data["digest"]["record"] = record_digest(data)
            elif op == 2:
                key = self.rng.choice(sorted(data))
                data[key] = self.rng.choice([None, True, 1, 1.5, "x", [], {}, 2**70])
            elif op == 3 and isinstance(data.get("controller_state"), dict) \
                    and data["controller_state"]:
                name = self.rng.choice(sorted(data["controller_state"]))
                t = data["controller_state"][name]
                t.view(-1)[0] = self.rng.choice([float("nan"), float("inf"), 1e30])
            elif op == 4 and isinstance(data.get("controller_config"), dict):
                data["controller_config"] = {**data["controller_config"],
                                             "time_scale": self.rng.choice(
                                                 [float("nan"), 1e300, -1.0])}
            elif op == 5 and isinstance(data.get("controller_config"), dict):
                data["controller_config"] = {**data["controller_config"],
                                             "hidden": self.rng.choice([[5], [10**9], [0], []])}
            elif op == 6:
                data["format_version"] = self.rng.choice([True, 0, 2, "1", 1.0])
            elif op == 9 and isinstance(data.get("controller_config"), dict):
                key, value = self.rng.choice([
                    ("activation", "relu"), ("hidden", [5.5]), ("hidden", [float("inf")]),
                    ("n_states", float("inf")), ("n_states", True), ("time_scale", 1.0)])
                data["controller_config"] = {**data["controller_config"], key: value}
                self.tampered = True
            elif op == 10 and isinstance(data.get("metrics"), dict):
                data["metrics"] = {**data["metrics"], "E_performance": 1e9}
                self.tampered = True
            elif op == 11 and isinstance(data.get("options"), dict):
                data["options"] = {**data["options"], "rho": 0.99}
                self.tampered = True
            elif op == 7:
                data["dynamics"] = self.rng.choice(["quadrotor", "unicycle", None])
            else:
                data["digest"] = None
        d = data.get("digest")
        try:
            stale = isinstance(d, dict) and d.get("record") != record_digest(data)
        except (TypeError, ValueError, RuntimeError):
            stale = False  # a file that cannot even be digested fails to load anyway
        self.tampered = self.tampered and stale
        p = case / self.rng.choice(["m.pt", "m.svg", "m.npy", "m"])
        torch.save(data, p)
        if self.rng.random() < 0.15:
            raw = bytearray(p.read_bytes())
            for _ in range(self.rng.randint(1, 8)):
                raw[self.rng.randrange(len(raw))] = self.rng.randrange(256)
            p.write_bytes(bytes(raw[:self.rng.randrange(len(raw) // 2, len(raw) + 1)]))
        return p

    # ---------------------------------------------------------------- one case
    def make_case(self, index: int) -> tuple[str, list[str], list[Path]]:
        case = self.work / f"case{index:05d}"
        case.mkdir(parents=True)
        shutil.copy(self.base / "helper.py", case / "helper.py")
        for name, text in BAD_PLUGINS.items():
            (case / name).write_text(text)
        command = self.rng.choice(sorted(COMMAND_OPTIONS) + (["train"] if self.train else []))
        inputs: list[Path] = []
        self.collide = False  # two outputs of the run name one file: must exit 2
        self.case_tampered = False  # an edited model with a stale digest: must exit 2
        self.trace_ids = self.empty_row = None
        if command == "check":
            inputs = [self.spec_file(case)]
        elif command == "eval" and self.rng.random() < 0.4:  # a valid pair: ids, rows
            inputs = [ROOT / "specs" / "monitor_example.stl", self.monitor_traces(case)]
        elif command == "eval":
            inputs = [self.spec_file(case), self.trace_file(case)]
        elif command == "simulate":
            if self.rng.random() < 0.05:
                (case / "folder").mkdir()
                inputs = [case / "folder"]
            elif self.rng.random() < 0.6:
                inputs = [self.model_file(case)]
                self.case_tampered = self.tampered
            else:
                inputs = [self.spec_file(case)]
        elif command in ("risk", "export"):
            inputs = [self.model_file(case)]
            self.case_tampered = self.tampered
        else:
            inputs = [self.spec_file(case)]
        args = [command, *map(str, inputs)]
        oracle = self.trace_ids is not None and command == "eval"  # its answer is known
        for opt in COMMAND_OPTIONS.get(command, []):
            if self.rng.random() < 0.3 and not oracle:  # --opt=value: "-1" stays a value
                args.append(f"{opt}={self.rng.choice(OPTION_VALUES[opt])}")
        if command == "risk" and not any(a.startswith("--n=") for a in args):
            args += ["--n", "2000", "--beta", "0.9"]
        if command == "simulate" and not any(a.startswith("--n=") for a in args):
            args += ["--n", "20"]
        if command == "train":
            args += ["--rho", "0.3", "--iters", "2", "--batch", "128", "--val-samples", "16",
                     "--no-compile",
                     "--validation-samples", "16", "--certify-samples", "0"]
            args += self._train_outputs(case, inputs)
            args[1] = str(inputs[0])  # the spec may have moved into the --plot folder
        if command == "export":
            args += self._export_outputs(case)
        if command == "eval" and self.rng.random() < 0.2 and not oracle:
            args += ["--model", str(self.model_file(case))]
            inputs.append(Path(args[-1]))
            self.case_tampered = self.tampered
        if command in ("simulate", "risk") and self.rng.random() < 0.3:
            out = self.rng.choice([*map(str, inputs), str(case / "p.png"), "/dev/full",
                                   str(case / "nodir" / "p.png"), str(case / ":skull:.png"),
                                   str(case / ("p" * 300 + ".png")), str(case / "p.png/")])
            args += ["--plot", out]
        if command == "simulate" and self.rng.random() < 0.2:
            args += ["--save", self.rng.choice([str(case / "t.npy"), *map(str, inputs)])]
        if command == "simulate" and self.rng.random() < 0.1:  # two outputs, one file
            (case / "b.npy").symlink_to(case / "a.png")
            args += ["--plot", str(case / "a.png"), "--save", str(case / "b.npy")]
            self.collide = True
        if self.rng.random() < 0.3 or (command == "eval" and self.trace_ids is not None):
            args.append("--json")
        return command, args, inputs

    def _train_outputs(self, case: Path, inputs: list[Path]) -> list[str]:
        """``train``'s output flags: usually a plain ``--out``, sometimes two outputs on one
        file, or the spec itself where a ``--plot`` folder's figure goes."""
        kind = self.rng.randrange(6)
        if kind == 0:
            self.collide = True
            return ["--log", str(case / "x.jsonl"), "--out", str(case / "x.jsonl")]
        if kind == 1:
            self.collide = True
            return ["--checkpoint", str(case / "x.pt"), "--checkpoint-every", "1",
                    "--out", str(case / "x.pt")]
        if kind == 2:
            self.collide = True
            return ["--plot", str(case / "p"), "--out", str(case / "p" / "tradeoff.png")]
        if kind == 3 and len(inputs[0].name) < 255 and inputs[0].exists():  # spec in DIR
            (case / "p").mkdir(exist_ok=True)
            moved = case / "p" / "betas.png"
            shutil.copy(inputs[0], moved)
            inputs[0] = moved
            self.collide = True
            return ["--plot", str(case / "p"), "--out", str(case / "out.pt")]
        return ["--out", str(case / self.rng.choice(["out.pt", "newdir/", "o" * 300 + ".pt"]))]

    def _export_outputs(self, case: Path) -> list[str]:
        if self.rng.random() < 0.3:
            (case / "c.pt").write_bytes(b"old")
            (case / "d.onnx").symlink_to(case / "c.pt")
            self.collide = True
            return ["--onnx", str(case / "d.onnx"), "--torchscript", str(case / "c.pt")]
        return self.rng.choice([["--torchscript", str(case / "c.pt")],
                                ["--torchscript", str(case / "c.onnx")], [],
                                ["--onnx", str(case / "c.onnx")]])

    def run_case(self, index: int) -> Outcome:
        """Make case ``index`` and run it in a forked child (a hang inside C code, which no
        Python signal interrupts, is killed after ``case_timeout``); then check the inputs
        and the markers here."""
        command, args, inputs = self.make_case(index)
        case = self.work / f"case{index:05d}"
        before = {p: _digest(p) for p in inputs}
        t0 = time.perf_counter()
        read_end, write_end = os.pipe()
        pid = os.fork()
        if pid == 0:  # the child: run the command, report (exit code, problem), leave
            os.close(read_end)
            try:
                result = self._invoke(args, case)
            except BaseException as exc:  # noqa: BLE001 - reported, never raised
                result = (None, f"fuzzer child failed: {exc!r}", "", "")
            with os.fdopen(write_end, "w") as fh:
                json.dump(result, fh)
            os._exit(0)
        os.close(write_end)
        code, problem = None, f"ran past {self.case_timeout:g} s (killed)"
        deadline = t0 + self.case_timeout
        while True:
            done, _status = os.waitpid(pid, os.WNOHANG)
            if done:
                break
            if time.perf_counter() > deadline:
                os.kill(pid, signal.SIGKILL)
                os.waitpid(pid, 0)
                break
            time.sleep(0.01)
        with os.fdopen(read_end) as fh:
            text = fh.read()
        if text:
            code, problem, stdout, output = json.loads(text)
            problem = problem or self._silent_nonsense(command, args, code, stdout, output)
        elif not done:
            pass  # killed: the timeout problem stands
        else:
            problem = "the case process died without a result (killed for memory?)"
        for p, digest in before.items():
            if digest is not None and _digest(p) != digest:
                problem = (problem or "") + f" input changed: {p.name}"
        markers = [p for p in (case / MARKER, self.base / MARKER) if p.exists()]
        named = "--trust-plugins" in args or any(
            a.startswith("--dynamics=") and ":" in a for a in args)
        # a spec you pass yourself may import what its dynamics line names (docs/security.md);
        # spec files here are named s*, model files m* (whatever their suffix)
        if command in ("check", "eval", "train", "simulate") and \
                not inputs[0].name.startswith("m"):
            try:
                named = named or "dynamics" in inputs[0].read_text(errors="replace")
            except OSError:
                pass  # a folder, or a name too long to exist
        if markers and not named:  # code the user named (a spec, --dynamics) may run
            problem = (problem or "") + " code from a model file ran"
        for p in markers:
            p.unlink()
        return Outcome(command, code, problem, time.perf_counter() - t0, args)

    def _silent_nonsense(self, command: str, args: list[str], code: int | None, stdout: str,
                         output: str) -> str | None:
        """The promises about what a run says (checked here, from its output): see the
        module docstring."""
        if self.collide and code == 0:
            return "two outputs of one run on one file were accepted"
        if self.case_tampered and code == 0:
            return "a model file with an edited config / options / metrics was accepted"
        if command == "eval" and self.empty_row and code == 0:
            return "an empty row among a CSV's data was dropped (later steps shifted)"
        if command == "eval" and code == 0 and self.trace_ids is not None and "--json" in args:
            with contextlib.suppress(ValueError, KeyError, TypeError):
                n = json.loads(stdout)["n"]
                if n != self.trace_ids:
                    return f"eval counted {n} traces, the file has {self.trace_ids} ids"
        if any(ch in output for ch in ("\U0001f480", "\u26a0")):
            return "an emoji code in user text was rendered"
        if code == 0 and not output.strip():
            return "exit 0 without a word"
        return None

    def _invoke(self, args: list[str], case: Path) -> tuple:
        """In the child: the CLI on ``args`` from folder ``case``; (exit code, problem,
        stdout, all output)."""
        from typer.testing import CliRunner

        from stlsynth.cli import app

        os.chdir(case)
        res = CliRunner().invoke(app, args, catch_exceptions=True)
        out = res.output
        stdout = res.stdout[-200_000:]
        if res.exception is not None and not isinstance(res.exception, SystemExit):
            return res.exit_code, ("exception escaped: " + "".join(
                traceback.format_exception(res.exception))[-1500:]), stdout, out[-5000:]
        if "Traceback" in out or "internal error" in out:
            return res.exit_code, "traceback / internal error: " + out[-1500:], stdout, out
        if res.exit_code not in (0, 2, 130):
            return res.exit_code, f"exit status {res.exit_code}: {out[-800:]}", stdout, out
        return res.exit_code, None, stdout, out[-20000:]


def _replace_number(line: str, rng: random.Random) -> str:
    import re

    nums = list(re.finditer(r"\d+(\.\d+)?", line))
    if not nums:
        return line
    m = rng.choice(nums)
    return line[:m.start()] + rng.choice(["1e308", "0", "-0", "1e-320", "99999999999",
                                          "nan", "2^1024"]) + line[m.end():]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=180.0, help="total fuzzing time")
    ap.add_argument("--cases", type=int, default=None,
                    help="run exactly this many cases instead (a reproducible run, whatever "
                         "the load)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--case-timeout", type=float, default=60.0,
                    help="seconds one case may take (a hang past it is a failure)")
    ap.add_argument("--out", type=Path, default=Path("fuzz-out"),
                    help="folder for the cases and the report (emptied first)")
    ap.add_argument("--memory-gib", type=float, default=8.0,
                    help="address-space limit of this process (a blow-up fails a case "
                         "instead of the machine); 0: none")
    ap.add_argument("--train", action="store_true", help="also fuzz tiny training runs")
    ap.add_argument("--keep", action="store_true", help="keep passing cases too")
    a = ap.parse_args(argv)

    if a.memory_gib > 0:
        limit = int(a.memory_gib * 2**30)
        with contextlib.suppress(ValueError, OSError):
            resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
    shutil.rmtree(a.out, ignore_errors=True)
    a.out.mkdir(parents=True)
    fuzzer = Fuzzer(random.Random(a.seed), a.out.resolve(), a.case_timeout, a.train)
    outcomes: list[Outcome] = []
    t_end = time.perf_counter() + a.seconds
    i = 0
    while (i < a.cases) if a.cases is not None else (time.perf_counter() < t_end):
        o = fuzzer.run_case(i)
        outcomes.append(o)
        if o.problem is None and not a.keep:
            shutil.rmtree(a.out / f"case{i:05d}", ignore_errors=True)
        i += 1

    from rich.console import Console
    from rich.table import Table

    budget = (f"{a.cases} cases" if a.cases is not None
              else f"{len(outcomes)} cases in {a.seconds:g} s")
    table = Table(title=f"fuzz_cli: {budget} (seed {a.seed})")
    for col in ("command", "cases", "exit 0", "exit 2", "failed", "slowest s"):
        table.add_column(col, justify="right")
    for cmd in sorted({o.command for o in outcomes}):
        mine = [o for o in outcomes if o.command == cmd]
        table.add_row(cmd, str(len(mine)), str(sum(o.exit_code == 0 for o in mine)),
                      str(sum(o.exit_code == 2 for o in mine)),
                      str(sum(o.problem is not None for o in mine)),
                      f"{max(o.seconds for o in mine):.1f}")
    Console().print(table)
    failed = [o for o in outcomes if o.problem is not None]
    report = [{"case": f"case{outcomes.index(o):05d}", "command": o.command, "args": o.args,
               "exit_code": o.exit_code, "problem": o.problem} for o in failed]
    (a.out / "report.json").write_text(json.dumps(report, indent=2, ensure_ascii=True))
    for r in report[:20]:
        print(f"FAIL {r['case']}: {' '.join(r['args'])!r}\n    {r['problem'][:600]!r}")
    print(f"{len(failed)} failing case(s); report: {a.out / 'report.json'}")
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
