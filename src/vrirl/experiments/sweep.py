"""The seed paper's network sweeps on the object grid (its Figs. 2-5).

One grid (and, for IRL, one set of demonstrations) per seed; on it, one VR function per
network configuration, fitted from the same start conditions, with the metric recorded
against gradient iterations:

- ``mode="rl"`` (Algorithm 1, Figs. 2-3): the mean relative Q error against value
  iteration, ``mean |Q - Q_VI| / mean |Q_VI|``, where ``Q`` is eq. 6 on the fitted f.
- ``mode="irl"`` (Algorithm 2, Figs. 4-5): the Pearson correlation of the recovered reward
  (eq. 8) with the true one; Pearson, because f and so r are identifiable only up to shift
  and scale.

Configurations (``VRModel(hidden=...)`` builds input -> hidden... -> 1):

- ``vary="depth"``: 3 to 8 layers counting input and output, each hidden layer ``width``
  wide: ``hidden = (width,) * (depth - 2)``.
- ``vary="width"``: the paper's shape input -> common hidden layer -> varied layer ->
  output, ``hidden = (width, w)`` for ``w`` in 10..50.

Two optimisers: ``"adam"`` runs the library's own fits (``fit_irl`` full-batch on pair
counts, ``fit_rl`` with its preconditioned direction), the faster default; ``"sgd"`` is
the paper's plain minibatch stochastic gradient descent (batches of ``batch_size = 50``
demonstrated pairs for IRL, 50 states for RL), implemented here on the model's public
``q()`` and ``f()``.
"""

from __future__ import annotations

import itertools
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch

from vrirl.backups import GeneralizedSoftmax
from vrirl.demos import as_pairs
from vrirl.envs.grid import ObjectGrid
from vrirl.fit import fit_irl, fit_rl, k_schedule
from vrirl.metrics import pearson, q_error
from vrirl.result import FitResult
from vrirl.vr import VRModel

__all__ = [
    "DEPTHS",
    "PAPER_BATCH",
    "SGD_LR",
    "WIDTHS",
    "SweepConfig",
    "SweepResult",
    "configurations",
    "depth_hidden",
    "markdown_table",
    "n_parameters",
    "quick_config",
    "run_sweep",
    "sgd_irl",
    "sgd_rl",
    "width_hidden",
]

DEPTHS: tuple[int, ...] = (3, 4, 5, 6, 7, 8)
"""Network depths of the depth sweep, counting the input and output layers."""
WIDTHS: tuple[int, ...] = (10, 20, 30, 40, 50)
"""Widths of the varied layer in the width sweep."""
PAPER_BATCH = 50
"""The seed's minibatch size for stochastic gradient descent."""
SGD_LR = 0.1
"""Step size of the ``"sgd"`` optimiser (plain SGD, no momentum, no schedule): the best of
{0.01, 0.1, 0.3} on the quick grid for both RL and IRL; pass ``lr`` to use another."""

Row = dict[str, Any]


def depth_hidden(depth: int, width: int) -> tuple[int, ...]:
    """Hidden widths of a ``depth``-layer network (input and output counted): ``depth - 2``
    layers of ``width``. ``depth = 2`` is the linear f ``()``."""
    if isinstance(depth, bool) or not isinstance(depth, int) or depth < 2:
        raise ValueError(f"depth: expected an integer >= 2 (input and output), got {depth!r}")
    if isinstance(width, bool) or not isinstance(width, int) or width < 1:
        raise ValueError(f"width: expected a positive integer, got {width!r}")
    return (width,) * (depth - 2)


def width_hidden(width: int, common: int) -> tuple[int, int]:
    """The paper's width-sweep shape: input -> ``common`` -> ``width`` -> output."""
    for name, value in (("width", width), ("common", common)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"{name}: expected a positive integer, got {value!r}")
    return (common, width)


def n_parameters(n_in: int, hidden: Sequence[int]) -> int:
    """Weights and biases of the MLP ``n_in -> hidden... -> 1``."""
    widths = [n_in, *hidden, 1]
    return sum((a + 1) * b for a, b in itertools.pairwise(widths))


@dataclass
class SweepConfig:
    """One sweep: the grid, the configurations, the optimiser and the seeds."""

    mode: str = "irl"
    """'rl' (Algorithm 1, Q error vs VI) or 'irl' (Algorithm 2, Pearson of the reward)."""
    vary: str = "depth"
    """'depth' (3..8 layers counting input and output) or 'width' (varied layer 10..50)."""
    values: tuple[int, ...] = ()
    """Depths or widths to run; () means DEPTHS or WIDTHS."""
    width: int = 10
    """Hidden width of the depth sweep, and the common hidden layer of the width sweep."""
    optimizer: str = "adam"
    """'adam': the library's fits (fast default); 'sgd': the paper's minibatch SGD."""
    steps: int | None = None
    """Gradient iterations per fit (None: 1500 IRL / 2000 RL for adam, 20000 for sgd)."""
    lr: float | None = None
    """Learning rate (None: the fit's default for adam, SGD_LR for sgd)."""
    batch_size: int = PAPER_BATCH
    """Pairs (IRL) or states (RL) per SGD update; ignored by adam (full batch)."""
    eval_every: int | None = None
    """Iterations between recorded points (None: steps / 60, at least 1)."""
    activation: str = "tanh"
    """Hidden nonlinearity."""
    k: Any = "anneal"
    """RL generalized-softmax level: a number or 'anneal' (see vrirl.fit.k_schedule)."""
    precondition: int | None = None
    """Neumann terms of fit_rl's preconditioner (RL with adam; None: fit_rl's default)."""
    dims: int = 4
    """Grid dimensions."""
    size: int = 10
    """Cells per dimension."""
    n_objects: int = 8
    """Reward-emitting objects."""
    decay: float = 2.0
    """Emission length scale, in cells."""
    gamma: float = 0.9
    """Discount factor."""
    trajectories: int = 200_000
    """Demonstrated trajectories (IRL)."""
    length: int = 10
    """Steps per trajectory (IRL)."""
    beta: float = 5.0
    """Demonstrator's inverse temperature b (IRL)."""
    seeds: int = 3
    """Seeds: each one a new grid, demonstrations and initialisation."""
    seed: int = 0
    """Base seed; the seeds are seed, seed + 1, ..."""
    device: str = "auto"
    """'auto', 'cpu' or 'cuda'."""

    def resolved_steps(self) -> int:
        """``steps`` or its default for this mode and optimiser."""
        if self.steps is not None:
            return self.steps
        if self.optimizer == "sgd":
            return 20_000
        return 1500 if self.mode == "irl" else 2000

    def resolved_eval_every(self) -> int:
        """``eval_every`` or about 60 points per curve."""
        return self.eval_every or max(1, self.resolved_steps() // 60)

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first field that is out of range."""
        if self.mode not in ("rl", "irl"):
            raise ValueError(f"mode: expected 'rl' or 'irl', got {self.mode!r}")
        if self.vary not in ("depth", "width"):
            raise ValueError(f"vary: expected 'depth' or 'width', got {self.vary!r}")
        if self.optimizer not in ("adam", "sgd"):
            raise ValueError(f"optimizer: expected 'adam' or 'sgd', got {self.optimizer!r}")
        for name in ("seeds", "batch_size", "width"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name}: expected a positive integer, got {value!r}")
        for name in ("steps", "eval_every"):
            value = getattr(self, name)
            if value is not None and (not isinstance(value, int) or value < 1):
                raise ValueError(f"{name}: expected a positive integer or None, got {value!r}")
        if self.lr is not None and not (math.isfinite(self.lr) and self.lr > 0):
            raise ValueError(f"lr: expected a finite positive learning rate, got {self.lr!r}")
        configurations(self)  # validates the values


def quick_config(**overrides: Any) -> SweepConfig:
    """A sweep that finishes in a few minutes on two cores: a 3-D grid of 8 cells (512
    states, 27 actions), 20 000 demonstrations, short fits, three seeds."""
    base: dict[str, Any] = dict(dims=3, size=8, n_objects=6, decay=1.6, trajectories=20_000)
    base.update(overrides)
    cfg = SweepConfig(**base)
    if cfg.steps is None:
        cfg.steps = 2000 if cfg.optimizer == "sgd" else (300 if cfg.mode == "irl" else 400)
    return cfg


def configurations(cfg: SweepConfig) -> list[tuple[str, tuple[int, ...]]]:
    """``[(label, hidden)]`` of the sweep, in order."""
    if cfg.vary == "depth":
        values = cfg.values or DEPTHS
        return [(f"{d} layers", depth_hidden(int(d), cfg.width)) for d in values]
    values = cfg.values or WIDTHS
    return [(f"width {w}", width_hidden(int(w), cfg.width)) for w in values]


# ------------------------------------------------------------------------ the SGD loops
def _record(
    result: FitResult,
    step: int,
    loss: float,
    t0: float,
    eval_fn: Callable[[VRModel], Row] | None,
    model: VRModel,
    callback: Callable[[Row], None] | None,
    **extra: Any,
) -> None:
    row: Row = {"step": step, "loss": loss, "seconds": time.perf_counter() - t0, **extra}
    result.record(row, model, eval_fn, callback)


def sgd_irl(
    model: VRModel,
    states: Any,
    actions: Any,
    *,
    beta: float,
    steps: int,
    lr: float = SGD_LR,
    batch_size: int = PAPER_BATCH,
    eval_fn: Callable[[VRModel], Row] | None = None,
    eval_every: int = 100,
    seed: int = 0,
    callback: Callable[[Row], None] | None = None,
) -> FitResult:
    """Algorithm 2 by plain minibatch SGD: the seed's optimiser.

    Each update draws ``batch_size`` demonstrated pairs uniformly with replacement and
    descends ``-(1/B) sum_b log softmax_a(beta Q*(s_b, .))[a_b]`` (eqs. 9, 11), with Q* from
    eq. 6 evaluated only on the batch's successors. No centring term and no schedule: the
    likelihood cannot see a constant in f, so f may drift slowly; Pearson does not either.

    Args:
        model: updated in place.
        states, actions: as ``fit_irl`` accepts them (pairs or trajectories).
        beta: the demonstrator's inverse temperature b.
        steps: updates; lr: SGD step size; batch_size: pairs per update.
        eval_fn, eval_every, seed, callback: as in ``fit_irl`` (rows at step 0, every
            ``eval_every`` and the last step).

    Returns:
        ``FitResult`` with the last step's parameters in the model.
    """
    mdp = model.mdp
    pairs = as_pairs(states, actions, mdp.n_states, mdp.n_actions)
    s_all, a_all = pairs.states.to(model.device), pairs.actions.to(model.device)
    gen = torch.Generator(device="cpu").manual_seed(seed)
    opt = torch.optim.SGD(model.parameters(), lr=lr)
    result = FitResult()
    t0 = time.perf_counter()

    def nll(s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        logp = torch.log_softmax(float(beta) * model.q(s), dim=-1)  # eq. 9
        return -logp.gather(1, a[:, None]).mean()  # eq. 11 per pair

    with torch.no_grad():
        probe = torch.randint(len(pairs), (min(len(pairs), 20_000),), generator=gen)
        loss0 = float(nll(s_all[probe], a_all[probe]))
    _record(result, 0, loss0, t0, eval_fn, model, callback)
    for step in range(1, steps + 1):
        idx = torch.randint(len(pairs), (batch_size,), generator=gen).to(model.device)
        loss = nll(s_all.index_select(0, idx), a_all.index_select(0, idx))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if step % eval_every == 0 or step == steps:
            _record(result, step, float(loss.detach()), t0, eval_fn, model, callback)
    result.steps = result.best_step = steps
    result.seconds = time.perf_counter() - t0
    return result


def sgd_rl(
    model: VRModel,
    rewards: Any,
    *,
    steps: int,
    k: Any = "anneal",
    lr: float = SGD_LR,
    batch_size: int = PAPER_BATCH,
    eval_fn: Callable[[VRModel], Row] | None = None,
    eval_every: int = 100,
    seed: int = 0,
    callback: Callable[[Row], None] | None = None,
) -> FitResult:
    """Algorithm 1 by plain minibatch SGD: the seed's optimiser.

    Each update draws ``batch_size`` states uniformly and descends the plain gradient of
    ``(1/B) sum_b (R(s_b) - r(s_b))^2`` with ``r = f - gamma GeneralizedSoftmax(k)(Q*)``
    (eq. 8 with a differentiable backup; Q* from eq. 6), the level ``k`` following
    ``vrirl.fit.k_schedule`` over training progress. Unlike ``fit_rl`` there is no
    preconditioning: this is the gradient the seed follows.

    Args:
        model: updated in place. rewards: observed ``R(s)`` ``[S]``.
        steps, k, lr, batch_size, eval_fn, eval_every, seed, callback: as in ``sgd_irl``
            and ``fit_rl``.

    Returns:
        ``FitResult`` whose rows also carry ``k`` (inf for the hard max).
    """
    mdp = model.mdp
    r_obs = torch.as_tensor(rewards, dtype=torch.float32).to(model.device).reshape(-1)
    if r_obs.numel() != mdp.n_states:
        raise ValueError(f"rewards: expected S={mdp.n_states} values, got {r_obs.numel()}")
    schedule = k_schedule(k)
    gen = torch.Generator(device="cpu").manual_seed(seed)
    opt = torch.optim.SGD(model.parameters(), lr=lr)
    gamma = model.gamma
    result = FitResult()
    t0 = time.perf_counter()

    def level_at(step: int) -> float | None:
        level = schedule(max(step - 1, 0) / max(steps - 1, 1))
        return None if level is None or math.isinf(level) else float(level)

    def loss_on(s: torch.Tensor, level: float | None) -> torch.Tensor:
        q = model.q(s)
        v = q.amax(-1) if level is None else GeneralizedSoftmax(level)(q)
        r = model.f(s) - gamma * v  # eq. 8
        return (r_obs.index_select(0, s) - r).square().mean()

    with torch.no_grad():
        loss0 = float(loss_on(torch.arange(mdp.n_states, device=model.device), level_at(0)))
    _record(result, 0, loss0, t0, eval_fn, model, callback, k=level_at(0) or math.inf)
    for step in range(1, steps + 1):
        level = level_at(step)
        idx = torch.randint(mdp.n_states, (batch_size,), generator=gen).to(model.device)
        loss = loss_on(idx, level)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if step % eval_every == 0 or step == steps:
            _record(
                result,
                step,
                float(loss.detach()),
                t0,
                eval_fn,
                model,
                callback,
                k=math.inf if level is None else level,
            )
    result.steps = result.best_step = steps
    result.seconds = time.perf_counter() - t0
    return result


# ----------------------------------------------------------------------------- the sweep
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
    """

    metric: str
    steps: np.ndarray
    curves: dict[str, np.ndarray]
    rows: list[Row]
    seconds: dict[str, list[float]]
    seeds: list[int]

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
) -> Row:
    """One table row: final and best metric (mean and std over seeds), iterations to the
    threshold (Pearson 0.9 / Q error 0.1; median over seeds that reach it), seconds per
    iteration (fit wall time over iterations, the curve's evaluations included)."""
    final = curves[:, -1]
    best = np.nanmax(curves, 1) if metric == "pearson" else np.nanmin(curves, 1)
    reach = np.array([_first_reaching(steps, c, metric) for c in curves])
    hit = reach[np.isfinite(reach)]
    return {
        "label": label,
        "hidden": list(hidden),
        "layers": len(hidden) + 2,
        "parameters": n_parameters(n_in, hidden),
        "final_mean": float(np.nanmean(final)),
        "final_std": float(np.nanstd(final)),
        "best_mean": float(np.nanmean(best)),
        "threshold": _threshold(metric),
        "steps_to_threshold": float(np.median(hit)) if hit.size else None,
        "seeds_reaching": int(hit.size),
        "seconds_per_step": float(np.mean(seconds)) / max(n_steps, 1),
    }


def _curve(history: list[Row], steps: np.ndarray, metric: str) -> np.ndarray:
    at = {int(h["step"]): h.get(metric) for h in history}
    return np.array([np.nan if at.get(int(s)) is None else float(at[int(s)]) for s in steps])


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
        ``SweepResult``; every curve is recorded at the same steps ``0, eval_every, ...``.
    """
    cfg.validate()
    stage = on_stage or (lambda _t: None)
    configs = configurations(cfg)
    n_steps, every = cfg.resolved_steps(), cfg.resolved_eval_every()
    steps = np.array(sorted({0, *range(every, n_steps + 1, every), n_steps}), dtype=np.int64)
    metric = "pearson" if cfg.mode == "irl" else "q_error"
    seeds = [cfg.seed + i for i in range(cfg.seeds)]
    curves = {label: np.full((len(seeds), steps.size), np.nan) for label, _ in configs}
    seconds: dict[str, list[float]] = {label: [] for label, _ in configs}
    n_in = cfg.n_objects
    for i, seed in enumerate(seeds):
        stage(f"seed {seed}: building grid")
        grid = ObjectGrid(cfg.dims, cfg.size, cfg.n_objects, 0.0, cfg.decay, cfg.gamma, seed)
        true_r, true_q = grid.reward, grid.q
        n_in = grid.mdp.n_features
        if cfg.mode == "irl":
            stage(f"seed {seed}: sampling demonstrations")
            states, actions = grid.sample_demos(cfg.trajectories, cfg.length, cfg.beta, seed)
        for j, (label, hidden) in enumerate(configs):
            stage(f"seed {seed}: {label}")
            model = VRModel(
                grid.mdp, hidden=hidden, activation=cfg.activation, device=cfg.device, seed=seed
            )
            run = i * len(configs) + j
            ref_r, ref_q = true_r.to(model.device), true_q.to(model.device)

            def eval_fn(
                m: VRModel, ref_r: torch.Tensor = ref_r, ref_q: torch.Tensor = ref_q
            ) -> Row:
                if metric == "pearson":
                    return {"pearson": pearson(m.reward(), ref_r)}
                return {"q_error": q_error(m.q(), ref_q)}

            def callback(row: Row, run: int = run) -> None:
                if on_row is not None:
                    on_row(run, row)

            common = dict(eval_fn=eval_fn, eval_every=every, seed=seed, callback=callback)
            lr = cfg.lr if cfg.lr is not None else (SGD_LR if cfg.optimizer == "sgd" else None)
            lr_kw = {} if lr is None else {"lr": lr}
            if cfg.mode == "irl" and cfg.optimizer == "adam":
                result = fit_irl(
                    model,
                    states,
                    actions,
                    beta=cfg.beta,
                    steps=n_steps,
                    holdout=0.0,
                    **lr_kw,
                    **common,
                )
            elif cfg.mode == "irl":
                result = sgd_irl(
                    model,
                    states,
                    actions,
                    beta=cfg.beta,
                    steps=n_steps,
                    batch_size=cfg.batch_size,
                    **lr_kw,
                    **common,
                )
            elif cfg.optimizer == "adam":
                with torch.no_grad():
                    start = {"step": 0, **eval_fn(model)}
                pre = {} if cfg.precondition is None else {"precondition": cfg.precondition}
                result = fit_rl(model, true_r, k=cfg.k, steps=n_steps, **pre, **lr_kw, **common)
                result.history.insert(0, start)
            else:
                result = sgd_rl(
                    model,
                    true_r,
                    k=cfg.k,
                    steps=n_steps,
                    batch_size=cfg.batch_size,
                    **lr_kw,
                    **common,
                )
            curves[label][i] = _curve(result.history, steps, metric)
            seconds[label].append(result.seconds)
    rows = [
        summarise(label, hidden, n_in, steps, curves[label], seconds[label], metric, n_steps)
        for label, hidden in configs
    ]
    return SweepResult(metric, steps, curves, rows, seconds, seeds)


def markdown_table(result: SweepResult, cfg: SweepConfig) -> str:
    """The per-configuration table as GitHub markdown."""
    name = "Pearson" if result.metric == "pearson" else "Q error"
    thr = _threshold(result.metric)
    op = ">=" if result.metric == "pearson" else "<="
    lines = [
        f"# vrirl sweep: {cfg.mode.upper()}, varying {cfg.vary} ({cfg.optimizer})",
        "",
        f"Grid: {cfg.dims} dims x {cfg.size} cells, {cfg.n_objects} objects, "
        f"decay {cfg.decay:g}, gamma {cfg.gamma:g}"
        + (
            f"; {cfg.trajectories} trajectories of length {cfg.length}, beta {cfg.beta:g}"
            if cfg.mode == "irl"
            else ""
        )
        + f". Seeds {result.seeds}; {int(result.steps[-1])} iterations; mean +- std over seeds.",
        "",
        f"| configuration | hidden | parameters | final {name} | best {name} "
        f"| iterations to {name} {op} {thr:g} | ms / iteration |",
        "|---|---|---:|---:|---:|---:|---:|",
    ]
    for row in result.rows:
        reach = row["steps_to_threshold"]
        reach_txt = "never" if reach is None else f"{reach:.0f} ({row['seeds_reaching']} seeds)"
        lines.append(
            f"| {row['label']} | {tuple(row['hidden'])} | {row['parameters']} "
            f"| {row['final_mean']:.4f} +- {row['final_std']:.4f} | {row['best_mean']:.4f} "
            f"| {reach_txt} | {1000 * row['seconds_per_step']:.2f} |"
        )
    return "\n".join(lines) + "\n"
