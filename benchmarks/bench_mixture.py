"""Several intentions on the paper's grid: a mixture of VR functions fitted by EM.

The paper's object grid (4 dimensions, 10 cells: 10^4 states, 81 actions), three reward
functions, each emitted by its own 8 objects, and Boltzmann demonstrations (length 10,
beta 5) split 60/30/10 among them. Two runs of ``vrirl grid`` (``run_grid_mixture``):

- ``known_k``: three VR functions fitted by EM (``--intentions 3``);
- ``auto_k``: K chosen from 1..5 by held-out likelihood (``--fit-intentions auto``).

Each reports, per fitted intention, the Pearson correlation with its matched true reward
(Hungarian matching), the trajectory assignment ARI and the mixing weights. The targets:
every Pearson >= 0.9, ARI >= 0.9, K = 3 chosen. Writes ``benchmarks/results/mixture.json``
(or ``--out``) and prints a table.

    python benchmarks/bench_mixture.py                          # the target: 200 000 trajectories
    python benchmarks/bench_mixture.py --trajectories 50000 --parts known_k

EM starts from the best of ``--em-restarts`` EM runs of a cheap mixture (VR functions
linear in the features; ``vrirl.fit.mixture.linear_start``). The full run is long on 2
busy cores (the K = 1..5 selection fits 15 VR functions); the ``--parts`` and
``--trajectories`` options measure a part of it, and ``--em-iterations`` /
``--em-restarts`` shorten the K scan.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import torch

from vrirl.experiments.grid import GridConfig
from vrirl.experiments.mixture import run_grid_mixture
from vrirl.report import atomic_write_json

RESULTS = Path(__file__).resolve().parent / "results"
PARTS = ("known_k", "auto_k")


def _summary(metrics: dict) -> dict:
    keys = (
        "intentions",
        "fit_intentions",
        "intention_pearson",
        "intention_match",
        "true_intention_pearson",
        "min_intention_pearson",
        "assignment_ari",
        "mixing_weights",
        "true_mixing_weights",
        "em_iterations",
        "em_converged",
        "em_log_likelihood",
        "start",
        "intention_selection",
        "fit_seconds",
        "total_seconds",
        "n_trajectories",
        "n_states",
        "n_actions",
    )
    return {k: metrics[k] for k in keys if k in metrics}


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--trajectories", type=int, default=200_000)
    p.add_argument("--parts", default=",".join(PARTS), help="comma-separated: known_k,auto_k")
    p.add_argument("--max-intentions", type=int, default=5)
    p.add_argument("--em-iterations", type=int, default=20)
    p.add_argument("--steps", type=int, default=None, help="the first M-step's most updates")
    p.add_argument("--em-steps", type=int, default=300, help="each later M-step's most updates")
    p.add_argument(
        "--em-restarts", type=int, default=8, help="EM restarts of the linear mixture (the start)"
    )
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=RESULTS / "mixture.json")
    args = p.parse_args(argv)
    parts = [x for x in args.parts.split(",") if x]
    unknown = sorted(set(parts) - set(PARTS))
    if unknown:
        p.error(f"--parts: unknown {unknown}; expected some of {PARTS}")
    torch.set_num_threads(args.threads)
    base = GridConfig(
        intentions=3,
        trajectories=args.trajectories,
        em_iterations=args.em_iterations,
        em_steps=args.em_steps,
        em_restarts=args.em_restarts,
        steps=args.steps,
        max_intentions=args.max_intentions,
        seed=args.seed,
        device="cpu",
    )
    report: dict = {"config": vars(args) | {"out": str(args.out)}}
    for part in parts:
        cfg = replace(base, fit_intentions="auto" if part == "auto_k" else None)
        t0, c0 = time.perf_counter(), time.process_time()

        def progress(row: dict, part: str = part) -> None:
            print(
                f"[{part}] EM {row['iteration']}: ll {row['log_likelihood']:.1f} "
                f"weights {[round(w, 3) for w in row['weights']]} "
                f"pearson {row.get('pearson')} ari {row.get('ari')}",
                file=sys.stderr,
                flush=True,
            )

        run = run_grid_mixture(cfg, callback=progress)
        if "start" in run.metrics:
            st = run.metrics["start"]
            print(
                f"[{part}] start: restart {st['chosen']} of log-likelihoods "
                f"{[round(v) for v in st['log_likelihoods']]} ({st['seconds']:.0f} s)",
                file=sys.stderr,
            )
        report[part] = _summary(run.metrics) | {
            "wall_seconds": time.perf_counter() - t0,
            "cpu_seconds": time.process_time() - c0,
        }
        args.out.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_json(args.out, report)
    print(f"{'part':8s} {'K':>3s} {'min pearson':>11s} {'ARI':>6s}  pearson / weights")
    for part in parts:
        r = report[part]
        pears = [None if v is None else round(v, 3) for v in r["intention_pearson"]]
        print(
            f"{part:8s} {r['fit_intentions']:3d} {r['min_intention_pearson']:11.3f} "
            f"{r['assignment_ari']:6.3f}  {pears} / {[round(w, 3) for w in r['mixing_weights']]}"
        )
        if "intention_selection" in r:
            sel = r["intention_selection"]
            lls = [round(v, 3) for v in sel["heldout_ll"]]
            print(f"{'':8s} held-out ll per trajectory, K = {sel['k']}: {lls}")
    print(json.dumps({"out": str(args.out)}))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
