"""The per-gesture part of the JIGSAWS evaluation (``SurgicalConfig.per_gesture``).

With rewards per gesture (``vrirl.surgical.gestures``) every scored row carries, beside the
usual scores (now under each frame's gesture's VR function), ``nll_single`` (the same
pairs under the shared, single-reward f of the same fit) and per gesture k ``frames_G<k>``,
``nll_G<k>``, ``baseline_nll_G<k>``, ``nll_gain_G<k>``, ``nll_single_G<k>`` and
``beta_hat_G<k>``. This module turns those rows into the report's ``gestures`` section and
names the classifier's per-gesture columns. Its inputs are the cross-validated rows, so
what it reports is held out as they are.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np

from vrirl.datasets.jigsaws import SKILLS
from vrirl.surgical import SurgicalModel
from vrirl.surgical.gestures import gesture_name

__all__ = ["GESTURE_FEATURE_KEYS", "gesture_columns", "gesture_metrics"]

# Per-gesture scores the skill classifier reads beside CLASSIFIER_FEATURES (the gain over
# pi0 and the rationality of the trial's frames of each gesture).
GESTURE_FEATURE_KEYS = ("nll_gain", "beta_hat")


def gesture_columns(models: Iterable[SurgicalModel]) -> tuple[str, ...]:
    """The classifier's per-gesture columns for rows scored by ``models``:
    ``GESTURE_FEATURE_KEYS`` suffixed ``_G<k>`` for every gesture k that each of the
    models has its own VR function for. Each model's gestures come from its own training
    trials' transcriptions, never from a skill label, so the columns are label-blind."""
    common: set[int] | None = None
    for m in models:
        vocab = set(m.gesture_vocabulary)
        common = vocab if common is None else common & vocab
    return tuple(
        f"{key}_{gesture_name(k)}" for k in sorted(common or ()) for key in GESTURE_FEATURE_KEYS
    )


def _weighted(rows: Sequence[Mapping[str, Any]], key: str, frames: str) -> float:
    """The frame-weighted mean of ``key`` over the rows that have it (finite)."""
    num = den = 0.0
    for r in rows:
        v, n = r.get(key), r.get(frames, 0.0)
        if v is not None and math.isfinite(v) and n:
            num += v * n
            den += n
    return num / den if den else math.nan


def _trial_mean(rows: Sequence[Mapping[str, Any]], key: str) -> float:
    vals = [r[key] for r in rows if key in r and math.isfinite(r[key])]
    return float(np.mean(vals)) if vals else math.nan


def _own_reward(
    held: Sequence[Mapping[str, Any]],
    k: int,
    suffix: str,
    fold_vocabularies: Mapping[str, Sequence[int]],
) -> dict[str, Any]:
    """Whether gesture k's held-out frames were scored by a head of k: per fold holding
    frames of k, whether its models (``fold_vocabularies[fold]``) have one."""
    frames: dict[str, float] = {}
    for r in held:
        n = float(r.get(f"frames{suffix}", 0.0) or 0.0)
        if n:
            frames[r["fold"]] = frames.get(r["fold"], 0.0) + n
    own = [f for f in frames if k in fold_vocabularies.get(f, ())]
    return {
        # Every fold's frames of k under k's own head; a gesture with no frame has none.
        "own_reward": bool(frames) and len(own) == len(frames),
        "own_reward_folds": len(own),
        "scored_folds": len(frames),
        "own_reward_frames": float(sum(frames[f] for f in own)),
    }


def gesture_metrics(
    rows: Sequence[Mapping[str, Any]],
    vocabulary: Sequence[int],
    fold_vocabularies: Mapping[str, Sequence[int]] | None = None,
) -> dict[str, Any]:
    """The ``gestures`` section of a task's metrics from its held-out rows.

    ``rows``: the leave-one-supertrial-out rows (those of fold ``all_experts``, scored by a
    model that saw them, are left out); ``vocabulary``: the gestures of the all-experts
    model; ``fold_vocabularies[fold]``: the gestures that every model which scored the
    rows of ``fold`` (a row's ``"fold"``) has its own VR function for. Keys:
    ``vocabulary`` (``G<k>`` names, the all-experts model's), ``held_out`` (frames,
    ``nll`` per frame under the per-gesture model, ``nll_single`` under the shared f, and
    their difference ``nll_gain_single``, frame-weighted over every held-out pair),
    ``by_skill`` (the same per skill level) and ``by_gesture`` (per ``G<k>`` labelled in
    the rows: the same three, and per skill the frames, ``nll``, ``nll_gain`` over pi0,
    frame-weighted, and the mean over trials of ``beta_hat``).

    A held-out frame of gesture k is scored by its fold's model, whose gestures come from
    its own (fewer) training trials: that model may have no head for k, and then the
    shared f scores the frame. So, with ``fold_vocabularies``, ``by_gesture[G<k>]`` says
    ``own_reward_folds`` (the folds holding frames of k whose models have k's head), of
    ``scored_folds`` (the folds holding frames of k), ``own_reward_frames`` (the held-out
    frames of k scored by a head of k) and ``own_reward`` (k's frames were all scored by a
    head of k: every such fold has it); ``own_reward_all_experts`` is whether the
    all-experts model has k's head (which scored no held-out frame). Without it (a caller
    that knows only the all-experts model), ``own_reward`` is that model's.
    """
    held = [r for r in rows if r.get("fold") != "all_experts" and "nll_single" in r]

    def nlls(rs: Sequence[Mapping[str, Any]], suffix: str = "") -> dict[str, float]:
        frames = f"frames{suffix}"
        nll, single = (
            _weighted(rs, f"nll{suffix}", frames),
            _weighted(rs, f"nll_single{suffix}", frames),
        )
        return {
            "frames": float(sum(r.get(frames, 0.0) for r in rs)),
            "nll": nll,
            "nll_single": single,
            "nll_gain_single": single - nll,
        }

    labelled = sorted(
        {int(k[len("frames_G") :]) for r in held for k in r if k.startswith("frames_G")}
    )
    by_gesture: dict[str, Any] = {}
    for k in labelled:
        suffix = f"_{gesture_name(k)}"
        entry = nlls(held, suffix)
        entry["own_reward_all_experts"] = k in vocabulary
        if fold_vocabularies is None:
            entry["own_reward"] = k in vocabulary
        else:
            entry.update(_own_reward(held, k, suffix, fold_vocabularies))
        entry["by_skill"] = {}
        for skill in SKILLS:
            group = [r for r in held if r["skill"] == skill and f"frames{suffix}" in r]
            if group:
                entry["by_skill"][skill] = {
                    "trials": len(group),
                    "frames": float(sum(r[f"frames{suffix}"] for r in group)),
                    "nll": _weighted(group, f"nll{suffix}", f"frames{suffix}"),
                    "nll_gain": _weighted(group, f"nll_gain{suffix}", f"frames{suffix}"),
                    "beta_hat": _trial_mean(group, f"beta_hat{suffix}"),
                }
        by_gesture[gesture_name(k)] = entry
    return {
        "vocabulary": [gesture_name(k) for k in vocabulary],
        "held_out": nlls(held),
        "by_skill": {
            s: nlls([r for r in held if r["skill"] == s])
            for s in SKILLS
            if any(r["skill"] == s for r in held)
        },
        "by_gesture": by_gesture,
    }
