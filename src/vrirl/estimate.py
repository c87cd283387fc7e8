"""Transition models learned from data, for IRL when P is not given.

Eq. 6 needs ``P(s' | s, a)``; when it is unknown it is estimated from the demonstrations'
own transitions ``(s_t, a_t, s_{t+1})`` and any extra ones, and the VR function is then
fitted on the estimate exactly as on a known model.

**Tabular** (``estimate_tabular``): the posterior mean of a Dirichlet prior per ``(s, a)``,

    P_hat(s' | s, a) = (n(s, a, s') + alpha b(s' | s, a)) / (n(s, a) + alpha),

with ``n`` the observed counts, ``alpha > 0`` the prior's mass (in pseudo-transitions) and
``b`` a stated fallback distribution, which is all an unseen ``(s, a)`` gets:

- ``"stay"``: ``b = delta_s``, the action does nothing. It assumes no geometry, and it is
  the conservative guess for a model of any MDP: an unseen action's Q is f of where the
  agent already is.
- ``"offsets"``: the pooled successor offsets of the same action. With state coordinates
  ``coords [S, D]`` on a lattice (a grid world), the displacements ``coords[s'] -
  coords[s]`` of action ``a`` are pooled over every source at least the largest observed
  displacement away from the lattice's box faces (where no move can be clipped), and
  ``b(. | s, a)`` applies them at ``s``, clipped to the box. A grid world whose moves are
  the same everywhere but at the walls (the paper's, slip included) is exactly of this
  kind, so the fallback there is the true model up to the pooled frequencies' noise, and
  a rarely demonstrated action borrows strength from every cell where it was taken.

The support of each row is the observed successors and the fallback's (``K`` their
largest number), or the ``max_successors`` most probable (renormalised). Everything is
vectorised over transitions (``torch.unique`` over integer keys), with no loop over states.

**Continuous** (``fit_linear_gaussian``, ``fit_residual``): maximum likelihood of a
linear-Gaussian model ``x' = A x + c + B u_a + eps``, ``eps ~ N(0, Sigma)`` (least squares
for the mean, the residuals' covariance for Sigma), or of a linear-Gaussian correction
``x' = g(x) + G u_a + W x + c + eps`` of known affine dynamics. Both are ``AffineModel``s,
so eq. 6 takes the factored path; Q uses the mean successor (``K = 1``), which is exact
for a VR function linear in ``x'`` and a first-order approximation otherwise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from vrirl.checks import positive_float, positive_int
from vrirl.demos import PAD, as_pairs, check_entries
from vrirl.dynamics import AffineModel
from vrirl.mdp import AffineDynamics, TabularMDP, as_tensor, index_tensor, require_finite

__all__ = [
    "ALPHA_GRID",
    "FALLBACKS",
    "LinearGaussianModel",
    "ResidualModel",
    "TabularEstimate",
    "estimate_tabular",
    "fit_linear_gaussian",
    "fit_residual",
    "gaussian_nll",
    "loo_alpha",
    "transition_triples",
]

FALLBACKS = ("stay", "offsets")


# ------------------------------------------------------------------------------ tabular
def transition_triples(
    states: Any, actions: Any, n_states: int, n_actions: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The transitions ``(s [M], a [M], s' [M])`` of demonstrated trajectories.

    Args:
        states: trajectories int ``[n, L+1]`` (``-1`` padding after a shorter one's end),
            or a list of ``[L_i + 1]`` arrays.
        actions: int ``[n, L]``, or a list of ``[L_i]`` arrays.
        n_states, n_actions: S and A, for the range checks of ``vrirl.demos.as_pairs``.

    Pair ``t`` of a trajectory is ``(states[t], actions[t], states[t + 1])``; the pairs and
    their successors are read by the same ``as_pairs``, so padding and errors are its own.
    """
    # The successors' own faults are named here, at the user's indices: read through
    # as_pairs, states[:, 1:] would be blamed at its own (one step early).
    if isinstance(states, list | tuple):
        for i, (s_i, a_i) in enumerate(zip(states, actions, strict=False)):
            if len(s_i) != len(a_i) + 1:
                raise ValueError(
                    f"states[{i}] has {len(s_i)} entries and actions[{i}] {len(a_i)}: "
                    "transitions need L + 1 states for L actions"
                )
            check_entries(np.asarray(s_i), n_states, f"states[{i}]")
        heads = [np.asarray(t)[:-1] for t in states]
        tails = [np.asarray(t)[1:] for t in states]
    else:
        arr = states.detach().cpu().numpy() if isinstance(states, torch.Tensor) else states
        arr = np.asarray(arr)
        if arr.ndim != 2:
            raise ValueError(
                f"states: expected trajectories [n, L+1] (or a list of them), got shape {arr.shape}"
            )
        check_entries(arr, n_states, "states", padded=True)
        acts = np.asarray(actions.detach().cpu() if isinstance(actions, torch.Tensor) else actions)
        if acts.shape == (arr.shape[0], arr.shape[1] - 1):
            missing = np.argwhere((acts != PAD) & (arr[:, 1:] == PAD))
            if missing.size:
                i, t = (int(v) for v in missing[0])
                raise ValueError(
                    f"states[{i}, {t + 1}] is the padding -1, but actions[{i}, {t}] = "
                    f"{int(acts[i, t])} needs its successor there"
                )
        heads, tails = arr[:, :-1], arr[:, 1:]
    pairs = as_pairs(heads, actions, n_states, n_actions)
    nexts = as_pairs(tails, actions, n_states, n_actions)
    return pairs.states, pairs.actions, nexts.states


@dataclass(frozen=True)
class TabularEstimate:
    """What ``estimate_tabular`` learned: the model, the prior mass it used (chosen, for
    ``alpha='auto'``) and the visits ``n(s, a)`` int64 ``[S, A]`` of the transitions."""

    mdp: TabularMDP
    alpha: float
    visits: torch.Tensor


def estimate_tabular(
    transitions: tuple[Any, Any, Any],
    n_actions: int,
    features: Any,
    gamma: float,
    *,
    alpha: float | str = 1.0,
    fallback: str = "stay",
    coords: Any = None,
    max_successors: int | None = None,
    terminal: Any = None,
) -> TabularEstimate:
    """The Dirichlet posterior-mean model of observed transitions (module docstring).

    Args:
        transitions: ``(s, a, s')``, int ``[M]`` each (``transition_triples`` of the
            demonstrations, concatenated with any extra transitions).
        n_actions: A.
        features: float ``[S, d]``: one row per state, every state is modelled.
        gamma: the discount of the returned model.
        alpha: the prior's mass ``> 0`` in pseudo-transitions per ``(s, a)``, or
            ``"auto"``: chosen by leave-one-out likelihood of the transitions (``loo_alpha``).
        fallback: ``"stay"`` or ``"offsets"`` (needs ``coords``), the prior's base ``b``.
        coords: int ``[S, D]`` lattice coordinates of the states (``"offsets"`` only).
        max_successors: keep only the K most probable successors of each row
            (renormalised); None keeps all of them.
        terminal: bool ``[S]``, the states where episodes end (``TabularMDP.terminal``),
            which no transition can show (none leaves them); None (default): no terminal
            states, so an episodic system's end states would be learned as continuing.

    Returns:
        A ``TabularEstimate`` whose ``mdp`` is a full ``TabularMDP``: successors int64
        ``[S, A, K]``, probs ``[S, A, K]``.
    """
    feats = as_tensor(features, torch.float32, "features")
    n_states = int(feats.shape[0])
    n_actions = positive_int(n_actions, "n_actions")
    transitions = tuple(transitions)  # any iterable of the three arrays
    if len(transitions) != 3:
        raise ValueError(
            f"transitions: expected (states, actions, next_states), got {len(transitions)} arrays"
        )
    s, a, s_next = (
        as_tensor(t, torch.int64, name).reshape(-1).cpu()
        for t, name in zip(transitions, ("states", "actions", "next_states"), strict=True)
    )
    if not (s.shape == a.shape == s_next.shape):
        raise ValueError(
            f"transitions: (s, a, s') of different lengths {len(s)}, {len(a)}, {len(s_next)}"
        )
    for name, t, n in (
        ("states", s, n_states),
        ("actions", a, n_actions),
        ("next_states", s_next, n_states),
    ):
        index_tensor(t, n, name)  # the range check
    if not (isinstance(alpha, str) and alpha == "auto"):
        if isinstance(alpha, bool) or isinstance(alpha, str):
            raise ValueError(
                f"alpha: expected a finite positive prior mass or 'auto', got {alpha!r}"
            )
        alpha = positive_float(alpha, "alpha", "prior mass or 'auto'")
    if fallback not in FALLBACKS:
        raise ValueError(f"fallback: expected one of {FALLBACKS}, got {fallback!r}")
    max_successors = positive_int(max_successors, "max_successors", allow_none=True)
    n_rows = n_states * n_actions
    row = s * n_actions + a  # the (s, a) of each transition
    # Observed counts as (row, s') keys, and the fallback's pseudo-counts alpha b(s'|s, a).
    if fallback == "offsets":
        if coords is None:
            raise ValueError("fallback 'offsets' needs the states' lattice coordinates coords")
        base_succ, base_prob = _offset_fallback(
            as_tensor(coords, torch.int64, "coords").cpu(), s, a, s_next, n_states, n_actions
        )
    else:
        base_succ = torch.arange(n_states).repeat_interleave(n_actions)[:, None]
        base_prob = torch.ones(n_rows, 1, dtype=torch.float64)
    base_rows = torch.arange(n_rows)[:, None].expand_as(base_succ)
    keep = base_prob > 0
    n_obs = len(s)
    keys = torch.cat([row * n_states + s_next, (base_rows * n_states + base_succ)[keep]])
    uniq, inverse = torch.unique(keys, return_inverse=True)
    # Per entry (row, s'): its observed count n and its fallback probability b.
    count = torch.zeros(len(uniq), dtype=torch.float64)
    count.index_add_(0, inverse[:n_obs], torch.ones(n_obs, dtype=torch.float64))
    base = torch.zeros(len(uniq), dtype=torch.float64)
    base.index_add_(0, inverse[n_obs:], base_prob[keep])
    rows, succ = uniq // n_states, uniq % n_states  # sorted by row: torch.unique sorts keys
    if alpha == "auto":
        alpha = loo_alpha(rows, count, base, n_rows)
    mass = count + float(alpha) * base
    mdp = _pack(rows, succ, mass, n_states, n_actions, max_successors, feats, gamma, terminal)
    visits = torch.bincount(row, minlength=n_rows).view(n_states, n_actions)
    return TabularEstimate(mdp, float(alpha), visits)


ALPHA_GRID = tuple(float(10**e) for e in np.linspace(-2, 4, 25))
"""The prior masses ``alpha='auto'`` chooses among: 10^-2 to 10^4, four per decade."""


def loo_alpha(
    rows: torch.Tensor,
    count: torch.Tensor,
    base: torch.Tensor,
    n_rows: int,
    grid: tuple[float, ...] = ALPHA_GRID,
) -> float:
    """The prior mass of ``grid`` that best predicts each transition from all the others.

    Leave-one-out is closed-form for the posterior mean: an observed transition to an
    entry with count ``n_j`` and fallback probability ``b_j``, in a row of ``n`` transitions,
    is predicted with ``(n_j - 1 + alpha b_j) / (n - 1 + alpha)``. The log-likelihood
    ``sum_j n_j log(...)`` is maximised over ``grid``; an entry seen once that the fallback
    cannot reach (``b_j = 0``) is predicted with 0 whatever alpha, so it is left out.
    The fallback ``b`` stays the one pooled from every transition, the left-out one
    included (``"offsets"`` pools an action's moves over all cells): leaving it out of
    the pool too would move the choice only with a handful of trajectories.

    Args:
        rows: int ``[E]``, the ``(s, a)`` row of each entry; count, base: float64 ``[E]``.
        n_rows: ``S A``.
    """
    n_row = torch.zeros(n_rows, dtype=torch.float64).index_add_(0, rows, count)[rows]
    used = (count > 0) & ((count > 1) | (base > 0))
    n_j, b_j, n = count[used], base[used], n_row[used]
    if n_j.numel() == 0:
        return 1.0  # nothing to predict: a neutral default
    alphas = torch.tensor(grid, dtype=torch.float64)[:, None]
    score = (n_j * (torch.log(n_j - 1 + alphas * b_j) - torch.log(n - 1 + alphas))).sum(1)
    if float(score.max() - score.min()) <= 1e-12 * max(1.0, float(score.abs().max())):
        # Every alpha predicts the transitions alike (each row seen once, on its fallback):
        # the data say nothing of alpha, so the neutral default, not the grid's first.
        return 1.0
    return float(alphas[int(score.argmax()), 0])


def _offset_fallback(
    coords: torch.Tensor,
    s: torch.Tensor,
    a: torch.Tensor,
    s_next: torch.Tensor,
    n_states: int,
    n_actions: int,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The pooled-offset base ``b``: successors int ``[S A, J]`` and probabilities float64
    ``[S A, J]`` (zero-padded), rows ``s A + a``.

    Offsets are pooled over sources at least ``R`` (the largest observed displacement
    component) from every box face, where no move is clipped; an action never observed
    there falls back to staying put. Applied offsets are clipped to the box; a clipped
    cell that is no state (a lattice with holes) means staying put.
    """
    if coords.ndim != 2 or coords.shape[0] != n_states:
        raise ValueError(f"coords: expected shape [S={n_states}, D], got {tuple(coords.shape)}")
    lo, hi = coords.min(0).values, coords.max(0).values
    extent = hi - lo + 1
    disp = coords[s_next] - coords[s]  # [M, D]
    reach = int(disp.abs().max()) if disp.numel() else 0
    src = coords[s]
    inside = ((src - lo >= reach) & (hi - src >= reach)).all(1)
    # An offset as one integer: its components shifted to [0, 2R] in base 2R + 1.
    width = 2 * reach + 1
    place = width ** torch.arange(coords.shape[1])
    code = ((disp[inside] + reach) * place).sum(1)
    n_codes = width ** coords.shape[1]
    if n_codes * n_actions >= 2**62:
        raise ValueError(f"coords: {coords.shape[1]} dimensions are too many for offset codes")
    stay = int((reach * place).sum())  # the zero offset's code
    # Offset counts per action as sparse (action, code) entries; every action gets a stay
    # entry too (mass 0 unless observed), which is all an action never seen inside gets.
    every = torch.arange(n_actions)
    keys = torch.cat([a[inside] * n_codes + code, every * n_codes + stay])
    weights = torch.cat(
        [
            torch.ones(int(inside.sum()), dtype=torch.float64),
            torch.zeros(n_actions, dtype=torch.float64),
        ]
    )
    uniq, inverse = torch.unique(keys, return_inverse=True)
    mass = torch.zeros(len(uniq), dtype=torch.float64).index_add_(0, inverse, weights)
    act, codes = uniq // n_codes, uniq % n_codes
    total = torch.zeros(n_actions, dtype=torch.float64).index_add_(0, act, mass)
    mass = torch.where((total[act] == 0) & (codes == stay), torch.ones_like(mass), mass)
    keep = mass > 0
    top_codes, top_counts = _ranked(act[keep], codes[keep], mass[keep], n_actions)  # [A, J]
    q = top_counts / top_counts.sum(1, keepdim=True)
    n_off = top_codes.shape[1]
    offsets = (top_codes[..., None] // place) % width - reach
    cells = (coords[:, None, None, :] + offsets[None]).clamp(lo, hi) - lo
    table = torch.full((int(extent.prod()),), -1, dtype=torch.int64)
    # C-order strides of the box: strides[i] = prod(extent[i + 1:]).
    rev = torch.cumprod(extent.flip(0), 0)
    strides = torch.cat([rev.new_ones(1), rev[:-1]]).flip(0)
    table[((coords - lo) * strides).sum(1)] = torch.arange(n_states)
    succ = table[(cells * strides).sum(-1)]  # [S, A, J]
    here = torch.arange(n_states)[:, None, None].expand_as(succ)
    succ = torch.where(succ < 0, here, succ)
    prob = q[None].expand(n_states, n_actions, n_off)
    return succ.reshape(n_states * n_actions, n_off), prob.reshape(n_states * n_actions, n_off)


def _ranked(
    rows: torch.Tensor,
    values: torch.Tensor,
    mass: torch.Tensor,
    n_rows: int,
    k: int | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Sparse ``(row, value, mass)`` entries as tables ``[n_rows, K]`` of values and masses,
    each row's entries by decreasing mass (ties: the order given) and zero-padded; K is the
    most entries of any row, or ``k`` if smaller (the rest are dropped)."""
    order = torch.sort(mass, descending=True, stable=True).indices
    order = order[torch.sort(rows[order], stable=True).indices]
    rows, values, mass = rows[order], values[order], mass[order]
    per_row = torch.bincount(rows, minlength=n_rows)
    first = torch.cumsum(per_row, 0) - per_row
    rank = torch.arange(len(rows)) - first[rows]
    width = max(int(per_row.max()), 1)
    if k is not None:
        width = min(width, int(k))
    kept = rank < width
    out_values = torch.zeros(n_rows, width, dtype=values.dtype)
    out_mass = torch.zeros(n_rows, width, dtype=torch.float64)
    out_values[rows[kept], rank[kept]] = values[kept]
    out_mass[rows[kept], rank[kept]] = mass[kept]
    return out_values, out_mass


def _pack(
    rows: torch.Tensor,
    succ: torch.Tensor,
    mass: torch.Tensor,
    n_states: int,
    n_actions: int,
    max_successors: int | None,
    features: torch.Tensor,
    gamma: float,
    terminal: Any = None,
) -> TabularMDP:
    """Sparse ``(row, s', mass)`` entries, sorted by row, into ``[S, A, K]`` arrays: each
    row's entries by decreasing mass, the first ``K`` kept and normalised."""
    n_rows = n_states * n_actions
    out_succ, out_prob = _ranked(rows, succ, mass, n_rows, max_successors)
    k = out_succ.shape[1]
    out_prob /= out_prob.sum(1, keepdim=True)
    shape = (n_states, n_actions, k)
    return TabularMDP(out_succ.view(shape), out_prob.view(shape), features, gamma, terminal)


# --------------------------------------------------------------------------- continuous
class _GaussianAffine(AffineModel):
    """An affine model with Gaussian noise ``noise_cov [d, d]`` around its mean successor."""

    noise_cov: torch.Tensor

    def mean(self, x: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """The mean successor of each ``(x_t, a_t)``: ``[B, d]``."""
        return self.drift(x) + self.offsets()[actions]

    def nll(self, x: Any, actions: Any, x_next: Any) -> float:
        """Mean negative log-density (nats per transition) of ``x_next`` given ``(x, a)``."""
        x, acts, x_next = _transitions(x, actions, x_next, self.n_actions)
        with torch.no_grad():
            return gaussian_nll(x_next.double() - self.mean(x, acts).double(), self.noise_cov)


class LinearGaussianModel(_GaussianAffine):
    """``x' = A x + c + B u_a + eps``, ``eps ~ N(0, noise_cov)``: a fitted affine model.

    Attributes: ``A [d, d]``, ``c [d]``, ``G = B [d, m]``, ``u [A, m]`` (the actions'
    vectors; one-hot when the actions have none), ``noise_cov [d, d]``. ``drift(x) = A x +
    c``; ``step`` gives the mean successor (``K = 1``).
    """

    def __init__(
        self,
        A: Any,
        c: Any,
        B: Any,
        u: Any,
        noise_cov: Any,
        gamma: float,
        feature_mean: Any = None,
        feature_std: Any = None,
        max_memory_mb: float | None = None,
    ) -> None:
        super().__init__(None, B, u, gamma, feature_mean, feature_std, max_memory_mb)
        self.A = torch.as_tensor(A, dtype=torch.float32)
        self.c = torch.as_tensor(c, dtype=torch.float32)
        self.noise_cov = torch.as_tensor(noise_cov, dtype=torch.float64)

    def drift(self, x: torch.Tensor) -> torch.Tensor:
        """``A x + c`` for states ``[B, d]`` -> ``[B, d]``."""
        return torch.addmm(self.c, x, self.A.T)


class ResidualModel(_GaussianAffine):
    """Known affine dynamics plus a fitted linear correction on the state:
    ``x' = g(x) + G u_a + W x + c + eps``, ``eps ~ N(0, noise_cov)``.

    ``base`` is the known model (an ``AffineDynamics``); ``W = 0, c = 0`` is the base
    itself. ``drift(x) = g(x) + W x + c``, so eq. 6 keeps the factored path.
    """

    def __init__(self, base: AffineDynamics, W: Any, c: Any, noise_cov: Any) -> None:
        super().__init__(
            None,
            base.G,
            base.u,
            base.gamma,
            getattr(base, "feature_mean", None),
            getattr(base, "feature_std", None),
            getattr(base, "max_memory_mb", None),
        )
        self.base = base
        self.W = torch.as_tensor(W, dtype=torch.float32)
        self.c = torch.as_tensor(c, dtype=torch.float32)
        self.noise_cov = torch.as_tensor(noise_cov, dtype=torch.float64)

    def drift(self, x: torch.Tensor) -> torch.Tensor:
        """``g(x) + W x + c`` for states ``[B, d]`` -> ``[B, d]``."""
        return self.base.drift(x) + torch.addmm(self.c, x, self.W.T)

    def to(self, device: torch.device | str) -> ResidualModel:
        """A copy with its tensors (and the base's) on ``device``."""
        new = super().to(device)
        base = self.base.to(device) if callable(getattr(self.base, "to", None)) else self.base
        new.base = base
        return new


def _transitions(
    x: Any, actions: Any, x_next: Any, n_actions: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Checked float32 ``x [M, d]``, int64 ``actions [M]``, float32 ``x_next [M, d]``."""
    x = as_tensor(x, torch.float32, "states")
    x_next = as_tensor(x_next, torch.float32, "next_states")
    acts = as_tensor(actions, torch.int64, "actions").reshape(-1)
    if x.ndim != 2 or x_next.shape != x.shape or acts.shape[0] != x.shape[0]:
        raise ValueError(
            f"states {tuple(x.shape)}, actions {tuple(acts.shape)}, next_states "
            f"{tuple(x_next.shape)}: expected [M, d], [M] and [M, d]"
        )
    if x.shape[0] == 0:  # a singular solve deep inside, or a model of NaN noise
        raise ValueError("states: no transitions to fit (M = 0)")
    index_tensor(acts, n_actions, "actions")  # the range check
    # A NaN would come out as an all-NaN correction, or as an error naming an inner array.
    return require_finite(x, "states"), acts, require_finite(x_next, "next_states")


def gaussian_nll(residuals: torch.Tensor, cov: torch.Tensor) -> float:
    """Mean ``-log N(residual; 0, cov)`` over rows of ``residuals [M, d]`` (nats)."""
    r = residuals.double()
    chol = torch.linalg.cholesky(cov.double())
    z = torch.linalg.solve_triangular(chol, r.T, upper=False)  # [d, M]
    log_det = 2.0 * torch.log(torch.diagonal(chol)).sum()
    d = r.shape[1]
    return float(0.5 * ((z * z).sum(0).mean() + log_det + d * math.log(2 * math.pi)))


def _least_squares(inputs: torch.Tensor, targets: torch.Tensor, ridge: float) -> torch.Tensor:
    """``argmin_W |inputs W - targets|^2 + ridge |W|^2`` in float64 -> ``[p, d]``.

    The normal equations on standardised inputs (the ridge is then scale-free); the
    intercept column, constant, is left unpenalised by centring.
    """
    xi, y = inputs.double(), targets.double()
    mu_x, mu_y = xi.mean(0), y.mean(0)
    sd = xi.std(0, unbiased=False)
    sd = torch.where(sd > 0, sd, torch.ones_like(sd))
    z = (xi - mu_x) / sd
    gram = z.T @ z + ridge * len(z) * torch.eye(z.shape[1], dtype=torch.float64)
    w = torch.linalg.solve(gram, z.T @ (y - mu_y)) / sd[:, None]  # [p, d]
    b = mu_y - mu_x @ w
    return torch.cat([w, b[None]])  # the last row is the intercept


def _noise_cov(res: torch.Tensor, floor: float) -> torch.Tensor:
    """The residuals' ML covariance ``[d, d]`` plus ``floor`` times its mean variance on the
    diagonal (a dimension the model predicts exactly would make it singular)."""
    r = res.double()
    cov = r.T @ r / len(r)
    scale = float(torch.diagonal(cov).mean()) or 1.0
    return cov + floor * scale * torch.eye(cov.shape[0], dtype=torch.float64)


def fit_linear_gaussian(
    states: Any,
    actions: Any,
    next_states: Any,
    n_actions: int,
    gamma: float,
    *,
    action_vectors: Any = None,
    ridge: float = 1e-8,
    noise_floor: float = 1e-6,
    feature_mean: Any = None,
    feature_std: Any = None,
) -> LinearGaussianModel:
    """Maximum likelihood of ``x' = A x + c + B u_a + eps``, ``eps ~ N(0, Sigma)``.

    Args:
        states, next_states: float ``[M, d]``; actions: int ``[M]``.
        n_actions: A.
        gamma: the discount of the returned model.
        action_vectors: ``u [A, m]``; None: one-hot, ``B u_a`` a free offset per action
            (``c`` is then folded into it and 0), so every action must occur in the
            transitions (``ValueError`` naming those that do not: the offset of an
            action never taken would be the others' frequency-weighted mean, made up);
            with vectors an unseen action's offset is read off ``B``.
        ridge: the least squares' penalty (relative to the standardised inputs' scale).
        noise_floor: added to Sigma's diagonal, relative to its mean variance.
        feature_mean, feature_std: f's input standardisation for the returned model.

    The mean's ML estimate is least squares on ``[x, u_a, 1]``; Sigma's is the residuals'
    covariance.
    """
    u = (
        torch.eye(n_actions)
        if action_vectors is None
        else as_tensor(action_vectors, torch.float32, "action_vectors")
    )
    if u.ndim != 2 or u.shape[0] != n_actions:
        raise ValueError(f"action_vectors: expected [A={n_actions}, m], got {tuple(u.shape)}")
    x, acts, x_next = _transitions(states, actions, next_states, n_actions)
    if action_vectors is None:
        unseen = sorted(set(range(n_actions)) - set(acts.unique().tolist()))
        if unseen:
            shown = ", ".join(map(str, unseen[:10])) + (" ..." if len(unseen) > 10 else "")
            raise ValueError(
                f"actions: {len(unseen)} of the {n_actions} actions never occur ({shown}), "
                "so their one-hot offsets are not identified; give action_vectors (u [A, m]) "
                "or leave those actions out of the model"
            )
    d, m = x.shape[1], u.shape[1]
    inputs = torch.cat([x, u[acts]], 1)
    w = _least_squares(inputs, x_next, ridge)  # [(d + m) + 1, d]
    A, B, c = w[:d].T, w[d : d + m].T, w[-1]
    pred = inputs.double() @ w[:-1] + c
    cov = _noise_cov(x_next.double() - pred, noise_floor)
    if action_vectors is None:
        # One-hot u: c and the offsets are confounded (every u_a sums to 1), so c is folded
        # into B, whose column a is then the whole offset of action a.
        B, c = B + c[:, None], torch.zeros_like(c)
    return LinearGaussianModel(A, c, B, u, cov, gamma, feature_mean, feature_std)


def fit_residual(
    base: AffineDynamics,
    states: Any,
    actions: Any,
    next_states: Any,
    *,
    correct: bool = True,
    ridge: float = 1e-6,
    noise_floor: float = 1e-6,
) -> ResidualModel:
    """Maximum likelihood of a linear-Gaussian correction of known affine dynamics.

    The residuals ``x' - (g(x) + G u_a)`` of ``base`` are regressed on ``[x, 1]`` (least
    squares with ``ridge``), and Sigma is the corrected residuals' covariance. With
    ``correct=False`` the correction is 0 and only Sigma is fitted: the known model as a
    Gaussian likelihood, the reference a correction is measured against. ``states``,
    ``next_states`` float ``[M, d]``; ``actions`` int ``[M]``.
    """
    x, acts, x_next = _transitions(states, actions, next_states, int(base.n_actions))
    with torch.no_grad():
        res = x_next.double() - (base.drift(x) + base.offsets()[acts]).double()
    d = x.shape[1]
    if correct:
        w = _least_squares(x, res, ridge)  # [d + 1, d]
        W, c = w[:-1].T, w[-1]
        res = res - (x.double() @ w[:-1] + c)
    else:
        W, c = torch.zeros(d, d, dtype=torch.float64), torch.zeros(d, dtype=torch.float64)
    return ResidualModel(base, W, c, _noise_cov(res, noise_floor))
