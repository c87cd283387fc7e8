"""The mixture's likelihood: each trajectory's log-likelihood under each intention
(eq. 11 summed over the trajectory) and the E-step's responsibilities."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch

from vrirl.demos import DemoPairs, as_pairs
from vrirl.equations import taken_log_prob
from vrirl.motion import MotionModel
from vrirl.vr import VRModel


def _trajectory_pairs(states: Any, actions: Any, mdp: Any) -> tuple[DemoPairs, int]:
    """The demonstrations as pairs (``states`` a ``DemoPairs`` with ``actions`` None, or
    trajectories as ``fit_irl`` takes them), trajectory ids ``0..n-1``, and ``n``."""
    if isinstance(states, DemoPairs) and actions is None:
        return _compact(states)
    return _compact(as_pairs(states, actions, mdp.n_states, mdp.n_actions, mdp.n_rows))


def _compact(pairs: DemoPairs) -> tuple[DemoPairs, int]:
    """The pairs with trajectory ids renumbered ``0..n-1`` (input order), and ``n``."""
    ids, inv = torch.unique(pairs.group, return_inverse=True)
    n = int(ids.numel())
    return DemoPairs(pairs.states, pairs.actions, inv, pairs.weight, n), n


def trajectory_log_likelihoods(
    models: Sequence[VRModel], pairs: DemoPairs, n_trajectories: int, motion: MotionModel
) -> torch.Tensor:
    """``log p(tau_i | k) = sum_t log P_k(a_it | s_it)`` (eqs. 9, 11) -> float64 ``[n, K]``.

    Args:
        models: the K tabular VR models.
        pairs: the demonstrated pairs; ``group`` numbers the trajectories ``0..n-1``.
        n_trajectories: n.
        motion: the demonstrator's action model (``log_prob`` of Q).

    Q is evaluated once per model on the visited states; each pair's log-probability is
    gathered and summed per trajectory in float64, weighted by the pair's ``weight`` where
    the pairs carry one (the weighted likelihood the M-step maximises).
    """
    rows, inv = torch.unique(pairs.states, return_inverse=True)
    out = torch.zeros(n_trajectories, len(models), dtype=torch.float64)
    with torch.no_grad():
        for k, model in enumerate(models):
            dev = model.device
            logp = motion.log_prob(model.q(rows.to(dev)))  # [B, A]
            taken = taken_log_prob(logp.index_select(0, inv.to(dev)), pairs.actions.to(dev))
            taken = taken.double().cpu()
            if pairs.weight is not None:
                taken = taken * pairs.weight.double().cpu()
            out[:, k].index_add_(0, pairs.group, taken)
    return out


def e_step(log_lik: torch.Tensor, weights: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The E-step: responsibilities and each trajectory's marginal log-likelihood.

    ``log_lik [n, K]`` (``log p(tau_i | k)``), mixing ``weights [K]`` ->
    ``(g [n, K], log p(tau_i) [n])`` with ``log p(tau_i) = logsumexp_k(log w_k +
    log p(tau_i | k))`` and ``g_ik = exp(log w_k + log p(tau_i | k) - log p(tau_i))``.
    A weight of 0 gives its intention responsibility 0.
    """
    joint = log_lik.double() + weights.double().log()[None, :]
    marginal = torch.logsumexp(joint, dim=1)
    return (joint - marginal[:, None]).exp(), marginal
