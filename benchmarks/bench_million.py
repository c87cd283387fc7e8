"""A 10^6-state tabular IRL: peak RSS and time to Pearson 0.9 (run as its own process).

A 3-D object grid of 100 cells a side (10^6 states, 27 actions, 8 objects, emission decay
20 cells, i.e. the paper's 2 cells per 10 scaled to the grid), 200 000 Boltzmann
demonstrations of length 10 at beta 5, fitted by ``fit_irl`` (full batch on pair counts,
no hold-out) until the Pearson correlation with the true reward reaches 0.9 or the budget
runs out. The process's peak RSS (``ru_maxrss``) covers everything: grid, value iteration
for the demonstrator, sampling and the fit.

    python benchmarks/bench_million.py [--threads 2] [--hidden 32,32] [--budget 600]

Writes ``benchmarks/results/million.json`` and ``million.md`` (or under ``--out``).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from vrirl.experiments.bench import markdown_report, million
from vrirl.report import atomic_write_json, atomic_write_text

RESULTS = Path(__file__).resolve().parent / "results"


def main(argv: list[str] | None = None) -> int:
    """Parse the options, run the fit, write the report."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--side", type=int, default=100, help="cells per side (default 100)")
    p.add_argument("--dims", type=int, default=3, help="grid dimensions (default 3)")
    p.add_argument("--trajectories", type=int, default=200_000, help="default 200000")
    p.add_argument("--length", type=int, default=10, help="steps per trajectory (default 10)")
    p.add_argument("--hidden", default="32,32", help="VR network widths (default 32,32)")
    p.add_argument("--steps", type=int, default=400, help="maximum updates (default 400)")
    p.add_argument("--budget", type=float, default=600.0, help="fit seconds (default 600)")
    p.add_argument("--eval-every", type=int, default=5, help="steps between evaluations")
    p.add_argument("--threads", type=int, default=None, help="torch threads (default torch's)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=RESULTS)
    args = p.parse_args(argv)
    hidden = tuple(int(h) for h in args.hidden.split(",") if h)

    def stage(text: str) -> None:
        print(text, file=sys.stderr, flush=True)

    row = million(
        side=args.side, dims=args.dims, trajectories=args.trajectories, length=args.length,
        hidden=hidden, steps=args.steps, budget_seconds=args.budget,
        eval_every=args.eval_every, seed=args.seed, threads=args.threads, on_stage=stage,
    )  # fmt: skip
    atomic_write_json(args.out / "million.json", row)
    text = markdown_report({"machine": row["machine"], "million": row})
    atomic_write_text(args.out / "million.md", text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
