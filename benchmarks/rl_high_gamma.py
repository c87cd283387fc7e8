"""``fit_rl`` above the discounts its defaults were measured on (gamma > 0.95).

Gauss-Newton (``optimizer="gn"``) and Adam (``optimizer="adam"``, 8 000 steps) at their
defaults on object grids nobody tuned them on, Q error against value iteration: the
measurement behind ``RL_GN_GAMMA`` (``fit_rl`` chooses Adam by itself above 0.95). One
torch thread. Writes JSON and prints a table:

    python benchmarks/rl_high_gamma.py --out benchmarks/results/rl_high_gamma.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import torch

from vrirl import VRModel, fit_rl, q_error, value_iteration
from vrirl.envs import ObjectGrid

GRIDS = [
    dict(dims=2, size=20, n_objects=3, seed=0),
    dict(dims=3, size=8, n_objects=5, seed=3),
    dict(dims=2, size=30, n_objects=4, seed=1),
]


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--gammas", default="0.97,0.985,0.99", help="comma-separated discounts")
    p.add_argument("--optimizers", default="gn,adam")
    p.add_argument("--only", default="", help="comma-separated grid indices (default all)")
    p.add_argument("--out", type=Path, default=Path("runs/rl_high_gamma.json"))
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    picks = [int(i) for i in args.only.split(",") if i] or list(range(len(GRIDS)))
    rows = []
    for i in picks:
        grid = ObjectGrid(**GRIDS[i])
        for gamma in (float(g) for g in args.gammas.split(",")):
            mdp = dataclasses.replace(grid.mdp, gamma=gamma)
            _, q_ref = value_iteration(mdp, grid.reward)
            for opt in args.optimizers.split(","):
                model = VRModel(mdp, device="cpu")
                t0 = time.process_time()
                result = fit_rl(model, grid.reward, optimizer=opt)
                rows.append({
                    "grid": GRIDS[i], "states": mdp.n_states, "gamma": gamma, "optimizer": opt,
                    "steps": result.steps, "q_error": q_error(model.q().detach(), q_ref),
                    "cpu_seconds": time.process_time() - t0,
                })  # fmt: skip
                r = rows[-1]
                print(f"grid {i} gamma {gamma} {opt}: Q error {100 * r['q_error']:.2f}% in "
                      f"{r['steps']} steps, {r['cpu_seconds']:.0f} CPU s", flush=True)  # fmt: skip
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"rows": rows}, indent=1) + "\n")
    print("| grid | states | gamma | optimizer | steps | Q error | CPU s |")
    print("|---|---:|---:|---|---:|---:|---:|")
    for r in rows:
        g = r["grid"]
        print(f"| {g['dims']}-D {g['size']}, {g['n_objects']} objects, seed {g['seed']} "
              f"| {r['states']} | {r['gamma']} | {r['optimizer']} | {r['steps']} "
              f"| {100 * r['q_error']:.2f}% | {r['cpu_seconds']:.0f} |")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
