"""``fit_rl``'s defaults on object grids that no test or README example uses.

Each grid gets a default ``VRModel`` and a default ``fit_rl`` on its true reward; the score
is the relative Q error against hard-max value iteration, ``mean |Q - Q_VI| / mean |Q_VI|``
(target: <= 2% on every grid, <= 1% on the paper's grid). The grids span dimensions 2-5,
sizes, object counts, slip 0-0.2, gamma 0.8-0.95 and several seeds; the last one is the
paper's (4-D, 10 cells, 8 objects, gamma 0.9).

    python benchmarks/rl_defaults.py [--threads 2] [--only 0,3] [--out DIR]
    python benchmarks/rl_defaults.py --threads 1 --former    # the former recipe beside
    python benchmarks/rl_defaults.py --only 12 --threads 1 --compare   # Adam's step's cost

``--former`` also fits each grid, just before the default, with the former default recipe
(``FORMER``: Adam at 3e-3 cosine-decayed over 8000 steps, the annealed softmax) and
reports both Q errors, both fits' CPU and wall seconds and their ratios, per grid and in
total. ``--compare`` also fits each grid with Adam as its step was computed before
``fit_rl`` left the backup out of autograd at ``residual=0`` (the same fit with
``residual=1e-12``: the backward pass then runs through eq. 6's gather and the backup
again, at a weight that moves nothing), alternating, and reports both fit times and
their ratio.

Writes ``rl_defaults.json`` and ``rl_defaults.md`` under ``benchmarks/results/`` (or --out).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import torch

from vrirl import VRModel, fit_rl, q_error
from vrirl.envs import ObjectGrid
from vrirl.report import atomic_write_json, atomic_write_text

RESULTS = Path(__file__).resolve().parent / "results"

GRIDS: list[dict[str, Any]] = [
    dict(dims=2, size=20, n_objects=4, slip=0.0, gamma=0.9, seed=0),
    dict(dims=2, size=30, n_objects=6, slip=0.1, gamma=0.95, seed=1),
    dict(dims=2, size=16, n_objects=3, slip=0.2, gamma=0.8, seed=2),
    dict(dims=3, size=8, n_objects=5, slip=0.0, gamma=0.9, seed=3),
    dict(dims=3, size=8, n_objects=5, slip=0.0, gamma=0.95, seed=3),
    dict(dims=3, size=10, n_objects=6, slip=0.2, gamma=0.95, seed=2),
    dict(dims=3, size=12, n_objects=8, slip=0.1, gamma=0.85, seed=4),
    dict(dims=4, size=6, n_objects=8, slip=0.0, gamma=0.9, seed=4),
    dict(dims=4, size=7, n_objects=6, slip=0.1, gamma=0.95, seed=5),
    dict(dims=4, size=8, n_objects=10, slip=0.2, gamma=0.8, seed=6),
    dict(dims=5, size=4, n_objects=5, slip=0.0, gamma=0.8, seed=5),
    dict(dims=5, size=4, n_objects=7, slip=0.1, gamma=0.9, seed=7),
    dict(dims=4, size=10, n_objects=8, slip=0.0, gamma=0.9, seed=0),  # the paper's grid
]


FORMER: dict[str, Any] = dict(optimizer="adam", k="anneal", steps=8000, lr=3e-3)
"""The former default recipe of ``fit_rl`` (Adam), for ``--former``."""


def run_grid(spec: dict[str, Any], compare: bool = False, former: bool = False) -> dict[str, Any]:
    """Fit one grid with the defaults (and, with ``compare``, Adam at the former step's
    cost; with ``former``, the former recipe, just before); return its row."""
    grid = ObjectGrid(**spec)
    extra: dict[str, Any] = {}
    baseline = dict(FORMER, residual=1e-12) if compare else FORMER if former else None
    if baseline is not None:
        model = VRModel(grid.mdp, device="cpu")
        t0, c0 = time.perf_counter(), time.process_time()
        fit_rl(model, grid.reward, **baseline)
        extra["former_fit_seconds"] = time.perf_counter() - t0
        extra["former_fit_cpu_seconds"] = time.process_time() - c0
        with torch.no_grad():
            extra["former_q_error"] = q_error(model.q(), grid.q)
    model = VRModel(grid.mdp, device="cpu")
    t0, c0 = time.perf_counter(), time.process_time()
    result = fit_rl(model, grid.reward, **(FORMER if compare else {}))
    seconds = time.perf_counter() - t0
    cpu = time.process_time() - c0
    with torch.no_grad():
        err = q_error(model.q(), grid.q)
    if baseline is not None:
        extra["cpu_ratio"] = extra["former_fit_cpu_seconds"] / cpu
        extra["wall_ratio"] = extra["former_fit_seconds"] / seconds
    return {
        **spec,
        "states": grid.mdp.n_states,
        "actions": grid.mdp.n_actions,
        "steps": result.steps,
        "evaluations": result.history[-1].get("evaluations") if result.history else None,
        "q_error": err,
        "fit_seconds": seconds,
        "fit_cpu_seconds": cpu,
        **extra,
    }


def markdown(rows: list[dict[str, Any]], note: str = "") -> str:
    """The rows as a table, with the median and the worst (and, beside the former recipe,
    its Q error, its CPU seconds and the ratios, per grid and in total)."""
    errs = [r["q_error"] for r in rows]
    beside = all("former_q_error" in r for r in rows)
    lines = [
        "# fit_rl defaults on object grids",
        "",
        "Relative Q error against value iteration, default `VRModel` and `fit_rl`.",
        f"Median {100 * statistics.median(errs):.2f}%, worst {100 * max(errs):.2f}% "
        f"over {len(rows)} grids; {sum(e <= 0.02 for e in errs)} of {len(rows)} at <= 2%.",
    ]
    cpu = sum(r["fit_cpu_seconds"] for r in rows)
    wall = sum(r["fit_seconds"] for r in rows)
    lines.append(f"Fitting in all: {cpu:.1f} CPU seconds, {wall:.1f} wall seconds.")
    head = "| dims | size | objects | slip | gamma | seed | S | A | steps | Q error | fit s "
    head += "| CPU s |"
    rule = "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"
    if beside:
        former = sum(r["former_fit_cpu_seconds"] for r in rows)
        wall = sum(r["former_fit_seconds"] for r in rows) / wall
        ok = sum(r["former_q_error"] <= 0.02 for r in rows)
        lines.append(
            f"Beside it in one run: {ok} of {len(rows)} at <= 2% before; CPU seconds "
            f"{cpu:.1f} against {former:.1f} before, {former / cpu:.2f}x sooner in CPU "
            f"and {wall:.2f}x in wall time in total."
        )
        head += " before: Q error | CPU s | CPU ratio | wall ratio |"
        rule += "---:|---:|---:|---:|"
    lines += [note, "", head, rule] if note else ["", head, rule]
    for r in rows:
        line = (
            f"| {r['dims']} | {r['size']} | {r['n_objects']} | {r['slip']:g} | {r['gamma']:g} "
            f"| {r['seed']} | {r['states']} | {r['actions']} | {r['steps']} "
            f"| {100 * r['q_error']:.2f}% | {r['fit_seconds']:.1f} | {r['fit_cpu_seconds']:.1f} |"
        )
        if beside:
            line += (
                f" {100 * r['former_q_error']:.2f}% "
                f"| {r['former_fit_cpu_seconds']:.1f} | {r['cpu_ratio']:.2f} "
                f"| {r['wall_ratio']:.2f} |"
            )
        lines.append(line)
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    """Parse the options, fit every grid, print and write the table."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--threads", type=int, default=None, help="torch threads (default torch's)")
    p.add_argument("--only", default="", help="comma-separated grid indices (default all)")
    p.add_argument("--out", type=Path, default=RESULTS)
    p.add_argument(
        "--compare", action="store_true", help="also time Adam's former step (residual=1e-12)"
    )
    p.add_argument(
        "--former", action="store_true", help="also fit the former recipe (FORMER) beside"
    )
    args = p.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    picks = [int(i) for i in args.only.split(",") if i] or list(range(len(GRIDS)))
    rows = []
    for i in picks:
        rows.append(run_grid(GRIDS[i], args.compare, args.former))
        r = rows[-1]
        print(f"grid {i}: {r['states']} states, Q error {100 * r['q_error']:.2f}%", flush=True)
        if args.compare or args.former:
            print(
                f"  CPU s {r['fit_cpu_seconds']:.1f} against {r['former_fit_cpu_seconds']:.1f} "
                f"before ({r['cpu_ratio']:.2f}x)",
                flush=True,
            )
    load = os.getloadavg()[0]
    note = f"Threads {torch.get_num_threads()}, load average {load:.1f} at the end."
    table = markdown(rows, note)
    print(table)
    args.out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(args.out / "rl_defaults.json", {"grids": rows})
    atomic_write_text(args.out / "rl_defaults.md", table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
