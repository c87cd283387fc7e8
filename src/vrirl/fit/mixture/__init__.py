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

from vrirl.fit.mixture.em import MixtureResult, fit_irl_mixture
from vrirl.fit.mixture.likelihood import e_step, trajectory_log_likelihoods
from vrirl.fit.mixture.select import IntentionSelection, select_intentions
from vrirl.fit.mixture.start import (
    LinearStart,
    kmeans,
    kmeans_responsibilities,
    linear_start,
    successor_features,
    trajectory_scores,
)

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
