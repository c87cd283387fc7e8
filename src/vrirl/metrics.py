"""Metrics for recovered rewards, values and policies.

A VR function is identifiable only up to a constant c (r shifts by c (1 - gamma); on a
terminal state, which has no V after it, by c) and the Boltzmann likelihood only up to the
scale that beta absorbs, so rewards are compared with shift- and scale-invariant metrics
(Pearson, Spearman, and EPIC, which is invariant to potential shaping as well) and through
the policies they induce (expected value difference, policy agreement). Where some states
are terminal, c moves terminal and other states' rewards apart, which Pearson and
Spearman see and EPIC does not (it is a shaping by the constant potential -c).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from vrirl.demos import as_pairs
from vrirl.equations import continuation, expect, gather
from vrirl.mdp import PROB_TOL, TabularMDP, as_tensor, require_finite, terminal_mask
from vrirl.parallel import all_reduce_max, all_reduce_sum
from vrirl.solvers import greedy_policy, policy_evaluation, value_iteration

__all__ = [
    "TransitionReward",
    "canonicalize_reward",
    "epic",
    "expected_value_difference",
    "mean_abs_q_error",
    "mean_total_variation",
    "nll_per_step",
    "pearson",
    "pearson_sharded",
    "policy_agreement",
    "q_error",
    "shaped",
    "spearman",
    "total_variation",
]


def _np(x: Any) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        return x.detach().cpu().double().numpy().reshape(-1)
    return np.asarray(x, dtype=np.float64).reshape(-1)


def _correlation(saa: float, sbb: float, sab: float, constant: bool) -> float:
    """Pearson's r from the centred sums ``saa, sbb, sab``; nan where a side is
    ``constant`` (all its values equal: centring ``[0.1] * 7`` leaves deviations of 1e-17,
    round-off of the mean, which no threshold on them tells from a real tiny spread)."""
    if constant or not saa * sbb > 0:
        return float("nan")
    return sab / float(np.sqrt(saa * sbb))


def _paired(x: Any, y: Any, name: str) -> tuple[np.ndarray, np.ndarray]:
    """``x`` and ``y`` as float64 vectors, once their shapes agree as given: a ``[2, 3]``
    and a ``[3, 2]`` (a Q table and its transpose) hold as many numbers, not the same
    entries in the same places."""
    shape_x, shape_y = tuple(np.shape(x)), tuple(np.shape(y))
    if shape_x != shape_y:
        raise ValueError(f"{name}: shapes differ, {shape_x} vs {shape_y}")
    return _np(x), _np(y)


def pearson(x: Any, y: Any) -> float:
    """Pearson correlation of two ``[n]`` arrays (any equal shapes, read flat; nan when
    either is constant or holds NaN or inf)."""
    a, b = _paired(x, y, "pearson")
    constant = a.size == 0 or a.min() == a.max() or b.min() == b.max()
    a, b = a - a.mean(), b - b.mean()
    return _correlation(float((a * a).sum()), float((b * b).sum()), float((a * b).sum()), constant)


def pearson_sharded(x: torch.Tensor, y: torch.Tensor) -> float:
    """``pearson`` of two vectors split over the ranks of a process group: ``x, y [n_own]``
    are this rank's parts (any lengths, rank order irrelevant); every rank gets the same
    value, that of the concatenated vectors (to float64 round-off).

    Two all-reduces of three float64 sums, means first and then centred moments, so no
    rank holds the whole vectors and the sums do not cancel. Every rank must call it.
    """
    a, b = x.detach().double().reshape(-1), y.detach().double().reshape(-1)
    if a.shape != b.shape:
        raise ValueError(f"pearson_sharded: shapes differ, {tuple(a.shape)} vs {tuple(b.shape)}")
    n, sa, sb = all_reduce_sum([a.numel(), float(a.sum()), float(b.sum())], a.device)
    if n == 0:
        return float("nan")
    # Every rank's extremes (an empty shard has none): constant where max == min overall.
    ends = [float(t.max()) if t.numel() else -math.inf for t in (a, -a, b, -b)]
    a_max, a_neg_min, b_max, b_neg_min = all_reduce_max(ends, a.device)
    constant = a_max == -a_neg_min or b_max == -b_neg_min
    a, b = a - sa / n, b - sb / n
    saa, sbb, sab = all_reduce_sum(
        [float(a.square().sum()), float(b.square().sum()), float((a * b).sum())], a.device
    )
    return _correlation(saa, sbb, sab, constant)


def spearman(x: Any, y: Any) -> float:
    """Spearman rank correlation of two ``[n]`` arrays (any equal shapes, read flat; ties
    get average ranks; nan as ``pearson``'s)."""
    a, b = _paired(x, y, "spearman")
    return pearson(_ranks(a), _ranks(b))


def _ranks(x: np.ndarray) -> np.ndarray:
    """Ranks 1..n of ``x [n]``, ties sharing their average rank (``scipy.stats.rankdata``'s
    default, without importing scipy.stats, about 1 CPU s); all NaN when ``x`` has a NaN
    or an infinity (as ``pearson`` is then)."""
    x = np.asarray(x, dtype=np.float64).reshape(-1)
    if not np.isfinite(x).all():
        return np.full(x.shape, np.nan)
    order = np.argsort(x, kind="stable")
    sorted_x = x[order]
    first = np.r_[True, sorted_x[1:] != sorted_x[:-1]]  # where each run of ties starts
    starts = np.flatnonzero(first)
    ends = np.r_[starts[1:], x.size]
    ranks = np.empty(x.size)
    ranks[order] = ((starts + ends + 1) / 2.0)[np.cumsum(first) - 1]
    return ranks


def mean_abs_q_error(q: Any, q_ref: Any) -> float:
    """``mean |Q - Q_ref|`` over all entries of two ``[S, A]`` arrays (of one shape:
    ``ValueError`` otherwise, where numpy would broadcast)."""
    shapes = [tuple(x.shape) if hasattr(x, "shape") else np.shape(x) for x in (q, q_ref)]
    if shapes[0] != shapes[1]:
        raise ValueError(f"mean_abs_q_error: shapes differ, {shapes[0]} vs {shapes[1]}")
    return float(np.abs(_np(q) - _np(q_ref)).mean())


def q_error(q: Any, q_ref: Any) -> float:
    """Relative Q error: ``mean |Q - Q_ref| / mean |Q_ref|`` (0 is exact; inf, or nan
    for ``Q = 0``, where ``Q_ref`` is 0 everywhere)."""
    err, scale = mean_abs_q_error(q, q_ref), float(np.abs(_np(q_ref)).mean())
    if scale == 0.0:  # relative to nothing: exact (0 / 0) is nan, like any other error
        return float("inf") if err > 0 else float("nan")
    return err / scale


def expected_value_difference(
    mdp: TabularMDP,
    true_reward: Any,
    recovered_reward: Any,
    backup: str = "max",
    *,
    v_opt: Any = None,
    q_recovered: Any = None,
) -> float:
    """EVD: value of the optimal policy minus that of the recovered reward's greedy policy.

    Both values are returns under the true reward (no entropy bonus), averaged over a
    uniform start distribution on the states where an episode can start: every state
    without terminal states, the non-terminal ones with them (an episode that starts in a
    terminal state has already ended, and every policy's value there is 0, so counting
    them would only dilute the difference); 0 means the recovered reward induces optimal
    behaviour.
    Needs a full model. The greedy policy takes the first of tied actions: where the
    recovered Q ties (a constant recovered reward, a state with one action) EVD is
    defined but rests on that order, which round-off in Q can decide.

    Args:
        mdp: the full model.
        true_reward, recovered_reward: ``[S]`` rewards received on arrival.
        backup: the backup the recovered reward is planned with (eq. 7's max by default;
            a soft one plans as a MaxEnt model would). The optimal value is always the
            hard max's: a soft V* holds an entropy bonus that no policy's return has.
        v_opt: the true reward's optimal ``V* [S]`` (hard max) when already known (an
            ``ObjectGrid``'s ``v``); None (default) solves for it by value iteration.
            Given, the true reward is kept as it is, so a constant offset in it far
            beyond its spread rides the stored float32 probabilities' round-off (rows
            summing to 1 within ~4e-8) into the values: on 6 states with an offset of
            1e6, the true reward's own EVD came out 0.53. For such rewards pass None,
            which takes the constant out first (without terminal states).
        q_recovered: the recovered reward's optimal ``Q [S, A]`` under ``backup`` when
            already known; for a VR model's own reward (eq. 8) that is the model's ``q()``
            (eq. 6), which satisfies the Bellman optimality equation of ``r = f - gamma V``
            under the model's backup for every parameter value; None (default) solves for
            it by value iteration.
    """
    r_true = as_tensor(true_reward, torch.float64, "true_reward").to(mdp.device)
    # Without terminal states a constant c added to a reward changes no greedy policy and
    # moves every value by c / (1 - gamma); taken out first (one of the reward's own
    # values, so a constant reward becomes exactly 0 and keeps its ties), an offset of
    # 1e12 cannot ride the stored float32 probabilities' round-off (rows summing to 1
    # within about 6e-8) into V state by state. A given V* keeps the true reward as it
    # is: it carries that round-off itself, which V^pi's must then match.
    episodic = mdp.terminal is not None and bool(mdp.terminal.any())
    if not episodic and v_opt is None and r_true.numel():
        r_true = r_true - r_true.reshape(-1)[0]
    if v_opt is None:
        v_opt, _ = value_iteration(mdp, r_true)
    else:
        v_opt = require_finite(as_tensor(v_opt, torch.float64, "v_opt"), "v_opt")
        v_opt = v_opt.to(mdp.device).reshape(-1)
        if v_opt.shape != r_true.reshape(-1).shape:
            raise ValueError(f"v_opt: expected shape [S={mdp.n_states}], got {tuple(v_opt.shape)}")
    if q_recovered is None:
        recovered = as_tensor(recovered_reward, torch.float64, "recovered_reward")
        if not episodic and recovered.numel():
            recovered = recovered - recovered.reshape(-1)[0]
        _, q_recovered = value_iteration(mdp, recovered.to(mdp.device), backup=backup)
    else:
        q_recovered = _q_table(q_recovered, "q_recovered").to(mdp.device)
        if q_recovered.shape != (mdp.n_states, mdp.n_actions):
            raise ValueError(
                f"q_recovered: expected shape [S={mdp.n_states}, A={mdp.n_actions}], "
                f"got {tuple(q_recovered.shape)}"
            )
    v_pi = policy_evaluation(mdp, r_true, greedy_policy(q_recovered))
    starts = _acting_states(mdp.terminal, mdp.n_states)
    if starts is None:
        return float((v_opt - v_pi).mean())
    if not bool(starts.any()):  # every episode has ended before it starts
        return 0.0
    return float((v_opt - v_pi)[starts.to(v_pi.device)].mean())


def policy_agreement(q: Any, q_ref: Any, terminal: Any = None) -> float:
    """Fraction of states where the greedy actions of ``q`` and ``q_ref [S, A]`` agree.

    ``terminal``: bool ``[S]`` (``TabularMDP.terminal``) or None. No action is taken in a
    terminal state (arriving there ends the episode), so its greedy action means nothing
    and only the other states are counted; with every state terminal the fraction is nan.
    """
    a = _q_table(q, "q")
    b = _q_table(q_ref, "q_ref")
    if a.shape != b.shape:
        raise ValueError(f"policy_agreement: shapes differ, {tuple(a.shape)} vs {tuple(b.shape)}")
    same = (a.argmax(-1) == b.argmax(-1)).double()
    acting = _acting_states(terminal, a.shape[0])
    if acting is None:
        return float(same.mean())
    return float(same[acting.to(same.device)].mean()) if bool(acting.any()) else float("nan")


def _acting_states(terminal: Any, n_states: int) -> torch.Tensor | None:
    """The states where an agent acts, bool ``[S]``: the non-terminal ones; None where
    there is no terminal state (every state)."""
    ends = terminal_mask(terminal, n_states, torch.device("cpu"))
    return None if ends is None or not bool(ends.any()) else ~ends


def _q_table(q: Any, name: str) -> torch.Tensor:
    """``q`` as a float64 ``[S, A]`` table whose greedy actions mean something: 2-D and
    without NaN (``argmax`` would take a NaN row's first action; -inf, an action ruled
    out, is a value)."""
    t = as_tensor(q, torch.float64, name)
    if t.ndim != 2:
        raise ValueError(f"{name}: expected shape [S, A], got {tuple(t.shape)}")
    if bool(torch.isnan(t).any()):
        raise ValueError(f"{name}: contains NaN")
    return t


_LOG_PROB_SLACK = 1e-5
"""How far above 0 a log-probability may stand (a float32 log-softmax's round-off)."""


def nll_per_step(log_policy: Any, states: Any, actions: Any) -> float:
    """Mean negative log-likelihood per demonstrated step (eq. 11 divided by M).

    ``log_policy [S, A]``; ``states``/``actions`` as accepted by ``fit_irl``. Weighted
    ``DemoPairs`` (``DemoPairs.weighted``) give the weighted mean, ``-sum_m w_m log
    P(a_m|s_m) / sum_m w_m``, as the fit's likelihood takes them.
    """
    lp = as_tensor(log_policy, torch.float64, "log_policy")
    if lp.ndim != 2:
        raise ValueError(f"log_policy: expected shape [S, A], got {tuple(lp.shape)}")
    # Probabilities given for log-probabilities gave a negative "NLL" without a word.
    if lp.numel() and float(lp.max()) > _LOG_PROB_SLACK:
        raise ValueError(
            f"log_policy: expected log-probabilities (at most 0), got a largest entry of "
            f"{float(lp.max()):.4g} (probabilities? pass their log)"
        )
    pairs = as_pairs(states, actions, lp.shape[0], lp.shape[1])
    taken = lp.cpu()[pairs.states.cpu(), pairs.actions.cpu()]
    if pairs.weight is None:
        return float(-taken.mean())
    w = pairs.weight.cpu().double()
    return float(-(w * taken).sum() / w.sum())


# ----------------------------------------------------------------------------------- EPIC
# Relative spread under which a canonical reward counts as constant (float64 round-off).
_CONSTANT = 1e-12


@dataclass(frozen=True)
class TransitionReward:
    """A reward of the transition ``(s, a, s')`` in a form EPIC canonicalises in O(S·A·K):

        R(s, a, s') = departure[s] + action[s, a] + arrival[s']

    Any of the three parts may be None (zero). It covers a reward received in the state
    left (``departure [S]``), one of the state and action (``action [S, A]``), vrirl's
    reward received on arrival (``arrival [S]``), and each of these after potential
    shaping ``gamma Phi(s') - Phi(s)`` (``shaped``), without a dense ``[S, A, S]`` array.
    """

    departure: Any = None
    action: Any = None
    arrival: Any = None


def shaped(
    reward: Any, potential: Any, gamma: float, terminal: Any = None
) -> TransitionReward | torch.Tensor:
    """``R(s, a, s') + gamma Phi(s') - Phi(s)`` (Ng et al. 1999): the same optimal policies.

    Args:
        reward: ``[S]`` (received on arrival), ``[S, A]``, a ``TransitionReward``, or a
            dense ``[S, A, S]`` reward.
        potential: ``Phi [S]``.
        gamma: the discount of the shaping term.
        terminal: bool ``[S]`` (``TabularMDP.terminal``) or None: no potential follows
            the end of an episode, ``gamma (1 - T(s')) Phi(s') - Phi(s)``, which keeps
            the optimal policies of an episodic problem.

    Returns:
        A ``TransitionReward`` with float64 parts; a dense float64 ``[S, A, S]`` for a
        dense reward.
    """
    phi = as_tensor(potential, torch.float64, "potential").reshape(-1)
    gamma = float(gamma)
    ends = None if terminal is None else as_tensor(terminal, torch.bool, "terminal").reshape(-1)
    if ends is not None and ends.shape != phi.shape:
        raise ValueError(
            f"terminal: expected the shape of potential {list(phi.shape)}, got {list(ends.shape)}"
        )
    phi_next = continuation(phi, ends)  # Phi after arriving
    if isinstance(reward, TransitionReward):
        base = reward
    else:
        r = as_tensor(reward, torch.float64, "reward")
        if r.ndim == 1:
            base = TransitionReward(arrival=r)
        elif r.ndim == 2:
            base = TransitionReward(action=r)
        elif r.ndim == 3:
            _same_states(r.shape[0], phi, "reward")
            if r.shape[2] != r.shape[0]:
                raise ValueError(f"reward: expected [S, A, S], got shape {tuple(r.shape)}")
            return r + gamma * phi_next[None, None, :] - phi[:, None, None]
        else:
            raise ValueError(
                "reward: expected [S], [S, A], [S, A, S] or a TransitionReward, "
                f"got shape {tuple(r.shape)}"
            )
    for part in (base.departure, base.action, base.arrival):
        t = None if part is None else as_tensor(part, torch.float64, "reward")
        if t is not None and t.ndim > 0:  # a scalar part broadcasts over any S
            _same_states(t.shape[0], phi, "reward")

    def plus(part: Any, extra: torch.Tensor) -> torch.Tensor:
        if part is None:
            return extra
        return as_tensor(part, torch.float64, "reward") + extra

    action = None if base.action is None else as_tensor(base.action, torch.float64, "reward")
    return TransitionReward(
        departure=plus(base.departure, -phi),
        action=action,
        arrival=plus(base.arrival, gamma * phi_next),
    )


def _same_states(n_states: int, phi: torch.Tensor, name: str) -> None:
    """``ValueError`` unless ``name`` covers as many states as the potential ``phi [S]``."""
    if n_states != phi.numel():
        raise ValueError(
            f"potential: expected one value per state of {name} ({n_states}), got {phi.numel()}"
        )


def _distribution(p: Any, shape: tuple[int, ...], name: str, device: torch.device) -> torch.Tensor:
    """A probability vector of ``shape`` (uniform for None), checked, float64 on ``device``."""
    if p is None:
        return torch.full(shape, 1.0 / shape[-1], dtype=torch.float64, device=device)
    d = as_tensor(p, torch.float64, name).to(device)
    if tuple(d.shape) != shape:
        raise ValueError(f"{name}: expected shape {list(shape)}, got {list(d.shape)}")
    if not bool(torch.isfinite(d).all()) or bool((d < 0).any()):
        raise ValueError(f"{name}: expected non-negative finite probabilities")
    if bool(((d.sum(-1) - 1.0).abs() > PROB_TOL).any()):
        raise ValueError(f"{name}: the probabilities do not sum to 1")
    return d


@dataclass(frozen=True)
class _Canonical:
    """A canonical reward ``C(s, a, s') = u[s, a] + v[s'] (+ z[s, a, k])`` and its scale.

    ``z`` (at the successor slots) only for a dense reward; ``scale`` is the largest
    ``|R|`` of the reward it came from, to tell round-off from spread.
    """

    u: torch.Tensor
    v: torch.Tensor
    z: torch.Tensor | None
    scale: float

    def at_slots(self, successors: torch.Tensor) -> torch.Tensor:
        """``C`` at every ``(s, a, successors[s, a, k])`` -> ``[S, A, K]``."""
        c = self.u[..., None] + gather(self.v, successors)
        return c if self.z is None else c + self.z


def _parts(reward: Any, mdp: TabularMDP, name: str) -> tuple[torch.Tensor, Any, Any]:
    """``R(s, a, s') = x[s, a] + y[s'] (+ dense[s, a, s'])`` from any accepted form:
    ``(x [S, A], y [S] or None, dense [S, A, S] or None)``, float64 on the MDP's device."""
    n_states, n_actions, dev = mdp.n_states, mdp.n_actions, mdp.device
    zeros = torch.zeros(n_states, n_actions, dtype=torch.float64, device=dev)
    if not isinstance(reward, TransitionReward):
        r = as_tensor(reward, torch.float64, name).to(dev)
        if r.ndim == 3:
            if tuple(r.shape) != (n_states, n_actions, n_states):
                raise ValueError(
                    f"{name}: a dense reward must have shape [S, A, S] = "
                    f"{[n_states, n_actions, n_states]}, got {list(r.shape)}"
                )
            if not bool(torch.isfinite(r).all()):
                raise ValueError(f"{name}: contains non-finite values")
            return zeros, None, r
        if r.ndim not in (1, 2):
            raise ValueError(
                f"{name}: expected [S], [S, A], [S, A, S] or a TransitionReward, "
                f"got shape {list(r.shape)}"
            )
        reward = TransitionReward(arrival=r) if r.ndim == 1 else TransitionReward(action=r)
    parts = {}
    for part, shape in (
        ("departure", (n_states,)),
        ("action", (n_states, n_actions)),
        ("arrival", (n_states,)),
    ):
        value = getattr(reward, part)
        if value is None:
            continue
        t = as_tensor(value, torch.float64, f"{name}.{part}").to(dev)
        if tuple(t.shape) != shape:
            raise ValueError(f"{name}.{part}: expected shape {list(shape)}, got {list(t.shape)}")
        if not bool(torch.isfinite(t).all()):
            raise ValueError(f"{name}.{part}: contains non-finite values")
        parts[part] = t
    x = zeros
    if "departure" in parts:
        x = x + parts["departure"][:, None]
    if "action" in parts:
        x = x + parts["action"]
    return x, parts.get("arrival"), None


def _canonical(
    reward: Any, mdp: TabularMDP, d_s: torch.Tensor, d_a: torch.Tensor, name: str
) -> _Canonical:
    """Definition 4.1 with ``m(x) = E_{A ~ D_A, S' ~ D_S} R(x, A, S')``:
    ``C = R(s, a, s') + gamma m(s') - m(s) - gamma E_{D_S} m``.

    For ``R = x(s, a) + y(s')``, ``m = mean_a x + E_{D_S} y`` costs O(S·A) and
    ``C = [x - m(s) - gamma E m] + [y + gamma m](s')``; a dense ``R`` costs O(S·A·S).
    """
    x, y, dense = _parts(reward, mdp, name)
    gamma = mdp.gamma
    succ = mdp.successors
    ends = mdp.terminal
    if ends is not None and bool(ends.any()):
        return _canonical_episodic(x, y, dense, mdp, d_s, d_a, ends)
    # A constant added to R leaves C unchanged (c + gamma c - c - gamma c = 0), so each part
    # loses one of its own values first, exactly: an offset of 1e12 then neither sets the
    # scale that tells a constant reward (nor costs the spread its digits in the sums).
    x = x - x.reshape(-1)[0]
    y = None if y is None else y - y[0]
    dense = None if dense is None else dense - dense.reshape(-1)[0]
    if dense is None:
        m, scale = _expected_reward(x, y, dense, d_s, d_a)
        v = gamma * m if y is None else y + gamma * m
        u = x - (m + gamma * (d_s * m).sum())[:, None]
        return _Canonical(u, v, None, scale)
    m, scale = _expected_reward(x, y, dense, d_s, d_a)
    # R at the slots through the one gather, on the flattened [S * A * S] table.
    rows = torch.arange(mdp.n_states * mdp.n_actions, device=mdp.device)
    flat = rows.view(mdp.n_states, mdp.n_actions, 1) * mdp.n_states + succ
    z = gather(dense.reshape(-1), flat)
    u = -(m + gamma * (d_s * m).sum())[:, None].expand(mdp.n_states, mdp.n_actions)
    return _Canonical(u, gamma * m, z, scale)


def _expected_reward(
    x: torch.Tensor,
    y: torch.Tensor | None,
    dense: torch.Tensor | None,
    d_s: torch.Tensor,
    d_a: torch.Tensor,
) -> tuple[torch.Tensor, float]:
    """``m(s) = E_{a ~ D_A, s' ~ D_S} R(s, a, s')`` ``[S]`` and the reward's scale (the
    largest magnitude of its parts), for ``R = x(s, a) + y(s')`` or a dense ``R``."""
    if dense is not None:
        return ((dense @ d_s) * d_a).sum(-1), float(dense.abs().max())
    m = (x * d_a).sum(-1)
    scale = float(x.abs().max())
    if y is not None:
        m = m + (d_s * y).sum()
        scale += float(y.abs().max())
    return m, scale


def _canonical_episodic(
    x: torch.Tensor,
    y: torch.Tensor | None,
    dense: torch.Tensor | None,
    mdp: TabularMDP,
    d_s: torch.Tensor,
    d_a: torch.Tensor,
    ends: torch.Tensor,
) -> _Canonical:
    """``_canonical`` on a model with terminal states ``T``, whose shaping is
    ``gamma (1 - T(s')) Phi(s') - Phi(s)`` (``shaped``).

    ``C = R(s, a, s') + gamma (1 - T(s')) (m(s') - k) - (m(s) - k)`` with ``m`` as in
    ``_canonical`` and ``k = -gamma E_{D_S}[(1 - T) m] / (1 - gamma E_{D_S}[1 - T])``: a
    shaping of ``R`` by ``Phi = m - k``, and the same for every shaping of ``R`` (a shaping
    by ``Phi`` moves ``m`` by ``gamma E[(1 - T) Phi] - Phi`` and ``k`` by
    ``gamma E[(1 - T) Phi]``). Without terminal states it is ``_canonical``'s form.
    """
    gamma = mdp.gamma
    m, scale = _expected_reward(x, y, dense, d_s, d_a)
    going_on = (d_s * (~ends).double()).sum()
    k = -gamma * (d_s * continuation(m, ends)).sum() / (1.0 - gamma * going_on)
    phi = m - k
    v = gamma * continuation(phi, ends)
    if dense is None:
        return _Canonical(x - phi[:, None], v if y is None else y + v, None, scale)
    rows = torch.arange(mdp.n_states * mdp.n_actions, device=mdp.device)
    flat = rows.view(mdp.n_states, mdp.n_actions, 1) * mdp.n_states + mdp.successors
    z = gather(dense.reshape(-1), flat)
    u = -phi[:, None].expand(mdp.n_states, mdp.n_actions)
    return _Canonical(u, v, z, scale)


def _action_dist(action_dist: Any, mdp: TabularMDP) -> torch.Tensor:
    if action_dist is not None and as_tensor(action_dist, torch.float64, "action_dist").ndim == 2:
        shape: tuple[int, ...] = (mdp.n_states, mdp.n_actions)
    else:
        shape = (mdp.n_actions,)
    return _distribution(action_dist, shape, "action_dist", mdp.device)


def canonicalize_reward(
    reward: Any,
    mdp: TabularMDP,
    state_dist: Any = None,
    action_dist: Any = None,
) -> torch.Tensor:
    """EPIC's canonically shaped reward at the model's successor slots.

    Gleave et al. 2021, "Quantifying Differences in Reward Functions", Definition 4.1:

        C(R)(s, a, s') = R(s, a, s') + E[gamma R(s', A, S') - R(s, A, S') - gamma R(S, A, S')]

    with ``S, S' ~ D_S`` and ``A ~ D_A`` independent. ``C(R)`` is the same for every
    potential shaping of ``R`` (``shaped``), so EPIC compares rewards up to shaping. On a
    model with terminal states the shaping is ``gamma (1 - T(s')) Phi(s') - Phi(s)`` (no
    potential after the episode's end) and ``C`` is the shaping of ``R`` that is the same
    for all of them (``_canonical_episodic``). With
    ``m(x) = E_{A, S'} R(x, A, S')`` this is ``R(s, a, s') + gamma m(s') - m(s) -
    gamma E_S m(S)``, evaluated here at every ``(s, a, successors[s, a, k])``.

    Args:
        reward: ``[S]`` vrirl's reward received on arrival (``R(s, a, s') = r(s')``),
            ``[S, A]`` a reward ``R(s, a)``, a ``TransitionReward`` (any of these plus
            shaping), or a dense ``[S, A, S]`` ``R(s, a, s')`` (tiny models only: computing
            ``m`` costs O(S·A·S)).
        mdp: a full ``TabularMDP`` (every successor is a modelled state).
        state_dist: ``D_S [S]``; None for uniform.
        action_dist: ``D_A [A]``, or ``D_A(a | s)`` ``[S, A]``; None for uniform.

    Returns:
        float64 ``[S, A, K]``; zero-probability padding slots hold values that carry no
        weight. Cost O(S·A·K) for all but the dense form.
    """
    mdp.require_full("canonicalize_reward")
    d_s = _distribution(state_dist, (mdp.n_states,), "state_dist", mdp.device)
    d_a = _action_dist(action_dist, mdp)
    return _canonical(reward, mdp, d_s, d_a, "reward").at_slots(mdp.successors)


def epic(
    r1: Any,
    r2: Any,
    mdp: TabularMDP,
    state_dist: Any = None,
    action_dist: Any = None,
) -> float:
    """EPIC distance between two rewards (Gleave et al. 2021), in ``[0, 1]``.

    Both rewards are canonicalised (``canonicalize_reward``, Definition 4.1) and compared
    with the Pearson distance ``sqrt((1 - rho) / 2)`` (their eq. 2) over the coverage
    distribution of the model's own transitions, ``D(s, a, s') = D_S(s) D_A(a | s)
    P(s' | s, a)``: the sparse successors. Cost O(S·A·K) (five eq.-6 expectations of
    ``[S]`` vectors) for all but dense rewards, so it runs at 10^6 states.

    0 means equivalent up to potential shaping and a positive scale (the same optimal
    policies under every dynamics); the distance is symmetric and a pseudometric. nan when
    either canonical reward is constant on the coverage distribution (as ``pearson``).

    Args:
        r1, r2: each ``[S]`` (received on arrival, vrirl's convention), ``[S, A]``, a
            ``TransitionReward``, or a dense ``[S, A, S]`` reward (tiny models).
        mdp: a full ``TabularMDP``.
        state_dist: ``D_S [S]``, for the canonicalisation and the coverage; None: uniform.
        action_dist: ``D_A [A]`` or ``[S, A]``; None: uniform.
    """
    mdp.require_full("epic")
    d_s = _distribution(state_dist, (mdp.n_states,), "state_dist", mdp.device)
    d_a = _action_dist(action_dist, mdp)
    c1 = _canonical(r1, mdp, d_s, d_a, "r1")
    c2 = _canonical(r2, mdp, d_s, d_a, "r2")
    succ, probs = mdp.successors, mdp.probs
    # Coverage weight of each (s, a); each slot k adds P(s'|s, a). The stored float32
    # probabilities sum to 1 only to round-off, so the weights are normalised by their
    # float64 total: every moment below is then exact for the stored model.
    w = d_s[:, None] * d_a.expand(mdp.n_states, mdp.n_actions)
    probs = probs.double()  # once, not in each expectation
    p_sum = probs.sum(-1)
    w = w / (w * p_sum).sum()
    if c1.z is None and c2.z is None:
        # C_i = u_i(s, a) + v_i(s'): the moments are expectations (eq. 6) of [S] vectors,
        # E_P v_i and E_P v_i v_j, with each half centred on the coverage first.
        u1, u2 = c1.u - (w * p_sum * c1.u).sum(), c2.u - (w * p_sum * c2.u).sum()
        ev1, ev2 = expect(c1.v, succ, probs), expect(c2.v, succ, probs)
        mean1, mean2 = (w * ev1).sum(), (w * ev2).sum()
        v1, v2 = c1.v - mean1, c2.v - mean2
        ev1, ev2 = ev1 - mean1 * p_sum, ev2 - mean2 * p_sum

        def moment(ua, ea, va, ub, eb, vb) -> float:
            cross = p_sum * ua * ub + ua * eb + ub * ea + expect(va * vb, succ, probs)
            return float((w * cross).sum())

        var1 = moment(u1, ev1, v1, u1, ev1, v1)
        var2 = moment(u2, ev2, v2, u2, ev2, v2)
        cov = moment(u1, ev1, v1, u2, ev2, v2)
    else:  # a dense reward: a tiny model, so its [S, A, K] table is small

        def mean(t: torch.Tensor) -> torch.Tensor:
            return (w * (t * probs).sum(-1)).sum()

        t1, t2 = c1.at_slots(succ), c2.at_slots(succ)
        t1, t2 = t1 - mean(t1), t2 - mean(t2)
        var1, var2, cov = float(mean(t1 * t1)), float(mean(t2 * t2)), float(mean(t1 * t2))
    std1, std2 = max(var1, 0.0) ** 0.5, max(var2, 0.0) ** 0.5
    # A reward equivalent to a constant leaves only round-off in its canonical form.
    if std1 <= _CONSTANT * c1.scale or std2 <= _CONSTANT * c2.scale:
        return float("nan")
    rho = min(max(cov / (std1 * std2), -1.0), 1.0)
    return float(np.sqrt((1.0 - rho) / 2.0))


# ------------------------------------------------------------------ model discrepancy
def total_variation(p: TabularMDP, q: TabularMDP) -> torch.Tensor:
    """Total variation ``TV(s, a) = 1/2 sum_s' |P(s'|s, a) - Q(s'|s, a)|`` -> float64 ``[S, A]``.

    Sparse: both models' ``(s, a, s')`` entries are merged by an integer key (duplicate
    slots of one row summed), never a dense ``[S, A, N]`` array. Both models need the same
    S and A; their feature rows index the same states. Values lie in ``[0, 1]``.
    """
    if (p.n_states, p.n_actions) != (q.n_states, q.n_actions):
        raise ValueError(
            f"total_variation: models of shape S x A = {p.n_states} x {p.n_actions} and "
            f"{q.n_states} x {q.n_actions}"
        )
    n_rows = max(p.n_rows, q.n_rows)
    n_sa = p.n_states * p.n_actions

    def entries(m: TabularMDP, sign: float) -> tuple[torch.Tensor, torch.Tensor]:
        rows = torch.arange(n_sa, device=m.device)[:, None].expand(n_sa, m.n_successors)
        keys = rows * n_rows + m.successors.reshape(n_sa, -1)
        return keys.reshape(-1).cpu(), sign * m.probs.reshape(-1).double().cpu()

    (kp, wp), (kq, wq) = entries(p, 1.0), entries(q, -1.0)
    keys, inverse = torch.unique(torch.cat([kp, kq]), return_inverse=True)
    diff = torch.zeros(len(keys), dtype=torch.float64).index_add_(0, inverse, torch.cat([wp, wq]))
    tv = torch.zeros(n_sa, dtype=torch.float64).index_add_(0, keys // n_rows, diff.abs())
    return (0.5 * tv).view(p.n_states, p.n_actions)


def mean_total_variation(tv: Any, weights: Any = None) -> float:
    """The mean of ``TV [S, A]`` (``total_variation``), weighted by ``weights [S, A]`` (e.g.
    the demonstrations' visits of each ``(s, a)``) or, with None, over every ``(s, a)``."""
    t = as_tensor(tv, torch.float64, "tv")
    if weights is None:
        return float(t.mean())
    w = as_tensor(weights, torch.float64, "weights").to(t.device)
    if w.shape != t.shape:
        raise ValueError(
            f"weights: expected the shape of tv {tuple(t.shape)}, got {tuple(w.shape)}"
        )
    if bool((w < 0).any()) or float(w.sum()) <= 0:
        raise ValueError("weights: expected non-negative weights with a positive sum")
    return float((t * w).sum() / w.sum())
