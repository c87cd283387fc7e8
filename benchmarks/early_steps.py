"""Pearson of the recovered reward after the first steps of ``fit_irl``'s default recipe,
per initial scale of f's output layer (``VRModel(out_scale=...)``).

Each grid (``rl_defaults.GRIDS``; 12 is the paper's) is built once with the Boltzmann
demonstrations of ``optimizers.py`` (beta 5, 200 pairs per state); every scale fits it from
the same seed with ``fit_irl``'s defaults, traced after every step up to ``--steps`` (the
trace changes no update). Reported: Pearson after steps 1, 2, 3, 5, 10, 20, 50 and 100,
and the first step at or above each of ``--targets`` (0.735: Deep MaxEnt IRL's best
Pearson on the paper's grid in ``vrirl bench``).

    python benchmarks/early_steps.py                        # the paper's grid, ~1 min
    python benchmarks/early_steps.py --only 0,7,12 --out-scales 1,0.1,0

Writes ``early_steps.json`` and ``early_steps.md`` under ``benchmarks/results/`` (or
``--out``) and prints the table.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Any

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from optimizers import BETA, build
from rl_defaults import GRIDS
from vrirl import VRModel, fit_irl
from vrirl.metrics import pearson
from vrirl.report import atomic_write_json, atomic_write_text

RESULTS = Path(__file__).resolve().parent / "results"
SHOWN = (1, 2, 3, 5, 10, 20, 50, 100)


class _Enough(Exception):
    """Raised by the trace once the traced steps are done: the fit need not go on."""


def trace(grid: Any, demos: Any, scale: float, steps: int) -> dict[int, float]:
    """Pearson after each of the first ``steps`` updates of fit_irl's default recipe."""
    model = VRModel(grid.mdp, device="cpu", seed=0, out_scale=scale)
    true_r = grid.reward
    seen: dict[int, float] = {}

    def eval_fn(m: VRModel) -> dict[str, Any]:
        return {"value": pearson(m.reward(), true_r)}

    def callback(row: dict[str, Any]) -> None:
        seen[row["step"]] = row["value"]
        if row["step"] >= steps:
            raise _Enough

    try:  # every step a row; patience kept at fit_irl's 500 steps
        fit_irl(model, *demos, beta=BETA, eval_fn=eval_fn, eval_every=1, patience=500,
                callback=callback)  # fmt: skip
    except _Enough:
        pass
    return seen


def main(argv: list[str] | None = None) -> int:
    """Parse the options, trace every grid at every scale, print and write the table."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--only", default="12", help="comma-separated grid indices (default 12)")
    p.add_argument("--out-scales", default="1,0.1,0", help="comma-separated out_scale values")
    p.add_argument("--steps", type=int, default=100, help="steps traced (default 100)")
    p.add_argument("--targets", default="0.735,0.9", help="comma-separated Pearson targets")
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    p.add_argument("--out", type=Path, default=RESULTS)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    scales = [float(w) for w in args.out_scales.split(",") if w]
    targets = [float(w) for w in args.targets.split(",") if w]
    rows = []
    for i in [int(w) for w in args.only.split(",") if w]:
        grid, demos = build(GRIDS[i], "irl")
        for scale in scales:
            seen = trace(grid, demos, scale, args.steps)
            first = {
                f"{t:g}": next((s for s in sorted(seen) if s > 0 and seen[s] >= t), None)
                for t in targets
            }
            rows.append({"grid": i, "states": grid.mdp.n_states, "out_scale": scale,
                         "pearson": {str(s): seen[s] for s in sorted(seen)},
                         "first_step_at": first})  # fmt: skip
            print(f"grid {i} out_scale {scale:g}: first steps at {first}", flush=True)
    head = " | ".join(f"step {s}" for s in SHOWN if s <= args.steps)
    lines = [
        "# Pearson after the first steps of fit_irl's default recipe, per out_scale",
        "",
        f"| grid | S | out_scale | {head} | "
        + " | ".join(f"first step >= {t:g}" for t in targets)
        + " |",
        "|---:|---:|---:|" + "---:|" * (sum(s <= args.steps for s in SHOWN) + len(targets)),
    ]
    for r in rows:
        cells = [f"{r['pearson'][str(s)]:.3f}" for s in SHOWN if s <= args.steps]
        hits = ["-" if v is None else str(v) for v in r["first_step_at"].values()]
        lines.append(
            f"| {r['grid']} | {r['states']} | {r['out_scale']:g} | "
            + " | ".join(cells + hits)
            + " |"
        )
    table = "\n".join(lines) + "\n"
    print(table)
    args.out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(args.out / "early_steps.json", {"threads": args.threads, "rows": rows})
    atomic_write_text(args.out / "early_steps.md", table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
