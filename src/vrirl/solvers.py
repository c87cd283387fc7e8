"""Exact references: (soft) value iteration and policy evaluation on full tabular MDPs.

Convention (the seed's): the reward is received on arrival,
``Q(s, a) = sum_s' P(s'|s, a) [r(s') + gamma V(s')]`` and ``V(s) = backup_a Q(s, a)``;
on a terminal state of the MDP (``TabularMDP.terminal``) the episode is over, ``V(s) = 0``
(``vrirl.equations.continuation``), so arriving there pays ``r(s)`` and nothing after.
Everything runs in float64 on the MDP's device with the sparse successor tables, on the
MDP's probabilities as ``TabularMDP`` stores them (float32): the solution is exact for
that model, and differs from the solution of float64 probabilities by their round-off
amplified by ``1 / (1 - gamma)`` (measured on random 6-state models: V* 2.7e-6 apart of 10
at gamma 0.9, 2.5e-2 of 970 at 0.999).
``value_iteration_sharded`` is value iteration with the states split over the ranks of a
``torch.distributed`` process group, for models too big for one process.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch

from vrirl.backups import Backup, GeneralizedSoftmax, get_backup
from vrirl.checks import nonnegative_float, positive_int
from vrirl.equations import continuation, expect
from vrirl.mdp import TabularMDP, as_tensor, check_distributions, index_tensor, require_finite
from vrirl.parallel import TabularShard, all_gather_rows, all_reduce_max, blocks, refuse_together

__all__ = [
    "SWEEP_LIMIT",
    "greedy_policy",
    "max_sweeps",
    "policy_evaluation",
    "soft_value_iteration",
    "value_iteration",
    "value_iteration_sharded",
]


def _expect(mdp: TabularMDP, values: torch.Tensor) -> torch.Tensor:
    """Eq. 6 over the ``S`` modelled states: ``values [S]`` -> ``[S, A]`` (its dtype)."""
    return expect(values, mdp.successors, mdp.probs)


def _reward(mdp: TabularMDP, reward: Any) -> torch.Tensor:
    r = as_tensor(reward, torch.float64, "reward").to(mdp.device).reshape(-1)
    if r.shape[0] != mdp.n_states:
        raise ValueError(f"reward: expected shape [S={mdp.n_states}], got {tuple(r.shape)}")
    require_finite(r, "reward")
    return r


_EPS = torch.finfo(torch.float64).eps


def _converged(delta: float, v_max: float, tol: float) -> bool:
    """The sweeps' stopping rule: the sup-norm change ``delta`` is under ``tol``, or under
    float64's resolution of V, ``4 eps max |V|`` (near gamma = 1, ``|V| ~ |r| / (1 - gamma)``
    is large enough that round-off alone moves it by more than ``tol``)."""
    # A sweep that changed nothing has converged, at tol 0 and V = 0 too.
    return delta == 0.0 or delta < max(tol, 4.0 * _EPS * v_max)


SWEEP_LIMIT = 1_000_000
"""The most sweeps a solver may need to reach its ``tol`` (``max_sweeps``): a gamma so near
1 that it needs more (about 0.99997 at the default tol) is refused up front, rather than
iterated for hours."""


def max_sweeps(
    gamma: float, r_max: float, n_actions: int, tol: float = 1e-10, what: str = "value_iteration"
) -> int:
    """The default cap on sweeps: the change after the first sweep is at most about
    ``max |r| + log A`` and shrinks by ``gamma`` a sweep, so ``log(tol / that) / log(gamma)``
    sweeps reach ``tol``; twice that, and at least 100 000. ``ValueError`` (naming gamma)
    when reaching ``tol`` needs more than ``SWEEP_LIMIT``."""
    tol = nonnegative_float(tol, "tol")
    if gamma <= 0.0:
        return 100_000
    scale = r_max + math.log(max(n_actions, 1)) + 1.0
    # tol 0 converges at round-off (_converged): count the sweeps to float64's resolution.
    tol = max(tol, _EPS)
    needed = math.ceil(math.log(tol / scale) / math.log(gamma))
    if needed > SWEEP_LIMIT:
        most = math.exp(math.log(tol / scale) / SWEEP_LIMIT)
        raise ValueError(
            f"gamma: {gamma!r} is too close to 1: {what} would need about {needed:,} sweeps "
            f"to converge (at most "
            f"{SWEEP_LIMIT:,}: gamma up to about {math.floor(most * 1e6) / 1e6:g} here)"
        )
    return max(100_000, 2 * needed + 10)


def _no_convergence(
    what: str, sweeps: int, gamma: float, delta: float, remedy: str = "a larger max_iter, or "
) -> ValueError:
    return ValueError(
        f"{what}: no convergence in {sweeps} sweeps at gamma {gamma:g} (the last change "
        f"was {delta:.3g}); pass {remedy}a smaller gamma"
    )


def value_iteration(
    mdp: TabularMDP,
    reward: Any,
    backup: str | Backup = "max",
    tol: float = 1e-10,
    max_iter: int | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Solve the Bellman optimality equation by value iteration.

    Args:
        mdp: a full model (every reachable successor is a modelled state).
        reward: ``[S]`` reward received on arriving in each state.
        backup: ``"max"`` (eq. 7), ``"logsumexp"`` or any ``Backup``.
        tol: stop when ``max |V_new - V| < tol`` (sup norm, float64), or below float64's
            resolution of V (``4 eps max |V|``, for a gamma so near 1 that V is huge).
            The last sweep's change, not V's error: that is at most ``tol gamma / (1 -
            gamma)`` (1e-7 at the default tol and gamma 0.999, measured 1.0e-7).
        max_iter: cap on sweeps (None: enough for gamma's contraction to reach ``tol``,
            at least 100 000). Not converging within it raises ``ValueError``.

    Returns:
        ``(V [S], Q [S, A])``, float64 tensors on the MDP's device; ``V = 0`` on terminal
        states (their ``Q`` rows are those of an episode started there).
    """
    mdp.require_full("value_iteration")
    op = get_backup(backup)
    r = _reward(mdp, reward)
    tol, max_iter = nonnegative_float(tol, "tol"), positive_int(max_iter, "max_iter", True)
    if max_iter is None:
        max_iter = max_sweeps(mdp.gamma, float(r.abs().max()), mdp.n_actions, tol)
    v = torch.zeros_like(r)
    delta = math.inf
    for _ in range(max_iter):
        q = _expect(mdp, r + mdp.gamma * v)
        v_new = continuation(op(q, dim=-1), mdp.terminal)
        delta = float((v_new - v).abs().max())
        v = v_new
        if _converged(delta, float(v.abs().max()), tol):
            break
    else:
        raise _no_convergence("value_iteration", max_iter, mdp.gamma, delta)
    q = _expect(mdp, r + mdp.gamma * v)
    return continuation(op(q, dim=-1), mdp.terminal), q


def value_iteration_sharded(
    mdp: TabularMDP,
    shard: TabularShard,
    reward: Any,
    backup: str | Backup = "max",
    tol: float = 1e-10,
    max_iter: int | None = None,
    chunk_rows: int | None = 1 << 16,
) -> torch.Tensor:
    """``value_iteration`` over one rank's states: V* ``[S_own]`` (float64) of the own states.

    Args:
        mdp: the whole model (``TabularShard.split``), or this rank's part of a bigger one
            (``vrirl.envs.shard.object_grid_shard``: the own states, then the rows their
            successors reach, whose global states are ``shard.local_rows``).
        shard: which states are this rank's.
        reward: ``[S_own]`` the reward received on arriving in each own state.
        backup, tol, max_iter: as ``value_iteration``'s.
        chunk_rows: own states backed up at a time (None: all), bounding Q's temporaries
            to ``[chunk_rows, A]``; Q is never held whole.

    Each sweep all-gathers ``r + gamma V`` of every state (float64 ``[S]``) and backs up
    the own states; the sup-norm change is the maximum over ranks, so every rank stops at
    the sweep where ``value_iteration`` on the whole MDP stops, and V equals its V bit for
    bit (the same float64 operations on every state). Q* of any state is then eq. 6 on
    ``f* = r + gamma V*`` (eq. 5). Every rank must call it (collectives).
    """
    op = get_backup(backup)
    lo, hi = shard.states
    if shard.local_rows is None:
        mdp.require_full("value_iteration_sharded")
    r = as_tensor(reward, torch.float64, "reward").to(mdp.device).reshape(-1)
    # The checks read this rank's part: agreed before the first collective, so that a
    # rank refusing alone leaves no other waiting in the sweep's all-gather.
    error = None
    if r.shape[0] != hi - lo:
        error = ValueError(f"reward: expected shape [S_own={hi - lo}], got {tuple(r.shape)}")
    else:
        try:
            require_finite(r, "reward")
        except ValueError as exc:
            error = exc
    refuse_together(error, "reward", mdp.device)
    succ, probs = mdp.successors[lo:hi], mdp.probs[lo:hi]
    ends = None if mdp.terminal is None else mdp.terminal[lo:hi]
    # Each rank's real number of states (one all-reduce): shard_bounds' sizes would pad
    # and cut the state vector of any other contiguous split wrongly.
    counts = shard.state_counts(mdp.device)
    rows = None if shard.local_rows is None else shard.local_rows.to(mdp.device)

    def sweep(v: torch.Tensor) -> torch.Tensor:
        u = all_gather_rows(r + mdp.gamma * v, counts)  # r + gamma V of every state [S]
        if rows is not None:
            u = u.index_select(0, rows)
        out = torch.empty_like(v)
        for b in blocks(hi - lo, chunk_rows):
            q = expect(u, succ[b], probs[b])
            out[b] = continuation(op(q, dim=-1), None if ends is None else ends[b])
        return out

    tol, max_iter = nonnegative_float(tol, "tol"), positive_int(max_iter, "max_iter", True)
    if max_iter is None:  # every rank the same cap: the largest reward of any rank
        (r_max,) = all_reduce_max([float(r.abs().max()) if r.numel() else 0.0], mdp.device)
        max_iter = max_sweeps(mdp.gamma, r_max, mdp.n_actions, tol, "value_iteration_sharded")
    v = torch.zeros_like(r)
    delta = math.inf
    for _ in range(max_iter):
        v_new = sweep(v)
        local = float((v_new - v).abs().max()) if v.numel() else 0.0
        v_local = float(v_new.abs().max()) if v.numel() else 0.0
        # Every rank stops at the same sweep: the change and max |V| over all states.
        delta, v_max = all_reduce_max([local, v_local], mdp.device)
        v = v_new
        if _converged(delta, v_max, tol):
            break
    else:
        raise _no_convergence("value_iteration_sharded", max_iter, mdp.gamma, delta)
    return sweep(v)


def soft_value_iteration(
    mdp: TabularMDP, reward: Any, k: float = 1.0, tol: float = 1e-10
) -> tuple[torch.Tensor, torch.Tensor]:
    """Value iteration with the generalized softmax ``(1/k) logsumexp(k Q)`` backup.

    ``k = 1`` is MaxEnt's soft value iteration. Returns ``(V [S], Q [S, A])`` float64.
    """
    return value_iteration(mdp, reward, backup=GeneralizedSoftmax(k), tol=tol)


def greedy_policy(q: torch.Tensor) -> torch.Tensor:
    """The deterministic greedy policy of ``q [S, A]`` as int64 actions ``[S]``."""
    return q.argmax(dim=-1)


def policy_evaluation(
    mdp: TabularMDP, reward: Any, policy: torch.Tensor, tol: float = 1e-10
) -> torch.Tensor:
    """Value ``V^pi [S]`` (float64) of a policy under ``reward`` (arrival convention),
    0 on terminal states, by iterating the policy's Bellman equation to ``tol`` (sup norm).

    ``policy`` is either int actions ``[S]`` or probabilities ``[S, A]`` (a tensor, numpy
    array or sequence); ``ValueError`` names ``policy`` for any other shape, an action out
    of ``[0, A)`` or a row that is not a distribution.
    """
    mdp.require_full("policy_evaluation")
    r = _reward(mdp, reward)
    n, n_actions = mdp.n_states, mdp.n_actions
    shape = tuple(policy.shape) if isinstance(policy, torch.Tensor) else np.shape(policy)
    if shape not in ((n,), (n, n_actions)):
        raise ValueError(
            f"policy: expected actions [S={n}] or probabilities [S={n}, A={n_actions}], "
            f"got shape {shape}"
        )
    if len(shape) == 1:
        # A deterministic policy reads one action's successors per state: S K per sweep,
        # not S A K.
        actions = index_tensor(policy, n_actions, "policy", "A").to(mdp.device)
        a = actions[:, None, None].expand(-1, 1, mdp.n_successors)
        succ, probs = mdp.successors.gather(1, a), mdp.probs.gather(1, a)

        def backup(values: torch.Tensor) -> torch.Tensor:
            return expect(values, succ, probs).squeeze(1)

    else:
        pi = as_tensor(policy, torch.float64, "policy")
        check_distributions(pi, "policy")
        pi = pi.to(mdp.device)

        def backup(values: torch.Tensor) -> torch.Tensor:
            return (pi * _expect(mdp, values)).sum(-1)

    v = torch.zeros_like(r)
    sweeps = max_sweeps(mdp.gamma, float(r.abs().max()), 1, tol, "policy_evaluation")
    delta = math.inf
    for _ in range(sweeps):
        v_new = continuation(backup(r + mdp.gamma * v), mdp.terminal)
        delta = float((v_new - v).abs().max())
        v = v_new
        if _converged(delta, float(v.abs().max()), tol):
            return v
    raise _no_convergence("policy_evaluation", sweeps, mdp.gamma, delta, remedy="")
