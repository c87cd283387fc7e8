"""Scoring a trial under a fitted VR function: per-frame scores (``TrialScore``) and summary.

Per frame: the log-likelihood of the observed action under the Boltzmann policy (eq. 9),
beside a state-free baseline (the expert action frequencies); the observed action's rank;
the distance from the observed acceleration to the most probable centroid and to the
policy's mean acceleration; alarms where the action is improbable under the expert model.
Per trial: the rationality ``beta_hat``, the inverse temperature that best explains the
trial's actions with the expert model's Q held fixed (``vrirl.equations.rationality_mle``).
Shapes: ``M`` frames, ``A`` actions, ``m`` acceleration numbers, ``d`` state numbers.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from vrirl.datasets.jigsaws import FRAME_RATE
from vrirl.dynamics import iter_q, log_prob_actions
from vrirl.equations import boltzmann_log_prob, frequency_log_prob, gather, rationality_mle
from vrirl.surgical.actions import ActionSpace
from vrirl.vr import VRModel

__all__ = [
    "TrialScore",
    "alarm_threshold",
    "baseline_log_prob",
    "policy_frames",
    "pooled_rationality",
    "score_frames",
    "summarise",
    "taken_log_prob",
    "trial_score",
]


@dataclass
class TrialScore:
    """Per-frame scores of one trial under a model (arrays ``[T-1]``) and their summary.

    ``alarms`` marks frames whose ``logp`` is below the model's ``threshold``;
    ``beta_hat`` is the trial's maximum-likelihood inverse temperature (NaN without frames).
    """

    name: str
    logp: np.ndarray
    baseline_logp: np.ndarray
    rank: np.ndarray
    accel_err_mode: np.ndarray
    accel_err_mean: np.ndarray
    accel_err_floor: np.ndarray
    alarms: np.ndarray
    threshold: float = -math.inf
    beta_hat: float = math.nan
    summary: dict[str, float] = field(default_factory=dict)


def baseline_log_prob(counts: np.ndarray) -> np.ndarray:
    """State-free log-probabilities ``[A]`` from expert action counts ``[A]``, add-one smoothed
    (``vrirl.equations.frequency_log_prob``; the reference measure ``pi0`` of the reference
    motion model)."""
    return frequency_log_prob(torch.as_tensor(np.asarray(counts, dtype=np.float64))).numpy()


def taken_log_prob(
    vr: VRModel,
    states: torch.Tensor,
    actions: torch.Tensor,
    beta: float,
    max_memory_mb: float | None,
    motion: Any = None,
) -> torch.Tensor:
    """Eq. 9 at the taken actions: ``log P(a_t | x_t)``; ``states [M, d]``, ``actions [M]``
    -> ``[M]`` on the CPU. ``motion`` (``vrirl.motion``) replaces eq. 9 at ``beta``."""
    return log_prob_actions(
        vr, states, actions, beta, max_memory_mb=max_memory_mb, motion=motion
    ).cpu()


def pooled_rationality(
    vr: VRModel,
    states: Sequence[torch.Tensor],
    actions: Sequence[torch.Tensor],
    max_memory_mb: float | None,
    log_pi0: torch.Tensor | None = None,
) -> float:
    """One inverse temperature for several trajectories: ``rationality_mle`` on their
    pooled Q (``states[i] [T_i, d]``, ``actions[i] int64 [T_i]``), with the reference
    measure ``log_pi0 [A]`` where given. NaN without frames."""
    qs, acts = [], []
    for x, a in zip(states, actions, strict=True):
        qs += [q.detach().float().cpu() for _, q in iter_q(vr, x, max_memory_mb=max_memory_mb)]
        acts.append(a.cpu())
    if not qs:
        return math.nan
    prior = None if log_pi0 is None else log_pi0.cpu()
    return rationality_mle(torch.cat(qs), torch.cat(acts), log_pi0=prior)


def alarm_threshold(logp: torch.Tensor, quantile: float) -> float:
    """The ``quantile`` of per-frame log-likelihoods ``[M]``: frames below it raise alarms."""
    return float(np.quantile(logp.double().numpy(), quantile))


def policy_frames(
    vr: VRModel,
    states: torch.Tensor,
    actions: torch.Tensor,
    z_obs: torch.Tensor,
    centroids: torch.Tensor,
    beta: float,
    max_memory_mb: float | None,
    motion: Any = None,
    q_out: list[torch.Tensor] | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, float]:
    """Per-frame scores under the Boltzmann policy (eq. 9), in one pass over Q's chunks.

    ``motion`` (``vrirl.motion``; None: eq. 9 at ``beta``) gives the policy's
    log-probabilities instead; a reference measure (its ``log_pi0``) also enters
    ``beta_hat``, which then measures what Q explains beyond ``pi0``.

    ``states [M, d]``, taken ``actions int64 [M]``, observed accelerations ``z_obs [M, m]``
    and ``centroids [A, m]`` (both standardised). Returns, on the CPU, ``logp [M]`` (of the
    taken action), ``rank int64 [M]`` (0: the most probable action), and the distances from
    ``z_obs`` to the most probable centroid and to the policy's mean centroid, ``[M]`` each,
    and the trial's ``beta_hat`` (``rationality_mle`` on the same Q; NaN when ``M = 0``).
    ``q_out`` (a list) receives that Q, float32 ``[M, A]`` on the CPU.
    """
    n = len(actions)
    logp = torch.zeros(n)
    rank = torch.zeros(n, dtype=torch.int64)
    err_mode, err_mean = torch.zeros(n), torch.zeros(n)
    if n == 0:
        return logp, rank, err_mode, err_mean, math.nan
    dev = vr.device
    cent_d = centroids.to(dev)
    # The trial's Q [M, A] kept on the CPU for beta_hat: its Newton iterations need every
    # frame at each step. Float32, as computed: float64 would double it and add nothing
    # (rationality_mle takes blocks of it to float64).
    qs: list[torch.Tensor] = []
    for sl, q in iter_q(vr, states, max_memory_mb=max_memory_mb):
        qs.append(q.detach().float().cpu())
        lp = boltzmann_log_prob(q, beta) if motion is None else motion.log_prob(q)
        taken = lp.gather(1, actions[sl, None].to(dev))
        logp[sl] = taken.squeeze(1).cpu()
        # Rank 0 is the most probable action; ties count in the frame's favour.
        rank[sl] = (lp > taken).sum(1).cpu()
        z = z_obs[sl].to(dev)
        err_mode[sl] = (cent_d[lp.argmax(1)] - z).norm(dim=1).cpu()
        # The policy's mean centroid as one matmul: equations.expectation's broadcast
        # product would hold [chunk, m, A] at once.
        err_mean[sl] = (lp.exp() @ cent_d - z).norm(dim=1).cpu()
    log_pi0 = getattr(motion, "log_pi0", None)
    log_pi0 = None if log_pi0 is None else log_pi0.cpu()
    q_all = torch.cat(qs)
    del qs
    if q_out is not None:
        q_out.append(q_all)
    beta_hat = rationality_mle(q_all, actions.cpu(), log_pi0=log_pi0)
    return logp, rank, err_mode, err_mean, beta_hat


def score_frames(
    vr: VRModel,
    space: ActionSpace,
    states: torch.Tensor,
    actions: torch.Tensor,
    accelerations: np.ndarray,
    baseline_logp: np.ndarray,
    *,
    beta: float,
    threshold: float,
    max_memory_mb: float | None,
    name: str,
    ks: Sequence[int],
    motion: Any = None,
) -> TrialScore:
    """One trial's ``TrialScore``, its ``summary`` included (see ``summarise``).

    ``states [M, d]`` and ``actions int64 [M]`` as the model's ``pairs`` gives them,
    ``accelerations [M, m]`` the observed ones in physical units, ``baseline_logp [A]`` the
    state-free log-probabilities; ``threshold`` marks alarm frames (``logp`` below it);
    ``motion`` as in ``policy_frames``.
    """
    z_obs = torch.as_tensor(space.standardise(accelerations), dtype=torch.float32)
    cent = torch.as_tensor(space.centroids, dtype=torch.float32)
    logp, rank, err_mode, err_mean, beta_hat = policy_frames(
        vr, states, actions, z_obs, cent, beta, max_memory_mb, motion
    )
    frames = (logp, rank, err_mode, err_mean)
    return trial_score(name, frames, actions, z_obs, cent, baseline_logp, threshold, beta_hat, ks)


def trial_score(
    name: str,
    frames: tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor],
    actions: torch.Tensor,
    z_obs: torch.Tensor,
    cent: torch.Tensor,
    baseline_logp: np.ndarray,
    threshold: float,
    beta_hat: float,
    ks: Sequence[int],
) -> TrialScore:
    """A ``TrialScore`` and its ``summary`` from the per-frame scores ``frames`` (``logp``,
    ``rank``, ``accel_err_mode``, ``accel_err_mean``, each ``[M]``, as ``policy_frames``
    gives them), the taken ``actions [M]``, the standardised observed accelerations
    ``z_obs [M, m]``, the centroids ``cent [A, m]`` and the state-free ``baseline_logp
    [A]``."""
    logp, rank, err_mode, err_mean = frames
    base = torch.as_tensor(baseline_logp, dtype=torch.float32)
    s = TrialScore(
        name=name,
        logp=logp.numpy(),
        baseline_logp=gather(base, actions).numpy(),
        rank=rank.numpy(),
        accel_err_mode=err_mode.numpy(),
        accel_err_mean=err_mean.numpy(),
        accel_err_floor=(cent[actions] - z_obs).norm(dim=1).numpy(),
        alarms=(logp < threshold).numpy(),
        threshold=threshold,
        beta_hat=beta_hat,
    )
    s.summary = summarise(s, ks, z_obs, cent, base)
    return s


def summarise(
    s: TrialScore,
    ks: Sequence[int],
    z_obs: torch.Tensor,
    centroids: torch.Tensor,
    baseline_logp: torch.Tensor,
) -> dict[str, float]:
    """The summary of per-frame scores ``s`` (``z_obs [M, m]``, ``centroids [A, m]``,
    ``baseline_logp [A]`` as in ``score_frames``).

    Keys: ``frames``, ``minutes``, ``nll`` (eq. 11 per frame), ``baseline_nll`` (state-free
    expert frequencies), ``nll_gain = baseline_nll - nll`` (nats/frame, > 0: the states
    help), ``nll_ratio``, ``top<k>`` hit rates for ``k < A`` (the observed cluster among the
    k most probable), ``rank_pct`` (mean rank / A, ranks from 0; chance is (A - 1) / (2A)),
    ``accel_err_mode`` / ``accel_err_mean`` (distance, in standardised acceleration units,
    from the observed acceleration to the most probable centroid / to the policy's mean
    acceleration),
    ``accel_err_floor`` (to the observed frame's own centroid: the quantisation floor), the
    same two for the state-free baseline, ``alarms_per_min`` (runs of alarm frames per
    minute) and ``alarm_frac``. A trial without frames gets ``frames``, ``minutes`` and NaN
    ``nll``, ``baseline_nll``, ``nll_gain`` only. The rationality is ``s.beta_hat``, not a
    summary key: saved models' summaries keep their keys (``tests/test_surgical_saved.py``).
    """
    n = len(s.logp)
    minutes = (n + 1) / FRAME_RATE / 60.0
    out: dict[str, float] = {"frames": float(n), "minutes": minutes}
    if n == 0:
        nan = float("nan")
        return out | {"nll": nan, "baseline_nll": nan, "nll_gain": nan}
    out |= _nll_summary(s)
    out |= _rank_summary(s.rank, ks, int(centroids.shape[0]))
    out |= _accel_summary(s, z_obs, centroids, baseline_logp)
    out |= _alarm_summary(s.alarms, minutes)
    return out


def _nll_summary(s: TrialScore) -> dict[str, float]:
    nll, b_nll = float(-s.logp.mean()), float(-s.baseline_logp.mean())
    return {
        "nll": nll,
        "baseline_nll": b_nll,
        "nll_gain": b_nll - nll,
        "nll_ratio": nll / b_nll if b_nll > 0 else float("nan"),
    }


def _rank_summary(rank: np.ndarray, ks: Sequence[int], n_actions: int) -> dict[str, float]:
    # k >= A would always hit: no information, so no key.
    out = {f"top{k}": float((rank < k).mean()) for k in ks if k < n_actions}
    out["rank_pct"] = float((rank / n_actions).mean())
    return out


def _accel_summary(
    s: TrialScore, z_obs: torch.Tensor, centroids: torch.Tensor, baseline_logp: torch.Tensor
) -> dict[str, float]:
    mode = centroids[baseline_logp.argmax()]
    mean = baseline_logp.exp() @ centroids
    return {
        "accel_err_mode": float(s.accel_err_mode.mean()),
        "accel_err_mean": float(s.accel_err_mean.mean()),
        "accel_err_floor": float(s.accel_err_floor.mean()),
        "baseline_accel_err_mode": float((mode - z_obs).norm(dim=1).mean()),
        "baseline_accel_err_mean": float((mean - z_obs).norm(dim=1).mean()),
    }


def _alarm_summary(alarms: np.ndarray, minutes: float) -> dict[str, float]:
    # An alarm is a run of alarm frames: count the frames that start one.
    starts = int(np.sum(alarms & ~np.concatenate(([False], alarms[:-1]))))
    return {"alarms_per_min": starts / minutes, "alarm_frac": float(alarms.mean())}
