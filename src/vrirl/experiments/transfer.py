"""Reward transfer: learn a reward from demonstrations in one MDP, change the dynamics,
re-plan with the learned reward, and measure the true return of the re-planned policy.

The source is the seed paper's object grid (its Boltzmann demonstrations sampled here) or
a user's ``.npz`` MDP with its true reward and demonstrations. VR-IRL (Algorithm 2) and the
MaxEnt baselines each learn a reward ``r [S]`` on the source; the VR model's r (eq. 8)
lives on the states, so it transfers to any dynamics over the same states. Each change of
the dynamics (``vrirl.envs.changes``: added slip, blocked moves, removed actions; a moved
start distribution; a user's second MDP) is a target MDP, on which every learned reward is
re-planned by value iteration (a real solve on the changed dynamics) and its greedy policy
evaluated under the true reward. Behaviour cloning of the same demonstrations (the
demonstrators' empirical action frequencies per state) is evaluated on the target as is.

Returns are exact: ``J(pi) = sum_s rho(s) V^pi(s)`` from the target's start distribution
``rho``, with ``V^pi`` by ``vrirl.solvers.policy_evaluation`` to a sup-norm change below
``1e-10``. The normalised return is ``(J(pi) - J(uniform)) / (J(pi*) - J(uniform))``: 0 for
the uniform random policy, 1 for the optimal one.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch

from vrirl.baselines import DeepMaxEntIRL, MaxEntIRL, as_trajectories, fit_maxent
from vrirl.config import open_fraction, refuse_repeats
from vrirl.config import path as path_arg
from vrirl.demos import as_pairs
from vrirl.envs.changes import added_slip, blocked_moves, random_actions, without_actions
from vrirl.envs.grid import ObjectGrid
from vrirl.experiments.config import (
    GridProblem,
    IRLTraining,
    Network,
    Run,
    fraction,
    option,
    positive_int,
)
from vrirl.experiments.fit import InputError, load_demos, load_mdp, require_solvable
from vrirl.fit import IRL_OUT_SCALE, fit_irl
from vrirl.mdp import TabularMDP
from vrirl.metrics import epic, pearson
from vrirl.solvers import greedy_policy, policy_evaluation, value_iteration
from vrirl.vr import VRModel

__all__ = [
    "BASELINES",
    "CHANGES",
    "METHODS",
    "TARGET_CHANGE",
    "TransferConfig",
    "TransferRun",
    "behaviour_cloning",
    "change_list",
    "evaluate_change",
    "normalised_return",
    "run_transfer",
]

CHANGES = ("none", "slip", "blocked", "removed", "start", "target")
"""The changes of the dynamics a transfer run can make; ``a+b`` makes both."""
BASELINES = ("maxent", "deep_maxent")
"""The IRL baselines (``vrirl.baselines``) a transfer run can fit beside VR-IRL."""
METHODS = ("vr_irl", *BASELINES, "bc", "bc_greedy")
"""Every policy a transfer run reports, in the report's order."""
TARGET_CHANGE = "slip+blocked"
"""The change of the issue's target (slip 0.2 and 10% of the moves blocked)."""

BC_FALLBACK = (
    "a state without demonstrations takes the action frequencies of the demonstrated "
    "state nearest to it in standardised features (Euclidean); actions a change removed "
    "are dropped and the rest renormalised, uniform where none is left"
)
EVALUATION = (
    "exact policy evaluation on the target under the true reward: V^pi iterated to a "
    "sup-norm change below 1e-10, J = sum_s rho(s) V^pi(s) from the target's start "
    "distribution rho (uniform over all states, or for 'start' uniform over the "
    "start_fraction of the non-terminal states with the lowest optimal value); normalised "
    "(J - J_uniform) / (J_optimal - J_uniform)"
)


def change_list(text: str) -> tuple[str, ...]:
    """Comma-separated changes, each a name of ``CHANGES`` or names joined by ``+``
    (``none,slip,blocked,slip+blocked``)."""
    out = []
    for item in text.replace(" ", "").split(","):
        parts = item.split("+")
        bad = [p for p in parts if p not in CHANGES]
        if not item or bad:
            raise ValueError(f"expected changes from {', '.join(CHANGES)} (joined by '+')")
        out.append(item)
    refuse_repeats(out)
    return tuple(out)


def baseline_list(text: str) -> tuple[str, ...]:
    """Comma-separated names of ``BASELINES``, or ``none``."""
    text = text.replace(" ", "")
    if text in ("", "none"):
        return ()
    names = tuple(text.split(","))
    if any(n not in BASELINES for n in names):
        raise ValueError(f"expected baselines from {', '.join(BASELINES)}, or 'none'")
    refuse_repeats(names)
    return names


@dataclass
class TransferConfig(Run, IRLTraining, Network, GridProblem):
    """Configuration of one transfer run (``vrirl transfer`` offers each field as a flag):
    the source (the paper's grid, ``GridProblem``, by default), the VR function and its fit
    (``Network``, ``Training``), the changes and the baselines."""

    slip: float = field(
        default=0.0,
        metadata=option("the source grid's slip (probability of staying put)", parse=fraction),
    )
    source: Path | None = field(
        default=None,
        metadata=option(
            "a source MDP .npz (successors, probs, features, gamma, true_reward; optional "
            "terminal) in place of the grid; needs --demos",
            parse=path_arg,
        ),
    )
    demos: Path | None = field(
        default=None,
        metadata=option(
            "the demonstrations in --source (as vrirl fit's --demos: .npz, imitation .pkl, "
            "Minari directory); the grid samples its own",
            parse=path_arg,
        ),
    )
    target: Path | None = field(
        default=None,
        metadata=option(
            "a second MDP .npz on the same states and actions, for the change 'target' "
            "(its true_reward if it has one, else the source's)",
            parse=path_arg,
        ),
    )
    changes: tuple[str, ...] = field(
        default=("none", "slip", "blocked", TARGET_CHANGE, "removed", "start"),
        metadata=option(
            "changes of the dynamics, comma-separated, each from none, slip, blocked, "
            "removed, start, target or several joined by '+'",
            parse=change_list,
        ),
    )
    added_slip: float = field(
        default=0.2,
        metadata=option(
            "slip of the change 'slip': the probability that the agent stays where it is "
            "instead of following the source's transition",
            parse=fraction,
        ),
    )
    blocked: float = field(
        default=0.1,
        metadata=option(
            "fraction of the moves (state, action pairs that may leave the state) that the "
            "change 'blocked' turns into staying put",
            parse=fraction,
        ),
    )
    removed: float = field(
        default=0.25,
        metadata=option("fraction of the actions the change 'removed' takes away", parse=fraction),
    )
    start_fraction: float = field(
        default=0.1,
        metadata=option(
            "the change 'start' starts uniformly among this fraction of the non-terminal "
            "states, those of the lowest optimal value (in (0, 1); at least one state)",
            parse=open_fraction,
        ),
    )
    baselines: tuple[str, ...] = field(
        default=BASELINES,
        metadata=option(
            "IRL baselines fitted beside VR-IRL: maxent, deep_maxent (comma-separated), or none",
            parse=baseline_list,
        ),
    )
    baseline_steps: int = field(
        default=200,
        metadata=option("gradient steps of each MaxEnt baseline", parse=positive_int),
    )


@dataclass
class TransferRun:
    """What ``run_transfer`` produced: metrics (JSON-ready), arrays and the VR model."""

    metrics: dict[str, Any]
    arrays: dict[str, Any]
    model: VRModel


@dataclass
class _Source:
    mdp: TabularMDP
    true_r: torch.Tensor
    states: Any
    actions: Any
    maxent_refusal: str | None  # why fit_maxent cannot take the demonstrations, or None


@dataclass
class _Target:
    mdp: TabularMDP
    true_r: torch.Tensor
    start: torch.Tensor
    kept: list[int]  # the source's index of each of the target's actions
    description: str


def normalised_return(j: float, j_uniform: float, j_optimal: float) -> float:
    """``(j - j_uniform) / (j_optimal - j_uniform)``: 0 uniform random, 1 optimal (nan when
    the two coincide: every policy is then as good)."""
    span = j_optimal - j_uniform
    return float((j - j_uniform) / span) if abs(span) > 1e-12 else float("nan")


def behaviour_cloning(
    states: torch.Tensor, actions: torch.Tensor, mdp: TabularMDP
) -> tuple[torch.Tensor, int]:
    """The demonstrators' empirical action frequencies per state, float64 ``[S, A]``.

    A state without demonstrations takes the frequencies of the demonstrated state
    nearest to it in standardised features (Euclidean; ``BC_FALLBACK``). Returns the
    policy and the number of states that fell back.
    """
    n_states, n_actions = mdp.n_states, mdp.n_actions
    counts = torch.bincount(states * n_actions + actions, minlength=n_states * n_actions)
    counts = counts.view(n_states, n_actions).double()
    seen = counts.sum(1) > 0
    policy = counts / counts.sum(1, keepdim=True).clamp_min(1.0)
    unseen = torch.nonzero(~seen).squeeze(1)
    if unseen.numel():
        x = mdp.features[:n_states].double().cpu()
        x = (x - x.mean(0)) / x.std(0, unbiased=False).clamp_min(1e-12)
        known = torch.nonzero(seen).squeeze(1)
        for block in torch.split(unseen, 4096):
            nearest = torch.cdist(x[block], x[known]).argmin(1)
            policy[block] = policy[known[nearest]]
    return policy, int(unseen.numel())


def _restrict(policy: torch.Tensor, kept: list[int]) -> torch.Tensor:
    """A source policy ``[S, A]`` on the target's actions ``kept``: renormalised, uniform
    where no mass is left."""
    sub = policy[:, kept]
    mass = sub.sum(1, keepdim=True)
    uniform = torch.full_like(sub, 1.0 / len(kept))
    return torch.where(mass > 0, sub / mass.clamp_min(1e-300), uniform)


def _returns(target: _Target, policy: torch.Tensor) -> float:
    """``J = rho . V^pi`` under the target's true reward (exact policy evaluation)."""
    v = policy_evaluation(target.mdp, target.true_r, policy)
    return float((target.start.to(v.device) * v).sum())


def _load_source(cfg: TransferConfig, stage: Callable[[str], None]) -> _Source:
    if cfg.source is None:
        if cfg.demos is not None:
            raise InputError("demos", cfg.demos, "only with --source (the grid samples its own)")
        stage("building grid")
        grid = ObjectGrid(
            cfg.dims, cfg.size, cfg.n_objects, cfg.slip, cfg.decay, cfg.gamma, cfg.seed
        )
        stage("sampling demonstrations")
        states, actions = grid.sample_demos(cfg.trajectories, cfg.length, cfg.beta, seed=cfg.seed)
        return _Source(
            grid.mdp, grid.reward, states, actions, _maxent_refusal(grid.mdp, states, actions)
        )
    mdp, true_r = load_mdp(cfg.source, "source")
    if true_r is None:
        raise InputError("source", cfg.source, "needs a true_reward [S] to measure returns")
    try:
        mdp.require_full("the source")
    except ValueError as exc:
        raise InputError("source", cfg.source, str(exc)) from None
    # The returns are solved after the fits: a gamma too near 1 for that is told now.
    require_solvable(mdp, true_r, "source", cfg.source, "the returns' value iteration")
    if mdp.n_actions < 2:
        # Every policy is then the one action: eq. 9's likelihood is constant (nothing to
        # learn) and every return on a target is the same (no normalised return).
        raise InputError(
            "source",
            cfg.source,
            "has one action, so every policy is the same: there is no reward to learn from "
            "the demonstrations and no return to compare (at least 2 actions are needed)",
        )
    if cfg.demos is None:
        raise InputError("demos", None, "--source needs its demonstrations (--demos)")
    states, actions = load_demos(cfg.demos)
    try:
        as_pairs(states, actions, mdp.n_states, mdp.n_actions)
    except (ValueError, TypeError) as exc:
        raise InputError("demos", cfg.demos, str(exc).splitlines()[0]) from None
    return _Source(
        mdp, torch.as_tensor(true_r), states, actions, _maxent_refusal(mdp, states, actions)
    )


def _maxent_refusal(mdp: TabularMDP, states: Any, actions: Any) -> str | None:
    """Why the MaxEnt baselines cannot fit these demonstrations (their finite-horizon
    model needs every trajectory to run the horizon or end in a terminal state), or None."""
    try:
        as_trajectories(mdp, states, actions)
    except ValueError as exc:
        return f"MaxEnt fits trajectories of one horizon: {exc}"
    return None


def _removed_actions(cfg: TransferConfig, n_actions: int) -> list[int]:
    """The actions the change 'removed' takes away; ``InputError`` where the fraction
    rounds to none of the ``n_actions`` (the change would then be none), or would leave
    fewer than 2 actions (every policy would then be the same, and no normalised return
    would be defined)."""
    removed = random_actions(n_actions, cfg.removed, seed=cfg.seed)
    asked = round(cfg.removed * n_actions)
    # Two actions at least must stay: with one, every policy is that action and
    # J_optimal = J_uniform (no normalised return).
    hint = (
        f"give at most {(n_actions - 2) / n_actions:.3g}"
        if n_actions > 2
        else "the model has two actions"
    )
    if asked >= n_actions and n_actions > 1:
        # random_actions keeps one action: the change would remove less than asked.
        raise InputError(
            "removed",
            None,
            f"{cfg.removed:g} of the {n_actions} actions would remove every one; the change "
            f"'removed' keeps at least two ({hint})",
        )
    if asked == n_actions - 1 and n_actions > 1:
        raise InputError(
            "removed",
            None,
            f"{cfg.removed:g} of the {n_actions} actions would leave one action: every "
            f"policy is then the same, so no return can be compared ({hint})",
        )
    if not removed and n_actions == 1:
        raise InputError(
            "removed", None, "the model has one action, which the change 'removed' keeps"
        )
    if not removed:
        raise InputError(
            "removed",
            None,
            f"{cfg.removed:g} of the {n_actions} actions rounds to none, so the change "
            f"'removed' would leave the source as it is (more than {0.5 / n_actions:.3g} "
            "removes one)",
        )
    return removed


def _blocked_moves(cfg: TransferConfig, mdp: TabularMDP) -> tuple[TabularMDP, torch.Tensor]:
    """``mdp`` with the change 'blocked''s moves blocked, and those moves (bool ``[S, A]``);
    ``InputError`` where the fraction rounds to none of its moves (the change would then
    be none) or to every one (every action would then stay put: every policy the same)."""
    changed, blocked = blocked_moves(mdp, cfg.blocked, seed=cfg.seed)
    if not bool(blocked.any()):
        raise InputError(
            "blocked",
            None,
            f"{cfg.blocked:g} of the model's moves rounds to none, so the change 'blocked' "
            "would leave the source as it is",
        )
    # A move may leave its state (blocked_moves' definition): none left after the change
    # means every (s, a) stays put, so every policy has the same return.
    own = torch.arange(mdp.n_states, device=changed.device)[:, None, None]
    stays = (changed.probs.double() * (changed.successors == own)).sum(-1)
    if not bool((stays < 1.0 - 1e-6).any()):
        n_blocked = int(blocked.sum())
        raise InputError(
            "blocked",
            None,
            f"{cfg.blocked:g} of the model's {n_blocked} moves would block every one: every "
            "action would then stay put, so every policy is the same and no return can be "
            f"compared (give less than {(n_blocked - 0.5) / n_blocked:.3g})",
        )
    return changed, blocked


def _load_target(
    cfg: TransferConfig, mdp: TabularMDP, source_r: torch.Tensor
) -> tuple[TabularMDP, torch.Tensor | None]:
    """The MDP of ``cfg.target`` and its true reward (float64 ``[S]``, or None where the
    file has none: ``source_r``, the source's, is then the one its returns are solved
    with), checked against the source ``mdp``: the same S x A, a full model, and a gamma
    its value iteration converges at.

    Raises:
        InputError: (field ``target``) for a file missing, unreadable or invalid, or not on
            the source's states and actions.
    """
    other, other_r = load_mdp(cfg.target, "target")
    if (other.n_states, other.n_actions) != (mdp.n_states, mdp.n_actions):
        raise InputError(
            "target",
            cfg.target,
            f"has S x A = {other.n_states} x {other.n_actions}; the source has "
            f"{mdp.n_states} x {mdp.n_actions} (the same states and actions are needed)",
        )
    try:
        other.require_full("the target")
    except ValueError as exc:
        raise InputError("target", cfg.target, str(exc)) from None
    true_r = None if other_r is None else torch.as_tensor(other_r, dtype=torch.float64)
    reward = true_r if true_r is not None else source_r
    require_solvable(other, reward, "target", cfg.target, "the returns' value iteration")
    return other, true_r


def _start_candidates(mdp: TabularMDP, change: str) -> torch.Tensor:
    """The states ``[n]`` (int64, CPU) the change 'start' may start in: the non-terminal
    ones. An episode started in a terminal state is already over (V = 0 there for every
    policy), so with positive rewards the terminal states, of the lowest V*, would be the
    whole start set and every policy would return 0. ``ValueError`` where none is left."""
    if mdp.terminal is None:
        return torch.arange(mdp.n_states)
    cand = torch.nonzero(~mdp.terminal.cpu()).squeeze(1)
    if not cand.numel():
        raise ValueError(
            f"changes: the change {change!r} starts among the non-terminal states of lowest "
            "optimal value, but every state of its MDP is terminal (an episode started "
            "there is over, so every policy returns 0)"
        )
    return cand


def _target(
    cfg: TransferConfig,
    source: _Source,
    change: str,
    other: tuple[TabularMDP, torch.Tensor | None] | None = None,
) -> _Target:
    """The target MDP, true reward and start distribution of ``change``; ``other`` is
    ``_load_target``'s ``(mdp, true_r)`` for the part 'target' (read here where None)."""
    mdp, true_r = source.mdp, source.true_r.double()
    kept = list(range(mdp.n_actions))
    parts = change.split("+")
    said = []
    if "target" in parts:
        other_mdp, other_r = other if other is not None else _load_target(cfg, mdp, source.true_r)
        mdp = other_mdp
        if other_r is not None:
            true_r = other_r
        said.append(f"the MDP of {cfg.target}")
    if "blocked" in parts:
        mdp, blocked = _blocked_moves(cfg, mdp)
        said.append(f"{int(blocked.sum())} moves blocked ({cfg.blocked:.0%} of the moves)")
    if "slip" in parts:
        mdp = added_slip(mdp, cfg.added_slip)
        said.append(f"slip {cfg.added_slip:g}")
    if "removed" in parts:
        removed = _removed_actions(cfg, mdp.n_actions)
        mdp, kept = without_actions(mdp, removed)
        said.append(f"actions {removed} removed")
    start = torch.full((mdp.n_states,), 1.0 / mdp.n_states, dtype=torch.float64)
    if "start" in parts:
        v_opt, _ = value_iteration(mdp, true_r)
        cand = _start_candidates(mdp, change)
        n = max(1, round(cfg.start_fraction * cand.numel()))
        low = cand[torch.argsort(v_opt.cpu()[cand], stable=True)[:n]]
        start = torch.zeros(mdp.n_states, dtype=torch.float64)
        start[low] = 1.0 / n
        which = "states" if cand.numel() == mdp.n_states else "non-terminal states"
        said.append(f"start uniform over the {n} {which} of lowest optimal value")
    return _Target(mdp, true_r, start, kept, "; ".join(said) or "the source itself")


def _fit_vr(
    cfg: TransferConfig, source: _Source, callback: Callable[[dict[str, Any]], None] | None
) -> tuple[VRModel, dict[str, Any]]:
    model = VRModel(
        source.mdp,
        hidden=cfg.hidden,
        activation=cfg.activation,
        device=cfg.device,
        seed=cfg.seed,
        out_scale=IRL_OUT_SCALE,
    )
    result = fit_irl(
        model,
        source.states,
        source.actions,
        beta=cfg.beta,
        batch_size=cfg.batch_size,
        holdout=cfg.holdout,
        eval_every=cfg.eval_every,
        seed=cfg.seed,
        callback=callback,
        **cfg.given(),  # steps, lr and optimizer where given
    )
    info = {"steps": result.steps, "best_step": result.best_step, "seconds": result.seconds}
    return model, info


def _fit_baseline(
    name: str,
    cfg: TransferConfig,
    source: _Source,
    device: torch.device,
    callback: Callable[[dict[str, Any]], None] | None,
) -> tuple[torch.Tensor, dict[str, Any]]:
    """The reward ``[S]`` (float64, CPU) of baseline ``name`` fitted to the demonstrations:
    MaxEnt with Adam at lr 0.05 (``fit_maxent``'s default), Deep MaxEnt with the VR
    function's hidden widths at lr 1e-2 (the rate its docstring suggests)."""
    mdp = source.mdp
    if name == "maxent":
        model: MaxEntIRL = MaxEntIRL(mdp, device=device, seed=cfg.seed)
        lr = 0.05
    else:
        hidden = cfg.hidden or (64, 64)
        model = DeepMaxEntIRL(mdp, hidden=hidden, device=device, seed=cfg.seed)
        lr = 1e-2
    result = fit_maxent(
        model,
        source.states,
        source.actions,
        steps=cfg.baseline_steps,
        lr=lr,
        eval_every=max(1, cfg.baseline_steps // 20),
        callback=callback,
        seed=cfg.seed,
    )
    with torch.no_grad():
        r = model.reward().double().cpu()
    return r, {"steps": result.steps, "seconds": result.seconds, "lr": lr}


def evaluate_change(
    cfg: TransferConfig,
    source: _Source,
    change: str,
    rewards: dict[str, torch.Tensor],
    bc: torch.Tensor,
    bc_greedy: torch.Tensor,
    other: tuple[TabularMDP, torch.Tensor | None] | None = None,
) -> dict[str, Any]:
    """One change's row of the report: every learned reward ``rewards[name] [S]``
    re-planned by value iteration on the changed model, the BC policies ``[S, A]`` as
    they are, the optimal and the uniform policy, their exact returns and normalised
    returns (``EVALUATION``). ``other``: the ``--target`` MDP and its true reward ``[S]``
    (or None) as ``run_transfer`` loaded them before the fits; None reads ``cfg.target``."""
    target = _target(cfg, source, change, other)
    t_mdp = target.mdp
    _, q_opt = value_iteration(t_mdp, target.true_r)
    # float64: float32 rows sum to 1 + 3e-8, which policy evaluation amplifies past
    # normalised_return's test of equal returns.
    uniform = torch.full(
        (t_mdp.n_states, t_mdp.n_actions), 1.0 / t_mdp.n_actions, dtype=torch.float64
    )
    returns = {
        "optimal": _returns(target, greedy_policy(q_opt)),
        "uniform": _returns(target, uniform),
    }
    for name, r in rewards.items():
        _, q = value_iteration(t_mdp, r)  # re-plan on the changed dynamics
        returns[name] = _returns(target, greedy_policy(q))
    returns["bc"] = _returns(target, _restrict(bc, target.kept))
    returns["bc_greedy"] = _returns(target, _restrict(bc_greedy, target.kept))
    normalised = {
        k: normalised_return(v, returns["uniform"], returns["optimal"]) for k, v in returns.items()
    }
    return {
        "description": target.description,
        "n_actions": t_mdp.n_actions,
        "returns": returns,
        "normalised": normalised,
    }


def run_transfer(
    cfg: TransferConfig,
    callback: Callable[[str, dict[str, Any]], None] | None = None,
    on_stage: Callable[[str], None] | None = None,
) -> TransferRun:
    """Learn rewards on the source, re-plan them on every change, and measure returns.

    Args:
        cfg: the run.
        callback: ``callback(fit, row)`` with each history row of the fits (``fit`` is
            ``"vr_irl"``, ``"maxent"`` or ``"deep_maxent"``), for progress bars.
        on_stage: called with the name of each stage.

    Returns:
        ``TransferRun``: ``metrics["changes"][change]`` holds ``description``,
        ``returns`` and ``normalised`` per method (``METHODS`` that ran, plus
        ``optimal`` and ``uniform``); ``metrics["target"]`` the issue's target check;
        ``arrays`` the learned rewards and the BC policy.

    Raises:
        InputError: for a file that cannot be used (``source``, ``demos``, ``target``),
            a source with one action, or an amount of a change that makes it none or
            leaves every policy the same (``removed``, ``blocked``).
        ValueError: (``changes: ...``) for the change 'start' on an MDP whose every state
            is terminal.

    Every refusal comes before the fits (none is told after the work is done).
    """
    t0 = time.perf_counter()
    stage = on_stage or (lambda _name: None)
    rows = callback or (lambda _fit, _row: None)
    if any("target" in c.split("+") for c in cfg.changes) and cfg.target is None:
        raise InputError("target", None, "the change 'target' needs a second MDP (--target)")
    source = _load_source(cfg, stage)
    mdp = source.mdp
    # Every input and amount is refused before the fits, not after them: a bad --target,
    # or an amount that rounds to no change or to one where every policy is the same,
    # would otherwise throw the fits' work away. The target is read once, here.
    parts = [set(c.split("+")) for c in cfg.changes]
    other = None
    if any("target" in p for p in parts):
        other = _load_target(cfg, mdp, source.true_r)
    if any("removed" in p for p in parts):
        _removed_actions(cfg, mdp.n_actions)  # the target has the source's actions
    # 'blocked' and 'start' are told on the MDP they change: the target's where the change
    # has the part 'target' (every change keeps the terminal mask, which 'start' reads).
    blocked_on: set[bool] = set()  # the MDPs already checked for 'blocked': target or not
    for change, p in zip(cfg.changes, parts, strict=True):
        on_target = "target" in p
        base = other[0] if on_target and other is not None else mdp
        if "blocked" in p and on_target not in blocked_on:
            _blocked_moves(cfg, base)
            blocked_on.add(on_target)
        if "start" in p:
            _start_candidates(base, change)
    stage("fitting VR-IRL")
    model, vr_info = _fit_vr(cfg, source, lambda row: rows("vr_irl", row))
    device = model.device
    with torch.no_grad():
        rewards = {"vr_irl": model.reward().double().cpu()}
    fits: dict[str, Any] = {"vr_irl": vr_info}
    skipped: dict[str, str] = {}
    for name in cfg.baselines:
        if source.maxent_refusal is not None:
            skipped[name] = source.maxent_refusal
            continue
        stage(f"fitting {name}")
        rewards[name], fits[name] = _fit_baseline(
            name, cfg, source, device, lambda r, n=name: rows(n, r)
        )
    for name, r in rewards.items():
        fits[name]["pearson"] = pearson(r, source.true_r)
        fits[name]["epic"] = epic(r, source.true_r.double(), mdp.to("cpu"))
    pairs = as_pairs(source.states, source.actions, mdp.n_states, mdp.n_actions)
    bc, n_fallback = behaviour_cloning(pairs.states, pairs.actions, mdp)
    bc_greedy = torch.nn.functional.one_hot(bc.argmax(1), mdp.n_actions).double()
    changes: dict[str, Any] = {}
    for change in cfg.changes:
        stage(f"change {change}: planning")
        changes[change] = evaluate_change(cfg, source, change, rewards, bc, bc_greedy, other)
    metrics: dict[str, Any] = {
        "changes": changes,
        "fits": fits,
        "skipped": skipped,
        "evaluation": EVALUATION,
        "bc_fallback": BC_FALLBACK,
        "bc_fallback_states": n_fallback,
        "n_states": mdp.n_states,
        "n_actions": mdp.n_actions,
        "n_pairs": len(pairs),
        "seed": cfg.seed,
        "device": str(device),
        "total_seconds": time.perf_counter() - t0,
        "config": {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(cfg).items()},
    }
    # The target's change by its parts, in whatever order they were written (the same MDP).
    target = next(
        (c for c in changes if sorted(c.split("+")) == sorted(TARGET_CHANGE.split("+"))), None
    )
    if target is not None:
        norm = changes[target]["normalised"]
        metrics["target"] = {
            "change": target,
            "vr_irl": norm["vr_irl"],
            "bc": norm["bc"],
            "reached": bool(norm["vr_irl"] >= 0.95 and norm["vr_irl"] > norm["bc"]),
        }
    arrays = {f"r_{name}": r for name, r in rewards.items()}
    arrays["true_r"] = source.true_r
    arrays["bc_policy"] = bc
    return TransferRun(metrics, arrays, model)
