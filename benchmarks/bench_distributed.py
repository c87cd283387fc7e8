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
actions) with its states sharded over the ranks: each rank builds only its own part of the
object grid (``object_grid_shard``), evaluates f in chunks of ``--chunk-rows`` rows and
all-gathers it (``ShardedObjective``). Demonstrations follow a Boltzmann policy on the
one-step lookahead of the true reward (the true Q* would need value iteration over the
whole grid); every rank draws the same ones from the all-gathered reward. Reports the
memory plans (sharded, and one process at full batch), each rank's peak resident memory
(while building its part, and while fitting) and the seconds per step.

    python benchmarks/bench_distributed.py throughput \
        --out benchmarks/results/distributed_throughput.json
    python benchmarks/bench_distributed.py scale --out benchmarks/results/distributed_scale.json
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
def _lookahead_demos(args: argparse.Namespace, reward: Any) -> tuple[Any, Any]:
    """Trajectories of a Boltzmann policy on ``r(s')`` (one-step lookahead).

    ``reward [S]`` is the true reward of every state (all-gathered from the ranks' parts);
    trajectories are drawn ``block`` at a time to bound the temporaries.
    """
    import numpy as np

    dims, size = args.dims, args.size
    n_states = size**dims
    shape = (size,) * dims
    moves = np.array(list(itertools.product((-1, 0, 1), repeat=dims)), dtype=np.int64)
    strides = size ** np.arange(dims - 1, -1, -1)
    gen = np.random.default_rng(args.seed + 1)
    n, length, block = args.trajectories, args.length, 1 << 16
    states = np.empty((n, length + 1), dtype=np.int64)
    actions = np.empty((n, length), dtype=np.int64)
    states[:, 0] = gen.integers(0, n_states, n)
    for t in range(length):
        for lo in range(0, n, block):
            rows = slice(lo, min(lo + block, n))
            c = np.stack(np.unravel_index(states[rows, t], shape), axis=1)
            nxt = np.clip(c[:, None, :] + moves[None], 0, size - 1) @ strides  # [b, A]
            logits = args.beta * reward[nxt]
            p = np.exp(logits - logits.max(1, keepdims=True))
            cdf = np.cumsum(p / p.sum(1, keepdims=True), axis=1)
            u = gen.random((nxt.shape[0], 1))
            a = (cdf < u).sum(1).clip(max=moves.shape[0] - 1)
            actions[rows, t] = a
            states[rows, t + 1] = nxt[np.arange(nxt.shape[0]), a]
    return states, actions


def _reset_peak() -> bool:
    """Reset VmHWM to the current RSS (Linux ``clear_refs`` 5); False where not allowed."""
    try:
        Path("/proc/self/clear_refs").write_text("5")
        return True
    except OSError:
        return False


def _scale_worker(rank: int, world: int, port: int, args: Any, out: str) -> None:
    import torch

    from vrirl.distributed import all_gather_rows, object_grid_shard, shard_bounds, shard_model
    from vrirl.fit import fit_irl
    from vrirl.memory import plan_tabular_irl

    _join(rank, world, port, args.threads)
    stamps: dict[str, Any] = {"start_rss_gib": _rss_gib("VmRSS"), "start_peak_gib": _rss_gib()}
    _reset_peak()  # the peak of building the part, not of starting the interpreter
    t0 = time.perf_counter()
    part = object_grid_shard(
        args.dims, args.size, args.objects, 0.0, args.decay, 0.9, args.seed, rank, world
    )
    stamps["build_seconds"] = time.perf_counter() - t0
    stamps["build_peak_rss_gib"] = _rss_gib()
    stamps["after_build_rss_gib"] = _rss_gib("VmRSS")
    t0 = time.perf_counter()
    counts = [h - lo for lo, h in shard_bounds(args.size**args.dims, world)]
    reward = all_gather_rows(part.reward, counts).numpy()
    states, actions = _lookahead_demos(args, reward)
    del reward
    stamps["demos_seconds"] = time.perf_counter() - t0
    stamps["after_demos_rss_gib"] = _rss_gib("VmRSS")
    stamps["peak_reset"] = _reset_peak()
    n_states, n_actions = args.size**args.dims, 3**args.dims
    kwargs = dict(n_pairs=states[:, :-1].size)
    plans = {
        "sharded": plan_tabular_irl(
            n_states,
            n_actions,
            1,
            args.objects,
            args.hidden,
            world_size=world,
            chunk_rows=args.chunk_rows,
            sharded_tables=True,
            **kwargs,
        ),
        "one_process_full_batch": plan_tabular_irl(
            n_states, n_actions, 1, args.objects, args.hidden, **kwargs
        ),
    }
    if rank == 0:
        print(plans["sharded"].format(True))
        print(plans["one_process_full_batch"].format(True))
    model = shard_model(part.mdp, part.shard, hidden=args.hidden, device="cpu", seed=0)
    t0 = time.perf_counter()
    res = fit_irl(
        model,
        states,
        actions,
        beta=args.beta,
        steps=args.steps,
        eval_every=1,
        holdout=0.0,  # no held-out pass between steps: the rows time the steps alone
        shard=part.shard,
        chunk_rows=args.chunk_rows,
        seed=args.seed,
    )
    fit_seconds = time.perf_counter() - t0
    secs = [r["seconds"] for r in res.history]
    per_step = [b - a for a, b in itertools.pairwise(secs)]
    record = {
        "rank": rank,
        "world_size": world,
        "own_states": part.shard.n_own,
        "local_rows": int(part.mdp.n_rows),
        "threads": torch.get_num_threads(),
        "seconds_per_step": per_step,
        "fit_seconds_including_setup": fit_seconds,
        "loss": res.column("loss"),
        "peak_rss_gib": max(_rss_gib(), stamps["build_peak_rss_gib"]),
        "fit_peak_rss_gib": _rss_gib(),
        **stamps,
        "memory_plans": {k: v.as_dict() for k, v in plans.items()},
    }
    Path(out.format(rank)).write_text(json.dumps(record))
    _leave(world)


def scale(args: argparse.Namespace) -> dict[str, Any]:
    recs = _spawn(_scale_worker, args.nproc, args)
    per_step = [max(s) for s in zip(*(r["seconds_per_step"] for r in recs), strict=True)]
    return {
        "workload": {
            "states": args.size**args.dims,
            "actions": 3**args.dims,
            "dims": args.dims,
            "size": args.size,
            "objects": args.objects,
            "hidden": list(args.hidden),
            "pairs": args.trajectories * args.length,
            "chunk_rows": args.chunk_rows,
            "ranks": args.nproc,
            "threads_per_rank": args.threads,
        },
        "seconds_per_step": per_step,
        "seconds_per_step_median": statistics.median(per_step),
        "peak_rss_gib_by_rank": [r["peak_rss_gib"] for r in recs],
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
    s = sub.add_parser("scale", help="a sharded tabular IRL of 1e7 states")
    s.add_argument("--dims", type=int, default=3)
    s.add_argument("--size", type=int, default=216)
    s.add_argument("--objects", type=int, default=8)
    s.add_argument("--decay", type=float, default=2.0)
    s.add_argument("--beta", type=float, default=5.0)
    s.add_argument("--trajectories", type=int, default=1_000_000)
    s.add_argument("--length", type=int, default=10)
    s.add_argument("--steps", type=int, default=5)
    s.add_argument("--chunk-rows", type=int, default=1 << 16)
    s.add_argument("--nproc", type=int, default=2)
    s.add_argument("--threads", type=int, default=1, help="threads per rank (default 1)")
    s.add_argument("--seed", type=int, default=0)
    for q in (t, s):
        q.add_argument(
            "--hidden", type=lambda x: tuple(int(v) for v in x.split(",")), default=(64, 64)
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
