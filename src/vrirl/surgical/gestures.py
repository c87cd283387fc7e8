"""Rewards per gesture: one VR function per gesture of the transcriptions, scored per gesture.

Where a transcription labels a trial's frames with gestures (``Trial.gestures``, 0 for an
unlabelled frame), the reward may change with the gesture. Each gesture ``g`` of the
training vocabulary then has its own VR function ``f_g`` on the same physics, and the pair
``(x_t, a_t)`` is explained by the one of its frame's gesture ``g_t``:

    Q_g(x, a) = f_g(g(x) + G u_a)                              (eq. 6, the factored path)
    P(a_t | x_t, g_t) = pi0(a_t) exp(b_g Q_g(x_t, a_t)) / Z    (eq. 9 against pi0; g = g_t)

Unlabelled frames, and frames of gestures with fewer than ``gesture_min_frames`` training
pairs, are explained by the shared f, fit on every training frame (the single-reward model,
which the heads start from). The heads share no parameters, so the likelihood (eq. 11) of
all frames is a sum of one term per head, and its maximum over the heads is each head's own
maximum-likelihood fit on its gesture's frames (``fit_irl_continuous``, warm-started from
the shared f and b): the same estimator, not an approximation of it. The reference measure
``pi0`` stays the training experts' action frequencies over all frames (less the head's
held-out trials', in its fit and its scoring alike), so what a head gains over the shared
f is its reward's, not a per-gesture histogram of actions.

The gesture of pair t (the action that takes frame t to t+1) is frame t's label. A trial
scored by a per-gesture model needs its transcription (``require_transcription``). The
heads are saved in ``gestures.pt`` beside the pipeline (format ``vrirl.SurgicalGestures/1``,
plain containers of tensors, read with ``weights_only=True``).

Shapes: ``M`` pairs, ``A`` actions, ``m`` acceleration numbers.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from vrirl.datasets.jigsaws import Trial
from vrirl.equations import rationality_mle
from vrirl.surgical.actions import ActionSpace
from vrirl.surgical.persistence import read_payload, write_payload
from vrirl.surgical.scoring import TrialScore, policy_frames, taken_log_prob, trial_score
from vrirl.vr import VRModel

__all__ = [
    "FORMAT",
    "SHARED",
    "Head",
    "gesture_name",
    "gesture_summary",
    "gesture_vocabulary",
    "head_keys",
    "head_log_prob",
    "load_heads",
    "pair_gestures",
    "require_transcription",
    "save_heads",
    "score_by_gesture",
]

FORMAT = "vrirl.SurgicalGestures/1"
SHARED = 0
"""The key of the shared VR function (and the label of an unlabelled frame)."""
FILE = "gestures.pt"


@dataclass
class Head:
    """One VR function and the motion model it is read through (its ``b``)."""

    vr: VRModel
    beta: float
    motion: Any = None


def gesture_name(k: int) -> str:
    """``G<k>``, the JIGSAWS name of gesture ``k`` (the suffix of per-gesture keys)."""
    return f"G{int(k)}"


def pair_gestures(trial: Trial) -> np.ndarray:
    """The gesture of each (state, action) pair of ``trial``, ``int64 [T-1]``: frame t's
    label, as pair t's action takes frame t to t+1 (``trial_pairs``' order)."""
    return np.asarray(trial.gestures[:-1], dtype=np.int64)


def require_transcription(trial: Trial) -> None:
    """``ValueError`` naming the trial when it has no usable transcription."""
    if not trial.transcribed:
        raise ValueError(
            f"{trial.name}: no usable transcription (transcriptions/{trial.name}.txt); a "
            "per-gesture model rewards each frame by its gesture, so it needs one"
        )


def gesture_vocabulary(gestures: Sequence[np.ndarray], min_frames: int) -> tuple[int, ...]:
    """The gestures with at least ``min_frames`` pairs among ``gestures`` (per-trial label
    arrays ``[T_i-1]``), sorted; 0 (unlabelled) never counts."""
    labels = np.concatenate([np.asarray(g, dtype=np.int64) for g in gestures] or [np.zeros(0)])
    counts = np.bincount(labels.astype(np.int64)) if labels.size else np.zeros(0, np.int64)
    return tuple(int(k) for k in np.flatnonzero(counts >= min_frames) if k != SHARED)


def head_keys(gestures: np.ndarray, vocabulary: Sequence[int]) -> np.ndarray:
    """Which head explains each pair, ``int64 [M]``: its gesture where the vocabulary has
    one, else ``SHARED`` (unlabelled frames and rare gestures)."""
    g = np.asarray(gestures, dtype=np.int64)
    return np.where(np.isin(g, np.asarray(vocabulary, dtype=np.int64)), g, SHARED)


def _groups(keys: np.ndarray) -> list[tuple[int, torch.Tensor]]:
    """``(key, frame indices)`` for each key present in ``keys [M]``."""
    return [(int(k), torch.as_tensor(np.flatnonzero(keys == k))) for k in np.unique(keys)]


def head_log_prob(
    heads: Mapping[int, Head],
    keys: np.ndarray,
    states: torch.Tensor,
    actions: torch.Tensor,
    max_memory_mb: float | None,
) -> torch.Tensor:
    """``log P(a_t | x_t, g_t)`` per pair ``[M]`` (CPU): each pair under the head of its
    key (``head_keys``); ``states [M, d]``, ``actions int64 [M]``."""
    out = torch.zeros(len(actions))
    for k, idx in _groups(keys):
        h = heads[k]
        out[idx] = taken_log_prob(h.vr, states[idx], actions[idx], h.beta, max_memory_mb, h.motion)
    return out


def score_by_gesture(
    heads: Mapping[int, Head],
    keys: np.ndarray,
    gestures: np.ndarray,
    space: ActionSpace,
    states: torch.Tensor,
    actions: torch.Tensor,
    accelerations: np.ndarray,
    baseline_logp: np.ndarray,
    single_logp: torch.Tensor,
    *,
    threshold: float,
    max_memory_mb: float | None,
    name: str,
    ks: Sequence[int],
) -> TrialScore:
    """``score_frames`` with each pair under its head: one trial's ``TrialScore``.

    ``keys [M]`` (``head_keys``) choose the head, ``gestures [M]`` the per-gesture summary;
    ``single_logp [M]`` is the shared f's ``log P(a_t | x_t)``, reported beside. The
    trial's ``beta_hat`` is one b over every pair's own head's Q (``rationality_mle``).
    The summary is ``summarise``'s with ``gesture_summary``'s keys added.
    """
    z_obs = torch.as_tensor(space.standardise(accelerations), dtype=torch.float32)
    cent = torch.as_tensor(space.centroids, dtype=torch.float32)
    n = len(actions)
    logp, err_mode, err_mean = torch.zeros(n), torch.zeros(n), torch.zeros(n)
    rank = torch.zeros(n, dtype=torch.int64)
    q = torch.zeros(n, space.n_actions)  # float32, as policy_frames keeps it
    for k, idx in _groups(keys):
        h, qs = heads[k], []
        lp, rk, em, en, _ = policy_frames(
            h.vr, states[idx], actions[idx], z_obs[idx], cent, h.beta, max_memory_mb, h.motion, qs
        )
        logp[idx], rank[idx], err_mode[idx], err_mean[idx], q[idx] = lp, rk, em, en, qs[0]
    log_pi0 = _pair_log_pi0(heads, keys, n, space.n_actions)
    beta_hat = rationality_mle(q, actions, log_pi0=log_pi0) if n else math.nan
    frames = (logp, rank, err_mode, err_mean)
    s = trial_score(name, frames, actions, z_obs, cent, baseline_logp, threshold, beta_hat, ks)
    if n:
        s.summary |= gesture_summary(s, gestures, q, actions, log_pi0, single_logp.numpy())
    return s


def _pair_log_pi0(
    heads: Mapping[int, Head], keys: np.ndarray, n: int, n_actions: int
) -> torch.Tensor | None:
    """Each pair's reference measure ``[M, A]``: its own head's ``pi0`` (a head that held
    trajectories out reads its kept ones', ``SurgicalModel.reference_counts``); None for
    eq. 9 without one."""
    if _log_pi0(heads[SHARED]) is None:
        return None
    out = torch.empty(n, n_actions)
    for k, idx in _groups(keys):
        out[idx] = _log_pi0(heads[k])
    return out


def _log_pi0(head: Head) -> torch.Tensor | None:
    log_pi0 = getattr(head.motion, "log_pi0", None)
    return None if log_pi0 is None else log_pi0.detach().cpu()


def gesture_summary(
    s: TrialScore,
    gestures: np.ndarray,
    q: torch.Tensor,
    actions: torch.Tensor,
    log_pi0: torch.Tensor | None,
    single_logp: np.ndarray,
) -> dict[str, float]:
    """The per-gesture scores of one trial (``s.logp [M]`` under the per-gesture model).

    Keys: ``nll_single`` (the shared f's NLL per frame on the same pairs) and
    ``nll_gain_single = nll_single - nll`` (what the gestures' rewards add, nats/frame); per
    labelled gesture k present, suffixed ``_G<k>``: ``frames``, ``nll``, ``baseline_nll``
    (the state-free expert frequencies), ``nll_gain`` (``baseline_nll - nll``),
    ``nll_single`` and ``beta_hat`` (the rationality on those pairs' Q, ``q [M, A]``,
    against ``log_pi0``: ``[A]``, or ``[M, A]``, each pair's head's).
    """
    nll_single = float(-single_logp.mean())
    out = {"nll_single": nll_single, "nll_gain_single": nll_single - float(-s.logp.mean())}
    g = np.asarray(gestures, dtype=np.int64)
    for k in np.unique(g[g != SHARED]):
        sel = g == k
        nll, b_nll = float(-s.logp[sel].mean()), float(-s.baseline_logp[sel].mean())
        idx = torch.as_tensor(np.flatnonzero(sel))
        suffix = gesture_name(int(k))
        out[f"frames_{suffix}"] = float(sel.sum())
        out[f"nll_{suffix}"] = nll
        out[f"baseline_nll_{suffix}"] = b_nll
        out[f"nll_gain_{suffix}"] = b_nll - nll
        out[f"nll_single_{suffix}"] = float(-single_logp[sel].mean())
        prior = log_pi0 if log_pi0 is None or log_pi0.ndim == 1 else log_pi0[idx]
        out[f"beta_hat_{suffix}"] = rationality_mle(q[idx], actions[idx], log_pi0=prior)
    return out


def save_heads(directory: str | Path, betas: Mapping[int, float], heads: Mapping[int, VRModel]):
    """Write ``gestures.pt``: each head's gesture, b and parameters (in gesture order)."""
    order = sorted(heads)
    payload = {
        "format": FORMAT,
        "gestures": order,
        "beta": [float(betas[k]) for k in order],
        "state_dicts": [
            {n: t.detach().cpu() for n, t in heads[k].state_dict().items()} for k in order
        ],
    }
    write_payload(payload, Path(directory) / FILE)


def load_heads(directory: str | Path) -> dict[int, tuple[float, dict[str, torch.Tensor]]]:
    """Read ``gestures.pt``: ``{gesture: (b, state_dict)}``; ``ValueError`` naming the file
    when it is missing or not one."""
    path = Path(directory) / FILE
    if not path.is_file():
        raise ValueError(f"{path}: missing (the pipeline was saved with per_gesture on)")
    payload = read_payload(path)
    keys = ("gestures", "beta", "state_dicts")
    if (
        not isinstance(payload, dict)
        or payload.get("format") != FORMAT
        or any(not isinstance(payload.get(k), list) for k in keys)
        or len({len(payload[k]) for k in keys}) != 1
    ):
        raise ValueError(f"{path}: not a vrirl per-gesture file ({FORMAT})")
    rows = zip(payload["gestures"], payload["beta"], payload["state_dicts"], strict=True)
    return {int(k): (float(b), sd) for k, b, sd in rows}
