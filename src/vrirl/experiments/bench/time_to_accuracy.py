"""The time-to-accuracy comparison: VR-IRL against linear and Deep MaxEnt IRL on one grid
and one set of demonstrations.

``compare`` fits, one after the other in one process, VR-IRL (Algorithm 2, ``fit_irl``),
linear MaxEnt IRL (Ziebart et al. 2008) and Deep MaxEnt IRL (Wulfmeier et al. 2016), both
through ``fit_maxent``. The Pearson correlation of the recovered reward with the true one is
recorded after every gradient step against wall time *spent in the fit* (the evaluations
are timed and subtracted), so time-to-accuracy compares optimisation alone. Every method
is tuned: a learning-rate grid; for VR-IRL its optimisers, for Deep MaxEnt the reward's
temperature (see ``ScaledDeepMaxEnt``), and for both networks the hidden activation; the
best configuration is reported beside the whole grid.
"""

from __future__ import annotations

import inspect
import itertools
import math
import time
from collections.abc import Callable, Sequence

import numpy as np
import torch

from vrirl.baselines.maxent import MaxEntIRL, fit_maxent
from vrirl.envs.grid import ObjectGrid
from vrirl.experiments.bench.baselines import ScaledDeepMaxEntIRL
from vrirl.experiments.bench.config import BenchConfig, Row, Stage
from vrirl.experiments.bench.probes import PeakMemory
from vrirl.experiments.bench.tracing import Trace, Tracer, step_seconds
from vrirl.fit import IRL_OUT_SCALE, fit_irl
from vrirl.fit.irl import IRL_LR, IRL_OPTIMIZER
from vrirl.fit.loop import DivergenceError
from vrirl.metrics import pearson
from vrirl.solvers import greedy_policy, policy_evaluation, value_iteration
from vrirl.vr import VRModel

__all__ = ["Extra", "Fit", "compare", "dominance", "least_squares_ceiling", "peer_ratio", "tune"]


def least_squares_ceiling(grid: ObjectGrid) -> float:
    """Pearson of the best linear reward: least squares of the true reward on the
    (distance) features with an intercept. Linear MaxEnt cannot exceed it."""
    phi = grid.mdp.features[: grid.mdp.n_states].double().cpu().numpy()
    x = np.column_stack([phi, np.ones(len(phi))])
    y = grid.reward.numpy()
    coef, *_ = np.linalg.lstsq(x, y, rcond=None)
    return pearson(x @ coef, y)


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


Fit = tuple[Row, torch.Tensor, Trace]


DEFAULT_ACTIVATION: str = inspect.signature(VRModel).parameters["activation"].default
"""VRModel's default hidden nonlinearity: the default recipe's (and DeepMaxEntIRL's)."""

PEER_RECURSION = "discounted"
"""The MaxEnt peers' soft Bellman recursion (``fit_maxent``'s ``recursion``): soft value
iteration at unit temperature with the grid's gamma, the model of the demonstrations'
stationary Boltzmann policy. ``"weighted"`` (``fit_maxent``'s default) weighs step t's
reward by gamma^t, a demonstrator ever noisier along the trajectory, whose best fit of
these demonstrations is worse (``tests/test_baselines.py``)."""


def _vr_model(cfg: BenchConfig, grid: ObjectGrid, activation: str = DEFAULT_ACTIVATION) -> VRModel:
    """VR-IRL's fresh network as the IRL experiments build it (output layer at
    ``IRL_OUT_SCALE``)."""
    return VRModel(
        grid.mdp,
        hidden=cfg.vr_hidden,
        activation=activation,
        device=cfg.device,
        seed=cfg.seed,
        out_scale=IRL_OUT_SCALE,
    )


def _warm_up(
    cfg: BenchConfig, grid: ObjectGrid, states: torch.Tensor, actions: torch.Tensor
) -> None:
    """Two untimed steps of VR-IRL with each of its optimisers and of Deep MaxEnt: the
    first fit in a process pays one-time costs (lazy initialisation, the allocator's first
    growth; about 1.7 CPU seconds seen on a 16-state grid; K-FAC's first factor pass and
    inverses: 20 ms for the first fit's second step against 14 ms in the next fit's, on
    the peers' grid) that no method's time should carry."""
    for optimizer, activation in itertools.product(
        dict.fromkeys((IRL_OPTIMIZER, *cfg.vr_optimizers)), cfg.vr_activations
    ):
        model = _vr_model(cfg, grid, activation)
        fit_irl(
            model,
            states,
            actions,
            beta=cfg.beta,
            steps=2,
            holdout=0.0,
            seed=cfg.seed,
            optimizer=optimizer,
        )
    for activation in cfg.deep_activations:
        deep = _maxent_model(cfg, grid, True, cfg.beta, activation)
        fit_maxent(
            deep,
            states,
            actions,
            steps=2,
            lr=cfg.deep_lrs[0],
            seed=cfg.seed,
            recursion=PEER_RECURSION,
        )


Extra = Callable[
    [ObjectGrid, torch.Tensor, torch.Tensor, Stage, Callable[[Row], None] | None],
    dict[str, tuple[Fit, list[Row]]],
]
"""More methods for ``compare``: called with the grid, its demonstrations ``(states,
actions)``, the stage and row callbacks; returns ``{key: (best fit, tuning table)}``."""


def _fit_vr(
    cfg: BenchConfig,
    grid: ObjectGrid,
    states: torch.Tensor,
    actions: torch.Tensor,
    lr: float | None,
    on_row: Callable[[Row], None] | None,
    optimizer: str = IRL_OPTIMIZER,
    activation: str = DEFAULT_ACTIVATION,
) -> Fit:
    """VR-IRL traced at every step: ``fit_irl`` full batch, no hold-out, ``cfg.vr_steps``,
    ``optimizer`` at ``lr`` (None: its default, ``IRL_LR``), f's hidden ``activation``."""
    model = _vr_model(cfg, grid, activation)
    tracer = Tracer(grid.reward.to(model.device), on_row)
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
            optimizer=optimizer,
            **kwargs,
        )
        call_seconds = time.perf_counter() - t0
    with torch.no_grad():
        r = model.reward().detach().cpu()
    config = {
        "hidden": list(cfg.vr_hidden),
        "activation": activation,
        "lr": f"default ({IRL_LR[optimizer]:g})" if lr is None else lr,
        "steps": cfg.vr_steps,
    }
    if optimizer != IRL_OPTIMIZER:
        config["optimizer"] = optimizer
    row: Row = {
        "method": "VR-IRL",
        "config": config,
        "fit_call_seconds": call_seconds - tracer.overhead,
        **mem.as_dict(),
    }
    return row, r, tracer.trace


def _maxent_model(
    cfg: BenchConfig,
    grid: ObjectGrid,
    deep: bool,
    scale: float,
    activation: str = DEFAULT_ACTIVATION,
) -> MaxEntIRL:
    if deep:
        return ScaledDeepMaxEntIRL(
            grid.mdp,
            hidden=cfg.deep_hidden,
            activation=activation,
            scale=scale,
            device=cfg.device,
            seed=cfg.seed,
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
    activation: str = DEFAULT_ACTIVATION,
) -> Fit:
    """(Deep) MaxEnt IRL traced at every step through ``fit_maxent`` (Adam); a deep
    reward's hidden ``activation``."""
    model = _maxent_model(cfg, grid, deep, scale, activation)
    tracer = Tracer(grid.reward.to(model.device), on_row)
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
            recursion=PEER_RECURSION,
        )
        call_seconds = time.perf_counter() - t0
    with torch.no_grad():
        r = model.reward().detach().cpu()
    config: Row = {"lr": lr, "scale": scale if deep else "learned (linear w)", "steps": steps}
    if deep:
        config["hidden"] = list(cfg.deep_hidden)
        config["activation"] = activation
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


def tune(
    runs: Sequence[Callable[[], Fit]], target: float, stage: Stage, labels: Sequence[str]
) -> tuple[Fit, list[Row], list[Fit | None]]:
    """Run every configuration; keep the one with the highest Pearson ever reached.

    A configuration whose fit diverges (``DivergenceError``: a rate too high for it) is a
    row of the table (``"diverged"``: where and what) and no candidate; only where every
    one diverges is the last divergence raised. One had ended the whole benchmark, with
    the parts already measured, and written no report.

    Returns ``(best fit, table of every configuration, every fit: None where it
    diverged)``, the fits in the order of ``runs``.
    """
    fits: list[Fit | None] = []
    table: list[Row] = []
    error: DivergenceError | None = None
    for run, label in zip(runs, labels, strict=True):
        stage(label)
        try:
            row, r, trace = run()
        except DivergenceError as exc:
            error = exc
            fits.append(None)
            table.append({"method": label, "config": {}, "diverged": str(exc)})
            continue
        _summarise(row, trace, target)
        fits.append((row, r, trace))
        table.append({k: v for k, v in row.items() if k != "trace"})
    ran = [f for f in fits if f is not None]
    if not ran:
        assert error is not None
        raise error
    best = max(ran, key=lambda f: f[0]["best_pearson"])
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
                model = _vr_model(cfg, grid, c["activation"])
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
                    optimizer=c.get("optimizer", IRL_OPTIMIZER),
                    **kw,
                )
            else:
                deep = key == "deep_maxent"
                scale = c["scale"] if deep else 1.0
                activation = c["activation"] if deep else DEFAULT_ACTIVATION
                model = _maxent_model(cfg, grid, deep, scale, activation)
                res = fit_maxent(
                    model,
                    states,
                    actions,
                    steps=n_me,
                    lr=c["lr"],
                    eval_every=1,
                    recursion=PEER_RECURSION,
                )
            samples[key].append(step_seconds(res.history))
    return {k: float(np.median(v)) for k, v in samples.items()}


def _first_to(fits: Sequence[Fit], level: float) -> Fit | None:
    """The fit among ``fits`` whose trace first reaches ``level`` in wall seconds (None
    when none does): a method's time to a level is its fastest configuration's."""
    timed = [(f[2].first_time(level), i) for i, f in enumerate(fits)]
    reached = [(t, i) for t, i in timed if t is not None]
    return fits[min(reached)[1]] if reached else None


def _speedup(
    vr: Fit, deep: Fit, cost: dict[str, float], deep_fits: Sequence[Fit | None] = ()
) -> Row:
    """VR's time to Deep MaxEnt's best Pearson against Deep MaxEnt's own, measured on the
    traces and modelled as steps x (probed seconds per step).

    Deep MaxEnt's time to 99% of its best is that of whichever of ``deep_fits`` (every
    configuration tried; ``deep`` alone when empty) gets there first, not the one that
    peaks highest: another rate may pass that level sooner, and the baseline gets the
    faster reading. Its steps are that configuration's, at the chosen one's probed cost.
    """
    vr_tr = vr[2]
    deep_best, _, deep_s = deep[2].best()
    out: Row = {
        "deep_best_pearson": deep_best,
        "deep_step_of_best": deep_s,
        "step_cost_ratio": cost["deep_maxent"] / cost["vr"],
    }
    for name, level in (("best", deep_best), ("99", 0.99 * deep_best)):
        ran = [f for f in deep_fits if f is not None]
        first = deep if name == "best" else _first_to(ran or [deep], level)
        deep_tr = (first or deep)[2]
        d_t, v_t = deep_tr.first_time(level), vr_tr.first_time(level)
        d_s, v_s = deep_tr.first_step(level), vr_tr.first_step(level)
        out[f"level_{name}"] = level
        out[f"deep_config_to_{name}"] = (first or deep)[0]["config"]
        out[f"deep_seconds_to_{name}"] = d_t
        out[f"vr_seconds_to_{name}"] = v_t
        out[f"deep_steps_to_{name}"] = d_s
        out[f"vr_steps_to_{name}"] = v_s
        # VR at the level before its first step: no ratio (its step-0 stamp is no time).
        at_start = v_s == 0
        out[f"vr_at_start_{name}"] = at_start
        measured = d_t is not None and v_t is not None and not at_start
        out[f"ratio_to_{name}"] = d_t / v_t if measured else None
        out[f"modelled_ratio_to_{name}"] = (
            (d_s * cost["deep_maxent"]) / (v_s * cost["vr"])
            if (d_s is not None and v_s is not None and not at_start)
            else None
        )
    out["ratio_to_deep_best"] = out["ratio_to_best"]
    return out


def setup_seconds(row: Row, trace: Trace) -> float:
    """A fit's wall seconds outside its traced loop: the whole call (evaluations taken
    out) less the loop's last stamp, i.e. what the fit does before its clock starts
    (VR-IRL: the pairs' aggregation into counts) and after its last row."""
    last = trace.seconds[-1] if trace.seconds else 0.0
    return max(float(row.get("fit_call_seconds", last)) - last, 0.0)


def peer_ratio(vr: Trace, peer: Trace, vr_setup: float = 0.0, peer_setup: float = 0.0) -> Row:
    """VR's time to a peer's best Pearson against the peer's own, in wall and CPU seconds.

    ``ratio_to_best = peer_seconds_to_best / vr_seconds_to_best`` (None when VR never
    gets there, or is there before its first step: ``vr_at_start``, as in the Deep MaxEnt
    speed-up, since its step-0 stamp is no time); ``cpu_ratio_to_best`` the same in CPU
    seconds; ``ratio_with_setup`` the wall ratio with each fit's set-up
    (``setup_seconds``) added to its time.
    """
    best, _, step = peer.best()
    d_t, v_t = peer.first_time(best), vr.first_time(best)
    d_c, v_c = peer.first_cpu(best), vr.first_cpu(best)
    at_start = vr.first_step(best) == 0
    reached = d_t is not None and v_t is not None and not at_start
    return {
        "vr_setup_seconds": vr_setup,
        "peer_setup_seconds": peer_setup,
        "ratio_with_setup": (d_t + peer_setup) / (v_t + vr_setup) if reached else None,
        "level_best": best,
        "peer_step_of_best": step,
        "peer_seconds_to_best": d_t,
        "vr_seconds_to_best": v_t,
        "peer_cpu_seconds_to_best": d_c,
        "vr_cpu_seconds_to_best": v_c,
        "vr_steps_to_best": vr.first_step(best),
        "vr_at_start": at_start,
        "ratio_to_best": d_t / v_t if (reached and v_t) else None,
        "cpu_ratio_to_best": d_c / v_c if (d_c is not None and v_c and not at_start) else None,
        "vr_best_pearson": vr.best()[0],
    }


def delayed(trace: Trace, seconds: float) -> Trace:
    """``trace`` with its wall clock started ``seconds`` earlier (its fit's set-up, which
    the traced loop does not count: ``setup_seconds``); its CPU clock as it is."""
    return Trace(
        steps=list(trace.steps),
        seconds=[t + seconds for t in trace.seconds],
        pearson=list(trace.pearson),
        cpu_seconds=list(trace.cpu_seconds),
    )


def dominance(vr: Trace, peer: Trace, cpu: bool = False) -> Row:
    """Is VR at least as accurate as the peer at every time budget?

    The budgets are every time at which either trace has a row (wall seconds, or CPU with
    ``cpu``), from the later of the two first rows on (both fits' step 0, the starting
    parameters, milliseconds in: before it one method has not started). At each, two
    readings of the time-to-accuracy plot: ``current``, the Pearson of each method's
    latest row within the budget (the plotted line), and ``best``, the best Pearson within
    it (the method stopped at its best step so far). ``holds`` is true when VR's is ``>=``
    the peer's at every budget; ``worst_margin`` is the least VR-minus-peer difference (and
    ``worst_at_seconds`` its budget); VR is behind at budgets from
    ``first_violation_seconds`` to ``last_violation_seconds`` (None where it never is).
    """
    vr_t, peer_t = (vr.cpu_seconds, peer.cpu_seconds) if cpu else (vr.seconds, peer.seconds)
    start = max(vr_t[0], peer_t[0]) if vr_t and peer_t else math.inf
    budgets = sorted(t for t in set(vr_t) | set(peer_t) if t >= start)

    def margin(read: str, budget: float) -> float:
        mine, theirs = getattr(vr, read)(budget, cpu), getattr(peer, read)(budget, cpu)
        if theirs is None:
            return math.inf
        return -math.inf if mine is None else mine - theirs

    out: Row = {"clock": "cpu_seconds" if cpu else "seconds", "budgets": len(budgets)}
    for name, read in (("current", "latest_by"), ("best", "best_by")):
        margins = [(margin(read, b), b) for b in budgets]
        worst, at = min(margins) if margins else (math.inf, None)
        out[name] = {
            "holds": bool(worst >= 0),
            "violations": sum(m < 0 for m, _ in margins),
            "worst_margin": worst if math.isfinite(worst) else None,
            "worst_at_seconds": at,
            "first_violation_seconds": next((b for m, b in margins if m < 0), None),
            "last_violation_seconds": max((b for m, b in margins if m < 0), default=None),
        }
    return out


def compare(
    cfg: BenchConfig,
    on_stage: Stage | None = None,
    on_row: Callable[[Row], None] | None = None,
    extra: Extra | None = None,
) -> Row:
    """VR-IRL vs MaxEnt vs Deep MaxEnt on one grid and one set of demonstrations.

    Every configuration of every method (``vr_activations`` x (``vr_lrs`` and
    ``vr_optimizers``); ``deep_activations`` x ``scales()`` x ``deep_lrs``; ``linear_lrs``)
    is fitted in turn and traced at every step; each method is represented
    by its configuration with the highest Pearson ever reached (an oracle choice: it
    reads the true reward, and for a baseline whose Pearson is noisy it sets the level at
    a late peak, which lengthens its time to it; ``ratio_to_99`` is the steadier reading).

    Returns a dict with ``grid`` (sizes, the least-squares ceiling of a linear reward),
    ``methods`` (per chosen configuration: probed seconds per step, fit seconds to the
    target and to the best Pearson, best and final Pearson, EVD, peak RSS, the trace),
    ``tuning`` (every configuration tried), ``speedup`` (VR's time to Deep MaxEnt's
    best Pearson against Deep MaxEnt's own; also for VR at its default learning rate) and
    ``versus`` (per other method: ``peer_ratio`` and ``dominance`` in wall and CPU seconds).

    ``extra`` adds methods (imitation's MCE IRL, ``peer_comparison``), fitted last on the
    same grid and demonstrations; their seconds per step are their traces' medians rather
    than probed.
    """
    stage = on_stage or (lambda _t: None)
    stage("compare: grid, value iteration, demonstrations")
    t0 = time.perf_counter()
    grid, states, actions = _demos(cfg)
    _ = grid.v  # value iteration once, outside every timed fit
    _warm_up(cfg, grid, states, actions)
    info = _grid_info(cfg, grid, time.perf_counter() - t0)
    fits, tuning, deep_fits, vr_default = _tune_methods(cfg, grid, states, actions, stage, on_row)
    stage("compare: seconds per step, interleaved")
    chosen = {k: f[0] for k, f in fits.items()}
    cost = _probe_costs(cfg, grid, states, actions, chosen)
    for key, (fit, table) in (extra(grid, states, actions, stage, on_row) if extra else {}).items():
        fits[key], tuning[key] = fit, table
        diffs = np.diff(np.array(fit[2].seconds, float))
        cost[key] = float(np.median(diffs)) if len(diffs) else math.nan
    methods: dict[str, Row] = {}
    for key, (row, r, trace) in fits.items():
        row["seconds_per_step"] = cost[key]
        row["trace"] = trace.as_dict()
        if cfg.evd:
            stage(f"compare: expected value difference ({row['method']})")
            row["evd"] = _evd(grid, r)
        methods[key] = row
    speedup = _speedup(fits["vr"], fits["deep_maxent"], cost, deep_fits)
    if vr_default is not None:
        default = _speedup(vr_default, fits["deep_maxent"], cost, deep_fits)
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
    versus = _versus(fits)
    return {
        "grid": info,
        "methods": methods,
        "tuning": tuning,
        "speedup": speedup,
        "versus": versus,
    }


def _grid_info(cfg: BenchConfig, grid: ObjectGrid, setup: float) -> Row:
    """The report's ``grid`` entry: the grid's sizes, the demonstrations' settings, the
    setup's seconds and the least-squares ceiling of a linear reward."""
    return {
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
        "setup_seconds": setup,
        "least_squares_linear_pearson": least_squares_ceiling(grid),
    }


def _tune_methods(
    cfg: BenchConfig,
    grid: ObjectGrid,
    states: torch.Tensor,
    actions: torch.Tensor,
    stage: Stage,
    on_row: Callable[[Row], None] | None,
) -> tuple[dict[str, Fit], dict[str, list[Row]], list[Fit], Fit | None]:
    """Every configuration of VR-IRL, Deep MaxEnt and MaxEnt fitted in turn (``tune``):
    each method's chosen fit, every method's tuning table, every Deep MaxEnt fit, and
    VR-IRL's fit at ``fit_irl``'s own recipe (None where it was the only one)."""

    def vr_run(lr: float | None, opt: str, act: str) -> Callable[[], Fit]:
        return lambda: _fit_vr(cfg, grid, states, actions, lr, on_row, opt, act)

    def me_run(
        deep: bool, lr: float, scale: float, act: str = DEFAULT_ACTIVATION
    ) -> Callable[[], Fit]:
        return lambda: _fit_maxent(cfg, grid, states, actions, deep, lr, scale, on_row, act)

    vr_lrs = list(cfg.vr_lrs)
    vr_opts = [o for o in cfg.vr_optimizers if o != IRL_OPTIMIZER]
    # Every activation with each rate of the default optimiser and each other optimiser.
    vr_grid = [
        (lr, opt, act)
        for act in cfg.vr_activations
        for lr, opt in [(lr, IRL_OPTIMIZER) for lr in vr_lrs] + [(None, o) for o in vr_opts]
    ]
    vr_runs = [vr_run(lr, opt, act) for lr, opt, act in vr_grid]
    vr_labels = [
        f"compare: VR-IRL {act} "
        + (f"lr {'default' if lr is None else f'{lr:g}'}" if opt == IRL_OPTIMIZER else opt)
        for lr, opt, act in vr_grid
    ]
    deep_grid = [
        (lr, sc, act) for act in cfg.deep_activations for sc in cfg.scales() for lr in cfg.deep_lrs
    ]
    fits: dict[str, Fit] = {}
    tuning: dict[str, list[Row]] = {}
    fits["vr"], tuning["vr"], vr_fits = tune(vr_runs, cfg.target, stage, vr_labels)
    # The default recipe's run (default rate and activation), for the speed-up at
    # fit_irl's own settings.
    default = (None, IRL_OPTIMIZER, cfg.vr_activations[0])
    vr_default = (
        vr_fits[vr_grid.index(default)] if default in vr_grid and len(vr_grid) > 1 else None
    )
    fits["deep_maxent"], tuning["deep_maxent"], deep_fits = tune(
        [me_run(True, lr, sc, act) for lr, sc, act in deep_grid],
        cfg.target,
        stage,
        [f"compare: Deep MaxEnt {act} lr {lr:g} scale {sc:g}" for lr, sc, act in deep_grid],
    )
    fits["maxent"], tuning["maxent"], _ = tune(
        [me_run(False, lr, 1.0) for lr in cfg.linear_lrs],
        cfg.target,
        stage,
        [f"compare: MaxEnt lr {lr:g}" for lr in cfg.linear_lrs],
    )
    return fits, tuning, deep_fits, vr_default


def _versus(fits: dict[str, Fit]) -> dict[str, Row]:
    """The report's ``versus`` entry: VR-IRL's chosen fit against every other method's
    (``peer_ratio``, and ``dominance`` in wall and CPU seconds)."""
    vr_trace = fits["vr"][2]
    return {
        key: {
            "method": fit[0]["method"],
            **peer_ratio(
                vr_trace,
                fit[2],
                setup_seconds(fits["vr"][0], vr_trace),
                setup_seconds(fit[0], fit[2]),
            ),
            "dominance": dominance(vr_trace, fit[2]),
            "dominance_cpu": dominance(vr_trace, fit[2], cpu=True),
            # Each clock started at its fit's call, as ratio_with_setup counts it.
            "dominance_with_setup": dominance(
                delayed(vr_trace, setup_seconds(fits["vr"][0], vr_trace)),
                delayed(fit[2], setup_seconds(fit[0], fit[2])),
            ),
        }
        for key, fit in fits.items()
        if key != "vr"
    }
