"""The method's equations as pure tensor functions (the seed's eqs. 6, 8, 9 and 11).

Beside eq. 9 lives its reference-measure form, ``P(a|s) ∝ pi0(a) exp(b Q(s, a))``
(``reference_log_prob``): eq. 9 is the case of a uniform ``pi0``.

Every tabular consumer — the VR model, the fits, the sharded objective, the solvers, the
metrics and the baselines — computes the expectation over successors (eq. 6) here, so
there is one gather to get right. Shapes: ``S`` modelled states, ``A`` actions, ``K``
successor slots, ``N >= S`` feature rows; ``successors`` index rows.

Terminal states. A ``TabularMDP`` may mark states ``terminal`` (``T(s) = 1``): arriving in
one ends the episode, so its reward is the last one received and its value afterwards is
0. With the reward received on arrival,

    f(s)    = r(s) + gamma (1 - T(s)) V*(s)                 (eq. 5: f = r on terminal states)
    Q*(s,a) = sum_s' P(s'|s, a) f(s')                       (eq. 6, unchanged)
    V*(s)   = (1 - T(s)) backup_a Q*(s, a)                  (eq. 7: V* = 0 on terminal states)
    r(s)    = f(s) - gamma (1 - T(s)) backup_a Q*(s, a)     (eq. 8)

``continuation`` is the one place that applies ``(1 - T)``; ``reward_from_f`` (eq. 8),
``neumann_series`` (whose ``gamma P`` loses the rows of terminal states: ``dr/df = I -
gamma (1 - T) P_pi``), the solvers, the metrics and the baselines call it. Without a mask
(``terminal=None``) every formula is the one above with ``T = 0``, and a mask of all False
gives the same numbers bit for bit.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import torch

from vrirl.checks import as_integer

__all__ = [
    "boltzmann_log_prob",
    "continuation",
    "counts_nll",
    "expect",
    "expectation",
    "frequency_log_prob",
    "gather",
    "neumann_series",
    "neumann_terms",
    "rationality_mle",
    "rationality_nll",
    "reference_log_prob",
    "reward_from_f",
    "softmax_counts_nll",
    "taken_log_prob",
]


class _Gather(torch.autograd.Function):
    """``values [N]`` at ``flat int [M]``: ``index_select`` forward; the backward one
    ``scatter_add``, which adds in ``index_add_``'s order (the same sums, bit for bit) and
    measured about 1.2x faster at the paper grid's ``[S A]`` (index_select's own backward
    is ``index_add_``). Forward-mode AD (the Gauss-Newton products) selects the tangent."""

    @staticmethod
    def forward(values: torch.Tensor, flat: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        return values.index_select(0, flat)

    @staticmethod
    def setup_context(ctx: Any, inputs: tuple[torch.Tensor, torch.Tensor], output: Any) -> None:
        values, flat = inputs
        ctx.save_for_backward(flat)
        ctx.save_for_forward(flat)
        ctx.n = values.shape[0]

    @staticmethod
    def backward(ctx: Any, g: torch.Tensor) -> tuple[torch.Tensor, None]:  # type: ignore[override]
        (flat,) = ctx.saved_tensors
        return g.new_zeros(ctx.n).scatter_add(0, flat, g), None

    @staticmethod
    def jvp(ctx: Any, t_values: torch.Tensor, _: Any) -> torch.Tensor:  # type: ignore[override]
        (flat,) = ctx.saved_tensors
        return t_values.index_select(0, flat)


def gather(values: torch.Tensor, successors: torch.Tensor) -> torch.Tensor:
    """``values[successors]``: ``values [N]``, ``successors int [..., K]`` -> ``[..., K]``.

    ``index_select`` on the flat table: much faster than fancy indexing, and autograd
    flows back into ``values`` (``_Gather``: one ``scatter_add``).
    """
    flat = successors.reshape(-1)
    if values.requires_grad:
        return _Gather.apply(values, flat).view(successors.shape)
    return values.index_select(0, flat).view(successors.shape)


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


def continuation(v: torch.Tensor, terminal: torch.Tensor | None) -> torch.Tensor:
    """``(1 - T(s)) v(s)``: the value that follows arriving in ``s``, 0 where the episode
    ends (module docstring). ``v [B]``, ``terminal`` bool ``[B]`` or None (``v`` itself).

    A ``where``, not a product: ``v`` is returned unchanged, bit for bit, on continuing
    states, and a non-finite value on a terminal state does not leak through ``0 * inf``.
    """
    if terminal is None:
        return v
    return torch.where(terminal, v.new_zeros(()), v)


def reward_from_f(
    f: torch.Tensor, v: torch.Tensor, gamma: float, terminal: torch.Tensor | None = None
) -> torch.Tensor:
    """Eq. 8: ``r(s) = f(s) - gamma (1 - T(s)) V*(s)``; ``f, v [B]`` -> ``[B]``.

    ``terminal`` bool ``[B]`` (the states' mask) or None for none: on a terminal state
    ``r = f`` (module docstring).
    """
    return f - gamma * continuation(v, terminal)


def boltzmann_log_prob(q: torch.Tensor, beta: float) -> torch.Tensor:
    """Eq. 9 in log form: ``log softmax_a(beta Q(s, a))``; ``q [B, A]`` -> ``[B, A]``."""
    return reference_log_prob(q, float(beta), None)


def reference_log_prob(
    q: torch.Tensor, beta: float | torch.Tensor, log_pi0: torch.Tensor | None
) -> torch.Tensor:
    """Eq. 9 against a reference measure: ``log P(a|s)`` with ``P(a|s) ∝ pi0(a) exp(b Q(s, a))``.

    ``log P(a|s) = log pi0(a) + b Q(s, a) - log sum_a' pi0(a') exp(b Q(s, a'))``;
    ``q [B, A]``, ``beta`` a float or a 0-d tensor (autograd flows into it), ``log_pi0 [A]``
    (or ``[B, A]``) the reference's log-probabilities -> ``[B, A]``. With ``b = 0`` the policy
    is ``pi0`` itself, so Q explains exactly what ``pi0`` does not; ``log_pi0 = None``
    (uniform) is eq. 9 (``boltzmann_log_prob``).
    """
    logits = q * beta
    if log_pi0 is not None:
        logits = logits + log_pi0.to(logits.dtype)
    return torch.log_softmax(logits, dim=-1)


def frequency_log_prob(counts: torch.Tensor, smoothing: float = 1.0) -> torch.Tensor:
    """State-free action log-probabilities from counts, ``log((c + s) / sum(c + s))``.

    ``counts [A]`` (demonstrations of each action) -> ``[A]``; add-``smoothing`` (default
    add-one) keeps an action never seen in training finite. The reference measure ``pi0``
    of ``reference_log_prob`` and the surgical state-free baseline.
    """
    c = counts.double() + float(smoothing)
    return torch.log(c / c.sum())


def taken_log_prob(log_prob: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    """``log P(a_t | s_t)`` at the taken actions: ``log_prob [B, A]``, ``actions [B]`` -> ``[B]``.

    Eq. 11's summands, one per demonstrated pair.
    """
    return log_prob.gather(1, actions[:, None]).squeeze(1)


def rationality_nll(
    q: torch.Tensor, actions: torch.Tensor, beta: float, log_pi0: torch.Tensor | None = None
) -> tuple[float, float]:
    """Eq. 11 summed over pairs as a function of ``beta`` with Q fixed, and its derivative.

    ``q [B, A]``, taken ``actions int64 [B]``, ``log_pi0 [A]`` an optional reference
    measure (``reference_log_prob``; None: eq. 9). Returns ``(nll, d nll / d beta)`` with
    ``nll = -sum_t log P_beta(a_t | x_t)`` and
    ``d nll / d beta = sum_t (E_{pi_beta}[Q(x_t, .)] - Q(x_t, a_t))``.
    """
    log_prob = reference_log_prob(q, beta, log_pi0)
    nll = -taken_log_prob(log_prob, actions).sum()
    return float(nll), _rationality_grad(q, actions, log_prob)


def _rationality_grad(q: torch.Tensor, actions: torch.Tensor, log_prob: torch.Tensor) -> float:
    # sum_t sum_a pi(a|x_t) (Q(x_t, a) - Q(x_t, a_t)), not E[Q] - Q(a_t): the difference of
    # two near-equal numbers would round a tiny negative slope (near-deterministic data at
    # large beta) to zero, and the bracket would stop short of the cap.
    q_taken = q.gather(1, actions[:, None])
    return float((log_prob.exp() * (q - q_taken)).sum())


_RATIONALITY_BLOCK_BYTES = 8 << 20
"""``rationality_mle`` works on blocks of Q's rows of at most this many float64 bytes."""


def rationality_mle(
    q: torch.Tensor,
    actions: torch.Tensor,
    *,
    log_pi0: torch.Tensor | None = None,
    beta_max: float = 1e3,
    tol: float = 1e-10,
    max_iter: int = 200,
) -> float:
    """The inverse temperature ``beta_hat >= 0`` maximising ``sum_t log P_beta(a_t | x_t)``.

    ``q [B, A]`` (the fitted Q, held fixed), taken ``actions int64 [B]`` -> a float in
    ``[0, beta_max]``. The NLL is convex in ``beta`` (a sum of log-sum-exps of linear
    functions minus a linear term); its derivative ``g`` (``rationality_nll``) is
    increasing, with second derivative ``sum_t Var_{pi_beta}[Q(x_t, .)] >= 0``. So:
    ``beta_hat = 0`` when ``g(0) >= 0`` (the taken actions are no better than uniform on
    average), ``beta_max`` when ``g(beta_max) <= 0`` (deterministic-looking data: the
    likelihood still rises at the cap), else the root of ``g`` in between, by Newton's
    method safeguarded by a bisection bracket. Computed in float64. An empty trial, or one
    whose Q is constant over actions (no information about ``beta``), gives NaN.

    With a reference measure ``log_pi0 [A]`` (or ``[B, A]``, one per pair) the policy is
    ``pi0(a) exp(beta Q) / Z`` (``reference_log_prob``): the same convexity holds, and
    ``beta_hat = 0`` then says the trial is explained no better by Q than by ``pi0`` alone.

    Memory: ``q`` itself (float32 as a network computes it is enough: float64 adds
    nothing) and float64 working arrays of at most ``_RATIONALITY_BLOCK_BYTES`` per copy.
    """
    if len(actions) == 0:
        return math.nan
    actions = actions.to(q.device)
    n = len(actions)
    prior = None if log_pi0 is None else log_pi0.to(q.device, torch.float64)
    # Blocks of rows, each centred and taken to float64 on its own: a trial's Q at the
    # paper's 10^4 actions is hundreds of MB, and a whole-array pass held about six
    # float64 copies of it at each Newton step.
    rows = max(1, _RATIONALITY_BLOCK_BYTES // (8 * max(1, q.shape[1])))
    blocks = [slice(i, min(i + rows, n)) for i in range(0, n, rows)]

    def centred(sl: slice) -> torch.Tensor:
        qb = q[sl].double()
        # Shifting each row by a constant changes no softmax; centring keeps exp() tame.
        return qb - qb.mean(1, keepdim=True)

    if all(float(centred(sl).abs().max()) == 0.0 for sl in blocks):
        return math.nan
    # One block is held centred; several are centred again at each step.
    held = centred(blocks[0]) if len(blocks) == 1 else None

    def grad_hess(beta: float) -> tuple[float, float]:
        g = h = 0.0
        for sl in blocks:
            qb = held if held is not None else centred(sl)
            pb = prior if prior is None or prior.ndim == 1 else prior[sl]  # [A] or [M, A]
            log_prob = reference_log_prob(qb, beta, pb)
            p = log_prob.exp()
            mean = (p * qb).sum(1, keepdim=True)
            g += _rationality_grad(qb, actions[sl], log_prob)
            h += float((p * (qb - mean) ** 2).sum())
        return g, h

    g0, _ = grad_hess(0.0)
    if g0 >= 0.0:
        return 0.0
    # Bracket the root by doubling: the likelihood's curvature is largest near 0, so the
    # bracket is found in a few steps and Newton starts inside it.
    lo, hi = 0.0, 1.0
    while True:
        g_hi, _ = grad_hess(hi)
        # g = 0 exactly here is the slope underflowing (every other action's probability
        # below float64's range): the likelihood is still rising, so keep doubling.
        if g_hi > 0.0:
            break
        lo = hi
        if hi >= beta_max:
            return float(beta_max)
        hi = min(2.0 * hi, beta_max)
    beta = 0.5 * (lo + hi)
    for _ in range(max_iter):
        g, h = grad_hess(beta)
        # |g| per pair below tol: the derivative of the mean log-likelihood is zero.
        if abs(g) <= tol * n:
            break
        if g < 0.0:
            lo = beta
        else:
            hi = beta
        step = beta - g / h if h > 0.0 else math.nan
        # Newton where it stays inside the bracket; bisection where it would leave it.
        beta = step if lo < step < hi else 0.5 * (lo + hi)
        if hi - lo <= tol * max(1.0, hi):
            break
    return float(beta)


def counts_nll(log_prob: torch.Tensor, counts: torch.Tensor, n: int | float) -> torch.Tensor:
    """Eq. 11 per pair over aggregated pairs: ``-(1/n) sum_{s,a} counts[s, a] log P(a|s)``.

    ``log_prob, counts [B, A]`` (``counts[s, a]`` the demonstrations of a in s) -> ``[]``;
    one term per visited (state, action) instead of one per pair.
    """
    return -(counts * log_prob).sum() / n


class _SoftmaxCountsNLL(torch.autograd.Function):
    """``softmax_counts_nll``'s forward and its closed-form backward (the docstring there)."""

    @staticmethod
    def forward(ctx, q, beta, log_pi0, counts, n):  # type: ignore[override]
        logits = q * beta
        if log_pi0 is not None:
            logits = logits + log_pi0.to(logits.dtype)
        log_p = torch.log_softmax(logits, dim=-1)
        ctx.save_for_backward(q, beta, log_pi0, counts, log_p)
        ctx.n = n
        nll = -torch.dot(counts.reshape(-1), log_p.reshape(-1)) / n
        return nll, q.mean()

    @staticmethod
    def backward(ctx, g_nll, g_mean):  # type: ignore[override]
        q, beta, log_pi0, counts, log_p = ctx.saved_tensors
        need_q, need_beta, need_pi0 = ctx.needs_input_grad[:3]
        c = g_nll / ctx.n
        # d nll / d logits = c (n_s softmax - counts), n_s = sum_a counts[s, a]; the mean's
        # gradient is the constant g_mean / (B A). Unless b's or pi0's gradient needs the
        # logits' own, b goes into the two scalars, so Q's gradient costs exp and three
        # in-place passes.
        scale = c if need_beta or need_pi0 else c * beta
        rows = counts.sum(-1, keepdim=True) * scale
        g = torch.exp(log_p).mul_(rows).addcmul_(counts, scale, value=-1)
        g_q = g_beta = g_pi0 = None
        if need_beta:
            g_beta = torch.dot(g.reshape(-1), q.reshape(-1)).reshape(beta.shape)
        if need_pi0:
            g_pi0 = g.sum_to_size(log_pi0.shape)
        if need_q:
            # In-place passes with 0-d operands: a broadcast 0-d input is the slow path.
            g_q = g * beta if need_beta or need_pi0 else g  # g may be pi0's gradient
            g_q.add_(g_mean / q.numel())
        return g_q, g_beta, g_pi0, None, None


def softmax_counts_nll(
    q: torch.Tensor,
    counts: torch.Tensor,
    n: int | float,
    beta: float | torch.Tensor,
    log_pi0: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Eq. 11 over counts for eq. 9's softmax (against ``pi0``), and the mean of Q.

    Returns ``counts_nll(reference_log_prob(q, beta, log_pi0), counts, n)`` and
    ``q.mean()`` (both ``[]``, both differentiable) from ``q, counts [B, A]``, ``beta`` a
    float or a 0-d tensor, ``log_pi0 [A]`` or ``[B, A]`` or None (uniform: eq. 9).

    The same numbers as the composition, with a closed-form backward,
    ``d nll / d Q = (b / n) (n_s P(.|s) - counts)`` plus the mean's constant. That is
    fewer passes over ``[B, A]`` than autograd's (no gradient of the product by b, of the
    product with the counts, or of the mean), and the step of every full-batch tabular fit
    is made of such passes. First derivatives only: the backward is not itself recorded.
    """
    beta_t = torch.as_tensor(beta, dtype=q.dtype, device=q.device)
    return _SoftmaxCountsNLL.apply(q, beta_t, log_pi0, counts.to(q.dtype), n)


def neumann_series(
    e: torch.Tensor,
    successors: torch.Tensor,
    probs: torch.Tensor,
    gamma: float,
    terms: int,
    gather_all: Callable[[torch.Tensor], torch.Tensor] | None = None,
    terminal: torch.Tensor | None = None,
) -> torch.Tensor:
    """``sum_{j < terms} (gamma D P)^j e``, a truncated ``(I - gamma D P)^-1 e``, with
    ``D = diag(1 - T)`` (the identity without terminal states).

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
        terminal: bool ``[B]``, the mask of the ``B`` states, or None: a terminal state's
            row of ``gamma P`` is cut (eq. 8 reads no value after it), so its terms are 0.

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
        term = continuation(gamma * expect(values, succ, weight).squeeze(1), terminal)
        delta += term
    return delta


def neumann_terms(
    gamma: float, precondition: int | str = "auto", tail: float = 0.01, most: int | None = 1000
) -> int:
    """The Neumann terms ``fit_rl`` uses: ``precondition`` itself when it is a count, else
    (``"auto"``) the fewest with ``gamma^terms <= tail``, capped at ``most`` (None: no cap).

    Ten terms were the old fixed default: at gamma 0.95 they cover only 40% of
    ``(I - gamma P)^-1`` (0.95^10 = 0.6), and smooth errors in f then survive the fit. The
    cap of 1000 binds above gamma 0.9954: a gradient fit's direction is then a cheaper
    approximation, but Gauss-Newton's step and its stopping test read the series as f's
    error and take it whole (``most=None``: 4 603 terms at gamma 0.999).
    """
    if precondition == "auto":
        if gamma <= 0:
            return 1
        terms = max(math.ceil(math.log(tail) / math.log(gamma)), 1)
        return terms if most is None else min(terms, most)
    terms = as_integer(precondition)
    if terms is None or terms < 0:
        raise ValueError(
            f"precondition: expected 'auto' or a non-negative integer, got {precondition!r}"
        )
    return terms
