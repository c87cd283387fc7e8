"""vrirl's tanh (``2 sigmoid(2 x) - 1``, ``vrirl.activations``) against ``torch.tanh``.

Each workload is timed with both functions in alternating rounds in one process, so the
ratio is measured side by side on the same machine state:

- ``elementwise``: ``[10^4, 64]`` float32, forward alone and forward plus backward;
- ``grid step``: the default IRL fit on the paper's grid (10^4 states, 81 actions, the
  ``vrirl grid`` demonstrations), ``--steps`` updates of eq. 11 through ``fit_irl``, with
  f's two hidden tanh layers one way or the other;
- ``surgical step``: one step of the fused continuous likelihood (eq. 11) on the factored
  path, eager (``VRIRL_NATIVE`` unset), at ``--actions`` actions: the in-place tanh of the
  tile loops one way or the other.

CPU seconds of this process are reported beside wall seconds (on a shared machine wall
time also counts other processes' turns). Writes JSON and prints a table:

    python benchmarks/tanh.py --threads 2 --out runs/tanh.json
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from torch import nn

import vrirl.factored as factored
import vrirl.vr as vr
from vrirl.activations import Tanh, tanh, tanh_
from workloads import surgical_workload

ARMS = ("torch", "vrirl")


def _timed(fn: Callable[[], Any]) -> tuple[float, float]:
    """``(wall seconds, CPU seconds)`` of one call."""
    w, c = time.perf_counter(), time.process_time()
    fn()
    return time.perf_counter() - w, time.process_time() - c


def _use(arm: str) -> None:
    """Route the tabular networks and the factored tile loops to one arm's tanh."""
    vr._ACTIVATIONS["tanh"] = nn.Tanh if arm == "torch" else Tanh
    factored._tanh_ = (lambda x: x.tanh_()) if arm == "torch" else tanh_


def elementwise(rounds: int) -> dict[str, Any]:
    x = torch.randn(10_000, 64, requires_grad=True)
    fns = {"torch": torch.tanh, "vrirl": tanh}

    def forward(f: Callable[[torch.Tensor], torch.Tensor]) -> Callable[[], Any]:
        def run() -> None:
            with torch.no_grad():
                for _ in range(50):
                    f(x)

        return run

    def both(f: Callable[[torch.Tensor], torch.Tensor]) -> Callable[[], Any]:
        g = torch.ones(10_000, 64)

        def run() -> None:
            for _ in range(50):
                f(x).backward(g)

        return run

    out = {}
    for name, make in (("forward", forward), ("forward+backward", both)):
        out[name] = _alternate({arm: make(fns[arm]) for arm in ARMS}, rounds, per=50)
    err = tanh(torch.linspace(-20, 20, 400_001)) - torch.linspace(-20, 20, 400_001).tanh()
    return {"calls": out, "max_abs_difference": float(err.abs().max())}


def grid_step(rounds: int, steps: int) -> dict[str, Any]:
    from vrirl.demos import as_pairs
    from vrirl.envs.grid import ObjectGrid
    from vrirl.experiments.grid import GridConfig, fit_grid_irl, grid_model

    cfg = GridConfig(steps=steps)
    grid = ObjectGrid(cfg.dims, cfg.size, cfg.n_objects, cfg.slip, cfg.decay, cfg.gamma, cfg.seed)
    states, actions = grid.sample_demos(cfg.trajectories, cfg.length, cfg.beta, seed=cfg.seed)
    pairs = as_pairs(states, actions, grid.mdp.n_states, grid.mdp.n_actions)
    losses: dict[str, float] = {}

    def fit(arm: str) -> Callable[[], Any]:
        def run() -> None:
            _use(arm)
            result = fit_grid_irl(grid_model(grid.mdp, cfg), pairs, None, cfg)
            losses[arm] = float(result.history[-1]["loss"])

        return run

    timing = _alternate({arm: fit(arm) for arm in ARMS}, rounds, per=steps)
    return {"steps": steps, "final_loss": losses, **timing}


def surgical_step(rounds: int, actions: int, frames: int) -> dict[str, Any]:
    from vrirl.continuous import memory_plan, nll_backward

    model, x, a = surgical_workload(frames, actions, (64, 64))
    plan = memory_plan(model, None)

    def step(arm: str) -> Callable[[], Any]:
        def run() -> None:
            _use(arm)
            model.zero_grad(set_to_none=True)
            nll_backward(model, x, a, plan=plan)

        return run

    step("torch")()  # warm-up
    timing = _alternate({arm: step(arm) for arm in ARMS}, rounds, per=1)
    return {"actions": actions, "frames": frames, **timing}


def _alternate(runs: dict[str, Callable[[], Any]], rounds: int, per: int) -> dict[str, Any]:
    """Median wall and CPU milliseconds per unit (``per`` units a call) of each arm over
    ``rounds`` alternating rounds, and the torch/vrirl ratio of the medians."""
    walls: dict[str, list[float]] = {arm: [] for arm in runs}
    cpus: dict[str, list[float]] = {arm: [] for arm in runs}
    for r in range(rounds):
        order = list(runs) if r % 2 == 0 else list(reversed(runs))
        for arm in order:
            w, c = _timed(runs[arm])
            walls[arm].append(1e3 * w / per)
            cpus[arm].append(1e3 * c / per)
    med = {arm: statistics.median(walls[arm]) for arm in runs}
    med_cpu = {arm: statistics.median(cpus[arm]) for arm in runs}
    return {
        "wall_ms": med,
        "cpu_ms": med_cpu,
        "rounds_wall_ms": walls,
        "speedup_wall": med["torch"] / med["vrirl"],
        "speedup_cpu": med_cpu["torch"] / med_cpu["vrirl"],
    }


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")
    p.add_argument("--rounds", type=int, default=4, help="alternating rounds (default 4)")
    p.add_argument("--steps", type=int, default=200, help="grid fit updates a round")
    p.add_argument("--actions", type=int, default=256, help="surgical actions (default 256)")
    p.add_argument("--frames", type=int, default=2048, help="surgical frames (default 2048)")
    p.add_argument("--out", type=Path, default=Path("runs/tanh.json"))
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    record = {
        "argv": argv,
        "threads": args.threads,
        "elementwise": elementwise(args.rounds),
        "grid_step": grid_step(args.rounds, args.steps),
        "surgical_step": surgical_step(args.rounds, args.actions, args.frames),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(record, indent=1) + "\n")
    print(f"| workload ({args.threads} threads) | torch ms | vrirl ms | wall ratio | CPU ratio |")
    print("|---|---:|---:|---:|---:|")
    rows = [(f"elementwise {k}, a call", v) for k, v in record["elementwise"]["calls"].items()]
    rows.append((f"grid fit, a step ({args.steps} steps)", record["grid_step"]))
    rows.append((f"surgical step, {args.frames} frames x {args.actions}", record["surgical_step"]))
    for name, t in rows:
        print(
            f"| {name} | {t['wall_ms']['torch']:.3f} | {t['wall_ms']['vrirl']:.3f} "
            f"| {t['speedup_wall']:.2f}x | {t['speedup_cpu']:.2f}x |"
        )
    print(f"max |vrirl - torch| over [-20, 20]: {record['elementwise']['max_abs_difference']:.2e}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
