"""EM over trajectories (``fit_irl_mixture``): the M-step's weighted fits, the E-step,
generalised EM's put-back, and the state a checkpoint saves; the model and why it is
fitted so are ``vrirl.fit.mixture``'s docstring."""

from __future__ import annotations

import copy
import inspect
import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from vrirl.checkpoint import mdp_fingerprint, plain, vector_fingerprint
from vrirl.checks import nonnegative_float, positive_int
from vrirl.demos import DemoPairs
from vrirl.fit.em_checkpoint import EMCheckpoint, em_config, fits_of
from vrirl.fit.irl import fit_irl, motion_config
from vrirl.fit.mixture.likelihood import _trajectory_pairs, e_step, trajectory_log_likelihoods
from vrirl.fit.mixture.start import LinearStart, _initial_responsibilities
from vrirl.motion import MotionModel, get_motion
from vrirl.parallel import current
from vrirl.result import FitResult
from vrirl.vr import VRModel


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


def _check_models(models: Sequence[VRModel]) -> list[VRModel]:
    info = current()
    if info.world_size > 1:
        # Each M-step is a weighted fit, which a process group would shard without its
        # weights (refused there as "weights: ... single-process fits only"); every rank
        # raises this alike, so none waits in a collective.
        raise ValueError(
            f"models: a mixture is fitted in one process; this is rank {info.rank} of a "
            f"process group of {info.world_size} (run it without torchrun)"
        )
    models = list(models)
    if not models:
        raise ValueError("models: expected at least one VRModel")
    first = None
    for i, m in enumerate(models):
        if not isinstance(m, VRModel) or not m.is_tabular:
            raise ValueError(f"models[{i}]: expected a tabular VRModel")
        # [model] * K is one network K times: each M-step would overwrite the others'.
        same = next(j for j, other in enumerate(models) if other is m)
        if same != i:
            raise ValueError(f"models[{i}] is models[{same}]: expected K distinct models")
        if m.mdp is not models[0].mdp:
            first = mdp_fingerprint(models[0].mdp) if first is None else first
            if mdp_fingerprint(m.mdp) != first:
                raise ValueError(f"models[{i}]: its MDP differs from models[0]'s")
    return models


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
            ``eval_every``, ``center``, ``batch_size``, ...); those the M-step sets itself
            (``beta``, ``motion``, ``steps``, ``holdout``, ``seed``, ``weights``) are
            refused, naming the mixture's own argument.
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
        settings = {
            **em.settings(),
            "k": len(models),
            "beta": float(beta),
            "motion": _motion_setting(motion),
        }
        config = em_config(mdp, pairs, models, settings)
        store = EMCheckpoint(checkpoint, config, [len(models)], resume=resume)
    return em.fit(models, pairs, n, beta, motion, mot, eval_fn, callback, store)


def _motion_setting(motion: Any) -> Any:
    """``motion`` as the EM checkpoint records it: a name as given (the files before kept
    its text), an object as ``fit_irl``'s checkpoint does (its text held an address)."""
    return motion if isinstance(motion, str) else motion_config(motion)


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


_M_STEP_OWN = {
    "beta": "its own beta",
    "motion": "its own motion",
    "steps": "first_steps and steps",
    "holdout": "its own holdout",
    "seed": "its own seed",
    "weights": "the responsibilities",
}
"""``fit_irl`` keywords every M-step sets itself, with the mixture's argument that sets each."""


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
        # The keywords each M-step sets itself: given again, fit_irl would raise a bare
        # TypeError, and only after the whole linear start had run.
        for name, own in _M_STEP_OWN.items():
            if name in self.fit_options:
                raise ValueError(f"fit_options: {name!r} is set by the mixture fit ({own})")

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
        traj_weight = _trajectory_weights(pairs, n)
        for it in range(result.iterations + 1, self.iterations + 1):
            # M-step: mixing weights exactly, each f_k by a warm-started weighted fit.
            weights = resp.mean(0)
            saved = [copy.deepcopy(m.state_dict()) for m in models]
            for j, model in enumerate(models):
                mass = resp[:, j]
                if _is_empty(mass, traj_weight, n):  # an empty intention: nothing to fit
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


def _trajectory_weights(pairs: DemoPairs, n: int) -> torch.Tensor | None:
    """Each trajectory's total pair weight, float64 ``[n]`` (``group`` numbering the
    trajectories ``0..n-1``); None for unweighted pairs."""
    if pairs.weight is None:
        return None
    total = torch.zeros(n, dtype=torch.float64)
    return total.index_add_(0, pairs.group.cpu(), pairs.weight.cpu().double())


def _is_empty(mass: torch.Tensor, traj_weight: torch.Tensor | None, n: int) -> bool:
    """Whether a component with responsibilities ``mass [n]`` is empty: at most 1e-9 of
    the ``n`` trajectories, or, for weighted pairs (``traj_weight [n]``, each trajectory's
    total pair weight), at most 1e-9 of the total weight once each responsibility is
    multiplied by its trajectory's weight.

    The M-step's ``fit_irl`` sees that product (``DemoPairs.weighted``): mass lying on
    weight-0 pairs is no data to fit (a weight-0 trajectory's posterior is the prior, so
    every component holds some), and such a component is skipped like one with no mass.
    """
    if float(mass.sum()) <= 1e-9 * n:
        return True
    if traj_weight is None:
        return False
    return float(mass.double() @ traj_weight) <= 1e-9 * float(traj_weight.sum())
