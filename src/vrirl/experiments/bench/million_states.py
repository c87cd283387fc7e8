"""The 10^6-state tabular IRL: time to a Pearson target and peak RSS, meant to run in its own
process (``million_in_subprocess``) so that the peak is its own."""

from __future__ import annotations

import contextlib
import multiprocessing
import time
from collections.abc import Sequence
from typing import Any

import torch

from vrirl.envs.grid import ObjectGrid
from vrirl.experiments.bench.config import Row, Stage
from vrirl.experiments.bench.probes import MIB, PeakMemory, machine_info, peak_rss_bytes
from vrirl.experiments.bench.tracing import Tracer
from vrirl.fit import fit_irl
from vrirl.vr import VRModel

__all__ = ["million", "million_in_subprocess"]


def million(
    side: int = 100,
    dims: int = 3,
    trajectories: int = 200_000,
    length: int = 10,
    beta: float = 5.0,
    hidden: Sequence[int] = (32, 32),
    steps: int = 400,
    target: float = 0.9,
    budget_seconds: float = 600.0,
    eval_every: int = 5,
    seed: int = 0,
    threads: int | None = None,
    device: str = "cpu",
    on_stage: Stage | None = None,
) -> Row:
    """A 10^6-state tabular IRL: ``dims``-D grid of ``side`` cells, decay ``0.2 * side``.

    Builds the grid, solves it once by value iteration (to draw Boltzmann demonstrations),
    then fits ``fit_irl`` (full batch, no hold-out) until the Pearson correlation reaches
    ``target`` or ``budget_seconds`` of fitting pass. Reports fit seconds (evaluations
    subtracted), peak RSS of the process and of the fit alone. ``seed`` seeds the grid,
    the demonstrations and the fit; ``device`` is where the fit runs ('cpu' or 'cuda': the
    grid and its demonstrations are built on the CPU either way).
    """
    stage = on_stage or (lambda _t: None)
    if threads:
        torch.set_num_threads(threads)
    machine = machine_info()
    t0 = time.perf_counter()
    stage("million: grid")
    grid = ObjectGrid(dims, side, 8, 0.0, 0.2 * side, 0.9, seed)
    stage("million: value iteration")
    _ = grid.q
    stage("million: demonstrations")
    states, actions = grid.sample_demos(trajectories, length, beta, seed=seed)
    setup = time.perf_counter() - t0
    setup_peak = peak_rss_bytes()
    model = VRModel(grid.mdp, hidden=hidden, device=device, seed=seed)
    true_r = grid.reward.to(model.device)
    tracer = Tracer(true_r)

    class _Done(Exception):
        pass

    def callback(row: Row) -> None:
        tracer.callback(row)
        stage(
            f"million: step {row['step']} pearson {row['pearson']:.4f} "
            f"({tracer.trace.seconds[-1]:.0f} s)"
        )
        if row["pearson"] >= target or tracer.trace.seconds[-1] > budget_seconds:
            raise _Done

    with PeakMemory(interval=0.05) as mem:
        with contextlib.suppress(_Done):
            fit_irl(
                model,
                states,
                actions,
                beta=beta,
                steps=steps,
                holdout=0.0,
                eval_fn=tracer.eval_fn,
                eval_every=eval_every,
                seed=seed,
                callback=callback,
            )
    trace = tracer.trace
    best, t_best, s_best = trace.best()
    return {
        "dims": dims,
        "size": side,
        "n_states": grid.mdp.n_states,
        "n_actions": grid.mdp.n_actions,
        "trajectories": trajectories,
        "length": length,
        "beta": beta,
        "hidden": list(hidden),
        "threads": torch.get_num_threads(),
        "seed": seed,
        "device": str(model.device),
        "setup_seconds": setup,
        "setup_peak_rss_mib": setup_peak / MIB,
        "fit_peak_rss_mib": mem.peak / MIB,
        "process_peak_rss_mib": peak_rss_bytes() / MIB,
        "target": target,
        "seconds_to_target": trace.first_time(target),
        "steps_to_target": trace.first_step(target),
        "best_pearson": best,
        "seconds_to_best": t_best,
        "step_of_best": s_best,
        "final_pearson": trace.pearson[-1],
        "fit_seconds": trace.seconds[-1],
        "seconds_per_step": trace.seconds[-1] / max(trace.steps[-1], 1),
        "trace": trace.as_dict(),
        "machine": {**machine, "loadavg_end": machine_info()["loadavg"]},
    }


def million_in_subprocess(**kwargs: Any) -> Row:
    """``million(**kwargs)`` in a fresh (spawned) process, so its peak RSS is its own.

    The child unpickles ``million`` by its module's name: it imports this package, not the
    parent's state.
    """
    ctx = multiprocessing.get_context("spawn")
    with ctx.Pool(1) as pool:
        return pool.apply(million, kwds=kwargs)
