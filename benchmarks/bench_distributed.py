"""Data-parallel IRL on torch.distributed (gloo): throughput and scale.

``throughput``: the continuous likelihood step (eq. 11) at JIGSAWS scale, 38-dimensional
kinematic states of two arms and ~1000 acceleration actions on the surgical physics, timed
through ``vrirl.continuous.fit_irl_continuous`` at full batch: under a process group each
rank takes a shard of the batch's frames (``nll_backward`` with the global frame count as
divisor), the gradients are summed in one all-reduce, and every rank takes the same Adam
step. It
compares 1 process x 1 thread, 1 process x 2 threads and 2 processes x 1 thread, each
configuration in fresh processes, interleaved over rounds (the machine may be shared), and
reports frames per second and (frame, action) pairs per second.

``scale``: a tabular IRL of ``size ** dims`` states (default 216^3 = 1.0e7 states, 27
actions) with its states sharded over the ranks, trained to a Pearson target. Each rank
builds only its own part of the object grid (``object_grid_shard``; ``ObjectGrid``'s
defaults: slip 0, gamma 0.9; 8 objects, emission decay 0.2 * size cells, the paper's 2 cells
per 10 scaled to the grid). The demonstrator is the true Q*: value iteration over the
ranks' states (``vrirl.solvers.value_iteration_sharded``, each sweep all-gathers
``r + gamma V`` in float64), then Boltzmann trajectories at beta 5 on
``Q*(s, a) = E[f*(s')]``, ``f* = r + gamma V*`` (``object_grid_demos``; every rank draws the
same ones from the all-gathered f*, Q* of the current states only). The fit is ``fit_irl``
at full batch (no hold-out) with its default optimiser unless ``--optimizer``/``--lr``
say otherwise; every ``--eval-every`` steps each rank computes the learned reward
``r = f - gamma V`` (eq. 8) of its own states and the Pearson with the true reward comes
from all-reduced sums (``pearson_sharded``). Evaluation time is subtracted from the fit's
(``Tracer``); the fit stops at ``--target`` or after ``--budget`` fit seconds. Reports
seconds and steps to the target, the best Pearson, the set-up's seconds by stage
(separately, and added), the memory plans and each rank's peak resident memory (set-up
and fit), and CPU seconds beside the wall seconds (the machine may be shared).

    python benchmarks/bench_distributed.py throughput \
        --out benchmarks/results/distributed_throughput.json
    python benchmarks/bench_distributed.py scale --out benchmarks/results/distributed_scale.json
    python benchmarks/bench_distributed.py scale --size 100 --trajectories 100000 \
        --out benchmarks/results/distributed_scale_1e6.json
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import resource
import socket
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from workloads import surgical_workload


def _rss_gib(key: str = "VmHWM") -> float:
    """Peak (``VmHWM``) or current (``VmRSS``) resident memory of this process in GiB."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(key + ":"):
                return float(line.split()[1]) / 2**20
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def _spawn(fn: Any, world: int, args: argparse.Namespace) -> list[dict[str, Any]]:
    """Run ``fn(rank, world, port, args, out)`` in ``world`` fresh processes; their records."""
    import torch.multiprocessing as mp

    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "rank{}.json")
        mp.spawn(fn, args=(world, _free_port(), args, out), nprocs=world, join=True)
        return [json.loads(Path(out.format(r)).read_text()) for r in range(world)]


def _join(rank: int, world: int, port: int, threads: int) -> None:
    import torch
    import torch.distributed as dist

    torch.set_num_threads(threads)
    if world > 1:
        dist.init_process_group(
            "gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=world
        )


def _leave(world: int) -> None:
    import torch.distributed as dist

    if world > 1:
        dist.destroy_process_group()


# ----------------------------------------------------------------------------- throughput
def _surgical(args: argparse.Namespace) -> tuple[Any, Any, Any]:
    return surgical_workload(args.frames, args.actions, args.hidden, None)


def _throughput_worker(rank: int, world: int, port: int, args: Any, out: str) -> None:
    import torch

    from vrirl.continuous import fit_irl_continuous

    _join(rank, world, port, args.threads)
    model, x, a = _surgical(args)
    # The library's own fit at full batch: under a process group each rank backpropagates a
    # shard of the frames and the gradients are summed in one all-reduce. A history row per
    # step (cheap without a hold-out) times each step; the first step is the warm-up.
    res = fit_irl_continuous(
        model,
        x,
        a,
        steps=args.repeats + 1,
        lr=1e-3,
        holdout=0.0,
        eval_every=1,
        max_memory_mb=args.max_memory_mb,
    )
    seconds = [row["seconds"] for row in res.history]
    record = {
        "rank": rank,
        "world_size": world,
        "threads": torch.get_num_threads(),
        "seconds_per_step": [t1 - t0 for t0, t1 in itertools.pairwise(seconds[1:])],
        "loss": res.history[-1]["loss"],
        "loss_first_step": res.history[1]["loss"],
        "peak_rss_gib": _rss_gib(),
    }
    Path(out.format(rank)).write_text(json.dumps(record))
    _leave(world)


def throughput(args: argparse.Namespace) -> dict[str, Any]:
    configs = [("1x1", 1, 1), ("1x2", 1, 2), ("2x1", 2, 1)]
    rounds: dict[str, list[float]] = {name: [] for name, _, _ in configs}
    losses: dict[str, float] = {}
    for r in range(args.rounds):
        for name, world, threads in configs:
            args.threads = threads
            recs = _spawn(_throughput_worker, world, args)
            # A data-parallel step lasts as long as its slowest rank.
            steps = zip(*(rec["seconds_per_step"] for rec in recs), strict=True)
            per_step = [max(s) for s in steps]
            rounds[name].append(statistics.median(per_step))
            losses[name] = recs[0]["loss_first_step"]
            fps = args.frames / rounds[name][-1]
            print(f"round {r} {name}: {rounds[name][-1]:.3f} s/step, {fps:.0f} frames/s")
    med = {name: statistics.median(v) for name, v in rounds.items()}
    fps = {name: args.frames / s for name, s in med.items()}
    return {
        "workload": {
            "kind": "continuous IRL step (surgical physics, factored first layer, fused nll)",
            "state_dim": 38,
            "actions": args.actions,
            "frames_per_step": args.frames,
            "hidden": list(args.hidden),
        },
        "seconds_per_step_by_round": rounds,
        "seconds_per_step_median": med,
        "frames_per_second": fps,
        "pairs_per_second": {k: v * args.actions for k, v in fps.items()},
        "speedup_2x1_over_1x1": fps["2x1"] / fps["1x1"],
        "speedup_2x1_over_1x2": fps["2x1"] / fps["1x2"],
        "speedup_1x2_over_1x1": fps["1x2"] / fps["1x1"],
        "first_step_loss": losses,
        "cpu_count": os.cpu_count(),
        "load_average": os.getloadavg(),
    }


# ---------------------------------------------------------------------------------- scale
def _reset_peak() -> bool:
    """Reset VmHWM to the current RSS (Linux ``clear_refs`` 5); False where not allowed."""
    try:
        Path("/proc/self/clear_refs").write_text("5")
        return True
    except OSError:
        return False


class _Done(Exception):
    """Raised from the fit's callback at the Pearson target or the time budget."""


def _scale_worker(rank: int, world: int, port: int, args: Any, out: str) -> None:
    import torch

    from vrirl.envs.shard import object_grid_demos, object_grid_shard
    from vrirl.experiments.bench.tracing import Tracer
    from vrirl.fit import fit_irl
    from vrirl.fit.sharded import ShardedObjective, shard_model
    from vrirl.memory import plan_tabular_irl
    from vrirl.metrics import pearson_sharded
    from vrirl.parallel import all_gather_rows, all_reduce_max, shard_bounds
    from vrirl.solvers import value_iteration_sharded

    _join(rank, world, port, args.threads)
    n_states, n_actions = args.size**args.dims, 3**args.dims
    stamps: dict[str, Any] = {"start_rss_gib": _rss_gib("VmRSS"), "start_peak_gib": _rss_gib()}
    _reset_peak()  # the peak of the set-up, not of starting the interpreter
    t_setup, c_setup = time.perf_counter(), time.process_time()
    part = object_grid_shard(
        args.dims, args.size, args.objects, args.slip, args.decay, args.gamma, args.seed,
        rank, world,
    )  # fmt: skip
    stamps["build_seconds"] = time.perf_counter() - t_setup
    stamps["after_build_rss_gib"] = _rss_gib("VmRSS")
    # The demonstrator: V* by value iteration over the ranks' states, then Boltzmann
    # trajectories on Q*(s, a) = E[f*(s')] with f* = r + gamma V* (eqs. 5, 6, 9).
    t0 = time.perf_counter()
    v_own = value_iteration_sharded(
        part.mdp, part.shard, part.reward, tol=args.vi_tol, chunk_rows=args.chunk_rows
    )
    stamps["value_iteration_seconds"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    counts = [h - lo for lo, h in shard_bounds(n_states, world)]
    f_star = all_gather_rows(part.reward + args.gamma * v_own, counts)
    del v_own
    states, actions = object_grid_demos(
        args.dims, args.size, args.slip, f_star, args.trajectories, args.length, args.beta,
        seed=args.seed + 1,
    )  # fmt: skip
    del f_star
    stamps["demos_seconds"] = time.perf_counter() - t0
    stamps["setup_seconds"] = time.perf_counter() - t_setup
    stamps["setup_cpu_seconds"] = time.process_time() - c_setup
    stamps["setup_peak_rss_gib"] = _rss_gib()
    stamps["after_setup_rss_gib"] = _rss_gib("VmRSS")
    stamps["peak_reset"] = _reset_peak()
    kwargs = dict(n_pairs=states[:, :-1].numel())
    plans = {
        "sharded": plan_tabular_irl(
            n_states, n_actions, 1 + (args.slip > 0), args.objects, args.hidden,
            world_size=world, chunk_rows=args.chunk_rows, sharded_tables=True, **kwargs,
        ),
        "one_process_full_batch": plan_tabular_irl(
            n_states, n_actions, 1 + (args.slip > 0), args.objects, args.hidden, **kwargs
        ),
    }  # fmt: skip
    if rank == 0:
        print(plans["sharded"].format(True), flush=True)
        print(plans["one_process_full_batch"].format(True), flush=True)
    model = shard_model(part.mdp, part.shard, hidden=args.hidden, device="cpu", seed=0)
    # The accuracy: Pearson of the learned r = f - gamma V (eq. 8) of every state with the
    # true reward, from each rank's own states (sharded sums); its time is subtracted.
    own = ShardedObjective(model, part.shard, args.chunk_rows)
    true_r = part.reward

    class ShardTracer(Tracer):
        def eval_fn(self, model: Any) -> dict[str, Any]:
            c0, t0 = time.process_time(), time.perf_counter()
            p = pearson_sharded(own.reward(), true_r)
            self._t_eval = time.perf_counter() - t0
            self._c_eval = time.process_time() - c0
            return {"pearson": p}

    tracer = ShardTracer(true_r)

    def callback(row: dict[str, Any]) -> None:
        tracer.callback(row)
        trace = tracer.trace
        (elapsed,) = all_reduce_max([trace.seconds[-1]])  # every rank stops together
        if rank == 0:
            print(
                f"step {row['step']} loss {row['loss']:.4f} pearson {row['pearson']:.4f} "
                f"fit {elapsed:.1f} s",
                flush=True,
            )
        if row["pearson"] >= args.target or elapsed > args.budget:
            raise _Done

    options = {} if args.optimizer is None else {"optimizer": args.optimizer}
    options |= {} if args.lr is None else {"lr": args.lr}
    try:
        fit_irl(
            model,
            states,
            actions,
            beta=args.beta,
            steps=args.steps,
            eval_every=args.eval_every,
            holdout=0.0,  # no held-out pass between steps: the trace times the steps alone
            shard=part.shard,
            chunk_rows=args.chunk_rows,
            seed=args.seed,
            eval_fn=tracer.eval_fn,
            callback=callback,
            **options,
        )
    except _Done:
        pass
    trace = tracer.trace
    record = {
        "rank": rank,
        "world_size": world,
        "own_states": part.shard.n_own,
        "local_rows": int(part.mdp.n_rows),
        "threads": torch.get_num_threads(),
        "trace": trace.as_dict(),
        "fit_seconds": trace.seconds[-1],
        "fit_cpu_seconds": trace.cpu_seconds[-1],
        "steps": trace.steps[-1],
        "fit_peak_rss_gib": _rss_gib(),
        "peak_rss_gib": max(_rss_gib(), stamps["setup_peak_rss_gib"]),
        **stamps,
        "memory_plans": {k: v.as_dict() for k, v in plans.items()},
    }
    Path(out.format(rank)).write_text(json.dumps(record))
    _leave(world)


def scale(args: argparse.Namespace) -> dict[str, Any]:
    from vrirl.fit.irl import IRL_LR, IRL_OPTIMIZER

    optimizer = args.optimizer or IRL_OPTIMIZER  # what fit_irl resolves them to
    lr = IRL_LR[optimizer] if args.lr is None else args.lr
    if args.decay is None:
        args.decay = 0.2 * args.size
    recs = _spawn(_scale_worker, args.nproc, args)
    # The ranks step together; the slower rank's clock is the fit's.
    slow = max(recs, key=lambda r: r["fit_seconds"])
    trace = slow["trace"]
    pearsons = [p for p in trace["pearson"] if p is not None]
    # Every rank records every row, so row i is the same step on each.
    i = next((i for i, p in enumerate(trace["pearson"]) if p >= args.target), None)
    setup = max(r["setup_seconds"] for r in recs)
    return {
        "workload": {
            "states": args.size**args.dims,
            "actions": 3**args.dims,
            "dims": args.dims,
            "size": args.size,
            "objects": args.objects,
            "decay": args.decay,
            "slip": args.slip,
            "gamma": args.gamma,
            "beta": args.beta,
            "hidden": list(args.hidden),
            "trajectories": args.trajectories,
            "length": args.length,
            "pairs": args.trajectories * args.length,
            "chunk_rows": args.chunk_rows,
            "value_iteration_tol": args.vi_tol,
            "optimizer": optimizer,
            "lr": lr,
            "ranks": args.nproc,
            "threads_per_rank": args.threads,
        },
        "target_pearson": args.target,
        "seconds_to_target": None if i is None else trace["seconds"][i],
        "steps_to_target": None if i is None else trace["steps"][i],
        "cpu_seconds_to_target": (
            None if i is None else max(r["trace"]["cpu_seconds"][i] for r in recs)
        ),
        "best_pearson": max(pearsons),
        "fit_seconds": slow["fit_seconds"],
        "fit_cpu_seconds_by_rank": [r["fit_cpu_seconds"] for r in recs],
        "steps": slow["steps"],
        "seconds_per_step": slow["fit_seconds"] / max(slow["steps"], 1),
        "setup_seconds": setup,
        "setup_seconds_by_stage": {
            k: max(r[k] for r in recs)
            for k in ("build_seconds", "value_iteration_seconds", "demos_seconds")
        },
        "setup_cpu_seconds_by_rank": [r["setup_cpu_seconds"] for r in recs],
        "seconds_to_target_including_setup": None if i is None else trace["seconds"][i] + setup,
        "peak_rss_gib_by_rank": [r["peak_rss_gib"] for r in recs],
        "setup_peak_rss_gib_by_rank": [r["setup_peak_rss_gib"] for r in recs],
        "fit_peak_rss_gib_by_rank": [r["fit_peak_rss_gib"] for r in recs],
        "trace": trace,
        "ranks": recs,
        "cpu_count": os.cpu_count(),
        "load_average": os.getloadavg(),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    sub = p.add_subparsers(dest="what", required=True)
    t = sub.add_parser("throughput", help="2x1 against 1x1 and 1x2 at JIGSAWS scale")
    t.add_argument("--actions", type=int, default=1000, help="A (default 1000)")
    t.add_argument("--frames", type=int, default=1024, help="frames per step (default 1024)")
    t.add_argument("--repeats", type=int, default=5, help="timed steps per run (default 5)")
    t.add_argument("--rounds", type=int, default=3, help="interleaved rounds (default 3)")
    t.add_argument("--max-memory-mb", type=float, default=512.0)
    s = sub.add_parser("scale", help="a sharded tabular IRL of 1e7 states to a Pearson target")
    s.add_argument("--dims", type=int, default=3)
    s.add_argument("--size", type=int, default=216, help="cells a side (default 216: 1.0e7)")
    s.add_argument("--objects", type=int, default=8)
    s.add_argument("--decay", type=float, default=None, help="emission length (default 0.2 * size)")
    s.add_argument("--slip", type=float, default=0.0, help="ObjectGrid's (default 0)")
    s.add_argument("--gamma", type=float, default=0.9, help="ObjectGrid's (default 0.9)")
    s.add_argument("--beta", type=float, default=5.0)
    s.add_argument("--trajectories", type=int, default=1_000_000)
    s.add_argument("--length", type=int, default=10)
    s.add_argument("--steps", type=int, default=400, help="maximum updates (default 400)")
    s.add_argument("--eval-every", type=int, default=5, help="steps between Pearson reads")
    s.add_argument("--target", type=float, default=0.9, help="stop at this Pearson")
    s.add_argument("--budget", type=float, default=600.0, help="fit seconds (default 600)")
    s.add_argument("--vi-tol", type=float, default=1e-8, help="value iteration's sup-norm tol")
    s.add_argument("--optimizer", default=None, help="fit_irl's optimizer (default its own)")
    s.add_argument("--lr", type=float, default=None, help="fit_irl's lr (default its own)")
    s.add_argument("--chunk-rows", type=int, default=1 << 16)
    s.add_argument("--nproc", type=int, default=2)
    s.add_argument("--threads", type=int, default=1, help="threads per rank (default 1)")
    s.add_argument("--seed", type=int, default=0)
    for q, hidden in ((t, (64, 64)), (s, (32, 32))):
        q.add_argument(
            "--hidden",
            type=lambda x: tuple(int(v) for v in x.split(",")),
            default=hidden,
            help=f"f's hidden widths (default {','.join(map(str, hidden))})",
        )
        q.add_argument("--out", type=Path, default=None, help="write the JSON record here")
    args = p.parse_args()
    record = throughput(args) if args.what == "throughput" else scale(args)
    record["command"] = " ".join(sys.argv[1:])
    text = json.dumps(record, indent=2)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")
    print(json.dumps({k: v for k, v in record.items() if k != "ranks"}, indent=2))


if __name__ == "__main__":
    main()
