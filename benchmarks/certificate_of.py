"""Print each model file's certificate (``metrics.certificate``: holds, bound, statement)
and its multi-start record's plan sources: how the long-suite tables' "certified" column is
read off the runs of ``benchmarks/suite.py``.

    python benchmarks/certificate_of.py RUNS/*.pt
"""

from __future__ import annotations

import sys

from stlsynth.modelfile import load_model


def main(paths: list[str]) -> int:
    for path in paths:
        m = load_model(path).metrics
        cert = m.get("certificate") or {}
        ms = m.get("multistart") or {}
        print(f"{path}: certified {cert.get('holds')} (bound {cert.get('bound')}); "
              f"plans {ms.get('plan_sources')} {ms.get('plan_robustness')}; continued "
              f"start {ms.get('continued')} of round {ms.get('continued_round')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
