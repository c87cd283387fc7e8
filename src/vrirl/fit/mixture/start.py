"""EM's start: k-means of the trajectories' scores, and EM restarts of a mixture of VR
functions linear in the features (``linear_start``); ``vrirl.fit.mixture`` says why."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from vrirl.checks import positive_int, seed_number
from vrirl.clustering import kmeans as cluster_kmeans
from vrirl.demos import DemoPairs
from vrirl.fit.mixture.likelihood import e_step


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
    eqs. 6, 9): the direction in feature space each trajectory pulls the reward. Each
    term is weighted by its pair's ``weight`` where the pairs carry one (the gradient of
    the weighted likelihood, eq. 11, that EM maximises). Computed ``block`` visited states
    at a time.
    """
    rows, inv = torch.unique(pairs.states.cpu(), return_inverse=True)
    per_state = successor_features(rows, mdp, block)
    per_pair = per_state[inv, pairs.actions.cpu()]
    if pairs.weight is not None:  # a weight-0 pair pulls nothing, as in the E-step
        per_pair = per_pair * pairs.weight.cpu().double()[:, None]
    out = torch.zeros(n_trajectories, per_state.shape[2], dtype=torch.float64)
    return out.index_add_(0, pairs.group.cpu(), per_pair)


def kmeans(
    x: torch.Tensor, k: int, seed: int = 0, n_init: int = 4, max_iter: int = 100
) -> torch.Tensor:
    """k-means++ (Arthur & Vassilvitskii 2007) of ``x [n, d]`` -> int64 labels ``[n]`` in
    ``0..k-1`` (with fewer than k points, some clusters are empty).

    scikit-learn's ``KMeans`` (``vrirl.clustering.kmeans``): D^2 seeding, then Lloyd's
    iterations, the best of ``n_init`` seedings by within-cluster sum of squares.
    """
    # Fewer (distinct) points than k leaves clusters empty, and the caller handles an
    # empty intention (its component is not fitted): at most one cluster per point, and no
    # warning to repeat it (select_intentions fits K on a part of the trajectories).
    fitted = cluster_kmeans(
        x.double().cpu().numpy(),
        min(int(k), x.shape[0]),
        seed,
        n_init=n_init,
        empty_ok=True,
        max_iter=max_iter,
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
    Boltzmann whatever the fit's motion model; it only chooses the responsibilities. Where
    the pairs carry weights, each pair's count and log-likelihood term is weighted by its
    ``weight``, as in the E- and M-steps (eq. 11 weighted), so the start climbs the
    objective EM then maximises.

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
    # The pairs' own weights, [P, 1] (ones where they carry none): they scale each pair's
    # count and log-likelihood term, as the E- and M-steps do.
    pair_weight = (
        torch.ones(group.numel(), 1, dtype=torch.float64)
        if pairs.weight is None
        else pairs.weight.cpu().double()[:, None]
    )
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
            counts = torch.zeros(n_cells, k, dtype=torch.float64).index_add_(
                0, cell, resp[group] * pair_weight
            )
            counts = counts.T.reshape(k, -1, n_actions)  # each component's weighted counts
            for j in range(k):
                mass = float(counts[j].sum())
                if mass > 1e-9 * n:
                    theta[j] = _newton_logit(x, counts[j], theta[j], ridge * mass)
            logp = torch.log_softmax(x @ theta.T, 1).reshape(-1, k)  # [B * A, K]
            log_lik = torch.zeros(n, k, dtype=torch.float64).index_add_(
                0, group, logp[cell] * pair_weight
            )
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
