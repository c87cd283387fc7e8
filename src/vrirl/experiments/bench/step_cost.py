"""What one VR step costs: measured against the number of states and of actions
(``scaling``), and modelled pass by pass (``vr_step_ops``) and priced at this machine's
copy bandwidth and matmul rate (``roofline``).

- ``scaling``: seconds per VR step (full-batch ``fit_irl`` on pair counts) against the
  number of states S (3-D grids up to 100 cells a side, 10^6 states, decay scaled with the
  side) and against the number of actions A (2 to 6 dimensions, 9 to 729 actions, S held
  near 10^4), with the log-log slope against S*A*K.
- ``roofline``: the FLOPs and bytes of one VR step (``vr_step_ops``), priced at the copy
  bandwidth and matmul rate this machine reaches in a microbenchmark, against the measured
  step.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence

import numpy as np
import torch

from vrirl.envs.grid import ObjectGrid
from vrirl.experiments.bench.config import BenchConfig, Row, Stage
from vrirl.experiments.bench.probes import copy_bandwidth, matmul_rate, trim_heap
from vrirl.experiments.bench.tracing import step_seconds
from vrirl.fit import fit_irl
from vrirl.mdp import TabularMDP
from vrirl.vr import VRModel

__all__ = ["fitted_exponent", "roofline", "scaling", "seconds_per_vr_step", "vr_step_ops"]


def seconds_per_vr_step(
    mdp: TabularMDP,
    hidden: Sequence[int],
    steps: int,
    seed: int = 0,
    device: str = "cpu",
    n_pairs: int = 2_000_000,
) -> float:
    """Median seconds of one full-batch ``fit_irl`` step on ``mdp``.

    The demonstrations are ``n_pairs`` uniformly random (state, action) pairs: once they
    are aggregated into counts the cost of a step does not depend on their content, and no
    value iteration is needed to draw them.
    """
    gen = torch.Generator().manual_seed(seed)
    s = torch.randint(mdp.n_states, (n_pairs,), generator=gen)
    a = torch.randint(mdp.n_actions, (n_pairs,), generator=gen)
    model = VRModel(mdp, hidden=hidden, device=device, seed=seed)
    result = fit_irl(model, s, a, beta=5.0, steps=steps + 1, holdout=0.0, eval_every=1, seed=seed)
    return step_seconds(result.history)


def fitted_exponent(x: Sequence[float], y: Sequence[float]) -> float:
    """Least-squares slope of ``log y`` on ``log x``."""
    lx, ly = np.log(np.asarray(x, float)), np.log(np.asarray(y, float))
    return float(np.polyfit(lx, ly, 1)[0]) if len(lx) >= 2 else math.nan


def _size_for(dims: int, n_states: int) -> int:
    return max(2, round(n_states ** (1.0 / dims)))


def scaling(cfg: BenchConfig, on_stage: Stage | None = None) -> Row:
    """Seconds per VR step vs S (3-D grids) and vs A (2..6 dims, S near ``scaling_states``).

    Returns ``states`` and ``actions`` (one row per grid: dims, size, S, A, K, S*A*K,
    seconds per step) and the fitted log-log exponents against S*A*K: per series and over
    all points.
    """
    stage = on_stage or (lambda _t: None)
    series: dict[str, list[Row]] = {"states": [], "actions": []}
    plan = [("states", 3, side) for side in cfg.scaling_sizes]
    plan += [("actions", d, _size_for(d, cfg.scaling_states)) for d in cfg.scaling_dims]
    for name, dims, side in plan:
        stage(f"scaling: {dims}-D grid of {side} cells")
        grid = ObjectGrid(
            dims, side, cfg.n_objects, 0.0, cfg.decay * side / cfg.size, cfg.gamma, cfg.seed
        )
        mdp = grid.mdp
        n_sak = mdp.n_states * mdp.n_actions * mdp.n_successors
        steps = max(3, min(cfg.timing_steps, int(3e8 / max(n_sak * 30, 1))))
        sec = seconds_per_vr_step(
            mdp,
            cfg.scaling_hidden,
            steps,
            cfg.seed,
            cfg.device,
            n_pairs=min(2_000_000, 20 * mdp.n_states),
        )
        series[name].append(
            {
                "dims": dims,
                "size": side,
                "n_states": mdp.n_states,
                "n_actions": mdp.n_actions,
                "n_successors": mdp.n_successors,
                "sak": n_sak,
                "decay": grid.decay,
                "seconds_per_step": sec,
                "timed_steps": steps,
            }
        )
        del grid, mdp
        trim_heap()
    every = series["states"] + series["actions"]
    out: Row = dict(series)
    for name, rows in (*series.items(), ("all", every)):
        out[f"exponent_{name}"] = fitted_exponent(
            [r["sak"] for r in rows], [r["seconds_per_step"] for r in rows]
        )
    # Above 10^4 states the per-step Python and launch overhead no longer dominates.
    big = [r for r in series["states"] if r["n_states"] >= 10_000]
    out["exponent_states_ge_1e4"] = fitted_exponent(
        [r["sak"] for r in big], [r["seconds_per_step"] for r in big]
    )
    for name, rows in series.items():
        out[f"local_exponents_{name}"] = [
            fitted_exponent([a["sak"], b["sak"]], [a["seconds_per_step"], b["seconds_per_step"]])
            for a, b in itertools.pairwise(rows)
        ]
    return out


# ---------------------------------------------------------------------------- roofline
def vr_step_ops(
    n_states: int,
    n_actions: int,
    n_successors: int,
    n_rows: int,
    n_features: int,
    hidden: Sequence[int],
) -> list[tuple[str, float, float]]:
    """``(pass, FLOPs, bytes)`` of one full-batch IRL step (``fit_irl`` on counts).

    The step is f on all ``N`` feature rows (standardise, then ``Linear``/``tanh``
    layers), the gather ``Q = f[successors]`` (eq. 6; times ``probs`` summed over K when
    K > 1), ``log_softmax(beta Q)`` (eq. 9), ``-(counts * log P).sum()`` (eq. 11) and the
    centring ``mean(Q)^2``, then the backward of each and Adam. Bytes count each pass's
    compulsory traffic once (inputs read, outputs written; float32 values, int64
    indices); small tensors (weights, Adam state) are ignored. FLOPs count multiply-adds
    as 2 and other element operations as 1.
    """
    sa, sak, n = (
        float(n_states * n_actions),
        float(n_states * n_actions * n_successors),
        float(n_rows),
    )
    widths = [n_features, *hidden, 1]
    ops: list[tuple[str, float, float]] = [("standardise", 2 * n * n_features, 8 * n * n_features)]
    for i, (w_in, w_out) in enumerate(itertools.pairwise(widths)):
        ops.append((f"linear {i} forward", 2 * n * w_in * w_out, 4 * n * (w_in + w_out)))
        if i < len(hidden):
            ops.append((f"tanh {i} forward", n * w_out, 8 * n * w_out))
    ops.append(("gather f[successors]", 0.0, 12 * sak + 4 * n))
    if n_successors > 1:
        ops.append(("sum_k probs * f", 2 * sak, 8 * sak + 4 * sa))
    ops += [
        ("beta * Q", sa, 8 * sa),
        ("log_softmax", 4 * sa, 8 * sa),
        ("counts * log P, sum", 2 * sa, 12 * sa),
        ("mean Q", sa, 4 * sa),
        ("backward: counts * grad", sa, 8 * sa),
        ("backward: log_softmax", 3 * sa, 12 * sa),
        ("backward: beta, centring", 2 * sa, 12 * sa),
    ]
    if n_successors > 1:
        ops.append(("backward: sum_k probs * f", sak, 4 * sa + 8 * sak))
    ops.append(("backward: scatter-add into grad f", sak, 12 * sak + 8 * n))
    for i in range(len(widths) - 2, -1, -1):
        w_in, w_out = widths[i], widths[i + 1]
        if i < len(hidden):
            ops.append((f"tanh {i} backward", 2 * n * w_out, 12 * n * w_out))
        grad_in = i > 0  # the standardised input needs no gradient
        ops.append(
            (
                f"linear {i} backward",
                (4 if grad_in else 2) * n * w_in * w_out,
                4 * n * (w_out + w_in + (w_in if grad_in else 0)),
            )
        )
    return ops


def _roofline_seconds(ops: list[tuple[str, float, float]], flops: float, bw: float) -> float:
    """Each pass at its own bound, ``max(FLOPs / rate, bytes / bandwidth)``, summed."""
    return float(sum(max(f / flops, b / bw) for _, f, b in ops))


def roofline(cfg: BenchConfig, points: Sequence[Row], on_stage: Stage | None = None) -> Row:
    """Copy bandwidth and matmul rate of this machine, and each scaling point's VR step
    against its roofline time (``vr_step_ops`` priced per pass at those two rates)."""
    stage = on_stage or (lambda _t: None)
    stage("roofline: microbenchmarks")
    scale = min(1.0, cfg.roofline_mib / 256)
    bw = copy_bandwidth(cfg.roofline_mib, device=cfg.device)
    rates = matmul_rate(device=cfg.device, scale=scale)
    rows = []
    for p in points:
        ops = vr_step_ops(
            p["n_states"],
            p["n_actions"],
            p["n_successors"],
            p["n_states"],
            cfg.n_objects,
            cfg.scaling_hidden,
        )
        flops = sum(f for _, f, _ in ops)
        nbytes = sum(b for _, _, b in ops)
        t_roof = _roofline_seconds(ops, rates["peak"], bw)
        rows.append(
            {
                "dims": p["dims"],
                "size": p["size"],
                "n_states": p["n_states"],
                "n_actions": p["n_actions"],
                "sak": p["sak"],
                "flops": flops,
                "bytes": nbytes,
                "roofline_seconds": t_roof,
                "measured_seconds": p["seconds_per_step"],
                "ratio": p["seconds_per_step"] / t_roof,
                "roofline_thin_seconds": _roofline_seconds(ops, rates["thin"], bw),
            }
        )
    return {
        "copy_bytes_per_second": bw,
        "matmul_flops_per_second": rates,
        "points": rows,
        "hidden": list(cfg.scaling_hidden),
    }
