"""VR-IRL against MaxEnt and Deep MaxEnt IRL, step-cost scaling and roofline.

Runs ``vrirl bench`` (``vrirl.experiments.bench``) and writes its report to
``benchmarks/results/`` (or ``--out``): ``metrics.json``, ``bench.md`` and the plots
``time_to_accuracy.png``, ``scaling.png``, ``roofline.png``.

    python benchmarks/bench_irl.py                  # full: ~20-30 min on 2 cores
    python benchmarks/bench_irl.py --quick          # ~2 min
    python benchmarks/bench_irl.py --threads 1 --parts scaling,roofline

Every other ``vrirl bench`` option is passed through.
"""

from __future__ import annotations

import sys
from pathlib import Path

from vrirl.cli import main

RESULTS = Path(__file__).resolve().parent / "results"


def run(argv: list[str]) -> int:
    """``vrirl bench`` with ``--out benchmarks/results`` unless another is given."""
    if "--out" not in argv:
        argv = [*argv, "--out", str(RESULTS)]
    return main(["bench", *argv])


if __name__ == "__main__":
    sys.exit(run(sys.argv[1:]))
