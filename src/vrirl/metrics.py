"""Metrics for recovered rewards, values and policies.

A VR function is identifiable only up to a constant c (r shifts by c (1 - gamma)) and
the Boltzmann likelihood only up to the scale that beta absorbs, so rewards are compared
with shift- and scale-invariant metrics (Pearson, Spearman) and through the policies they
induce (expected value difference, policy agreement).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from scipy import stats

from vrirl.demos import as_pairs
from vrirl.mdp import TabularMDP, as_tensor
from vrirl.solvers import greedy_policy, policy_evaluation, value_iteration

__all__ = [
    "expected_value_difference",
    "mean_abs_q_error",
    "nll_per_step",
    "pearson",
    "policy_agreement",
    "q_error",
    "spearman",
]


def _np(x: Any) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        return x.detach().cpu().double().numpy().reshape(-1)
    return np.asarray(x, dtype=np.float64).reshape(-1)


def pearson(x: Any, y: Any) -> float:
    """Pearson correlation of two ``[n]`` arrays (nan when either is constant)."""
    a, b = _np(x), _np(y)
    if a.shape != b.shape:
        raise ValueError(f"pearson: shapes differ, {a.shape} vs {b.shape}")
    a, b = a - a.mean(), b - b.mean()
    denom = np.sqrt((a * a).sum() * (b * b).sum())
    return float((a * b).sum() / denom) if denom > 0 else float("nan")


def spearman(x: Any, y: Any) -> float:
    """Spearman rank correlation of two ``[n]`` arrays (ties get average ranks)."""
    a, b = _np(x), _np(y)
    if a.shape != b.shape:
        raise ValueError(f"spearman: shapes differ, {a.shape} vs {b.shape}")
    return pearson(stats.rankdata(a), stats.rankdata(b))


def mean_abs_q_error(q: Any, q_ref: Any) -> float:
    """``mean |Q - Q_ref|`` over all entries of two ``[S, A]`` arrays."""
    a, b = _np(q), _np(q_ref)
    return float(np.abs(a - b).mean())


def q_error(q: Any, q_ref: Any) -> float:
    """Relative Q error: ``mean |Q - Q_ref| / mean |Q_ref|`` (0 is exact)."""
    b = _np(q_ref)
    return mean_abs_q_error(q, q_ref) / float(np.abs(b).mean())


def expected_value_difference(
    mdp: TabularMDP, true_reward: Any, recovered_reward: Any, backup: str = "max"
) -> float:
    """EVD: value of the optimal policy minus that of the recovered reward's greedy policy.

    Both values are under the true reward, averaged over a uniform start distribution;
    0 means the recovered reward induces optimal behaviour. Needs a full model.
    """
    r_true = as_tensor(true_reward, torch.float64, "true_reward").to(mdp.device)
    v_opt, _ = value_iteration(mdp, r_true, backup=backup)
    _, q_rec = value_iteration(mdp, recovered_reward, backup=backup)
    v_pi = policy_evaluation(mdp, r_true, greedy_policy(q_rec))
    return float((v_opt - v_pi).mean())


def policy_agreement(q: Any, q_ref: Any) -> float:
    """Fraction of states where the greedy actions of ``q`` and ``q_ref [S, A]`` agree."""
    a = as_tensor(q, torch.float64, "q")
    b = as_tensor(q_ref, torch.float64, "q_ref")
    if a.shape != b.shape:
        raise ValueError(f"policy_agreement: shapes differ, {tuple(a.shape)} vs {tuple(b.shape)}")
    return float((a.argmax(-1) == b.argmax(-1)).double().mean())


def nll_per_step(log_policy: Any, states: Any, actions: Any) -> float:
    """Mean negative log-likelihood per demonstrated step (eq. 11 divided by M).

    ``log_policy [S, A]``; ``states``/``actions`` as accepted by ``fit_irl``.
    """
    lp = as_tensor(log_policy, torch.float64, "log_policy")
    pairs = as_pairs(states, actions, lp.shape[0], lp.shape[1])
    return float(-lp.cpu()[pairs.states, pairs.actions].mean())
