"""Running a sweep: every configuration on every seed's grid, from the same start
(``run_sweeps``), and the curves and per-configuration rows it measured (``SweepResult``).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import torch

from vrirl.envs.grid import ObjectGrid
from vrirl.experiments.sweep.config import Row, SweepConfig, configurations, n_parameters
from vrirl.fit import fit_irl, fit_rl
from vrirl.fit.sgd import SGD_LR, sgd_irl, sgd_rl
from vrirl.metrics import pearson, q_error
from vrirl.result import FitResult
from vrirl.vr import VRModel


@dataclass
class SweepResult:
    """What ``run_sweep`` measured.

    Attributes:
        metric: ``"pearson"`` (IRL) or ``"q_error"`` (RL).
        steps: int ``[T]`` gradient iterations of the recorded points.
        curves: ``label -> float [n_seeds, T]`` the metric at those points (nan if absent).
        rows: one summary dict per configuration (see ``summarise``).
        seconds: ``label -> [n_seeds]`` fit wall time (evaluation included).
        seeds: the seeds used.
        finals: ``label -> float [n_seeds]`` the metric of each seed's fitted model (after
            an early stop, the best held-out step's); empty where not recorded.
    """

    metric: str
    steps: np.ndarray
    curves: dict[str, np.ndarray]
    rows: list[Row]
    seconds: dict[str, list[float]]
    seeds: list[int]
    finals: dict[str, np.ndarray] = field(default_factory=dict)

    def plotted_curves(self) -> dict[str, np.ndarray]:
        """``curves`` as the figures draw them, every seed at every step: a gap between a
        fit's recorded points (a step another fit recorded) holds its last value, and
        after its last point (an early stop) it is its fitted model's metric (``finals``).
        A mean over seeds then stays over all of them, where averaging the fits still
        running jumped at each stop. The curves saved in ``metrics.json`` keep their
        gaps."""
        out = {}
        for label, curves in self.curves.items():
            filled = np.array(curves, dtype=float, copy=True)
            final = self.finals.get(label)
            for i, c in enumerate(filled):
                seen = np.flatnonzero(~np.isnan(c))
                if not seen.size:
                    continue
                last = seen[-1]
                if final is not None and last + 1 < c.size:
                    c[last + 1 :] = final[i]
                for j in range(seen[0] + 1, last + 1):
                    if np.isnan(c[j]):
                        c[j] = c[j - 1]
            out[label] = filled
        return out

    def metrics(self, cfg: SweepConfig, total_seconds: float) -> Row:
        """A JSON-ready summary (configuration, per-configuration table, curves)."""
        return {
            "mode": cfg.mode,
            "vary": cfg.vary,
            "optimizer": cfg.optimizer,
            "metric": self.metric,
            "seeds": self.seeds,
            "steps": self.steps.tolist(),
            "table": self.rows,
            "curves": {k: v.tolist() for k, v in self.curves.items()},
            # The end of each seed's drawn curve after an early stop (plotted_curves), so
            # that the figure can be redrawn from the report.
            "finals": {k: np.asarray(v).tolist() for k, v in self.finals.items()},
            "config": asdict(cfg),
            "total_seconds": total_seconds,
        }


def _threshold(metric: str) -> float:
    return 0.9 if metric == "pearson" else 0.1


def _first_reaching(steps: np.ndarray, curve: np.ndarray, metric: str) -> float:
    """First recorded step at which the metric reaches its threshold (nan if never)."""
    thr = _threshold(metric)
    hit = curve >= thr if metric == "pearson" else curve <= thr
    return float(steps[np.argmax(hit)]) if hit.any() else math.nan


def summarise(
    label: str,
    hidden: tuple[int, ...],
    n_in: int,
    steps: np.ndarray,
    curves: np.ndarray,
    seconds: list[float],
    metric: str,
    n_steps: int,
    final: np.ndarray | None = None,
    iterations: Sequence[int] | None = None,
) -> Row:
    """One table row: final and best metric (mean and population std, ddof 0, over
    seeds; the sample std is sqrt(n / (n - 1)) times it, 1.22 at 3 seeds), iterations to the
    threshold (Pearson 0.9 / Q error 0.1; median over seeds that reach it), seconds per
    iteration (fit wall time over iterations, the curve's evaluations included).

    ``final`` is the metric of each seed's fitted model (default: the last curve point);
    ``iterations`` the iterations each seed ran (default ``n_steps``): they differ from
    those where a fit stops early and keeps its best held-out step. ``undefined_seeds``
    counts the seeds whose final metric is undefined (NaN: Pearson of a constant reward,
    as from a network so deep that f no longer varies); the means are over the others,
    and null when no seed has one.
    """
    final = curves[:, -1] if final is None else np.asarray(final, dtype=float)
    runs = np.full(len(seconds), n_steps) if iterations is None else np.asarray(iterations)
    pick = np.nanmax if metric == "pearson" else np.nanmin
    best = np.array([_finite(pick, c) for c in curves])
    reach = np.array([_first_reaching(steps, c, metric) for c in curves])
    hit = reach[np.isfinite(reach)]
    return {
        "label": label,
        "hidden": list(hidden),
        "layers": len(hidden) + 2,
        "parameters": n_parameters(n_in, hidden),
        "final_mean": _finite(np.nanmean, final),
        "final_std": _finite(np.nanstd, final),
        "best_mean": _finite(np.nanmean, best),
        "threshold": _threshold(metric),
        "steps_to_threshold": float(np.median(hit)) if hit.size else None,
        "seeds_reaching": int(hit.size),
        "seconds_per_step": float(np.mean(np.asarray(seconds) / np.maximum(runs, 1))),
        "iterations_mean": float(np.mean(runs)),
        "undefined_seeds": int(np.isnan(final).sum()),
    }


def _finite(stat: Callable[[np.ndarray], Any], x: Any) -> float:
    """``stat`` (``np.nanmean``, ...) over the defined values of ``x``; NaN, without numpy's
    warning, where none is (a network so deep that f is constant has no Pearson r)."""
    x = np.asarray(x, dtype=float)
    return float(stat(x)) if (~np.isnan(x)).any() else math.nan


def _curve(history: list[Row], steps: np.ndarray, metric: str) -> np.ndarray:
    at = {int(h["step"]): h.get(metric) for h in history}
    return np.array([np.nan if at.get(int(s)) is None else float(at[int(s)]) for s in steps])


def _fit(
    cfg: SweepConfig,
    model: VRModel,
    rewards: torch.Tensor,
    demos: tuple[Any, Any] | None,
    eval_fn: Callable[[VRModel], Row],
    callback: Callable[[Row], None],
    seed: int,
) -> FitResult:
    """One configuration's fit, by ``cfg``'s optimiser; its history starts at step 0."""
    common: dict[str, Any] = dict(eval_fn=eval_fn, seed=seed, callback=callback)
    if cfg.fit_defaults:
        steps = cfg.fit_steps()
        own = {"steps": steps, "lr": cfg.lr, "eval_every": cfg.eval_every}
        if cfg.mode == "rl":
            own["precondition"] = cfg.precondition
        common.update({name: value for name, value in own.items() if value is not None})
    else:
        lr = cfg.lr if cfg.lr is not None else (SGD_LR if cfg.optimizer == "sgd" else None)
        common.update(steps=cfg.resolved_steps(), eval_every=cfg.resolved_eval_every())
        if lr is not None:
            common["lr"] = lr
    if cfg.mode == "irl":
        assert demos is not None
        if cfg.optimizer == "sgd":
            return sgd_irl(model, *demos, beta=cfg.beta, batch_size=cfg.batch_size, **common)
        if not cfg.fit_defaults:
            common["holdout"] = 0.0
        return fit_irl(model, *demos, beta=cfg.beta, **common)
    k = "anneal" if cfg.k is None else cfg.k  # the gradient fits' level
    if cfg.optimizer == "sgd":
        return sgd_rl(model, rewards, k=k, batch_size=cfg.batch_size, **common)
    if cfg.precondition is not None:
        common["precondition"] = cfg.precondition
    with torch.no_grad():
        start = {"step": 0, **eval_fn(model)}
    # The sweep compares Adam's recipe with the seed's SGD: fit_rl runs Adam here.
    result = fit_rl(model, rewards, k=k, optimizer="adam", **common)
    result.history.insert(0, start)
    return result


def run_sweeps(
    cfgs: Sequence[SweepConfig],
    on_row: Callable[[int, Row], None] | None = None,
    on_stage: Callable[[str], None] | None = None,
) -> list[SweepResult]:
    """Run several sweeps of one problem on the same grids and demonstrations.

    Each seed's grid (and, for IRL, its demonstrations) is built once and every sweep's
    every configuration is fitted on it from the same start (``VRModel(seed=seed)``).

    Args:
        cfgs: the sweeps; they must agree on ``SweepConfig.problem()``.
        on_row: ``on_row(run_index, history_row)`` for progress; runs are numbered in the
            order seed, sweep, configuration (for one sweep
            ``seed_index * n_configs + config_index``).
        on_stage: ``on_stage(text)`` when a grid is built or a fit starts.

    Returns:
        One ``SweepResult`` per sweep. A fixed-iteration sweep records every curve at
        ``0, eval_every, ...``; a ``fit_defaults`` one at every step any of its fits
        recorded, nan where a fit had stopped.
    """
    if not cfgs:
        raise ValueError("cfgs: expected at least one sweep")
    for cfg in cfgs:
        cfg.validate()
    if len({cfg.problem() for cfg in cfgs}) > 1:
        raise ValueError("cfgs: the sweeps must share mode, grid, demonstrations and seeds")
    stage = on_stage or (lambda _t: None)
    first = cfgs[0]
    plans = [configurations(cfg) for cfg in cfgs]
    metric = "pearson" if first.mode == "irl" else "q_error"
    seeds = [first.seed + i for i in range(first.seeds)]
    histories: list[dict[str, list[list[Row]]]] = [{lb: [] for lb, _ in p} for p in plans]
    finals: list[dict[str, list[float]]] = [{lb: [] for lb, _ in p} for p in plans]
    seconds: list[dict[str, list[float]]] = [{lb: [] for lb, _ in p} for p in plans]
    iterations: list[dict[str, list[int]]] = [{lb: [] for lb, _ in p} for p in plans]
    n_in = first.n_objects
    run = 0
    for seed in seeds:
        stage(f"seed {seed}: building grid")
        grid = ObjectGrid(
            first.dims, first.size, first.n_objects, 0.0, first.decay, first.gamma, seed
        )
        n_in = grid.mdp.n_features
        demos = None
        if first.mode == "irl":
            stage(f"seed {seed}: sampling demonstrations")
            demos = grid.sample_demos(first.trajectories, first.length, first.beta, seed)
        for v, (cfg, configs) in enumerate(zip(cfgs, plans, strict=True)):
            for label, hidden in configs:
                stage(f"seed {seed}: {label}" + (f" ({v + 1}/{len(cfgs)})" if v else ""))
                model = VRModel(
                    grid.mdp, hidden=hidden, activation=cfg.activation, device=cfg.device, seed=seed
                )
                ref_r, ref_q = grid.reward.to(model.device), grid.q.to(model.device)

                def eval_fn(
                    m: VRModel, ref_r: torch.Tensor = ref_r, ref_q: torch.Tensor = ref_q
                ) -> Row:
                    if metric == "pearson":
                        return {"pearson": pearson(m.reward(), ref_r)}
                    return {"q_error": q_error(m.q(), ref_q)}

                def callback(row: Row, run: int = run) -> None:
                    if on_row is not None:
                        on_row(run, row)

                result = _fit(cfg, model, ref_r, demos, eval_fn, callback, seed)
                with torch.no_grad():
                    finals[v][label].append(float(eval_fn(model)[metric]))
                histories[v][label].append(result.history)
                seconds[v][label].append(result.seconds)
                iterations[v][label].append(int(result.steps))
                run += 1
    results = []
    for v, (cfg, configs) in enumerate(zip(cfgs, plans, strict=True)):
        if cfg.fit_defaults:
            seen = {int(h["step"]) for hs in histories[v].values() for h in itertools.chain(*hs)}
            steps = np.array(sorted(seen), dtype=np.int64)
        else:
            n_steps, every = cfg.resolved_steps(), cfg.resolved_eval_every()
            steps = np.array(sorted({0, *range(every, n_steps + 1, every), n_steps}), np.int64)
        curves = {
            label: np.array([_curve(h, steps, metric) for h in histories[v][label]])
            for label, _ in configs
        }
        rows = [
            summarise(
                label,
                hidden,
                n_in,
                steps,
                curves[label],
                seconds[v][label],
                metric,
                cfg.resolved_steps(),
                final=np.array(finals[v][label]),
                iterations=iterations[v][label],
            )
            for label, hidden in configs
        ]
        fitted = {label: np.array(finals[v][label]) for label, _ in configs}
        results.append(SweepResult(metric, steps, curves, rows, seconds[v], seeds, fitted))
    return results


def run_sweep(
    cfg: SweepConfig,
    on_row: Callable[[int, Row], None] | None = None,
    on_stage: Callable[[str], None] | None = None,
) -> SweepResult:
    """Run every configuration on every seed and collect the curves.

    Args:
        cfg: the sweep.
        on_row: ``on_row(run_index, history_row)`` for progress; runs are numbered
            ``seed_index * n_configs + config_index``.
        on_stage: ``on_stage(text)`` when a grid is built or a fit starts.

    Returns:
        ``SweepResult``; every curve is recorded at the same steps ``0, eval_every, ...``
        (see ``run_sweeps`` for ``fit_defaults``).
    """
    return run_sweeps([cfg], on_row, on_stage)[0]
