"""Multiple intentions: a mixture of VR functions fitted by expectation-maximisation.

Each demonstrated trajectory ``tau_i`` comes from one of K intentions, unobserved; under
intention k the demonstrator follows the Boltzmann policy of its own VR function ``f_k``
(eq. 9), so ``log p(tau_i | k) = sum_t log P_k(a_it | s_it)`` (eq. 11 summed over the
trajectory; the known transitions' factors are the same for every k and cancel). With
mixing weights ``w``, the observed-data log-likelihood is

    l(theta, w) = sum_i log sum_k w_k p(tau_i | k).

EM over trajectories (Babes-Vroman et al. 2011, "Apprenticeship learning about multiple
intentions"):

- E-step: the responsibility of intention k for trajectory i,
  ``g_ik = softmax_k(log w_k + log p(tau_i | k))`` (log-sum-exp normalised).
- M-step: ``w_k = mean_i g_ik`` (exact), and each ``f_k`` by the weighted likelihood
  ``sum_i g_ik log p(tau_i | k)``: ``fit_irl`` with trajectory weights ``g_ik`` (weighted
  counts, one training loop), warm-started from the current ``f_k``.

The M-step of ``f_k`` is a finite gradient fit, not an exact maximiser, so this is
generalised EM (Dempster, Laird & Rubin 1977): ``l`` cannot decrease as long as each
M-step does not decrease its own term ``sum_i g_ik log p(tau_i | k)``; a component whose
fit would decrease it is put back, so the recorded ``l`` is non-decreasing from the
second iteration on.

Initialisation (``linear_start``): EM on a cheap model first, a mixture of VR functions
linear in the features (``f_k = theta_k . phi``: each M-step a concave multinomial logit,
one Newton step over ``d`` parameters), restarted — restart 0 from k-means++ (``kmeans``)
on each trajectory's score (``trajectory_scores``: that model's log-likelihood gradient
at the uniform policy, which way in feature space the trajectory pulls the reward), the
others from random responsibilities — and the restart of highest training
log-likelihood gives the start. The score clusters alone (``init="kmeans"``) are a
first-order view: with uneven intentions they find the large one and split the rest
wrongly, a local optimum the neural EM then keeps. An explicit ``[n, K]`` array may be
given instead.

The number of intentions, when not known: ``select_intentions`` fits each K on a
training part of the trajectories and scores the held-out trajectories' log-likelihood
(the mixture's, per trajectory), choosing the smallest K whose score is within two
standard errors (of the paired per-trajectory differences) of the best. A K whose fit
holds two VR functions with nearly the same reward (Pearson above ``duplicate``) has
found one intention twice — a mixture of several networks can fit one intention's
trajectories better than one network, region by region, so held-out likelihood alone
over-counts — and does not compete. BIC is not used: its penalty counts parameters, and a
neural f's nominal count (about 5 800 for the default 64-64 network) is not its effective
dimension, so the penalty would be arbitrary.
"""

from __future__ import annotations

import copy
import inspect
import math
import os
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from vrirl import clustering
from vrirl.checkpoint import plain, vector_fingerprint
from vrirl.checks import nonnegative_float, positive_int, seed_number
from vrirl.demos import DemoPairs, as_pairs, holdout_mask
from vrirl.equations import taken_log_prob
from vrirl.fit.em_checkpoint import EMCheckpoint, em_config, fits_of
from vrirl.fit.irl import fit_irl
from vrirl.metrics import pearson
from vrirl.motion import MotionModel, get_motion
from vrirl.result import FitResult
from vrirl.vr import VRModel

__all__ = [
    "IntentionSelection",
    "LinearStart",
    "MixtureResult",
    "e_step",
    "fit_irl_mixture",
    "kmeans",
    "kmeans_responsibilities",
    "linear_start",
    "select_intentions",
    "successor_features",
    "trajectory_log_likelihoods",
    "trajectory_scores",
]


@dataclass
class MixtureResult:
    """What ``fit_irl_mixture`` did.

    Attributes:
        weights: float64 ``[K]`` mixing weights ``w``: with the models, the parameters the
            last E-step was run on (the last M-step's, ``w = mean_i g_ik`` of the E-step
            before it).
        responsibilities: float64 ``[n, K]`` posteriors ``g_ik`` of the last E-step, under
            ``weights`` and the models (rows: the trajectories with at least one pair, in
            input order). Their mean is the next M-step's weights, not ``weights``: one
            more iteration would move them.
        log_likelihood: the observed-data log-likelihood ``l`` (nats, summed over
            trajectories) of ``weights`` and the models.
        history: one row per EM iteration: ``iteration``, ``log_likelihood``,
            ``weights`` (list), ``kept`` (per component: True when its M-step was kept,
            False when put back), ``m_steps`` (optimiser updates per component),
            ``seconds``, then ``eval_fn``'s keys.
        fits: the ``FitResult`` of each component's last M-step.
        iterations: EM iterations run.
        converged: True when ``l`` improved by less than ``tol`` per trajectory.
        seconds: wall time.
        start: the ``LinearStart`` that chose the initial responsibilities (None when
            ``init`` was ``"kmeans"`` or an array, or for one intention: nothing to choose).
    """

    weights: torch.Tensor
    responsibilities: torch.Tensor
    log_likelihood: float
    history: list[dict[str, Any]] = field(default_factory=list)
    fits: list[FitResult] = field(default_factory=list)
    iterations: int = 0
    converged: bool = False
    seconds: float = 0.0
    start: LinearStart | None = None

    @property
    def assignments(self) -> torch.Tensor:
        """int64 ``[n]``: each trajectory's most responsible intention."""
        return self.responsibilities.argmax(1)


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


def successor_features(rows: torch.Tensor, mdp: Any, block: int = 4096) -> torch.Tensor:
    """``phi_bar(s, a) - mean_b phi_bar(s, b)`` on the states ``rows [B]`` -> float64
    ``[B, A, d]``, with ``phi_bar(s, a) = sum_k P(s_k | s, a) phi(s_k)`` the expected
    successor features (eq. 6 for a VR function linear in the features). Centring over
    actions drops what every action shares, which no Boltzmann policy sees. Computed
    ``block`` states at a time."""
    succ, probs = mdp.successors.cpu(), mdp.probs.cpu().double()
    phi = mdp.features.cpu().double()
    out = torch.empty(rows.numel(), mdp.n_actions, phi.shape[1], dtype=torch.float64)
    for start in range(0, rows.numel(), block):
        r = rows[start : start + block]
        bar = (phi[succ[r]] * probs[r][..., None]).sum(2)  # [b, A, d]
        out[start : start + block] = bar - bar.mean(1, keepdim=True)
    return out


def trajectory_scores(
    pairs: DemoPairs, n_trajectories: int, mdp: Any, block: int = 4096
) -> torch.Tensor:
    """Per trajectory, ``sum_t (phi_bar(s_t, a_t) - mean_b phi_bar(s_t, b))`` -> float64
    ``[n, d]``, with ``phi_bar(s, a) = sum_k P(s_k | s, a) phi(s_k)`` the expected
    successor features (``successor_features``).

    This is, up to ``beta``, the gradient of ``log p(tau | theta)`` for a VR function
    linear in the features, ``f = theta . phi``, at ``theta = 0`` (the uniform policy;
    eqs. 6, 9): the direction in feature space each trajectory pulls the reward. Computed
    ``block`` visited states at a time.
    """
    rows, inv = torch.unique(pairs.states.cpu(), return_inverse=True)
    per_state = successor_features(rows, mdp, block)
    per_pair = per_state[inv, pairs.actions.cpu()]
    out = torch.zeros(n_trajectories, per_state.shape[2], dtype=torch.float64)
    return out.index_add_(0, pairs.group.cpu(), per_pair)


def kmeans(
    x: torch.Tensor, k: int, seed: int = 0, n_init: int = 4, max_iter: int = 100
) -> torch.Tensor:
    """k-means++ (Arthur & Vassilvitskii 2007) of ``x [n, d]`` -> int64 labels ``[n]``.

    scikit-learn's ``KMeans`` (``vrirl.clustering.kmeans``): D^2 seeding, then Lloyd's
    iterations, the best of ``n_init`` seedings by within-cluster sum of squares.
    """
    from sklearn.exceptions import ConvergenceWarning  # with scikit-learn, on first use

    with warnings.catch_warnings():
        # Fewer distinct points than k leaves clusters empty, and the caller handles an
        # empty intention (its component is not fitted); the warning would only repeat it.
        warnings.simplefilter("ignore", ConvergenceWarning)
        fitted = clustering.kmeans(
            x.double().cpu().numpy(), k, seed, n_init=n_init, max_iter=max_iter
        )
    return torch.from_numpy(fitted.labels_.astype(np.int64))


def kmeans_responsibilities(
    pairs: DemoPairs, n_trajectories: int, mdp: Any, k: int, seed: int = 0
) -> torch.Tensor:
    """Initial responsibilities: k-means++ clusters of the trajectories' scores, one-hot.

    Args:
        pairs: the demonstrated pairs, ``group`` numbering trajectories ``0..n-1``.
        n_trajectories: n.
        mdp: the tabular MDP (successors, probabilities, features).
        k: the number of clusters (intentions).
        seed: seeds k-means.

    Returns:
        float64 ``[n, k]`` one-hot rows: ``kmeans`` (scikit-learn's, four k-means++
        seedings, the lowest inertia kept) on ``trajectory_scores``, unscaled (every column
        is in the features' own units, and rescaling would inflate the columns that carry
        no signal).
    """
    if k == 1:
        return torch.ones(n_trajectories, 1, dtype=torch.float64)
    labels = kmeans(trajectory_scores(pairs, n_trajectories, mdp), k, seed)
    return torch.nn.functional.one_hot(labels, k).double()


@dataclass
class LinearStart:
    """What ``linear_start`` found: the chosen start and every restart's outcome.

    Attributes:
        responsibilities: float64 ``[n, K]``, the last E-step posteriors of the restart
            with the highest training log-likelihood.
        log_likelihoods: each restart's final observed-data log-likelihood (nats, summed
            over trajectories) under the linear mixture; restart 0 starts from k-means.
        iterations: the EM iterations each restart ran.
        chosen: the index of the chosen restart.
        seconds: wall time.
    """

    responsibilities: torch.Tensor
    log_likelihoods: list[float]
    iterations: list[int]
    chosen: int
    seconds: float = 0.0


def _random_responsibilities(n: int, k: int, gen: torch.Generator) -> torch.Tensor:
    """Each trajectory leaning to one random intention: rows ``(onehot + 1/k) / 2``."""
    labels = torch.randint(k, (n,), generator=gen)
    return 0.5 * torch.nn.functional.one_hot(labels, k).double() + 0.5 / k


def _newton_logit(
    x: torch.Tensor, counts: torch.Tensor, theta: torch.Tensor, ridge: float
) -> torch.Tensor:
    """One damped Newton step on ``sum_{s,a} c(s,a) log softmax_a(x theta)(s, a) -
    ridge/2 |theta|^2`` (concave): ``x [B, A, d]``, ``counts [B, A]``, ``theta [d]``."""
    d = x.shape[2]
    n_s = counts.sum(1)

    def objective(t: torch.Tensor) -> float:
        logp = torch.log_softmax(x @ t, 1)
        return float((counts * logp).sum()) - 0.5 * ridge * float(t @ t)

    p = torch.softmax(x @ theta, 1)  # [B, A]
    mean = torch.bmm(p[:, None, :], x).squeeze(1)  # E_pi phi_bar [B, d]
    flat = x.reshape(-1, d)
    grad = counts.reshape(-1) @ flat - n_s @ mean - ridge * theta
    hess = (flat * (n_s[:, None] * p).reshape(-1, 1)).T @ flat - (mean * n_s[:, None]).T @ mean
    step = torch.linalg.solve(hess + ridge * torch.eye(d, dtype=x.dtype), grad)
    # Backtracking keeps the step an ascent one (generalised EM).
    start, t = objective(theta), 1.0
    while t >= 1e-3:
        if objective(theta + t * step) >= start:
            return theta + t * step
        t /= 2
    return theta


def linear_start(
    pairs: DemoPairs,
    n_trajectories: int,
    mdp: Any,
    k: int,
    *,
    restarts: int = 8,
    iterations: int = 50,
    ridge: float = 1e-6,
    tol: float = 1e-4,
    seed: int = 0,
) -> LinearStart:
    """Initial responsibilities from EM on a cheap model: a mixture of VR functions linear
    in the features, restarted, the best training likelihood kept.

    Intention k's VR function is ``f_k = theta_k . phi`` (``phi`` the MDP's features), so
    ``Q_k(s, a) = theta_k . phi_bar(s, a)`` (eq. 6) and its Boltzmann policy (eq. 9, the
    temperature absorbed into ``theta_k``) is a multinomial logit: each M-step maximises a
    concave objective (the responsibility-weighted counts' log-likelihood, with a ridge of
    ``ridge`` times the component's mass on ``|theta|^2``), one Newton step per EM
    iteration, warm-started, over ``d`` parameters. EM's local optima are then those of the
    assignment alone, and restarts escape them: restart 0 starts from
    ``kmeans_responsibilities`` (the same model's score at ``theta = 0``), the others from
    random responsibilities (each trajectory leaning to one random intention); each runs
    at most ``iterations`` EM iterations, stopping when the log-likelihood gains less than
    ``tol`` nats per trajectory. The restart with the highest training log-likelihood
    wins: the choice sees the demonstrations alone, never a label. The start's policy is
    Boltzmann whatever the fit's motion model; it only chooses the responsibilities.

    Args:
        pairs: the demonstrated pairs, ``group`` numbering trajectories ``0..n-1``.
        n_trajectories: n.
        mdp: the tabular MDP (successors, probabilities, features ``[S, d]``).
        k: the number of intentions.
        restarts: EM runs (default 8; at least 1).
        iterations: the most EM iterations per run (default 50).
        ridge: the ridge per unit of responsibility mass (features standardised).
        tol: the stopping threshold (nats per trajectory).
        seed: seeds k-means and the random starts.

    Returns:
        ``LinearStart``.
    """
    restarts = positive_int(restarts, "restarts")
    iterations = positive_int(iterations, "iterations")
    t0 = time.perf_counter()
    n = n_trajectories
    if k == 1:  # one intention: every trajectory is its own, and no restart runs
        return LinearStart(torch.ones(n, 1, dtype=torch.float64), [], [], 0)
    rows, inv = torch.unique(pairs.states.cpu(), return_inverse=True)
    x = successor_features(rows, mdp)  # [B, A, d], centred over actions
    x = x / x.reshape(-1, x.shape[2]).std(0).clamp(min=1e-12)  # a scale-free ridge
    n_actions = x.shape[1]
    cell = inv * n_actions + pairs.actions.cpu()  # each pair's (visited state, action)
    group = pairs.group.cpu()
    n_cells = x.shape[0] * n_actions
    gen = torch.Generator().manual_seed(seed_number(seed))
    found: list[tuple[float, int, torch.Tensor]] = []
    for run in range(restarts):
        if run == 0:
            resp = kmeans_responsibilities(pairs, n, mdp, k, seed)
        else:
            resp = _random_responsibilities(n, k, gen)
        theta = torch.zeros(k, x.shape[2], dtype=torch.float64)
        ll, done = -math.inf, 0
        while done < iterations:
            done += 1
            weights = resp.mean(0)
            counts = torch.zeros(n_cells, k, dtype=torch.float64).index_add_(0, cell, resp[group])
            counts = counts.T.reshape(k, -1, n_actions)  # each component's weighted counts
            for j in range(k):
                mass = float(counts[j].sum())
                if mass > 1e-9 * n:
                    theta[j] = _newton_logit(x, counts[j], theta[j], ridge * mass)
            logp = torch.log_softmax(x @ theta.T, 1).reshape(-1, k)  # [B * A, K]
            log_lik = torch.zeros(n, k, dtype=torch.float64).index_add_(0, group, logp[cell])
            resp, marginal = e_step(log_lik, weights)
            previous, ll = ll, float(marginal.sum())
            if ll - previous < tol * n:
                break
        found.append((ll, done, resp))
    chosen = max(range(restarts), key=lambda i: found[i][0])
    return LinearStart(
        found[chosen][2],
        [f[0] for f in found],
        [f[1] for f in found],
        chosen,
        time.perf_counter() - t0,
    )


def _check_models(models: Sequence[VRModel]) -> list[VRModel]:
    models = list(models)
    if not models:
        raise ValueError("models: expected at least one VRModel")
    for i, m in enumerate(models):
        if not isinstance(m, VRModel) or not m.is_tabular:
            raise ValueError(f"models[{i}]: expected a tabular VRModel")
        if m.mdp is not models[0].mdp and (
            m.mdp.n_states != models[0].mdp.n_states or m.mdp.n_actions != models[0].mdp.n_actions
        ):
            raise ValueError(f"models[{i}]: its MDP differs from models[0]'s")
    return models


def _initial_responsibilities(
    init: str | Any, pairs: DemoPairs, n: int, mdp: Any, k: int, restarts: int, seed: int
) -> tuple[torch.Tensor, LinearStart | None]:
    """EM's starting responsibilities, float64 ``[n, K]`` (rows sum to one), and the
    ``LinearStart`` that chose them (None unless ``init="linear"``); ``init`` as in
    ``fit_irl_mixture``."""
    if isinstance(init, str):
        if k == 1 and init in ("linear", "kmeans"):  # nothing to choose: no start to report
            return torch.ones(n, 1, dtype=torch.float64), None
        if init == "linear":
            start = linear_start(pairs, n, mdp, k, restarts=restarts, seed=seed)
            return start.responsibilities, start
        if init == "kmeans":
            return kmeans_responsibilities(pairs, n, mdp, k, seed), None
        raise ValueError(f"init: expected 'linear', 'kmeans' or an [n, K] array, got {init!r}")
    resp = torch.as_tensor(np.asarray(init, dtype=np.float64))
    if resp.shape != (n, k):
        raise ValueError(f"init: expected shape ({n}, {k}), got {tuple(resp.shape)}")
    if not bool(torch.isfinite(resp).all()) or bool((resp < 0).any()):
        raise ValueError("init: expected finite non-negative responsibilities")
    empty = torch.nonzero(resp.sum(1) <= 0)
    if empty.numel():  # no distribution to normalise: the mixing weights would not sum to 1
        raise ValueError(f"init: row {int(empty[0, 0])} sums to 0 (a trajectory in no intention)")
    return resp / resp.sum(1, keepdim=True), None


def fit_irl_mixture(
    models: Sequence[VRModel],
    states: Any,
    actions: Any = None,
    *,
    beta: float = 1.0,
    motion: str | MotionModel = "boltzmann",
    iterations: int = 20,
    tol: float = 1e-3,
    init: str | Any = "linear",
    restarts: int = 8,
    first_steps: int = 3000,
    steps: int = 300,
    warm_lr: float | None = None,
    holdout: float = 0.1,
    seed: int = 0,
    fit_options: dict[str, Any] | None = None,
    eval_fn: Callable[[list[VRModel], MixtureResult], dict[str, Any]] | None = None,
    callback: Callable[[dict[str, Any]], None] | None = None,
    checkpoint: str | os.PathLike[str] | None = None,
    resume: bool = False,
) -> MixtureResult:
    """Fit K VR functions and mixing weights to trajectories of latent intention by EM.

    The model is the module's: trajectory i follows intention k with probability
    ``w_k``, and then the Boltzmann policy of ``f_k`` (eq. 9); the fit maximises the
    observed-data log-likelihood ``sum_i log sum_k w_k prod_t P_k(a_it | s_it)``.

    Args:
        models: K tabular ``VRModel``s on one MDP, updated in place (warm-started from
            their current parameters at every M-step).
        states, actions: trajectories as ``fit_irl`` takes them (``[n, L+1]`` and
            ``[n, L]``, padded, or lists); or ``states`` a ``DemoPairs`` and ``actions``
            None. Each row (trajectory) has one latent intention.
        beta, motion: the demonstrator's action model, as in ``fit_irl``, without
            parameters of its own (a ``Reference``, whose pi0 and b the K components would
            share, is refused).
        iterations: the most EM iterations (one M-step and one E-step each; default 20).
        tol: stop when ``l`` improves by less than ``tol`` nats per trajectory
            (default 1e-3).
        init: ``"linear"`` (default; ``linear_start``: EM restarts on a mixture of VR
            functions linear in the features, the best training likelihood kept),
            ``"kmeans"`` (``kmeans_responsibilities``, that model's score clustered) or
            float ``[n, K]`` initial responsibilities (rows summing to one).
        restarts: ``linear_start``'s EM runs (default 8).
        first_steps: the most optimiser updates of the first M-step (default 3000: the
            models usually start untrained), early-stopped as in ``fit_irl``.
        steps: the most updates of each later, warm-started M-step (default 300).
        warm_lr: Adam's learning rate in those M-steps; None (default) for the first
            M-step's (``fit_options["lr"]``, else 1e-2: a given rate, so Adam without
            ``fit_irl``'s warm-up). Each M-step starts a fresh Adam; early stopping keeps
            the old parameters when no step improves the held-out weighted likelihood.
        holdout: the fraction of trajectories each M-step holds out for early stopping
            (``fit_irl``'s, by trajectory; default 0.1).
        seed: seeds k-means, the hold-out draw and ``fit_irl``.
        fit_options: further ``fit_irl`` keywords for the M-steps (``lr``, ``patience``,
            ``eval_every``, ``center``, ``batch_size``, ...).
        eval_fn: ``eval_fn(models, result) -> dict`` merged into each history row.
        callback: called with each history row (progress bars live here); a resumed fit
            passes its saved rows first.
        checkpoint: a file to save the EM state to after every iteration
            (``vrirl.fit.em_checkpoint``); None (default) saves none.
        resume: continue from ``checkpoint``'s last finished iteration (it must exist and
            be of these trajectories and settings, else ``CheckpointError``); the result
            equals the uninterrupted fit's. A finished fit's file gives its result whole.

    Returns:
        ``MixtureResult``. The observed-data log-likelihood of ``history`` is
        non-decreasing from the second row on (generalised EM; see the module).
    """
    models = _check_models(models)
    em = _EM(
        iterations, tol, init, restarts, first_steps, steps, warm_lr, holdout, seed, fit_options
    )
    mot = _motion_without_parameters(motion, beta)
    mdp = models[0].mdp
    pairs, n = _trajectory_pairs(states, actions, mdp)
    _check_resume(checkpoint, resume)
    store = None
    if checkpoint is not None:
        settings = {**em.settings(), "k": len(models), "beta": float(beta), "motion": str(motion)}
        config = em_config(mdp, pairs, models, settings)
        store = EMCheckpoint(checkpoint, config, [len(models)], resume=resume)
    return em.fit(models, pairs, n, beta, motion, mot, eval_fn, callback, store)


def _em_of(seed: int, mixture: dict[str, Any]) -> tuple[_EM, tuple[Any, Any]]:
    """``fit_irl_mixture``'s keywords ``mixture`` (its defaults where absent) as its EM
    options, and its ``eval_fn`` and ``callback``."""
    mixture = dict(mixture)
    callbacks = (mixture.pop("eval_fn", None), mixture.pop("callback", None))
    for name in ("checkpoint", "resume"):
        if name in mixture:
            raise TypeError(f"select_intentions: {name} is its own keyword")
    defaults = inspect.signature(fit_irl_mixture).parameters
    names = [f for f in _EM.__dataclass_fields__ if f != "seed"]
    # The EM's options only: the models, the data, beta, motion and seed are
    # select_intentions' own arguments.
    unknown = sorted(set(mixture) - set(names))
    if unknown:
        raise TypeError(f"select_intentions: unexpected keyword {unknown[0]!r}")
    em = _EM(seed=seed, **{name: mixture.get(name, defaults[name].default) for name in names})
    return em, callbacks


def _motion_without_parameters(motion: str | MotionModel, beta: float) -> Any:
    mot = get_motion(motion, beta)
    if isinstance(mot, torch.nn.Module):
        # A reference measure or a learned b is state every component's M-step would move
        # for all of them (and pi0 is bound inside each fit, not for the E-step).
        raise ValueError(
            "motion: fit_irl_mixture takes 'boltzmann', 'maxent' or another motion model "
            "without parameters, not a Reference (its pi0 and b would be shared by the "
            "K components)"
        )
    return mot


@dataclass
class _EM:
    """``fit_irl_mixture``'s EM options (see there), and its loop."""

    iterations: int
    tol: float
    init: str | Any
    restarts: int
    first_steps: int
    steps: int
    warm_lr: float | None
    holdout: float
    seed: int
    fit_options: dict[str, Any] | None

    def __post_init__(self) -> None:
        self.iterations = positive_int(self.iterations, "iterations")
        self.tol = nonnegative_float(self.tol, "tol")
        self.first_steps = positive_int(self.first_steps, "first_steps")
        self.steps = positive_int(self.steps, "steps")
        self.fit_options = dict(self.fit_options or {})

    def settings(self) -> dict[str, Any]:
        """The options as a checkpoint's configuration records them (an init array by
        its fingerprint)."""
        out = {f: getattr(self, f) for f in self.__dataclass_fields__ if f != "init"}
        if isinstance(self.init, str):
            out["init"] = self.init
        else:
            arr = torch.as_tensor(np.asarray(self.init, dtype=np.float64))
            out["init"] = vector_fingerprint(arr.reshape(-1))
        out["fit_options"] = {k: plain(v) for k, v in self.fit_options.items() if _plain_option(v)}
        return out

    def fit(
        self,
        models: list[VRModel],
        pairs: DemoPairs,
        n: int,
        beta: float,
        motion: str | MotionModel,
        mot: Any,
        eval_fn: Callable[[list[VRModel], MixtureResult], dict[str, Any]] | None,
        callback: Callable[[dict[str, Any]], None] | None,
        store: EMCheckpoint | None,
    ) -> MixtureResult:
        """EM on ``pairs`` (``n`` trajectories, ids ``0..n-1``) for ``models``, from
        ``store``'s entry for ``len(models)`` where it holds one."""
        k, mdp = len(models), models[0].mdp
        options = dict(self.fit_options)
        first_lr = float(options.pop("lr", 1e-2))
        warm_lr = first_lr if self.warm_lr is None else float(self.warm_lr)
        saved_entry = None if store is None else store.entry(k)
        log_lik: torch.Tensor | None = None  # log p(tau_i | k) of the current parameters
        if saved_entry is None:
            t0 = time.perf_counter()
            resp, start = _initial_responsibilities(
                self.init, pairs, n, mdp, k, self.restarts, self.seed
            )
            result = MixtureResult(resp.mean(0), resp, -math.inf, start=start)
            fits: list[FitResult] = [FitResult() for _ in models]
        else:
            result, log_lik = _restored(saved_entry, models, mot)
            resp, fits = result.responsibilities, list(result.fits)
            t0 = time.perf_counter() - result.seconds
            if callback is not None:
                for row in result.history:
                    callback(row)
            if saved_entry["done"]:
                return result
        for it in range(result.iterations + 1, self.iterations + 1):
            # M-step: mixing weights exactly, each f_k by a warm-started weighted fit.
            weights = resp.mean(0)
            saved = [copy.deepcopy(m.state_dict()) for m in models]
            for j, model in enumerate(models):
                mass = resp[:, j]
                if float(mass.sum()) <= 1e-9 * n:  # an empty intention: nothing to fit
                    continue
                fits[j] = fit_irl(
                    model,
                    pairs,
                    None,
                    beta=beta,
                    motion=motion,
                    steps=self.first_steps if it == 1 else self.steps,
                    lr=first_lr if it == 1 else warm_lr,
                    holdout=self.holdout,
                    seed=self.seed,
                    weights=mass,
                    **options,
                )
            new_lik = trajectory_log_likelihoods(models, pairs, n, mot)
            kept = [True] * k
            if log_lik is not None:
                # Generalised EM: a component whose weighted log-likelihood fell is put back.
                for j, model in enumerate(models):
                    if float(resp[:, j] @ new_lik[:, j]) < float(resp[:, j] @ log_lik[:, j]):
                        model.load_state_dict(saved[j])
                        new_lik[:, j] = log_lik[:, j]
                        kept[j] = False
            log_lik = new_lik
            # E-step.
            resp, marginal = e_step(log_lik, weights)
            ll = float(marginal.sum())
            previous, result.log_likelihood = result.log_likelihood, ll
            result.weights, result.responsibilities = weights, resp
            result.iterations, result.fits = it, list(fits)
            row: dict[str, Any] = {
                "iteration": it,
                "log_likelihood": ll,
                "weights": [float(w) for w in weights],
                "kept": kept,
                "m_steps": [f.steps for f in fits],
                "seconds": time.perf_counter() - t0,
            }
            if eval_fn is not None:
                with torch.no_grad():
                    row.update(eval_fn(models, result))
            result.history.append(row)
            result.converged = it > 1 and ll - previous < self.tol * n
            result.seconds = time.perf_counter() - t0
            if store is not None:
                store.save(k, models, result, log_lik, result.converged or it == self.iterations)
            if callback is not None:
                callback(row)
            if result.converged:
                break
        result.seconds = time.perf_counter() - t0
        return result


def _check_resume(checkpoint: Any, resume: bool) -> None:
    if resume and checkpoint is None:  # as fit_irl refuses it: nothing to continue from
        raise ValueError("resume: needs the checkpoint file to continue from (checkpoint=)")


def _plain_option(value: Any) -> bool:
    """Whether a ``fit_irl`` option is a setting a checkpoint can record (not a callable
    or an object such as a reference model)."""
    value = plain(value)  # numpy scalars as the numbers they are
    if isinstance(value, list | tuple):
        return all(_plain_option(v) for v in value)
    return value is None or isinstance(value, bool | int | float | str)


def _restored(
    entry: dict[str, Any], models: list[VRModel], mot: Any
) -> tuple[MixtureResult, torch.Tensor | None]:
    """The ``MixtureResult`` and log-likelihoods a saved EM entry holds, its parameters
    loaded into ``models``."""
    for model, state in zip(models, entry["models"], strict=True):
        model.load_state_dict(state)
    start = None if entry["start"] is None else LinearStart(**entry["start"])
    result = MixtureResult(
        entry["weights"],
        entry["responsibilities"],
        float(entry["log_likelihood"]),
        history=[dict(row) for row in entry["history"]],
        fits=fits_of(entry, mot),
        iterations=int(entry["iteration"]),
        converged=bool(entry["converged"]),
        seconds=float(entry["seconds"]),
        start=start,
    )
    return result, entry["log_lik"]


@dataclass
class IntentionSelection:
    """What ``select_intentions`` found.

    Attributes:
        k_values: the numbers of intentions tried.
        heldout_ll: the held-out trajectories' mean log-likelihood per K (nats per
            trajectory, under the mixture fitted on the other trajectories).
        heldout_se: the standard error of each K's paired difference from the best K.
        reward_correlation: per K, the largest Pearson correlation between two of its
            fitted rewards (None for K = 1: no pair).
        distinct: per K, True when that correlation is at most ``duplicate`` (only these
            compete).
        chosen: the smallest distinct K within two standard errors of the best distinct K.
        models, results: per K, the fitted models and their ``MixtureResult``.
        heldout: bool ``[n]``, the held-out trajectories.
    """

    k_values: list[int]
    heldout_ll: list[float]
    heldout_se: list[float]
    reward_correlation: list[float | None]
    distinct: list[bool]
    chosen: int
    models: dict[int, list[VRModel]]
    results: dict[int, MixtureResult]
    heldout: torch.Tensor


def select_intentions(
    make_models: Callable[[int], Sequence[VRModel]],
    states: Any,
    actions: Any = None,
    *,
    k_values: Sequence[int] = (1, 2, 3, 4, 5),
    heldout: float = 0.2,
    beta: float = 1.0,
    motion: str | MotionModel = "boltzmann",
    seed: int = 0,
    duplicate: float = 0.9,
    on_k: Callable[[int], None] | None = None,
    checkpoint: str | os.PathLike[str] | None = None,
    resume: bool = False,
    **mixture: Any,
) -> IntentionSelection:
    """Choose the number of intentions by held-out log-likelihood over trajectories.

    Args:
        make_models: ``make_models(K)`` -> K fresh tabular ``VRModel``s on one MDP.
        states, actions: trajectories, as ``fit_irl_mixture`` takes them.
        k_values: the candidate numbers of intentions (default 1 to 5).
        heldout: the fraction of trajectories scored, never fitted (default 0.2; the one
            hold-out draw, ``vrirl.demos.holdout_mask``).
        beta, motion, seed: as in ``fit_irl_mixture``.
        duplicate: a K with two fitted rewards correlated above this (Pearson; default
            0.9) found one intention twice and does not compete.
        on_k: called with each K before its fit (progress).
        checkpoint, resume: as in ``fit_irl_mixture``, one file for every K (each K's EM
            state an entry of it): a resumed selection takes the finished K whole and
            continues the others.
        mixture: further ``fit_irl_mixture`` keywords.

    Returns:
        ``IntentionSelection``: for each K the held-out trajectories' mean
        ``log sum_k w_k p(tau | k)``; among the K whose fitted rewards are distinct, the
        chosen K is the smallest whose mean is within two standard errors of the best
        one's (paired per-trajectory differences), since a larger mixture fits at least
        as well in expectation and only its significant gains count.
    """
    k_values = [positive_int(v, "k_values") for v in k_values]
    if not k_values:
        raise ValueError("k_values: expected at least one number of intentions")
    first = list(make_models(k_values[0]))
    mdp = first[0].mdp
    pairs, n = _trajectory_pairs(states, actions, mdp)
    mask = holdout_mask(pairs.group, nonnegative_float(heldout, "heldout"), seed)
    if mask is None:
        raise ValueError("heldout: expected a positive fraction and two or more trajectories")
    held_traj = torch.zeros(n, dtype=torch.bool)
    held_traj[pairs.group[mask]] = True
    train, n_train = _compact(pairs.take(~mask))
    held, n_held = _compact(pairs.take(mask))
    mot = _motion_without_parameters(motion, beta)
    em, callbacks = _em_of(seed, mixture)
    _check_resume(checkpoint, resume)
    store = None
    if checkpoint is not None:
        settings = {
            **em.settings(),
            "k_values": k_values,
            "heldout": float(heldout),
            "beta": float(beta),
            "motion": str(motion),
        }
        config = em_config(mdp, train, first, settings)
        store = EMCheckpoint(checkpoint, config, k_values, resume=resume)
    scores: dict[int, torch.Tensor] = {}
    models_by_k: dict[int, list[VRModel]] = {}
    results: dict[int, MixtureResult] = {}
    for i, kk in enumerate(k_values):
        if on_k is not None:
            on_k(kk)
        models = first if i == 0 else list(make_models(kk))
        if len(models) != kk:
            raise ValueError(f"make_models({kk}): returned {len(models)} models")
        models = _check_models(models)
        res = em.fit(models, train, n_train, beta, motion, mot, *callbacks, store)
        log_lik = trajectory_log_likelihoods(models, held, n_held, mot)
        scores[kk] = e_step(log_lik, res.weights)[1]
        models_by_k[kk], results[kk] = models, res
    means = [float(scores[kk].mean()) for kk in k_values]
    corr = [_largest_correlation(models_by_k[kk]) for kk in k_values]
    distinct = [c is None or c <= duplicate for c in corr]
    if not any(distinct):
        distinct = [True] * len(k_values)
    best = max((i for i in range(len(k_values)) if distinct[i]), key=lambda i: means[i])
    ses = []
    for kk in k_values:
        diff = scores[k_values[best]] - scores[kk]
        ses.append(float(diff.std() / math.sqrt(n_held)) if n_held > 1 else 0.0)
    chosen = next(
        kk
        for i, kk in enumerate(k_values)
        if distinct[i] and means[best] - means[i] <= 2.0 * ses[i]
    )
    return IntentionSelection(
        k_values, means, ses, corr, distinct, chosen, models_by_k, results, held_traj
    )


def _largest_correlation(models: Sequence[VRModel]) -> float | None:
    """The largest Pearson correlation between two of the models' rewards (eq. 8); None
    for one model (no pair)."""
    if len(models) < 2:
        return None
    with torch.no_grad():
        rewards = [m.reward() for m in models]
    pairs = [(i, j) for i in range(len(models)) for j in range(i + 1, len(models))]
    return max(pearson(rewards[i], rewards[j]) for i, j in pairs)
