"""The peers' comparison: VR-IRL against imitation's MCE IRL, Deep MaxEnt and MaxEnt IRL
on the largest grid whose dense model MCE IRL can hold, one set of demonstrations.

imitation's ``MCEIRL`` plans on a seals environment's dense ``transition_matrix [S, A, S]``
(float64), so its grid is bounded by memory: ``peer_size`` picks the largest grid of the
comparison's dimensions whose MCE IRL arrays (``mce_bytes``) fit ``peer_gib``. For the 4-D
grid (81 actions) that is 7 cells (2 401 states, a 3.7 GB transition array); 8 cells
would need 10.9 GB. Every method then runs on that grid through ``compare`` (the same
demonstrations, tuning and tracing), MCE IRL added as an ``Extra``.

Needs imitation and seals (``pip install "vrirl[peers]"``): without them ``peers`` raises
the one-line error that names the extra.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable

import torch
from threadpoolctl import threadpool_limits

from vrirl.baselines.maxent import standardised_features, start_distribution
from vrirl.envs.grid import ObjectGrid
from vrirl.experiments.bench.config import BenchConfig, Row, Stage
from vrirl.experiments.bench.probes import MIB, PeakMemory
from vrirl.experiments.bench.time_to_accuracy import Extra, Fit, compare, tune
from vrirl.extras import require
from vrirl.interop import dense_bytes, to_seals

__all__ = ["mce_bytes", "peer_grid_size", "peer_size", "peers", "require_peers"]

GIB = 2**30


def require_peers() -> None:
    """Raise the one-line ``ImportError`` naming ``vrirl[peers]`` when imitation or seals
    is missing (the CLI checks before it starts)."""
    for module in ("seals.base_envs", "imitation.algorithms.mce_irl"):
        require(module, "vrirl bench --parts peers", extra="peers")


def mce_bytes(n_states: int, n_actions: int, horizon: int) -> int:
    """Bytes of MCE IRL's arrays: the dense float64 ``[S, A, S]`` transition array (seals
    keeps the one ``to_seals`` builds, and ``mce_partition_fh`` / ``mce_occupancy_measures``
    multiply it in place), plus five float64 ``[H, S, A]`` arrays: ``Q``, ``pi`` and the
    temporary ``Q - V`` of the soft backward pass, and the uniform policy ``MCEIRL``
    builds (its ``ones`` and the quotient)."""
    return dense_bytes(n_states, n_actions) + 5 * 8 * horizon * n_states * n_actions


def peer_size(dims: int, horizon: int, gib: float) -> int:
    """The most cells per dimension of a ``dims``-D object grid (``3^dims`` actions) whose
    MCE IRL arrays (``mce_bytes``) fit ``gib`` GiB."""
    size = 1
    while mce_bytes((size + 1) ** dims, 3**dims, horizon) <= gib * GIB:
        size += 1
    return size


def _mce(cfg: BenchConfig, memory: Row) -> Extra:
    """The ``Extra`` of ``compare`` that tunes imitation's MCE IRL; it fills ``memory``."""

    def run(
        grid: ObjectGrid,
        states: torch.Tensor,
        actions: torch.Tensor,
        stage: Stage,
        on_row: Callable[[Row], None] | None,
    ) -> dict[str, tuple[Fit, list[Row]]]:
        peer = require("vrirl.experiments.bench.mce_peer", "vrirl bench --parts peers")
        stage("peers: seals environment (dense S x A x S), the demonstrations' occupancy")
        with PeakMemory() as mem:
            t0 = time.perf_counter()
            start = start_distribution(states[:, 0], grid.mdp.n_states, torch.float64)
            # MCE IRL's reward network reads the standardised features that every other
            # method's does (VRFunction and the MaxEnt rewards standardise their own).
            env = to_seals(
                grid.mdp,
                grid.reward,
                horizon=cfg.length,
                start=start,
                observations=standardised_features(grid.mdp),
            )
            # What MCEIRL would count from imitation Trajectory objects, built once.
            occupancy = peer.demo_occupancy(states, grid.mdp.n_states, cfg.gamma)
            setup = time.perf_counter() - t0
            grid_cfg = [(lr, sc) for sc in cfg.scales(cfg.mce_scales) for lr in cfg.mce_lrs]
            runs = [
                (
                    lambda lr=lr, sc=sc: peer.fit_mce_irl(
                        env,
                        occupancy,
                        grid.reward,
                        hidden=cfg.deep_hidden,
                        lr=lr,
                        scale=sc,
                        steps=cfg.mce_steps,
                        discount=cfg.gamma,
                        seed=cfg.seed,
                        on_row=on_row,
                    )
                )
                for lr, sc in grid_cfg
            ]
            # imitation computes with numpy: its BLAS gets torch's thread count.
            with threadpool_limits(torch.get_num_threads()):
                best, table, _ = tune(
                    runs,
                    cfg.target,
                    stage,
                    [f"peers: MCE IRL lr {lr:g} scale {sc:g}" for lr, sc in grid_cfg],
                )
        n, a = grid.mdp.n_states, grid.mdp.n_actions
        memory.update(
            {
                "dense_transition_bytes": dense_bytes(n, a),
                "mce_bytes_estimate": mce_bytes(n, a, cfg.length),
                "measured_peak_extra_bytes": mem.peak - mem.start,
                "measured_peak_rss_bytes": mem.peak,
                "setup_seconds": setup,
            }
        )
        best[0]["peak_rss_mib"] = mem.peak / MIB
        best[0]["peak_extra_mib"] = (mem.peak - mem.start) / MIB
        return {"mce_irl": (best, table)}

    return run


def peer_grid_size(cfg: BenchConfig) -> int:
    """The peers' cells per dimension: ``cfg.peer_size`` or, when None, ``peer_size(dims,
    length, peer_gib)``.

    Raises:
        ValueError: naming ``peer_size``, when that grid's MCE IRL arrays exceed
            ``peer_gib`` (``run_bench`` asks before any part runs, so that a size too large
            is refused at once rather than after the comparison's minutes).
    """
    size = cfg.peer_size or peer_size(cfg.dims, cfg.length, cfg.peer_gib)
    need = mce_bytes(size**cfg.dims, 3**cfg.dims, cfg.length)
    if need > cfg.peer_gib * GIB:
        raise ValueError(
            f"peer_size: a {cfg.dims}-D grid of {size} cells needs {need / GIB:.1f} GiB for "
            f"MCE IRL's dense model, over peer_gib = {cfg.peer_gib:g}"
        )
    return size


def peers(
    cfg: BenchConfig,
    on_stage: Stage | None = None,
    on_row: Callable[[Row], None] | None = None,
) -> Row:
    """VR-IRL, MaxEnt, Deep MaxEnt and imitation's MCE IRL on the peers' grid.

    The grid is ``cfg``'s with ``size = cfg.peer_size`` or, when None, ``peer_size(dims,
    length, peer_gib)``; everything else (demonstrations, tuning grids, steps) is ``cfg``'s,
    MCE IRL tuned over ``mce_lrs`` x ``mce_scales`` for ``mce_steps`` steps each.

    Returns ``compare``'s dict (its ``versus["mce_irl"]`` the ratio of times to MCE IRL's
    best Pearson and the dominance at every time budget) with ``memory``: the bytes of the
    dense model and of MCE IRL's arrays against ``peer_gib``, the measured peak RSS, and
    for the next size up the bytes that do not fit.

    Raises:
        ImportError: without imitation or seals, naming ``vrirl[peers]``.
        ValueError: when the chosen grid's MCE IRL arrays exceed ``peer_gib``.
    """
    require_peers()
    size = peer_grid_size(cfg)
    n_actions = 3**cfg.dims
    memory: Row = {
        "peer_gib": cfg.peer_gib,
        "size": size,
        "chosen_by": "peer_size" if cfg.peer_size else "largest that fits peer_gib",
        "next_size_bytes_estimate": mce_bytes((size + 1) ** cfg.dims, n_actions, cfg.length),
    }
    out = compare(dataclasses.replace(cfg, size=size), on_stage, on_row, extra=_mce(cfg, memory))
    out["memory"] = memory
    return out
