"""The seed paper's four network sweeps: RL and IRL, varying depth and width (Figs. 2-5).

Runs ``vrirl sweep`` for each (mode, vary) pair and writes each report to
``benchmarks/results/sweep-<mode>-<vary>/`` (``metrics.json``, ``table.md``,
``curves.png``, ``arrays.npz``).

    python benchmarks/sweep_paper.py --quick          # a few minutes each
    python benchmarks/sweep_paper.py                  # the paper's grid: much longer
    python benchmarks/sweep_paper.py --only irl-depth --optimizer sgd

Other options are passed through to every ``vrirl sweep``.
"""

from __future__ import annotations

import sys
from pathlib import Path

from vrirl.cli import main

RESULTS = Path(__file__).resolve().parent / "results"
SWEEPS = ("rl-depth", "rl-width", "irl-depth", "irl-width")


def run(argv: list[str]) -> int:
    """Run the selected sweeps; returns the first non-zero exit status, else 0."""
    only = SWEEPS
    if "--only" in argv:
        i = argv.index("--only")
        only = tuple(argv[i + 1].split(","))
        argv = argv[:i] + argv[i + 2 :]
        bad = [s for s in only if s not in SWEEPS]
        if bad:
            print(f"sweep_paper: error: --only expects some of {','.join(SWEEPS)}", file=sys.stderr)
            return 2
    for name in only:
        mode, vary = name.split("-")
        out = ["--out", str(RESULTS / f"sweep-{name}")] if "--out" not in argv else []
        code = main(["sweep", "--mode", mode, "--vary", vary, *argv, *out])
        if code:
            return code
    return 0


if __name__ == "__main__":
    sys.exit(run(sys.argv[1:]))
