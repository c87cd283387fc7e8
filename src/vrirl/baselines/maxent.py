"""MaxEnt IRL baselines on the sparse tabular model.

``MaxEntIRL`` is Ziebart et al. (2008), "Maximum Entropy Inverse Reinforcement Learning"
(AAAI), with a linear reward on standardised state features; ``DeepMaxEntIRL`` is
Wulfmeier et al. (2016), "Maximum Entropy Deep Inverse Reinforcement Learning"
(arXiv:1507.04888), the same gradient backpropagated into an MLP reward. Both solve the
MDP inside every gradient step, which is what the VR function avoids.

The model (one for both, and the one the tests check by brute force)
---------------------------------------------------------------------
A demonstration is ``tau = (s_0, a_0, s_1, ..., a_{L-1}, s_L)``. The reward is received on
arrival, as everywhere in ``vrirl``, and step ``t`` is weighted by ``w_t = gamma^t``
(``discount=True``, the default) or ``w_t = 1``: the return is
``R(tau) = sum_t w_t r(s_{t+1})``. The time-indexed soft policy comes from the
finite-horizon soft Bellman recursion over the demonstrations' horizon ``L``::

    V_L = 0
    Q_t(s, a) = sum_k probs[s, a, k] (w_t r(s'_k) + V_{t+1}(s'_k)),   s'_k = successors[s, a, k]
    V_t(s) = log sum_a exp Q_t(s, a),      pi_t(a | s) = exp(Q_t(s, a) - V_t(s)).

With deterministic dynamics ``P(tau | s_0) = prod_t pi_t(a_t | s_t) = exp(R(tau) - V_0(s_0))``,
exactly Ziebart's ``P(tau) ~ exp(R(tau))``; with stochastic dynamics ``pi`` is the maximum
causal entropy policy (Ziebart et al. 2010) that matches the weighted visitation. The
log-likelihood of ``n`` demonstrations, ``l(r) = (1/n) sum_i sum_t log pi_t(a^i_t | s^i_t)``,
then has the gradient

    dl/dr = mu_D - mu_pi,    mu_D = (1/n) sum_i sum_t w_t e(s^i_{t+1}),
                             mu_pi = E_pi[sum_t w_t e(s_{t+1}) | s_0 ~ D_0],

the (discounted, with ``w_t = gamma^t``) visitation counts of arrival states, ``D_0`` the
demonstrations' empirical start distribution. It is exact for deterministic dynamics; for
stochastic dynamics the two differ by a term of zero mean under the model's transitions
(the usual MaxEnt estimator: ``mu_D`` counts the states the demonstrations actually
reached rather than the expected ones).

Why ``w_t r`` rather than ``r + gamma V_{t+1}``: writing ``V_t = gamma^t Vh_t`` turns the
recursion into the core's ``Qh_t = sum_k probs (r + gamma Vh_{t+1})`` with the soft
backup taken at inverse temperature ``gamma^t``. Keeping unit temperature at every step
instead (the core's ``soft_value_iteration`` run for ``L`` steps) makes ``mu_D - mu_pi``
the gradient of ``sum_t gamma^t log pi_t``, a discounted pseudo-likelihood rather than the
likelihood of the demonstrations; this choice keeps the reported loss a true likelihood and
its gradient the visitation difference. ``discount=False`` is Ziebart's undiscounted model.

Terminal states (``TabularMDP.terminal``): an episode ends on arriving in one, so the
backward pass reads no value after it, ``Q_t(s, a) = sum_k probs (w_t r(s'_k) + (1 -
T(s'_k)) V_{t+1}(s'_k))``, the forward pass stops the mass that arrives there (it is
counted once, on arrival), and a demonstration's steps after it reached a terminal state
are not counted in ``mu_D`` or the likelihood; a trajectory that starts in one takes no
step, in the data as in the forward pass.

Everything uses the sparse successor tables (``index_select`` gathers, ``index_add_``
scatters); no ``S x A x S`` array is built.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch
from torch import nn

from vrirl.activations import Tanh
from vrirl.backups import LogSumExp
from vrirl.checks import seed_number
from vrirl.demos import PAD, check_entries, is_trajectory_list
from vrirl.equations import continuation, expect
from vrirl.fit.loop import LoopConfig, Update, train
from vrirl.mdp import TabularMDP, as_tensor
from vrirl.result import FitResult

__all__ = [
    "RECURSIONS",
    "DeepMaxEntIRL",
    "MaxEntIRL",
    "as_trajectories",
    "empirical_visitation",
    "expected_visitation",
    "fit_maxent",
    "soft_backward_pass",
    "standardised_features",
    "start_distribution",
    "trajectory_log_likelihood",
]

Callback = Callable[[dict[str, Any]], None]

RECURSIONS: tuple[str, ...] = ("weighted", "discounted")
"""``fit_maxent``'s soft Bellman recursions: ``"weighted"``, ``Q_t = E[w_t r + V_{t+1}]``
(the module docstring's; with ``w_t = gamma^t`` a demonstrator whose inverse temperature
falls as ``gamma^t``), and ``"discounted"``, ``Q_t = E[r + gamma V_{t+1}]`` at unit
temperature (soft value iteration over the horizon: a stationary Boltzmann demonstrator's
finite-horizon policy)."""


# ------------------------------------------------------------------------------ validation
def _int_tensor(x: Any, name: str) -> torch.Tensor:
    """An int64 tensor from integer (or integral float) input; ValueError naming ``name``."""
    if isinstance(x, torch.Tensor):
        t = x.detach()
    else:
        try:
            arr = np.asarray(x)
        except Exception as exc:  # ragged nested lists and the like
            raise ValueError(f"{name}: expected an integer array ({exc})") from None
        if arr.dtype == object or arr.dtype.kind not in "biuf":
            raise ValueError(f"{name}: expected integer indices, got dtype {arr.dtype}")
        t = torch.from_numpy(np.ascontiguousarray(arr))
    if t.dtype == torch.bool or t.is_complex():
        raise ValueError(f"{name}: expected integer indices, got dtype {t.dtype}")
    if t.is_floating_point():
        # Integral floats (e.g. a float array of indices) are accepted; anything else is a bug.
        if t.numel() and not bool((torch.isfinite(t) & (t == t.round())).all()):
            raise ValueError(f"{name}: expected integer indices, got non-integral {t.dtype}")
    return t.to(torch.int64)


def _trajectories(
    states: Any,
    actions: Any,
    n_states: int,
    n_actions: int,
    device: torch.device,
    terminal: Any = None,
    horizon: int | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Validated trajectories: states int64 ``[n, L+1]`` and actions int64 ``[n, L]``;
    with ``horizon``, their first ``horizon`` steps (cut before any length is checked).

    Also as ``fit_irl`` takes demonstrations of different lengths: per-trajectory lists
    (``L_i + 1`` states for ``L_i`` actions) or arrays padded with -1 after each end. The
    finite-horizon model has one horizon ``L`` (the longest), so a shorter trajectory must
    end in a terminal state (``terminal``): it is continued there, where the steps after
    the end count for nothing (``_steps_in_episode``); one that was merely cut short is
    refused, naming it, since its missing steps would read as the demonstrator's.
    """
    # As fit_irl reads them (vrirl.demos): equal-length lists beside an array of actions
    # are an array written as lists.
    if is_trajectory_list(states) and (
        is_trajectory_list(actions) or len({len(x) for x in states}) > 1
    ):
        states, actions = _padded(states, actions)
    s = _int_tensor(states, "states")
    a = _int_tensor(actions, "actions")
    if s.ndim != 2 or s.shape[1] < 2 or s.shape[0] < 1:
        raise ValueError(
            f"states: expected trajectories of shape [n, L+1] with n >= 1, L >= 1, "
            f"got {tuple(s.shape)}"
        )
    if a.shape != (s.shape[0], s.shape[1] - 1):
        raise ValueError(
            f"actions: expected shape [n, L] = {[s.shape[0], s.shape[1] - 1]} to match "
            f"states {tuple(s.shape)}, got {tuple(a.shape)}"
        )
    if horizon is not None:
        horizon = _check_horizon(horizon)
        if horizon > a.shape[1]:
            raise ValueError(
                f"horizon: expected at most the demonstrations' L = {a.shape[1]}, got {horizon}"
            )
        s, a = s[:, : horizon + 1], a[:, :horizon]
    if bool((a == PAD).any()):
        s, a = _continued_at_the_end(s, a, n_states, terminal)
    check_entries(s, n_states, "states")
    check_entries(a, n_actions, "actions")
    return s.to(device), a.to(device)


def as_trajectories(
    mdp: TabularMDP, states: Any, actions: Any
) -> tuple[torch.Tensor, torch.Tensor]:
    """Demonstrations as the MaxEnt passes take them: states int64 ``[n, L+1]`` and
    actions ``[n, L]`` on the MDP's device, from any form ``fit_maxent`` accepts (lists or
    -1 padding, each shorter trajectory ending in a terminal state of ``mdp``); a
    ``ValueError`` saying why where they cannot be (``fit_maxent`` would refuse them)."""
    return _trajectories(states, actions, mdp.n_states, mdp.n_actions, mdp.device, mdp.terminal)


def _padded(states: Any, actions: Any) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-trajectory lists as -1-padded ``[n, L+1]`` and ``[n, L]`` arrays."""
    if not is_trajectory_list(actions) or len(actions) != len(states):
        raise ValueError(
            f"actions: expected a list of {len(states)} per-trajectory arrays, like states"
        )
    s_rows = [_int_tensor(x, f"states[{i}]").reshape(-1) for i, x in enumerate(states)]
    a_rows = [_int_tensor(x, f"actions[{i}]").reshape(-1) for i, x in enumerate(actions)]
    for i, (s_i, a_i) in enumerate(zip(s_rows, a_rows, strict=True)):
        if len(a_i) < 1 or len(s_i) != len(a_i) + 1:
            raise ValueError(
                f"states[{i}] has {len(s_i)} entries and actions[{i}] {len(a_i)}: expected "
                "L + 1 states for L >= 1 actions"
            )
    horizon = max(len(a_i) for a_i in a_rows)
    s = torch.full((len(s_rows), horizon + 1), PAD, dtype=torch.int64)
    a = torch.full((len(a_rows), horizon), PAD, dtype=torch.int64)
    for i, (s_i, a_i) in enumerate(zip(s_rows, a_rows, strict=True)):
        s[i, : len(s_i)], a[i, : len(a_i)] = s_i, a_i
    return s, a


def _continued_at_the_end(
    s: torch.Tensor, a: torch.Tensor, n_states: int, terminal: Any
) -> tuple[torch.Tensor, torch.Tensor]:
    """-1-padded trajectories continued in their terminal end state (action 0) to the
    horizon; ``ValueError`` naming the first that is padded out of place or ends before the
    horizon in a state that is not terminal."""
    pad = a == PAD
    late = pad[:, :-1] & ~pad[:, 1:]
    if bool(late.any()):
        i, t = (int(v) for v in torch.nonzero(late)[0])
        raise ValueError(f"actions[{i}, {t + 1}] follows the padding -1: padding goes at the end")
    lengths = (~pad).sum(1)
    if bool((lengths == 0).any()):
        i = int(torch.nonzero(lengths == 0)[0])
        raise ValueError(f"actions[{i}]: a trajectory of no steps")
    cols = torch.arange(s.shape[1], device=s.device)
    if not torch.equal(s == PAD, cols > lengths[:, None]):
        i = int(torch.nonzero(((s == PAD) != (cols > lengths[:, None])).any(1))[0])
        raise ValueError(
            f"states[{i}]: expected L_i + 1 states before the padding for its L_i = "
            f"{int(lengths[i])} actions"
        )
    ends = s[torch.arange(len(s), device=s.device), lengths]
    check_entries(ends, n_states, "states")
    mask = None if terminal is None else as_tensor(terminal, torch.bool, "terminal").reshape(-1)
    short = lengths < a.shape[1]
    cut = short & (True if mask is None else ~mask.to(ends.device)[ends])
    if bool(cut.any()):
        i = int(torch.nonzero(cut)[0])
        why = "no terminal states were given (terminal)" if mask is None else "not terminal"
        raise ValueError(
            f"states[{i}]: {int(lengths[i])} steps, fewer than the horizon {a.shape[1]}, "
            f"ending in state {int(ends[i])}, {why}: the finite-horizon model needs every "
            "trajectory to run the horizon or end in a terminal state (cut them to one "
            "length, or pass a horizon= they all reach)"
        )
    s = torch.where(s == PAD, ends[:, None], s)
    return s, torch.where(pad, 0, a)


def _check_horizon(horizon: Any, name: str = "horizon") -> int:
    if isinstance(horizon, bool) or not isinstance(horizon, int | np.integer) or horizon < 1:
        raise ValueError(f"{name}: expected a positive integer, got {horizon!r}")
    return int(horizon)


def _reward_vector(mdp: TabularMDP, reward: Any) -> torch.Tensor:
    """``reward`` as a floating ``[S]`` tensor on the MDP's device, keeping autograd."""
    if isinstance(reward, torch.Tensor):
        r = reward if reward.is_floating_point() else reward.float()
    else:
        r = as_tensor(reward, torch.float32, "reward")
    r = r.to(mdp.device).reshape(-1)
    if r.shape[0] != mdp.n_states:
        raise ValueError(f"reward: expected shape [S={mdp.n_states}], got {tuple(r.shape)}")
    if not bool(torch.isfinite(r.detach()).all()):
        raise ValueError("reward: contains non-finite values")
    return r


def _weights(gamma: float, horizon: int, discount: bool) -> list[float]:
    """Per-step weights ``w_t``: ``gamma^t`` or 1 (see the module docstring)."""
    return [gamma**t if discount else 1.0 for t in range(horizon)]


# ----------------------------------------------------------------------------- the passes
class _Tables:
    """The successor tables of a full model, for the backward and forward passes.

    A full ``TabularMDP`` keeps every successor, padding included, inside the ``S``
    modelled states, so the passes gather over ``[S]`` vectors directly.
    """

    def __init__(self, mdp: TabularMDP) -> None:
        mdp.require_full("MaxEnt IRL")
        self.n_states, self.n_actions = mdp.n_states, mdp.n_actions
        self.successors = mdp.successors
        self.flat = mdp.successors.reshape(-1)
        self.probs = mdp.probs
        self.terminal = mdp.terminal
        self.deterministic = mdp.n_successors == 1

    def expect(self, values: torch.Tensor) -> torch.Tensor:
        """Eq. 6 with ``values [S]`` in place of f -> ``[S, A]``."""
        return expect(values, self.successors, self.probs)

    def backward(
        self, reward: torch.Tensor, weights: Sequence[float], gamma: float = 1.0
    ) -> torch.Tensor:
        """``log pi_t [L, S, A]`` of ``Q_t = E[w_t r(s') + gamma V_{t+1}(s')]`` (``gamma``
        1: the weighted recursion; ``w_t`` 1 and the MDP's gamma: the discounted one)."""
        horizon = len(weights)
        steps = []
        v = torch.zeros_like(reward)
        for t in range(horizon - 1, -1, -1):
            q = self.expect(weights[t] * reward + gamma * continuation(v, self.terminal))
            # The soft backup subtracts the row max first, so large rewards do not overflow.
            v = LogSumExp()(q, dim=-1)
            steps.append(q - v.unsqueeze(-1))
        # Stacked, not written into a preallocated tensor: the discounted recursion
        # differentiates through these steps.
        return torch.stack(steps[::-1])

    def forward(
        self, log_pi: torch.Tensor, start: torch.Tensor, weights: Sequence[float]
    ) -> torch.Tensor:
        # A trajectory that starts in a terminal state has ended: it takes no step, as
        # the demonstrations' own steps say (``_steps_in_episode``).
        d = continuation(start.to(log_pi.dtype), self.terminal)
        visits = torch.zeros_like(d)
        probs = self.probs.to(log_pi.dtype)
        for t in range(log_pi.shape[0]):
            flow = d.unsqueeze(-1) * log_pi[t].exp()  # [S, A] mass taking a in s at t
            if self.deterministic:
                flow = flow.reshape(-1)
            else:
                flow = (flow.unsqueeze(-1) * probs).reshape(-1)
            d = torch.zeros_like(d).index_add_(0, self.flat, flow)
            visits = visits + weights[t] * d
            d = continuation(d, self.terminal)  # the episodes that ended go no further
        return visits


def soft_backward_pass(
    mdp: TabularMDP, reward: Any, horizon: int, *, discount: bool = True
) -> torch.Tensor:
    """The time-indexed soft policy of the finite-horizon MaxEnt model.

    Ziebart et al. (2008), Algorithm 1 (backward pass), in its causal form (Ziebart et al.
    2010) with the reward on arrival and step weights ``w_t`` (see the module docstring):
    ``Q_t(s, a) = sum_k probs[s, a, k] (w_t r(s'_k) + V_{t+1}(s'_k))``, ``V_L = 0``,
    ``V_t = logsumexp_a Q_t`` (no ``V_{t+1}`` after a terminal state).

    Args:
        mdp: a full model (``S`` states, ``A`` actions).
        reward: ``[S]`` reward on arrival. Float tensors keep their dtype and autograd
            (float64 for exact checks); anything else becomes float32.
        horizon: ``L >= 1``, the number of decisions.
        discount: weight step ``t`` by ``gamma^t`` (default) or by 1.

    Returns:
        ``log_policy [L, S, A]``: ``log pi_t(a | s)`` for ``t = 0..L-1``.
    """
    horizon = _check_horizon(horizon)
    r = _reward_vector(mdp, reward)
    return _Tables(mdp).backward(r, _weights(mdp.gamma, horizon, discount))


def _as_log_policy(log_policy: Any) -> torch.Tensor:
    """``log_policy`` as a tensor: a tensor as it is (autograd kept), an array in its own
    float precision (float64 in, float64 out; float32 for anything else)."""
    if isinstance(log_policy, torch.Tensor):
        return log_policy
    floating = getattr(getattr(log_policy, "dtype", None), "kind", "") == "f"
    return as_tensor(log_policy, torch.float64 if floating else torch.float32, "log_policy")


def _log_policy(mdp: TabularMDP, log_policy: Any) -> torch.Tensor:
    lp = _as_log_policy(log_policy)
    if lp.ndim != 3 or tuple(lp.shape[1:]) != (mdp.n_states, mdp.n_actions) or lp.shape[0] < 1:
        raise ValueError(
            f"log_policy: expected shape [L, S={mdp.n_states}, A={mdp.n_actions}], "
            f"got {tuple(lp.shape)}"
        )
    return lp.to(mdp.device)


def expected_visitation(
    mdp: TabularMDP, log_policy: Any, start_dist: Any, *, discount: bool = True
) -> torch.Tensor:
    """Expected visitation of arrival states under the time-indexed policy.

    Ziebart et al. (2008), Algorithm 1 (forward pass): ``D_0 = start_dist``,
    ``D_{t+1}(s') = sum_{s, a, k: s'_k = s'} D_t(s) pi_t(a | s) probs[s, a, k]``, scattered
    with ``index_add_``; returns ``mu_pi = sum_{t=0}^{L-1} w_t D_{t+1}``, ``w_t = gamma^t``
    (default) or 1. The start states are not counted: the reward is received on arrival.
    Mass that arrives in a terminal state is counted there once and goes no further; start
    mass on a terminal state takes no step (its episode has ended).

    Args:
        mdp: the model ``log_policy`` was computed on.
        log_policy: ``[L, S, A]`` from ``soft_backward_pass`` (L is its first dimension).
        start_dist: ``[S]`` start distribution (e.g. ``start_distribution(states[:, 0])``).
        discount: must match the backward pass for the gradient to be exact.

    Returns:
        ``[S]`` in ``log_policy``'s dtype; without terminal states it sums to ``sum_t w_t``
        times the start mass.
    """
    lp = _log_policy(mdp, log_policy)
    d0 = (
        start_dist
        if isinstance(start_dist, torch.Tensor)
        else as_tensor(start_dist, lp.dtype, "start_dist")
    )
    d0 = d0.to(mdp.device).reshape(-1)
    if d0.shape[0] != mdp.n_states:
        raise ValueError(f"start_dist: expected shape [S={mdp.n_states}], got {tuple(d0.shape)}")
    return _Tables(mdp).forward(lp, d0, _weights(mdp.gamma, lp.shape[0], discount))


def empirical_visitation(
    states: Any,
    n_states: int,
    *,
    gamma: float = 1.0,
    dtype: torch.dtype = torch.float32,
    terminal: Any = None,
) -> torch.Tensor:
    """Empirical visitation of arrival states, ``mu_D = (1/n) sum_i sum_t gamma^t e(s^i_{t+1})``.

    Ziebart et al. (2008), the empirical feature counts in state space. Pass
    ``gamma=mdp.gamma`` to match ``discount=True`` in the passes (default 1: plain counts).

    Args:
        states: int ``[n, L+1]`` trajectories; ``states[:, 1:]`` are counted.
        n_states: ``S``.
        terminal: bool ``[S]`` (``TabularMDP.terminal``) or None: a trajectory's arrivals
            after it reached a terminal state are not counted (its episode had ended).

    Returns:
        ``[S]`` of ``dtype`` on the states' device.
    """
    s = _int_tensor(states, "states")
    if s.ndim != 2 or s.shape[1] < 2 or s.shape[0] < 1:
        raise ValueError(f"states: expected shape [n, L+1] with n, L >= 1, got {tuple(s.shape)}")
    check_entries(s, n_states, "states")
    arrivals = s[:, 1:]
    w = torch.tensor(
        [gamma**t for t in range(arrivals.shape[1])], dtype=dtype, device=s.device
    ).expand(arrivals.shape)
    if terminal is not None:
        w = w * _steps_in_episode(s, terminal).to(dtype)
    out = torch.zeros(n_states, dtype=dtype, device=s.device)
    return out.index_add_(0, arrivals.reshape(-1), w.reshape(-1)) / s.shape[0]


def _steps_in_episode(states: torch.Tensor, terminal: Any) -> torch.Tensor:
    """bool ``[n, L]``: step ``t`` of trajectory ``states [n, L+1]`` is taken before the
    trajectory reached a terminal state (none of ``states[:, :t+1]`` is terminal)."""
    mask = as_tensor(terminal, torch.bool, "terminal").to(states.device).reshape(-1)
    if states.numel() and mask.numel() <= int(states.max()):
        raise ValueError(f"terminal: expected one flag per state, got {mask.numel()}")
    ended = mask[states[:, :-1]].to(torch.int64).cummax(dim=1).values
    return ended == 0


def start_distribution(
    start_states: Any, n_states: int, dtype: torch.dtype = torch.float32
) -> torch.Tensor:
    """The empirical distribution ``[S]`` of start states ``[n]`` (``states[:, 0]``)."""
    s = _int_tensor(start_states, "start_states").reshape(-1)
    if s.numel() == 0:
        raise ValueError("start_states: no start states")
    check_entries(s, n_states, "start_states")
    return torch.bincount(s, minlength=n_states).to(dtype) / s.numel()


def trajectory_log_likelihood(
    log_policy: Any, states: Any, actions: Any, terminal: Any = None
) -> torch.Tensor:
    """``log prod_t pi_t(a_t | s_t)`` of each demonstration ``[n]``.

    The reward-dependent part of the trajectory log-probability (the dynamics' factor
    ``prod_t P(s_{t+1} | s_t, a_t)`` does not depend on the reward); its mean over the
    demonstrations is the ``l(r)`` whose gradient is ``mu_D - mu_pi`` (module docstring).

    Args:
        log_policy: ``[H, S, A]`` with ``H >= L``.
        states, actions: int ``[n, L+1]`` and ``[n, L]`` (only ``states[:, :L]`` are used),
            or of different lengths as ``fit_maxent`` takes them.
        terminal: bool ``[S]`` or None: steps after a terminal state are not counted.

    Returns:
        ``[n]`` in ``log_policy``'s dtype, differentiable through it.
    """
    lp = _as_log_policy(log_policy)
    if lp.ndim != 3:
        raise ValueError(f"log_policy: expected shape [L, S, A], got {tuple(lp.shape)}")
    s, a = _trajectories(states, actions, lp.shape[1], lp.shape[2], lp.device, terminal)
    horizon = a.shape[1]
    if horizon > lp.shape[0]:
        raise ValueError(f"actions: {horizon} steps exceed the policy's horizon {lp.shape[0]}")
    t = torch.arange(horizon, device=lp.device).expand(a.shape)
    steps = lp[t, s[:, :-1], a]
    if terminal is not None:
        steps = torch.where(_steps_in_episode(s[:, : horizon + 1], terminal), steps, 0.0)
    return steps.sum(-1)


# ----------------------------------------------------------------------------- the models
def standardised_features(mdp: TabularMDP) -> torch.Tensor:
    """The modelled states' features standardised over the states, float64 ``[S, d]``
    (zero mean, unit spread; a constant column stays 0): what the MaxEnt rewards read, and
    what the benchmark gives every peer's reward network."""
    phi = mdp.features[: mdp.n_states].double()
    std = phi.std(0, unbiased=False)
    std = torch.where(std > 1e-12, std, torch.ones_like(std))
    return (phi - phi.mean(0)) / std


class MaxEntIRL(nn.Module):
    """MaxEnt IRL's linear reward ``r(s) = w . phi~(s)`` (Ziebart et al. 2008).

    ``phi~`` are the MDP's features of the ``S`` modelled states standardised per column
    (zero mean, unit variance; constant columns become 0), so one learning rate suits any
    feature scale. Without terminal states there is no bias: a constant added to ``r``
    shifts every return from a given start state equally and leaves the likelihood
    unchanged. With them episodes end at different times, so a constant is a living cost
    the likelihood sees, and ``r(s) = w . phi~(s) + c`` (``c`` also starts at 0); the
    zero-mean features alone could not express it. ``w`` starts at 0 (the uniform
    policy); the problem is concave in ``w`` (and ``c``), so the start does not matter.

    Args:
        mdp: a full model (MaxEnt's passes need transitions for every reachable state).
        device: where the model and passes live (default: the MDP's device).
        seed: seeds the parameter initialisation (used by the deep variant).
    """

    def __init__(
        self, mdp: TabularMDP, *, device: torch.device | str | None = None, seed: int = 0
    ) -> None:
        super().__init__()
        mdp.require_full(type(self).__name__)
        dev = mdp.device if device is None else torch.device(device)
        self.mdp = mdp.to(dev)
        self.register_buffer("phi", standardised_features(self.mdp).float())
        self._tables = _Tables(self.mdp)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed_number(seed))
            self.net = self._build(self.mdp.n_features).to(dev)

    def _build(self, n_features: int) -> nn.Module:
        episodic = self.mdp.terminal is not None and bool(self.mdp.terminal.any())
        lin = nn.Linear(n_features, 1, bias=episodic, dtype=torch.float32)
        nn.init.zeros_(lin.weight)
        if lin.bias is not None:
            nn.init.zeros_(lin.bias)
        return lin

    @property
    def device(self) -> torch.device:
        """The device of the parameters and passes."""
        return self.mdp.device

    @property
    def weights(self) -> torch.Tensor:
        """The linear weights ``w [d]`` on the standardised features (MaxEntIRL only)."""
        return self.net.weight.detach().reshape(-1)

    def reward(self, states: Any = None) -> torch.Tensor:
        """The reward on arrival, float32.

        Args:
            states: int indices of any shape into the ``S`` modelled states; None (default)
                means all of them.

        Returns:
            ``[S]`` (or ``states``' shape), differentiable in the parameters.
        """
        r = self.net(self.phi).squeeze(-1)
        if states is None:
            return r
        s = _int_tensor(states, "states").to(self.device)
        check_entries(s, self.mdp.n_states, "states")
        return r[s]

    def log_policy(self, horizon: int, *, discount: bool = True) -> torch.Tensor:
        """The model's time-indexed soft policy ``[L, S, A]`` (no autograd)."""
        with torch.no_grad():
            return self._tables.backward(
                self.reward(), _weights(self.mdp.gamma, _check_horizon(horizon), discount)
            )


_ACTIVATIONS: dict[str, type[nn.Module]] = {"tanh": Tanh, "relu": nn.ReLU}


class DeepMaxEntIRL(MaxEntIRL):
    """Deep MaxEnt IRL's MLP reward ``r(s) = MLP(phi~(s))`` (Wulfmeier et al. 2016).

    Same features, passes and gradient as ``MaxEntIRL``; the visitation difference is
    backpropagated through the network (their eq. 10-11).

    Args:
        mdp: a full model.
        hidden: hidden layer widths (default ``(64, 64)``).
        activation: ``"tanh"`` (default) or ``"relu"``.
        device: where the model lives (default: the MDP's device).
        seed: seeds PyTorch's default initialisation of the layers.
    """

    def __init__(
        self,
        mdp: TabularMDP,
        *,
        hidden: Sequence[int] = (64, 64),
        activation: str = "tanh",
        device: torch.device | str | None = None,
        seed: int = 0,
    ) -> None:
        hidden = tuple(hidden)
        if any(isinstance(h, bool) or not isinstance(h, int) or h < 1 for h in hidden):
            raise ValueError(f"hidden: expected positive layer widths, got {hidden!r}")
        if activation not in _ACTIVATIONS:
            raise ValueError(
                f"activation: expected one of {sorted(_ACTIVATIONS)}, got {activation!r}"
            )
        self._hidden, self._activation = hidden, activation
        super().__init__(mdp, device=device, seed=seed)

    def _build(self, n_features: int) -> nn.Module:
        layers: list[nn.Module] = []
        width = n_features
        for h in self._hidden:
            layers += [nn.Linear(width, h, dtype=torch.float32), _ACTIVATIONS[self._activation]()]
            width = h
        layers.append(nn.Linear(width, 1, dtype=torch.float32))
        return nn.Sequential(*layers)


# ---------------------------------------------------------------------------------- fitting
def fit_maxent(
    model: MaxEntIRL,
    states: Any,
    actions: Any,
    *,
    steps: int = 200,
    lr: float = 0.05,
    optimizer: str = "adam",
    horizon: int | None = None,
    discount: bool = True,
    recursion: str = "weighted",
    weight_decay: float = 0.0,
    eval_fn: Callable[[MaxEntIRL], dict[str, Any]] | None = None,
    eval_every: int = 10,
    callback: Callback | None = None,
    seed: int = 0,
) -> FitResult:
    """Fit a MaxEnt reward to demonstrated trajectories by maximum likelihood.

    Each step runs the soft backward pass and the forward visitation pass over the
    demonstrations' horizon (Ziebart et al. 2008, Algorithm 1) and ascends
    ``dl/dr = mu_D - mu_pi`` through the reward model (Wulfmeier et al. 2016, eq. 11): the
    surrogate ``-(mu_D - mu_pi) . r`` has exactly that gradient, so autograd differentiates
    only the reward network, never the passes. Calling convention as ``vrirl.fit_irl``'s,
    for trajectories (not flat pairs: the passes need each trajectory's steps in order).

    Args:
        model: ``MaxEntIRL`` or ``DeepMaxEntIRL``, updated in place.
        states: int ``[n, L+1]`` trajectories (numpy or torch); or of different lengths,
            as per-trajectory lists or padded with -1 after each end, where every one
            shorter than the longest ends in a terminal state (``_trajectories``).
        actions: int ``[n, L]`` (or lists, or padded, like ``states``).
        steps: optimiser updates (default 200).
        lr: learning rate (default 0.05, for Adam on the linear model; 1e-2 suits the MLP).
        optimizer: ``"adam"`` (default) or ``"sgd"``.
        horizon: use the first ``H <= L`` steps of each demonstration (default: all ``L``).
        discount: weight step ``t`` by ``gamma^t`` (default) or 1, in both passes and in
            ``mu_D`` (module docstring); the ``"weighted"`` recursion only.
        recursion: ``"weighted"`` (default): the module docstring's ``Q_t = E[w_t r +
            V_{t+1}]``, ascended by the visitation difference. ``"discounted"``: soft value
            iteration at unit temperature over the horizon, ``Q_t = E[r + gamma V_{t+1}]``
            (``RECURSIONS``), the finite-horizon form of a stationary Boltzmann
            demonstrator with discount gamma (Wulfmeier et al. 2016 iterate it to
            convergence); its likelihood ``l(r)`` is not the visitation difference's, so
            autograd differentiates it through the backward pass (no forward pass).
        weight_decay: the optimiser's L2 weight decay (default 0).
        eval_fn: ``eval_fn(model) -> dict`` merged into each history row.
        eval_every: steps between history rows (default 10); step 0 and the last step
            always get one.
        callback: called with each history row.
        seed: for parity with ``fit_irl``; the full-batch fit is deterministic.

    Returns:
        ``FitResult``. Rows carry ``step``, ``loss`` (negative log-likelihood per step
        of the horizon, ``-l(r) / H``, at the parameters the step started from, as in
        ``fit_irl``; with terminal states the steps after an episode's end count in ``H``
        and add nothing to ``l``), ``trajectory_nll`` (``-l(r)``) and ``seconds``. The model ends
        with the last step's parameters.
    """
    if not isinstance(model, MaxEntIRL):
        raise ValueError(f"model: expected a MaxEntIRL or DeepMaxEntIRL, got {type(model)!r}")
    for name, value, least in (("steps", steps, 0), ("eval_every", eval_every, 1)):
        if isinstance(value, bool) or not isinstance(value, int) or value < least:
            raise ValueError(f"{name}: expected an integer >= {least}, got {value!r}")
    lr = float(lr)
    if not (math.isfinite(lr) and lr > 0):
        raise ValueError(f"lr: expected a finite positive learning rate, got {lr!r}")
    mdp, dev = model.mdp, model.device
    s, a = _trajectories(
        states, actions, mdp.n_states, mdp.n_actions, dev, mdp.terminal, horizon=horizon
    )
    horizon = a.shape[1]
    cfg = LoopConfig(
        steps=steps,
        lr=lr,
        optimizer=optimizer,
        weight_decay=weight_decay,
        floor=None,
        eval_every=eval_every,
    )
    if recursion not in RECURSIONS:
        raise ValueError(f"recursion: expected one of {RECURSIONS}, got {recursion!r}")
    objective = _MaxEntObjective(model, s, a, discount, recursion)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed_number(seed))
        return train(model, objective, cfg, eval_fn=eval_fn, callback=callback)


class _MaxEntObjective:
    """The MaxEnt likelihood for the loop: one soft backward pass and one forward
    visitation pass per update (the discounted recursion: the backward pass alone, with
    autograd); the row's loss is at the parameters the step started from."""

    def __init__(
        self,
        model: MaxEntIRL,
        s: torch.Tensor,
        a: torch.Tensor,
        discount: bool,
        recursion: str = "weighted",
    ):
        mdp, horizon = model.mdp, a.shape[1]
        self.model, self.discount, self.horizon = model, discount, horizon
        self.discounted = recursion == "discounted"
        # The discounted recursion: unit weights, the MDP's gamma on the continuation.
        self.weights = _weights(mdp.gamma, horizon, discount and not self.discounted)
        self.gamma = mdp.gamma if self.discounted else 1.0
        if not self.discounted:  # the visitation gradient's terms (autograd needs neither)
            self.mu_d = empirical_visitation(
                s, mdp.n_states, gamma=mdp.gamma if discount else 1.0, terminal=mdp.terminal
            )
            self.d0 = start_distribution(s[:, 0], mdp.n_states)
        self.t_idx = torch.arange(horizon, device=model.device).expand(a.shape)
        self.s_now, self.a = s[:, :-1], a
        # The steps that count: all of them, or those before a terminal state was reached.
        self.live = None if mdp.terminal is None else _steps_in_episode(s, mdp.terminal)

    def _nll(self, log_pi: torch.Tensor) -> torch.Tensor:
        """``-l(r)``: the demonstrations' negative log-likelihood per trajectory (float64)."""
        steps = log_pi[self.t_idx, self.s_now, self.a].double()
        if self.live is not None:
            steps = torch.where(self.live, steps, 0.0)
        return -steps.sum(-1).mean()

    def _update(self, log_pi: torch.Tensor) -> Update:
        traj_nll = float(self._nll(log_pi.detach()))
        return Update(traj_nll / self.horizon, {"trajectory_nll": traj_nll})

    def start(self) -> Update:
        with torch.no_grad():
            r = self.model.reward()
            return self._update(self.model._tables.backward(r, self.weights, self.gamma))

    def backward(self, step: int) -> Update:
        tables = self.model._tables
        r = self.model.reward()
        if self.discounted:
            log_pi = tables.backward(r, self.weights, self.gamma)
            self._nll(log_pi).backward()
            return self._update(log_pi)
        with torch.no_grad():
            log_pi = tables.backward(r.detach(), self.weights)
            mu_pi = tables.forward(log_pi, self.d0, self.weights)
        # d(-l)/dr = -(mu_D - mu_pi); the surrogate carries it into the parameters.
        surrogate = -torch.dot(self.mu_d - mu_pi, r)
        surrogate.backward()
        return self._update(log_pi)

    def holdout_loss(self) -> None:
        return None
