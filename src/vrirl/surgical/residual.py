"""The surgical physics with a learned residual, against the pure physics, on held-out NLL.

The known physics (``SurgicalPhysics``, affine in the action: ``x' = g(x) + G u_a``) maps
frame t to frame t+1 through the action's centroid ``u_a``; what it misses (the
acceleration's quantisation to the vocabulary, damping, sensor drift) is left to a
linear-Gaussian correction on the state, ``x' = g(x) + G u_a + W x + c + eps``
(``vrirl.estimate.fit_residual``). Both are Gaussian likelihoods of the next frame: the
pure physics with only its noise covariance fitted, the corrected one with ``W``, ``c``
and its covariance; each is fitted on the training groups' transitions and scored on the
held-out group's, leave-one-group-out, each fold under a model whose action vocabulary
never saw the held-out group (a vocabulary fit on every trial quantises the held-out
accelerations with clusters that saw them: an optimistic held-out NLL; ``vrirl jigsaws
evaluate`` passes its supertrial-out models, whose vocabularies see every trial only under
``--vocabulary all``, by design). The correction's
ridge is chosen inside each fold,
by leave-one-group-out over the training groups alone (``RIDGES``): with d = 38 state
dimensions the correction has d (d + 1) coefficients, and a small task's few thousand
autocorrelated frames overfit it without one.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch

from vrirl.datasets.jigsaws import Trial
from vrirl.estimate import fit_residual
from vrirl.surgical.model import SurgicalModel
from vrirl.surgical.state import trial_states

__all__ = ["RIDGES", "physics_residual", "trial_transitions"]

RIDGES: tuple[float, ...] = (1e-6, 1e-4, 1e-3, 1e-2, 1e-1, 1.0)
"""The ridges (on standardised states, per frame) a fold chooses its correction's from."""


def trial_transitions(
    model: SurgicalModel, trial: Trial
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """A trial's transitions: states ``[T-1, d]``, the model's action indices ``[T-1]`` and
    next states ``[T-1, d]`` (float32)."""
    x, actions = model.pairs(trial)
    x_next = torch.as_tensor(trial_states(trial, model.spec)[1:], dtype=torch.float32)
    return x, actions, x_next


Parts = list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]


def _stack(parts: Parts) -> tuple[torch.Tensor, ...]:
    return tuple(torch.cat([p[i] for p in parts]) for i in range(3))


def _choose_ridge(model: SurgicalModel, parts: Parts, groups: list[Any]) -> float:
    """The ridge of ``RIDGES`` with the least pooled held-out NLL over the leave-one-group-out
    folds of these (training) transitions: chosen without the outer fold's held-out group.
    With one training group there is no fold to choose by: the largest, the correction the
    least free to fit that group's own frames (the smallest gave a fold of two groups a
    held-out NLL 15 600 nats per frame worse than the physics alone)."""
    ids = sorted(set(groups), key=str)
    if len(ids) < 2:
        return max(RIDGES)
    total = dict.fromkeys(RIDGES, 0.0)
    for g in ids:
        fit = _stack([p for p, h in zip(parts, groups, strict=True) if h != g])
        x_t, a_t, y_t = _stack([p for p, h in zip(parts, groups, strict=True) if h == g])
        for ridge in RIDGES:
            corrected = fit_residual(model.physics, *fit, ridge=ridge)
            total[ridge] += corrected.nll(x_t, a_t, y_t) * len(a_t)
    return min(RIDGES, key=lambda r: total[r])


def physics_residual(
    model: SurgicalModel | Mapping[Any, SurgicalModel],
    trials: Sequence[Trial],
    groups: Sequence[Any],
) -> dict[str, Any]:
    """Held-out NLL per frame of the pure physics and of the physics with a fitted residual.

    Args:
        model: supplies the physics, the state spec and the action vocabulary (a fold's two
            likelihoods use the same, so the comparison is of the dynamics alone): a
            mapping from each group to the model of the fold that holds it out, fit
            without it (``vrirl jigsaws evaluate`` passes its supertrial-out models), or
            one model for every fold, which must not have seen the trials it scores
            (otherwise the held-out NLL is optimistic). A group missing from the mapping
            is not held out (``groups_without_model``); its transitions still train the
            other folds.
        trials: the task's trials (any skill: fitting dynamics reads no label).
        groups: one group per trial; each group is held out in turn (at least two).

    Returns:
        ``nll_physics``, ``nll_residual`` (nats per frame, pooled over the held-out frames of
        every fold), ``nll_gain`` (physics minus residual: positive when the correction
        helps), ``frames``, per-fold ``folds`` (each with the ridge its training groups
        chose) and ``groups_without_model``.
    """
    groups = list(groups)
    if len(groups) != len(trials):
        raise ValueError(f"groups: expected one per trial ({len(trials)}), got {len(groups)}")
    ids = sorted(set(groups), key=str)
    if len(ids) < 2:
        raise ValueError("groups: need at least two groups to hold one out")
    models = model if isinstance(model, Mapping) else dict.fromkeys(ids, model)
    # Each distinct model's transitions once (the action indices depend on its vocabulary).
    by_model: dict[int, Parts] = {}
    folds = []
    sums = {"physics": 0.0, "residual": 0.0}
    frames = 0
    for g in ids:
        if g not in models:
            continue
        m = models[g]
        if id(m) not in by_model:
            by_model[id(m)] = [trial_transitions(m, t) for t in trials]
        parts = by_model[id(m)]
        inner = [(p, h) for p, h in zip(parts, groups, strict=True) if h != g]
        x, a, x_next = _stack([p for p, _ in inner])
        xt, at, xt_next = _stack([p for p, h in zip(parts, groups, strict=True) if h == g])
        ridge = _choose_ridge(m, [p for p, _ in inner], [h for _, h in inner])
        pure = fit_residual(m.physics, x, a, x_next, correct=False)
        corrected = fit_residual(m.physics, x, a, x_next, ridge=ridge)
        nll = {"physics": pure.nll(xt, at, xt_next), "residual": corrected.nll(xt, at, xt_next)}
        n = len(at)
        for k in sums:
            sums[k] += nll[k] * n
        frames += n
        folds.append(
            {
                "group": str(g),
                "frames": n,
                "ridge": ridge,
                "nll_physics": nll["physics"],
                "nll_residual": nll["residual"],
            }
        )
    if not folds:
        raise ValueError("model: no group has a model to be held out under")
    out = {f"nll_{k}": v / frames for k, v in sums.items()}
    out["nll_gain"] = out["nll_physics"] - out["nll_residual"]
    out["frames"] = frames
    out["folds"] = folds
    out["groups_without_model"] = [str(g) for g in ids if g not in models]
    out["state_dim"] = int(next(iter(models.values())).spec.dim)
    return {k: (float(v) if isinstance(v, np.floating) else v) for k, v in out.items()}
