"""Benchmarks: the VR function against MaxEnt and Deep MaxEnt IRL, its scaling, its roofline.

Three parts, each a function returning JSON-ready dicts:

- ``compare``: on one grid and one set of demonstrations, in one process and one after
  the other, VR-IRL (Algorithm 2, ``fit_irl``), linear MaxEnt IRL (Ziebart et al. 2008) and
  Deep MaxEnt IRL (Wulfmeier et al. 2016), both through ``fit_maxent``. The Pearson
  correlation of the recovered reward with the true one is recorded after every gradient
  step against wall time *spent in the fit* (the evaluations are timed and subtracted), so
  time-to-accuracy compares optimisation alone. The baselines are tuned: a learning-rate
  grid, and for Deep MaxEnt the reward's temperature (see ``ScaledDeepMaxEnt``); the best
  configuration is reported beside the whole grid.
- ``scaling``: seconds per VR step (full-batch ``fit_irl`` on pair counts) against the
  number of states S (3-D grids up to 100 cells a side, 10^6 states, decay scaled with the
  side) and against the number of actions A (2 to 6 dimensions, 9 to 729 actions, S held
  near 10^4), with the log-log slope against S*A*K.
- ``roofline``: the FLOPs and bytes of one VR step (``vr_step_ops``), priced at the copy
  bandwidth and matmul rate this machine reaches in a microbenchmark, against the measured
  step.

``million`` fits a 10^6-state tabular IRL (meant to run in its own process, for an honest
peak RSS).
"""

from __future__ import annotations

import contextlib
import ctypes
import itertools
import math
import os
import resource
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import torch

from vrirl.baselines.maxent import DeepMaxEntIRL, MaxEntIRL, fit_maxent
from vrirl.envs.grid import ObjectGrid
from vrirl.fit import fit_irl
from vrirl.mdp import TabularMDP
from vrirl.metrics import pearson
from vrirl.plots import bench_figures as figures  # moved to vrirl.plots; re-exported
from vrirl.solvers import greedy_policy, policy_evaluation, value_iteration
from vrirl.vr import VRModel

__all__ = [
    "BenchConfig",
    "PeakMemory",
    "ScaledDeepMaxEnt",
    "Trace",
    "compare",
    "copy_bandwidth",
    "figures",
    "fitted_exponent",
    "least_squares_ceiling",
    "machine_info",
    "markdown_report",
    "matmul_rate",
    "million",
    "million_in_subprocess",
    "quick_config",
    "roofline",
    "scaling",
    "seconds_per_vr_step",
    "tiny_config",
    "vr_step_ops",
]

Row = dict[str, Any]
Stage = Callable[[str], None]
MIB = 2**20


# ----------------------------------------------------------------------------- config
@dataclass
class BenchConfig:
    """What the benchmark runs (defaults: the full benchmark on the paper's grid)."""

    dims: int = 4
    """Comparison grid: dimensions (the paper's 4)."""
    size: int = 10
    """Comparison grid: cells per dimension (the paper's 10)."""
    n_objects: int = 8
    """Comparison grid: objects (the paper's 8)."""
    decay: float = 2.0
    """Comparison grid: emission length scale in cells."""
    gamma: float = 0.9
    """Discount factor."""
    trajectories: int = 200_000
    """Demonstrated trajectories (the paper's 200 000)."""
    length: int = 10
    """Steps per trajectory (the paper's 10)."""
    beta: float = 5.0
    """Demonstrator's inverse temperature b: its policy is softmax(b Q*)."""
    target: float = 0.9
    """Pearson level for the time-to-accuracy figure."""
    vr_hidden: tuple[int, ...] = (64, 64)
    """Hidden widths of the VR function (VRModel's default)."""
    vr_steps: int = 600
    """VR updates (fit_irl, full batch, Adam, no early stopping)."""
    vr_lrs: tuple[float | None, ...] = (None, 3e-2)
    """VR learning rates tried (None: fit_irl's default)."""
    deep_hidden: tuple[int, ...] = (64, 64)
    """Hidden widths of the Deep MaxEnt reward network (the same as the VR function's)."""
    deep_steps: int = 400
    """Deep MaxEnt updates per tuning configuration."""
    deep_lrs: tuple[float, ...] = (3e-3, 1e-2, 3e-2, 1e-1)
    """Deep MaxEnt Adam learning rates tried."""
    deep_scales: tuple[float, ...] = (1.0, -1.0)
    """Deep MaxEnt reward temperatures tried; -1 stands for beta."""
    linear_steps: int = 200
    """Linear MaxEnt updates per tuning configuration."""
    linear_lrs: tuple[float, ...] = (0.05, 0.2, 1.0)
    """Linear MaxEnt Adam learning rates tried."""
    scaling_sizes: tuple[int, ...] = (10, 22, 46, 100)
    """Sides of the 3-D grids of the |S| series (10^3 to 10^6 states)."""
    scaling_dims: tuple[int, ...] = (2, 3, 4, 5, 6)
    """Dimensions of the |A| series (3^d actions), each with S near ``scaling_states``."""
    scaling_states: int = 10_000
    """S of the |A| series."""
    scaling_hidden: tuple[int, ...] = (64, 64)
    """Hidden widths in the scaling and roofline series."""
    timing_steps: int = 12
    """Timed VR steps per point (median of per-step times after one warm-up step)."""
    roofline_mib: int = 256
    """Array size of the copy-bandwidth microbenchmark."""
    evd: bool = True
    """Compute the expected value difference of each method's final reward."""
    seed: int = 0
    """Seeds the grid, the demonstrations and every initialisation."""
    device: str = "cpu"
    """'cpu', 'cuda' or 'auto'."""

    def scales(self) -> list[float]:
        """``deep_scales`` with -1 replaced by ``beta``, without repeats."""
        out: list[float] = []
        for s in self.deep_scales:
            value = self.beta if s < 0 else float(s)
            if value not in out:
                out.append(value)
        return out


def quick_config(**overrides: Any) -> BenchConfig:
    """About two minutes on two cores: the paper's grid with 50 000 demonstrations, a
    smaller tuning grid and shorter fits, scaling up to 10^5 states and 243 actions."""
    base: dict[str, Any] = dict(
        trajectories=50_000,
        vr_steps=200,
        deep_steps=60,
        deep_lrs=(3e-2,),
        deep_scales=(1.0, -1.0),
        linear_steps=30,
        linear_lrs=(0.2, 1.0),
        scaling_sizes=(10, 22, 46),
        scaling_dims=(2, 3, 4, 5),
        timing_steps=6,
        roofline_mib=64,
    )
    base.update(overrides)
    return BenchConfig(**base)


def tiny_config(**overrides: Any) -> BenchConfig:
    """Seconds: a 2-D grid of 6 cells, a few steps of everything (for tests)."""
    base: dict[str, Any] = dict(
        dims=2,
        size=6,
        n_objects=3,
        decay=1.2,
        trajectories=300,
        length=5,
        vr_steps=8,
        vr_lrs=(None,),
        vr_hidden=(8,),
        deep_hidden=(8,),
        deep_steps=4,
        deep_lrs=(1e-2,),
        deep_scales=(-1.0,),
        linear_steps=3,
        linear_lrs=(0.05,),
        scaling_sizes=(4, 6),
        scaling_dims=(2, 3),
        scaling_states=40,
        scaling_hidden=(8,),
        timing_steps=3,
        roofline_mib=1,
    )
    base.update(overrides)
    return BenchConfig(**base)


# ----------------------------------------------------------------------------- machine
def _rss_bytes() -> int:
    """Resident set size now (Linux ``/proc``; elsewhere the peak so far)."""
    try:
        with open("/proc/self/statm") as fh:
            return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return peak_rss_bytes()


def peak_rss_bytes() -> int:
    """The process's peak resident set size so far (``ru_maxrss``)."""
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return int(peak) if sys.platform == "darwin" else int(peak) * 1024


def _trim() -> None:
    """Hand freed heap memory back to the OS (glibc), so a phase starts from a low RSS."""
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL("libc.so.6").malloc_trim(0)


class PeakMemory:
    """Peak RSS during a ``with`` block, sampled every ``interval`` seconds by a thread.

    Attributes after the block: ``start`` and ``peak`` (bytes), ``extra = peak - start``.
    Torch kernels release the GIL, so the sampler runs during them; allocations shorter
    than ``interval`` can be missed.
    """

    def __init__(self, interval: float = 0.01) -> None:
        self.interval = interval
        self.start = self.peak = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def _run(self) -> None:
        while not self._stop.wait(self.interval):
            self.peak = max(self.peak, _rss_bytes())

    def __enter__(self) -> PeakMemory:
        _trim()
        self.start = self.peak = _rss_bytes()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        self.peak = max(self.peak, _rss_bytes())

    @property
    def extra(self) -> int:
        return self.peak - self.start

    def as_dict(self) -> Row:
        return {
            "peak_rss_mib": self.peak / MIB,
            "peak_extra_mib": self.extra / MIB,
            "start_rss_mib": self.start / MIB,
        }


def machine_info() -> Row:
    """Threads, CPU count, load averages and versions: the context of every timing."""
    try:
        load = list(os.getloadavg())
    except OSError:
        load = None
    return {
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "cpu_count": os.cpu_count(),
        "loadavg": load,
        "cuda": torch.cuda.is_available(),
    }


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def copy_bandwidth(mib: int = 256, repeats: int = 5, device: str = "cpu") -> float:
    """Bytes per second of ``dst.copy_(src)`` on float32 arrays of ``mib`` MiB (read +
    write counted), best of ``repeats``."""
    dev = torch.device(device)
    n = max(mib * MIB // 4, 1024)
    src = torch.rand(n, device=dev)
    dst = torch.empty_like(src)
    best = math.inf
    for _ in range(repeats + 1):
        _sync(dev)
        t0 = time.perf_counter()
        dst.copy_(src)
        _sync(dev)
        best = min(best, time.perf_counter() - t0)
    return 2 * 4 * n / best


def matmul_rate(repeats: int = 5, device: str = "cpu", scale: float = 1.0) -> Row:
    """FLOP/s of float32 ``torch.mm``: a square GEMM and the VR network's thin shape
    ``[rows, 64] @ [64, 64]``; ``peak`` is the better of the two (best of ``repeats``)."""
    dev = torch.device(device)
    out: Row = {}
    side = max(int(1024 * scale), 64)
    rows = max(int(2**18 * scale), 1024)
    for name, (m, k, n) in {"square": (side, side, side), "thin": (rows, 64, 64)}.items():
        a, b = torch.rand(m, k, device=dev), torch.rand(k, n, device=dev)
        best = math.inf
        for _ in range(repeats + 1):
            _sync(dev)
            t0 = time.perf_counter()
            torch.mm(a, b)
            _sync(dev)
            best = min(best, time.perf_counter() - t0)
        out[name] = 2.0 * m * k * n / best
    out["peak"] = max(out["square"], out["thin"])
    return out


# ---------------------------------------------------------------------- the baselines
class ScaledDeepMaxEntIRL(DeepMaxEntIRL):
    """Deep MaxEnt IRL with a fixed temperature on its reward: ``r(s) = scale * MLP(phi(s))``.

    MaxEnt's soft policy has temperature 1 (``pi = exp(Q - V)``), while the demonstrator
    acts by ``softmax(beta Q*)``; to match it the network must output a reward about
    ``beta`` times the true one. ``scale = beta`` puts that factor outside the network, so
    its initial output scale and Adam's step sizes suit the problem; ``scale = 1`` leaves
    the network to learn it. Everything else is ``DeepMaxEntIRL``.
    """

    def __init__(self, mdp: TabularMDP, *, scale: float = 1.0, **kwargs: Any) -> None:
        super().__init__(mdp, **kwargs)
        self.scale = float(scale)

    def reward(self, states: Any = None) -> torch.Tensor:
        return self.scale * super().reward(states)


ScaledDeepMaxEnt = ScaledDeepMaxEntIRL


def least_squares_ceiling(grid: ObjectGrid) -> float:
    """Pearson of the best linear reward: least squares of the true reward on the
    (distance) features with an intercept. Linear MaxEnt cannot exceed it."""
    phi = grid.mdp.features[: grid.mdp.n_states].double().cpu().numpy()
    x = np.column_stack([phi, np.ones(len(phi))])
    y = grid.reward.numpy()
    coef, *_ = np.linalg.lstsq(x, y, rcond=None)
    return pearson(x @ coef, y)


# ------------------------------------------------------------------------------ traces
@dataclass
class Trace:
    """Pearson against fit-only wall time: ``steps [T]``, ``seconds [T]``, ``pearson [T]``."""

    steps: list[int] = field(default_factory=list)
    seconds: list[float] = field(default_factory=list)
    pearson: list[float] = field(default_factory=list)

    def first_time(self, level: float) -> float | None:
        """Fit seconds when Pearson first reaches ``level`` (None if never)."""
        for t, p in zip(self.seconds, self.pearson, strict=True):
            if p is not None and p >= level:
                return t
        return None

    def first_step(self, level: float) -> int | None:
        """Step at which Pearson first reaches ``level`` (None if never)."""
        for s, p in zip(self.steps, self.pearson, strict=True):
            if p is not None and p >= level:
                return s
        return None

    def best(self) -> tuple[float, float, int]:
        """``(best Pearson, fit seconds when first reached, step)``."""
        i = int(np.nanargmax(np.array(self.pearson, dtype=float)))
        return self.pearson[i], self.seconds[i], self.steps[i]

    def as_dict(self) -> Row:
        return asdict(self)


class _Tracer:
    """An ``eval_fn`` + ``callback`` pair that records Pearson and subtracts its own time.

    The fits stamp ``row["seconds"]`` before calling ``eval_fn`` and ``callback``, so the
    fit-only time of row ``i`` is its stamp minus the time spent in rows ``< i``.
    """

    def __init__(self, true_r: torch.Tensor, on_row: Callable[[Row], None] | None = None):
        self.true_r = true_r
        self.on_row = on_row
        self.trace = Trace()
        self.overhead = 0.0
        self._t_eval = 0.0

    def eval_fn(self, model: Any) -> Row:
        t0 = time.perf_counter()
        p = pearson(model.reward(), self.true_r)
        self._t_eval = time.perf_counter() - t0
        return {"pearson": p}

    def callback(self, row: Row) -> None:
        t0 = time.perf_counter()
        self.trace.steps.append(int(row["step"]))
        self.trace.seconds.append(float(row["seconds"]) - self.overhead)
        self.trace.pearson.append(row.get("pearson"))
        if self.on_row is not None:
            self.on_row(row)
        self.overhead += self._t_eval + (time.perf_counter() - t0)


def _step_seconds(history: list[Row]) -> float:
    """Median seconds per step from per-step history stamps (first step skipped)."""
    rows = [(h["step"], h["seconds"]) for h in history]
    diffs = [
        (t1 - t0) / (s1 - s0) for (s0, t0), (s1, t1) in itertools.pairwise(rows[1:]) if s1 > s0
    ]
    if not diffs:
        diffs = [(t1 - t0) / max(s1 - s0, 1) for (s0, t0), (s1, t1) in itertools.pairwise(rows)]
    return float(np.median(diffs)) if diffs else math.nan


def _evd(grid: ObjectGrid, reward: torch.Tensor) -> float:
    """Expected value difference (vrirl.metrics), with the optimal value read once from
    the grid: ``mean_s V*(s) - V^{greedy(r)}(s)`` under the true reward."""
    mdp = grid.mdp
    _, q_rec = value_iteration(mdp, reward.detach().double().cpu())
    v_pi = policy_evaluation(mdp, grid.reward, greedy_policy(q_rec))
    return float((grid.v - v_pi).mean())


def _demos(cfg: BenchConfig) -> tuple[ObjectGrid, torch.Tensor, torch.Tensor]:
    grid = ObjectGrid(cfg.dims, cfg.size, cfg.n_objects, 0.0, cfg.decay, cfg.gamma, cfg.seed)
    states, actions = grid.sample_demos(cfg.trajectories, cfg.length, cfg.beta, seed=cfg.seed)
    return grid, states, actions


# ---------------------------------------------------------------------------- compare
Fit = tuple[Row, torch.Tensor, Trace]


def _fit_vr(
    cfg: BenchConfig,
    grid: ObjectGrid,
    states: torch.Tensor,
    actions: torch.Tensor,
    lr: float | None,
    on_row: Callable[[Row], None] | None,
) -> Fit:
    """VR-IRL traced at every step: ``fit_irl`` full batch, no hold-out, ``cfg.vr_steps``."""
    model = VRModel(grid.mdp, hidden=cfg.vr_hidden, device=cfg.device, seed=cfg.seed)
    tracer = _Tracer(grid.reward.to(model.device), on_row)
    kwargs = {} if lr is None else {"lr": lr}
    with PeakMemory() as mem:
        t0 = time.perf_counter()
        fit_irl(
            model,
            states,
            actions,
            beta=cfg.beta,
            steps=cfg.vr_steps,
            holdout=0.0,
            eval_fn=tracer.eval_fn,
            eval_every=1,
            seed=cfg.seed,
            callback=tracer.callback,
            **kwargs,
        )
        call_seconds = time.perf_counter() - t0
    with torch.no_grad():
        r = model.reward().detach().cpu()
    config = {
        "hidden": list(cfg.vr_hidden),
        "lr": "default (1e-2)" if lr is None else lr,
        "steps": cfg.vr_steps,
    }
    row: Row = {
        "method": "VR-IRL",
        "config": config,
        "fit_call_seconds": call_seconds - tracer.overhead,
        **mem.as_dict(),
    }
    return row, r, tracer.trace


def _maxent_model(cfg: BenchConfig, grid: ObjectGrid, deep: bool, scale: float) -> MaxEntIRL:
    if deep:
        return ScaledDeepMaxEntIRL(
            grid.mdp, hidden=cfg.deep_hidden, scale=scale, device=cfg.device, seed=cfg.seed
        )
    return MaxEntIRL(grid.mdp, device=cfg.device, seed=cfg.seed)


def _fit_maxent(
    cfg: BenchConfig,
    grid: ObjectGrid,
    states: torch.Tensor,
    actions: torch.Tensor,
    deep: bool,
    lr: float,
    scale: float,
    on_row: Callable[[Row], None] | None,
) -> Fit:
    """(Deep) MaxEnt IRL traced at every step through ``fit_maxent`` (Adam)."""
    model = _maxent_model(cfg, grid, deep, scale)
    tracer = _Tracer(grid.reward.to(model.device), on_row)
    steps = cfg.deep_steps if deep else cfg.linear_steps
    with PeakMemory() as mem:
        t0 = time.perf_counter()
        fit_maxent(
            model,
            states,
            actions,
            steps=steps,
            lr=lr,
            eval_fn=tracer.eval_fn,
            eval_every=1,
            callback=tracer.callback,
            seed=cfg.seed,
        )
        call_seconds = time.perf_counter() - t0
    with torch.no_grad():
        r = model.reward().detach().cpu()
    config: Row = {"lr": lr, "scale": scale if deep else "learned (linear w)", "steps": steps}
    if deep:
        config["hidden"] = list(cfg.deep_hidden)
    row: Row = {
        "method": "Deep MaxEnt IRL" if deep else "MaxEnt IRL",
        "config": config,
        "fit_call_seconds": call_seconds - tracer.overhead,
        **mem.as_dict(),
    }
    return row, r, tracer.trace


def _summarise(row: Row, trace: Trace, target: float) -> Row:
    """Add the trace's figures to ``row``: best Pearson (when, at which step), final
    Pearson, time and step to ``target``, and the traced seconds per step."""
    best, t_best, s_best = trace.best()
    row.update(
        {
            "best_pearson": best,
            "seconds_to_best": t_best,
            "step_of_best": s_best,
            "final_pearson": trace.pearson[-1],
            "seconds_to_target": trace.first_time(target),
            "steps_to_target": trace.first_step(target),
            "target": target,
            "traced_seconds_per_step": trace.seconds[-1] / max(trace.steps[-1], 1),
        }
    )
    return row


def _tune(
    runs: Sequence[Callable[[], Fit]], target: float, stage: Stage, labels: Sequence[str]
) -> tuple[Fit, list[Row], list[Fit]]:
    """Run every configuration; keep the one with the highest Pearson ever reached.

    Returns ``(best fit, table of every configuration, every fit)``.
    """
    fits: list[Fit] = []
    for run, label in zip(runs, labels, strict=True):
        stage(label)
        row, r, trace = run()
        _summarise(row, trace, target)
        fits.append((row, r, trace))
    table = [{k: v for k, v in f[0].items() if k != "trace"} for f in fits]
    best = max(fits, key=lambda f: f[0]["best_pearson"])
    return best, table, fits


def _probe_costs(
    cfg: BenchConfig,
    grid: ObjectGrid,
    states: torch.Tensor,
    actions: torch.Tensor,
    chosen: dict[str, Row],
    rounds: int = 3,
) -> dict[str, float]:
    """Seconds per gradient step of each chosen configuration, without evaluations.

    The three methods are timed in turn, ``rounds`` times over, so that a change in the
    machine's load touches all of them alike; each figure is the median over rounds of
    the median per-step time of a short fit (its first step skipped).
    """
    n_vr = max(3, min(2 * cfg.timing_steps, cfg.vr_steps))
    n_me = max(3, min(cfg.timing_steps, cfg.deep_steps))
    samples: dict[str, list[float]] = {k: [] for k in chosen}
    for _ in range(rounds):
        for key, row in chosen.items():
            c = row["config"]
            if key == "vr":
                model = VRModel(grid.mdp, hidden=cfg.vr_hidden, device=cfg.device, seed=cfg.seed)
                kw = {} if isinstance(c["lr"], str) else {"lr": c["lr"]}
                res = fit_irl(
                    model,
                    states,
                    actions,
                    beta=cfg.beta,
                    steps=n_vr,
                    holdout=0.0,
                    eval_every=1,
                    seed=cfg.seed,
                    **kw,
                )
            else:
                deep = key == "deep_maxent"
                model = _maxent_model(cfg, grid, deep, c["scale"] if deep else 1.0)
                res = fit_maxent(model, states, actions, steps=n_me, lr=c["lr"], eval_every=1)
            samples[key].append(_step_seconds(res.history))
    return {k: float(np.median(v)) for k, v in samples.items()}


def _speedup(vr: Fit, deep: Fit, cost: dict[str, float]) -> Row:
    """VR's time to Deep MaxEnt's best Pearson against Deep MaxEnt's own, measured on the
    traces and modelled as steps x (probed seconds per step)."""
    vr_tr, deep_tr = vr[2], deep[2]
    deep_best, _, deep_s = deep_tr.best()
    out: Row = {
        "deep_best_pearson": deep_best,
        "deep_step_of_best": deep_s,
        "step_cost_ratio": cost["deep_maxent"] / cost["vr"],
    }
    for name, level in (("best", deep_best), ("99", 0.99 * deep_best)):
        d_t, v_t = deep_tr.first_time(level), vr_tr.first_time(level)
        d_s, v_s = deep_tr.first_step(level), vr_tr.first_step(level)
        out[f"level_{name}"] = level
        out[f"deep_seconds_to_{name}"] = d_t
        out[f"vr_seconds_to_{name}"] = v_t
        out[f"deep_steps_to_{name}"] = d_s
        out[f"vr_steps_to_{name}"] = v_s
        out[f"ratio_to_{name}"] = d_t / v_t if (d_t is not None and v_t) else None
        out[f"modelled_ratio_to_{name}"] = (
            (d_s * cost["deep_maxent"]) / (v_s * cost["vr"]) if (d_s and v_s) else None
        )
    out["ratio_to_deep_best"] = out["ratio_to_best"]
    return out


def compare(
    cfg: BenchConfig, on_stage: Stage | None = None, on_row: Callable[[Row], None] | None = None
) -> Row:
    """VR-IRL vs MaxEnt vs Deep MaxEnt on one grid and one set of demonstrations.

    Every configuration of every method (``vr_lrs``; ``deep_lrs`` x ``scales()``;
    ``linear_lrs``) is fitted in turn and traced at every step; each method is represented
    by its configuration with the highest Pearson ever reached (an oracle choice that
    favours the baselines, whose Pearson peaks and then falls).

    Returns a dict with ``grid`` (sizes, the least-squares ceiling of a linear reward),
    ``methods`` (per chosen configuration: probed seconds per step, fit seconds to the
    target and to the best Pearson, best and final Pearson, EVD, peak RSS, the trace),
    ``tuning`` (every configuration tried) and ``speedup`` (VR's time to Deep MaxEnt's
    best Pearson against Deep MaxEnt's own; also for VR at its default learning rate).
    """
    stage = on_stage or (lambda _t: None)
    stage("compare: grid, value iteration, demonstrations")
    t0 = time.perf_counter()
    grid, states, actions = _demos(cfg)
    _ = grid.v  # value iteration once, outside every timed fit
    info: Row = {
        "dims": cfg.dims,
        "size": cfg.size,
        "n_objects": cfg.n_objects,
        "decay": cfg.decay,
        "gamma": cfg.gamma,
        "n_states": grid.mdp.n_states,
        "n_actions": grid.mdp.n_actions,
        "trajectories": cfg.trajectories,
        "length": cfg.length,
        "beta": cfg.beta,
        "setup_seconds": time.perf_counter() - t0,
        "least_squares_linear_pearson": least_squares_ceiling(grid),
    }

    def vr_run(lr: float | None) -> Callable[[], Fit]:
        return lambda: _fit_vr(cfg, grid, states, actions, lr, on_row)

    def me_run(deep: bool, lr: float, scale: float) -> Callable[[], Fit]:
        return lambda: _fit_maxent(cfg, grid, states, actions, deep, lr, scale, on_row)

    vr_lrs = list(cfg.vr_lrs)
    vr_runs = [vr_run(lr) for lr in vr_lrs]
    vr_labels = [f"compare: VR-IRL lr {'default' if lr is None else f'{lr:g}'}" for lr in vr_lrs]
    deep_grid = [(lr, sc) for sc in cfg.scales() for lr in cfg.deep_lrs]
    fits: dict[str, Fit] = {}
    tuning: dict[str, list[Row]] = {}
    fits["vr"], tuning["vr"], vr_fits = _tune(vr_runs, cfg.target, stage, vr_labels)
    # The default-rate run, for the speed-up at fit_irl's own settings.
    vr_default = vr_fits[vr_lrs.index(None)] if None in vr_lrs and len(vr_lrs) > 1 else None
    fits["deep_maxent"], tuning["deep_maxent"], _ = _tune(
        [me_run(True, lr, sc) for lr, sc in deep_grid],
        cfg.target,
        stage,
        [f"compare: Deep MaxEnt lr {lr:g} scale {sc:g}" for lr, sc in deep_grid],
    )
    fits["maxent"], tuning["maxent"], _ = _tune(
        [me_run(False, lr, 1.0) for lr in cfg.linear_lrs],
        cfg.target,
        stage,
        [f"compare: MaxEnt lr {lr:g}" for lr in cfg.linear_lrs],
    )
    stage("compare: seconds per step, interleaved")
    chosen = {k: f[0] for k, f in fits.items()}
    cost = _probe_costs(cfg, grid, states, actions, chosen)
    methods: dict[str, Row] = {}
    for key, (row, r, trace) in fits.items():
        row["seconds_per_step"] = cost[key]
        row["trace"] = trace.as_dict()
        if cfg.evd:
            stage(f"compare: expected value difference ({row['method']})")
            row["evd"] = _evd(grid, r)
        methods[key] = row
    speedup = _speedup(fits["vr"], fits["deep_maxent"], cost)
    if vr_default is not None:
        default = _speedup(vr_default, fits["deep_maxent"], cost)
        speedup["vr_default_lr"] = {
            k: default[k]
            for k in (
                "vr_seconds_to_best",
                "vr_steps_to_best",
                "ratio_to_best",
                "ratio_to_99",
                "modelled_ratio_to_best",
                "modelled_ratio_to_99",
            )
        }
    return {"grid": info, "methods": methods, "tuning": tuning, "speedup": speedup}


# ----------------------------------------------------------------------------- scaling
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
    return _step_seconds(result.history)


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
        _trim()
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


# ----------------------------------------------------------------------------- million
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
    on_stage: Stage | None = None,
) -> Row:
    """A 10^6-state tabular IRL: ``dims``-D grid of ``side`` cells, decay ``0.2 * side``.

    Builds the grid, solves it once by value iteration (to draw Boltzmann demonstrations),
    then fits ``fit_irl`` (full batch, no hold-out) until the Pearson correlation reaches
    ``target`` or ``budget_seconds`` of fitting pass. Reports fit seconds (evaluations
    subtracted), peak RSS of the process and of the fit alone.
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
    model = VRModel(grid.mdp, hidden=hidden, device="cpu", seed=seed)
    true_r = grid.reward
    tracer = _Tracer(true_r)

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
    """``million(**kwargs)`` in a fresh (spawned) process, so its peak RSS is its own."""
    import multiprocessing

    ctx = multiprocessing.get_context("spawn")
    with ctx.Pool(1) as pool:
        return pool.apply(million, kwds=kwargs)


# ------------------------------------------------------------------------------ report
def _load(load: Any) -> str:
    return "n/a" if not load else "/".join(f"{x:.1f}" for x in load)


def _fmt(x: Any, digits: int = 3) -> str:
    if x is None:
        return "never"
    if isinstance(x, float):
        return f"{x:.{digits}g}" if abs(x) < 1e4 else f"{x:.3e}"
    return str(x)


def _ratio_line(sp: Row, name: str, what: str) -> str:
    return (
        f"- to {what} ({sp[f'level_{name}']:.4f}): Deep MaxEnt "
        f"{_fmt(sp[f'deep_seconds_to_{name}'])} s "
        f"(step {_fmt(sp[f'deep_steps_to_{name}'])}), VR-IRL {_fmt(sp[f'vr_seconds_to_{name}'])} s "
        f"(step {_fmt(sp[f'vr_steps_to_{name}'])}): **{_fmt(sp[f'ratio_to_{name}'])}x** measured, "
        f"{_fmt(sp[f'modelled_ratio_to_{name}'])}x as steps x probed s/step"
    )


def _compare_md(cmp_: Row) -> list[str]:
    g = cmp_["grid"]
    target = cmp_["methods"]["vr"]["target"]
    lines = [
        "## Time to accuracy",
        "",
        f"{g['dims']}-D grid of {g['size']} cells ({g['n_states']} states, {g['n_actions']} "
        f"actions), {g['n_objects']} objects, {g['trajectories']} trajectories of length "
        f"{g['length']}, beta {g['beta']:g}; all methods on the same demonstrations, one after "
        "the other in one process. Fit seconds exclude the per-step evaluations; s / step is "
        "the median of short fits of the three methods timed in turn. Each method is its "
        "best configuration (highest Pearson ever reached) of the tuning table below.",
        "",
        f"| method | configuration | s / step | s to Pearson {target:g} (step) "
        "| best Pearson (s, step) | final Pearson | EVD | peak RSS MiB (+ during fit) |",
        "|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    for row in cmp_["methods"].values():
        conf = ", ".join(f"{k} {v}" for k, v in row["config"].items())
        lines.append(
            f"| {row['method']} | {conf} | {_fmt(row['seconds_per_step'])} "
            f"| {_fmt(row['seconds_to_target'])} ({_fmt(row['steps_to_target'])}) "
            f"| {row['best_pearson']:.4f} ({_fmt(row['seconds_to_best'])} s, "
            f"{row['step_of_best']}) | {row['final_pearson']:.4f} | {_fmt(row.get('evd'))} "
            f"| {row['peak_rss_mib']:.0f} (+{row['peak_extra_mib']:.0f}) |"
        )
    sp = cmp_["speedup"]
    lines += [
        "",
        f"Least-squares linear reward on the features: Pearson "
        f"{g['least_squares_linear_pearson']:.4f} (the ceiling of linear MaxEnt).",
        "",
        f"Deep MaxEnt IRL's best Pearson is {sp['deep_best_pearson']:.4f}; a Deep MaxEnt step "
        f"costs {_fmt(sp['step_cost_ratio'])}x a VR step.",
        "",
        _ratio_line(sp, "best", "Deep MaxEnt's best Pearson"),
        _ratio_line(sp, "99", "99% of it"),
    ]
    d = sp.get("vr_default_lr")
    if d:
        lines.append(
            f"- VR-IRL at fit_irl's default learning rate: {_fmt(d['ratio_to_best'])}x "
            f"(modelled {_fmt(d['modelled_ratio_to_best'])}x) to the best, "
            f"{_fmt(d['ratio_to_99'])}x (modelled {_fmt(d['modelled_ratio_to_99'])}x) to 99%"
        )
    lines += [
        "",
        "### Tuning (every configuration tried)",
        "",
        "| method | lr | reward scale | best Pearson | at s (step) | final Pearson "
        f"| s to {target:g} | traced s / step |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for key in ("vr", "deep_maxent", "maxent"):
        for row in cmp_["tuning"].get(key, []):
            c = row["config"]
            lr = c["lr"] if isinstance(c["lr"], str) else f"{c['lr']:g}"
            lines.append(
                f"| {row['method']} | {lr} | {c.get('scale', '-')} "
                f"| {row['best_pearson']:.4f} | {_fmt(row['seconds_to_best'])} "
                f"({row['step_of_best']}) | {row['final_pearson']:.4f} "
                f"| {_fmt(row['seconds_to_target'])} | {_fmt(row['traced_seconds_per_step'])} |"
            )
    lines.append("")
    return lines


def markdown_report(results: Row) -> str:
    """The benchmark's tables as GitHub markdown."""
    lines: list[str] = ["# vrirl bench", ""]
    m = results.get("machine", {})
    lines.append(
        f"torch {m.get('torch')}, {m.get('threads')} thread(s), {m.get('cpu_count')} "
        f"CPUs, load average at start {_load(m.get('loadavg'))}, at end "
        f"{_load(m.get('loadavg_end'))} (the machine was shared with other jobs)."
    )
    lines.append("")
    cmp_ = results.get("compare")
    if cmp_:
        lines += _compare_md(cmp_)
    sc = results.get("scaling")
    if sc:
        lines += [
            "## Seconds per VR step",
            "",
            "| series | dims | side | S | A | S*A*K | s / step |",
            "|---|---:|---:|---:|---:|---:|---:|",
        ]
        for name in ("states", "actions"):
            for r in sc[name]:
                lines.append(
                    f"| {name} | {r['dims']} | {r['size']} | {r['n_states']} "
                    f"| {r['n_actions']} | {r['sak']} | {_fmt(r['seconds_per_step'])} |"
                )
        lines += [
            "",
            f"Fitted exponent of s/step in S*A*K: states series "
            f"{sc['exponent_states']:.3f}, actions series {sc['exponent_actions']:.3f}, "
            f"all points {sc['exponent_all']:.3f}; states series from 10^4 states: "
            f"{_fmt(sc['exponent_states_ge_1e4'])}. Slopes between neighbouring points: "
            f"states {[round(x, 2) for x in sc['local_exponents_states']]}, actions "
            f"{[round(x, 2) for x in sc['local_exponents_actions']]}.",
            "",
        ]
    rf = results.get("roofline")
    if rf:
        mm = rf["matmul_flops_per_second"]
        lines += [
            "## Roofline",
            "",
            "Each pass of a step (``vr_step_ops``) at max(FLOPs / matmul rate, bytes / copy "
            "bandwidth), summed; the matmul rate is the better of the two shapes measured.",
            "",
            f"Copy bandwidth {rf['copy_bytes_per_second'] / 1e9:.2f} GB/s; matmul "
            f"{mm['square'] / 1e9:.1f} GFLOP/s (square), {mm['thin'] / 1e9:.1f} GFLOP/s "
            f"([rows, 64] @ [64, 64]); network {tuple(rf['hidden'])}.",
            "",
            "| dims | side | S | A | GFLOP | MB | roofline s | measured s | measured / roofline "
            "| roofline s at the thin-GEMM rate |",
            "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
        ]
        for r in rf["points"]:
            lines.append(
                f"| {r['dims']} | {r['size']} | {r['n_states']} | {r['n_actions']} "
                f"| {r['flops'] / 1e9:.3g} | {r['bytes'] / 1e6:.4g} "
                f"| {_fmt(r['roofline_seconds'])} | {_fmt(r['measured_seconds'])} "
                f"| {r['ratio']:.2f} | {_fmt(r.get('roofline_thin_seconds'))} |"
            )
        lines.append("")
    mi = results.get("million")
    if mi:
        lines += [
            "## Tabular IRL at scale",
            "",
            f"{mi['dims']}-D grid of {mi['size']} cells ({mi['n_states']} states, "
            f"{mi['n_actions']} actions), {mi['trajectories']} trajectories of length "
            f"{mi['length']}, network {tuple(mi['hidden'])}, {mi['threads']} thread(s).",
            "",
            "| setup s | s / step | s to Pearson "
            f"{mi['target']:g} (step) | best Pearson | peak RSS MiB (process / fit) |",
            "|---:|---:|---:|---:|---:|",
            f"| {mi['setup_seconds']:.0f} | {_fmt(mi['seconds_per_step'])} "
            f"| {_fmt(mi['seconds_to_target'])} ({_fmt(mi['steps_to_target'])}) "
            f"| {mi['best_pearson']:.4f} | {mi['process_peak_rss_mib']:.0f} / "
            f"{mi['fit_peak_rss_mib']:.0f} |",
            "",
        ]
    return "\n".join(lines)


@contextlib.contextmanager
def _threads(n: int | None) -> Iterator[None]:
    old = torch.get_num_threads()
    if n:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(old)


def run_bench(
    cfg: BenchConfig,
    parts: Sequence[str] = ("compare", "scaling", "roofline"),
    on_stage: Stage | None = None,
    on_row: Callable[[Row], None] | None = None,
) -> Row:
    """Run the chosen parts and return ``{"machine", "config", part: result, ...}``."""
    results: Row = {"machine": machine_info(), "config": asdict(cfg)}
    t0 = time.perf_counter()
    if "compare" in parts:
        results["compare"] = compare(cfg, on_stage, on_row)
    if "scaling" in parts or "roofline" in parts:
        results["scaling"] = scaling(cfg, on_stage)
    if "roofline" in parts:
        pts = results["scaling"]["states"] + results["scaling"]["actions"]
        results["roofline"] = roofline(cfg, pts, on_stage)
    results["machine"]["loadavg_end"] = machine_info()["loadavg"]
    results["total_seconds"] = time.perf_counter() - t0
    return results
