"""The fits' optimisers side by side: steps, evaluations and time to accuracy per grid.

Each grid (``rl_defaults.GRIDS``: 12 object grids no test uses, then the paper's) is built
once, with Boltzmann demonstrations at beta 5 (200 pairs per state, as on the paper's
grid) for IRL; then every optimiser fits it from the same initialisation, the optimisers
alternating in turn so that a change in the machine's load touches each alike. A fit is
traced every ``--eval-every`` steps (IRL: Pearson of the recovered reward with the true
one; RL: the relative Q error against value iteration); the tracing is timed and left
out, so the CPU seconds (``time.process_time``) and wall seconds are optimisation time.
Reported per optimiser and grid: steps, function evaluations (gradient computations,
line-search trials included) and CPU and wall seconds to the target (IRL: Pearson 0.95;
RL: Q error 2%), and the fit's final value with its own defaults (early stopping on, its
patience kept at fit_irl's 500 steps whatever ``--eval-every``).

    python benchmarks/optimizers.py                         # IRL, every grid, ~25 min
    python benchmarks/optimizers.py --only 12               # the paper's grid
    python benchmarks/optimizers.py --mode rl --only 12     # RL on the paper's grid
    python benchmarks/optimizers.py --optimizers adam@0.01:3000~1,adam,adam~1

Writes ``optimizers_<mode>.json`` and ``optimizers_<mode>.md`` under
``benchmarks/results/`` (or ``--out``) and prints the table.
"""

from __future__ import annotations

import argparse
import importlib
import os
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from rl_defaults import GRIDS
from vrirl import VRModel, fit_irl, fit_rl, q_error
from vrirl.envs import ObjectGrid
from vrirl.fit import IRL_OUT_SCALE, kfac
from vrirl.metrics import pearson
from vrirl.report import atomic_write_json, atomic_write_text

RESULTS = Path(__file__).resolve().parent / "results"
TARGET = {"irl": 0.95, "rl": 0.02}
BETA = 5.0
LENGTH = 10


def parse_optimizer(word: str) -> dict[str, Any]:
    """``adam`` (the fit's default recipe), ``adam@0.03`` (that rate, no warm-up),
    ``adam@0.01:3000`` (and that many most steps, the schedule's horizon), a suffix
    ``~1`` for the initial scale of f's output layer (``VRModel(out_scale=...)``; without
    it IRL starts at ``IRL_OUT_SCALE``, RL at 1) and a last suffix ``^0.999`` for Adam's
    second-moment decay (IRL; without it ``ADAM_BETAS``), ``kfac/10`` for K-FAC's factor
    refresh interval (``vrirl.fit.kfac.FACTOR_EVERY``) and ``kfac=0.003`` (last) for its KL
    bound (``KL_CLIP``), and after a ``%`` f's hidden
    activation (``%relu``; without it the model's default) -> the fit's keyword arguments,
    with ``out_scale`` and ``activation`` for the model."""
    word, _, activation = word.partition("%")
    word, _, clip = word.partition("=")
    word, _, every = word.partition("/")
    word, _, beta2 = word.partition("^")
    word, _, scale = word.partition("~")
    word, _, steps = word.partition(":")
    name, _, lr = word.partition("@")
    return {
        "optimizer": name,
        **({"lr": float(lr)} if lr else {}),
        **({"steps": int(steps)} if steps else {}),
        **({"out_scale": float(scale)} if scale else {}),
        **({"betas": (0.9, float(beta2))} if beta2 else {}),
        **({"activation": activation} if activation else {}),
        **({"every": int(every)} if every else {}),
        **({"kl_clip": float(clip)} if clip else {}),
    }


def label(kwargs: dict[str, Any]) -> str:
    lr, steps, scale = kwargs.get("lr"), kwargs.get("steps"), kwargs.get("out_scale")
    betas, activation = kwargs.get("betas"), kwargs.get("activation")
    every, clip = kwargs.get("every"), kwargs.get("kl_clip")
    return (
        kwargs["optimizer"]
        + ("" if lr is None else f"@{lr:g}")
        + ("" if steps is None else f":{steps}")
        + ("" if scale is None else f"~{scale:g}")
        + ("" if betas is None else f"^{betas[1]:g}")
        + ("" if every is None else f"/{every}")
        + ("" if clip is None else f"={clip:g}")
        + ("" if activation is None else f"%{activation}")
    )


def reached(value: float, mode: str) -> bool:
    return value >= TARGET[mode] if mode == "irl" else value <= TARGET[mode]


def fit_one(
    grid: ObjectGrid, demos: Any, mode: str, kwargs: dict[str, Any], eval_every: int
) -> dict[str, Any]:
    """One traced fit; the row of ``label(kwargs)`` on this grid."""
    name = label(kwargs)
    scale = kwargs.pop("out_scale", IRL_OUT_SCALE if mode == "irl" else 1.0)
    net = {"activation": kwargs.pop("activation")} if "activation" in kwargs else {}
    every, clip = kwargs.pop("every", None), kwargs.pop("kl_clip", None)
    model = VRModel(grid.mdp, device="cpu", seed=0, out_scale=scale, **net)
    true_r, true_q = grid.reward, grid.q
    traced = [0.0, 0.0]  # CPU and wall seconds spent tracing
    cpu0 = time.process_time()

    def eval_fn(m: VRModel) -> dict[str, Any]:
        c, w = time.process_time(), time.perf_counter()
        value = pearson(m.reward(), true_r) if mode == "irl" else q_error(m.q(), true_q)
        traced[0] += time.process_time() - c
        traced[1] += time.perf_counter() - w
        return {"value": value, "cpu": time.process_time() - cpu0 - traced[0]}

    common = dict(eval_fn=eval_fn, eval_every=eval_every, **kwargs)
    saved = kfac.FACTOR_EVERY, kfac.KL_CLIP
    # K-FAC reads its default refresh interval and KL bound when it is built.
    kfac.FACTOR_EVERY = saved[0] if every is None else every
    kfac.KL_CLIP = saved[1] if clip is None else clip
    try:
        result = _fit(model, demos, grid, mode, eval_every, common)
    finally:
        kfac.FACTOR_EVERY, kfac.KL_CLIP = saved

    with torch.no_grad():
        final = pearson(model.reward(), true_r) if mode == "irl" else q_error(model.q(), true_q)
    first = next((r for r in result.history if reached(r["value"], mode)), None)
    row: dict[str, Any] = {
        "optimizer": name,
        "steps": result.steps,
        "best_step": result.best_step,
        "evaluations": result.history[-1]["evaluations"],
        "final": final,
        "best_traced": (max if mode == "irl" else min)(r["value"] for r in result.history),
        "fit_cpu_seconds": time.process_time() - cpu0 - traced[0],
        "fit_wall_seconds": result.seconds - traced[1],
    }
    for key in ("step", "evaluations", "cpu", "wall"):
        row[f"{key}_to_target"] = None
    if first is not None:
        row["step_to_target"] = first["step"]
        row["evaluations_to_target"] = first["evaluations"]
        row["cpu_to_target"] = first["cpu"]
        # Wall time to the row, less the tracing before it (in proportion of rows).
        before = result.history.index(first) / max(len(result.history), 1)
        row["wall_to_target"] = first["seconds"] - traced[1] * before
    return row


def _fit(
    model: VRModel, demos: Any, grid: ObjectGrid, mode: str, eval_every: int, common: dict
) -> Any:
    if mode == "irl":
        # Patience counts evaluations: keep fit_irl's own 10 x 50 = 500 steps of it.
        patience = max(1, 500 // eval_every)
        return fit_irl(model, *demos, beta=BETA, patience=patience, **common)
    return fit_rl(model, grid.reward, **common)


def build(spec: dict[str, Any], mode: str) -> tuple[ObjectGrid, Any]:
    grid = ObjectGrid(**spec)
    demos = None
    if mode == "irl":
        trajectories = 20 * grid.mdp.n_states  # 200 pairs per state, as the paper's grid
        demos = grid.sample_demos(trajectories, LENGTH, BETA, seed=spec["seed"])
    return grid, demos


def markdown(rows: list[dict[str, Any]], mode: str, meta: dict[str, Any]) -> str:
    """The table, then per optimiser the median ratio of CPU seconds to the target against
    the first optimiser."""
    what = f"Pearson {TARGET[mode]:g}" if mode == "irl" else f"Q error {TARGET[mode]:.0%}"
    lines = [
        f"# Optimisers ({mode}): time to {what}",
        "",
        f"torch threads {meta['threads']}, load average at start {meta['loadavg_start']}, "
        f"at end {meta['loadavg_end']}. Seconds exclude the tracing. '-': not reached.",
        "",
        "| grid | S | optimizer | steps to | evals to | CPU s to | wall s to | steps | evals "
        "| final | fit CPU s |",
        "|---:|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]

    def fmt(x: Any, spec: str) -> str:
        return "-" if x is None else format(x, spec)

    for r in rows:
        lines.append(
            f"| {r['grid']} | {r['states']} | {r['optimizer']} | {fmt(r['step_to_target'], 'd')} "
            f"| {fmt(r['evaluations_to_target'], 'd')} | {fmt(r['cpu_to_target'], '.2f')} "
            f"| {fmt(r['wall_to_target'], '.2f')} | {r['steps']} | {r['evaluations']} "
            f"| {r['final']:.4f} | {r['fit_cpu_seconds']:.2f} |"
        )
    names = list(dict.fromkeys(r["optimizer"] for r in rows))
    base = names[0]
    lines += ["", f"Median over grids of CPU seconds to the target, {base} / optimizer:", ""]
    for name in names[1:]:
        ratios = []
        for g in {r["grid"] for r in rows}:
            a = next(r for r in rows if r["grid"] == g and r["optimizer"] == base)
            b = next(r for r in rows if r["grid"] == g and r["optimizer"] == name)
            if a["cpu_to_target"] and b["cpu_to_target"]:
                ratios.append(a["cpu_to_target"] / b["cpu_to_target"])
        misses = sum(r["cpu_to_target"] is None for r in rows if r["optimizer"] == name)
        med = f"{statistics.median(ratios):.2f}x" if ratios else "-"
        lines.append(f"- {name}: {med} over {len(ratios)} grids; target missed on {misses}")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    """Parse the options, fit every grid with every optimiser, print and write the table."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--mode", choices=("irl", "rl"), default="irl")
    p.add_argument(
        "--optimizers",
        default="adam@0.01:3000~1,adam,kfac",
        help="comma-separated name[@lr][:steps][~out_scale][^beta2][/every][=kl_clip]"
        "[%%activation] "
        "(adam@0.01:3000~1: the "
        "recipe before the default, from f's default initialisation; no @lr: the fit's "
        "default recipe; no ~: IRL starts at IRL_OUT_SCALE; ^0.95: Adam's second-moment "
        "decay, IRL only, else ADAM_BETAS; /10 and =0.003: K-FAC's factor refresh interval and "
        "KL bound; %%relu: f's activation, else tanh); the first is "
        "the baseline of the ratios",
    )
    p.add_argument("--target", type=float, default=None, help="IRL: Pearson; RL: relative Q error")
    p.add_argument("--only", default="", help="comma-separated grid indices (default all)")
    p.add_argument("--eval-every", type=int, default=10)
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    p.add_argument("--out", type=Path, default=RESULTS)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    if args.target is not None:
        TARGET[args.mode] = args.target
    # The first torch.optim optimiser imports torch._dynamo (about a CPU second): import it
    # here, untimed, so that no fit of the table pays it.
    importlib.import_module("torch._dynamo")
    picks = [int(i) for i in args.only.split(",") if i] or list(range(len(GRIDS)))
    optimizers = [parse_optimizer(w) for w in args.optimizers.split(",") if w]
    meta = {
        "threads": args.threads,
        "target": TARGET[args.mode],
        "loadavg_start": round(os.getloadavg()[0], 2),
    }
    rows = []
    for turn, i in enumerate(picks):
        grid, demos = build(GRIDS[i], args.mode)
        # Alternate the order grid by grid: no optimiser always runs first.
        order = optimizers[turn % len(optimizers) :] + optimizers[: turn % len(optimizers)]
        for kwargs in order:
            row = fit_one(grid, demos, args.mode, dict(kwargs), args.eval_every)
            row = {"grid": i, "states": grid.mdp.n_states, **GRIDS[i], **row}
            rows.append(row)
            print(
                f"grid {i} ({row['states']} states) {row['optimizer']}: to target "
                f"{row['step_to_target']} steps / {row['evaluations_to_target']} evals / "
                f"{row['cpu_to_target']} CPU s; final {row['final']:.4f}",
                flush=True,
            )
    rows.sort(
        key=lambda r: (picks.index(r["grid"]), [label(o) for o in optimizers].index(r["optimizer"]))
    )
    meta["loadavg_end"] = round(os.getloadavg()[0], 2)
    table = markdown(rows, args.mode, meta)
    print(table)
    args.out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(args.out / f"optimizers_{args.mode}.json", {**meta, "rows": rows})
    atomic_write_text(args.out / f"optimizers_{args.mode}.md", table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
