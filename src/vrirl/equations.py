"""The method's equations as pure tensor functions (the seed's eqs. 6, 8, 9 and 11).

Every tabular consumer — the VR model, the fits, the sharded objective, the solvers, the
metrics and the baselines — computes the expectation over successors (eq. 6) here, so
there is one gather to get right. Shapes: ``S`` modelled states, ``A`` actions, ``K``
successor slots, ``N >= S`` feature rows; ``successors`` index rows.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch

__all__ = [
    "boltzmann_log_prob",
    "counts_nll",
    "expect",
    "expectation",
    "gather",
    "neumann_series",
    "neumann_terms",
    "reward_from_f",
    "taken_log_prob",
]


def gather(values: torch.Tensor, successors: torch.Tensor) -> torch.Tensor:
    """``values[successors]``: ``values [N]``, ``successors int [..., K]`` -> ``[..., K]``.

    ``index_select`` on the flat table: much faster than fancy indexing, and autograd
    flows back into ``values``.
    """
    return values.index_select(0, successors.reshape(-1)).view(successors.shape)


def expectation(at_successors: torch.Tensor, probs: torch.Tensor) -> torch.Tensor:
    """``sum_k probs[..., k] at_successors[..., k]`` -> ``[...]`` (the reduction of eq. 6).

    With ``K = 1`` the probabilities are all 1 (``TabularMDP`` checks it), so the product
    is skipped: deterministic models cost one gather.
    """
    if at_successors.shape[-1] == 1:
        return at_successors.squeeze(-1)
    return (at_successors * probs.to(at_successors.dtype)).sum(-1)


def expect(values: torch.Tensor, successors: torch.Tensor, probs: torch.Tensor) -> torch.Tensor:
    """Eq. 6: ``Q(s, a) = sum_k probs[s, a, k] values[successors[s, a, k]]``.

    Args:
        values: ``[N]`` per feature row — ``f`` for eq. 6, ``r + gamma V`` for value
            iteration — in any float dtype (the result has it too).
        successors: int64 ``[B, A, K]`` rows (a ``TabularMDP``'s, or some states' of them).
        probs: ``[B, A, K]`` their probabilities; zero-probability padding points at row 0
            (``TabularMDP`` makes it so), so ``values`` needs only as many rows as the
            reachable successors index: ``S`` for a full model.

    Returns:
        ``[B, A]``.
    """
    return expectation(gather(values, successors), probs)


def reward_from_f(f: torch.Tensor, v: torch.Tensor, gamma: float) -> torch.Tensor:
    """Eq. 8: ``r(s) = f(s) - gamma V*(s)``; ``f, v [B]`` -> ``[B]``."""
    return f - gamma * v


def boltzmann_log_prob(q: torch.Tensor, beta: float) -> torch.Tensor:
    """Eq. 9 in log form: ``log softmax_a(beta Q(s, a))``; ``q [B, A]`` -> ``[B, A]``."""
    return torch.log_softmax(q * float(beta), dim=-1)


def taken_log_prob(log_prob: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    """``log P(a_t | s_t)`` at the taken actions: ``log_prob [B, A]``, ``actions [B]`` -> ``[B]``.

    Eq. 11's summands, one per demonstrated pair.
    """
    return log_prob.gather(1, actions[:, None]).squeeze(1)


def counts_nll(log_prob: torch.Tensor, counts: torch.Tensor, n: int | float) -> torch.Tensor:
    """Eq. 11 per pair over aggregated pairs: ``-(1/n) sum_{s,a} counts[s, a] log P(a|s)``.

    ``log_prob, counts [B, A]`` (``counts[s, a]`` the demonstrations of a in s) -> ``[]``;
    one term per visited (state, action) instead of one per pair.
    """
    return -(counts * log_prob).sum() / n


def neumann_series(
    e: torch.Tensor,
    successors: torch.Tensor,
    probs: torch.Tensor,
    gamma: float,
    terms: int,
    gather_all: Callable[[torch.Tensor], torch.Tensor] | None = None,
) -> torch.Tensor:
    """``sum_{j < terms} (gamma P)^j e``, a truncated ``(I - gamma P)^-1 e``.

    ``P`` is one policy's transitions: ``successors`` int ``[B, K]`` and ``probs [B, K]``
    for the ``B`` states of ``e [B]``. With the greedy policy of Q this is the f-space Newton
    step for the RL residual ``e = r - R`` (eq. 8). Successors at or beyond the number of
    states that have a value (rows without transitions) contribute zero.

    Args:
        e: ``[B]`` the vector to precondition (no gradient is taken).
        successors, probs: the policy's successor rows and probabilities.
        gamma: the discount; terms: how many terms (>= 1).
        gather_all: maps this process's ``[B]`` term to the vector ``[S]`` that
            ``successors`` index (all ranks' states under ``torch.distributed``); None for
            the identity (one process, ``S = B``).

    Returns:
        ``[B]``, the dtype of ``e``.
    """
    full = e if gather_all is None else gather_all(e)
    n_values = int(full.shape[0])
    # One zero slot after the values: rows without a value point there, once.
    succ = torch.where(successors < n_values, successors, n_values)[:, None, :]
    weight = probs[:, None, :]
    delta, term = e.clone(), e
    for _ in range(terms - 1):
        full = term if gather_all is None else gather_all(term)
        values = torch.cat([full, full.new_zeros(1)])
        term = gamma * expect(values, succ, weight).squeeze(1)
        delta += term
    return delta


def neumann_terms(gamma: float, precondition: int | str = "auto", tail: float = 0.01) -> int:
    """The Neumann terms ``fit_rl`` uses: ``precondition`` itself when it is a count, else
    (``"auto"``) the fewest with ``gamma^terms <= tail``, capped at 1000.

    Ten terms were the old fixed default: at gamma 0.95 they cover only 40% of
    ``(I - gamma P)^-1`` (0.95^10 = 0.6), and smooth errors in f then survive the fit.
    """
    if precondition == "auto":
        if gamma <= 0:
            return 1
        return min(max(math.ceil(math.log(tail) / math.log(gamma)), 1), 1000)
    if isinstance(precondition, bool) or not isinstance(precondition, int) or precondition < 0:
        raise ValueError(
            f"precondition: expected 'auto' or a non-negative integer, got {precondition!r}"
        )
    return precondition
