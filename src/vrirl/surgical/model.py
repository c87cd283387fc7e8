"""The surgical estimator: ``SurgicalModel`` builds, fits and delegates scoring and saving.

It bundles the state spec, the action set, the physics and the VR function, which it fits
by maximum likelihood on expert trials (eqs. 9, 11, through ``fit_irl_continuous``).
Scoring is ``vrirl.surgical.scoring``'s and saving ``vrirl.surgical.persistence``'s; the
class holds the pieces and passes them on. With ``config.per_gesture`` it also holds one VR
function per gesture of the transcriptions (``vrirl.surgical.gestures``), fit after the
shared one and starting from it.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from vrirl.datasets.jigsaws import Trial
from vrirl.demos import holdout_mask
from vrirl.fit import fit_irl_continuous
from vrirl.motion import Boltzmann, MotionModel, Reference
from vrirl.result import FitResult
from vrirl.surgical.actions import ActionSpace
from vrirl.surgical.config import SurgicalConfig
from vrirl.surgical.gestures import FILE as GESTURES_FILE
from vrirl.surgical.gestures import (
    SHARED,
    Head,
    gesture_vocabulary,
    head_keys,
    head_log_prob,
    load_heads,
    pair_gestures,
    require_transcription,
    save_heads,
    score_by_gesture,
)
from vrirl.surgical.persistence import SavedPipeline, load_pipeline, save_pipeline
from vrirl.surgical.physics import SurgicalPhysics
from vrirl.surgical.scoring import (
    TrialScore,
    alarm_threshold,
    baseline_log_prob,
    pooled_rationality,
    score_frames,
    taken_log_prob,
)
from vrirl.surgical.state import trial_pairs
from vrirl.vr import VRModel

__all__ = ["SurgicalModel", "epoch_schedule"]

_BETA_FLOOR = 1e-6


class SurgicalModel:
    """State spec, action set, physics and VR function: fit on experts, score anyone.

    Build with ``SurgicalModel.build(config, train_trials, action_space)`` (feature scaling
    and the state-free baseline from the training trials) or ``SurgicalModel.load(dir)``;
    ``fit`` runs the IRL, ``score`` evaluates a trial, ``save`` writes a folder. ``vr`` is
    the ``VRModel`` on ``physics``, so ``vr.reward(x)`` is eq. 8 on state vectors.

    With ``config.per_gesture``, ``gesture_vr[k]`` (a ``VRModel`` on the same physics) and
    ``gesture_beta[k]`` are gesture k's VR function and b, for the gestures of the training
    vocabulary (``gesture_vocabulary``); ``vr`` is the shared one, for unlabelled frames
    and rare gestures. Before ``fit`` (or without the option) there are no heads and every
    frame is the shared f's.
    """

    def __init__(
        self,
        config: SurgicalConfig,
        action_space: ActionSpace,
        feature_mean: np.ndarray,
        feature_std: np.ndarray,
        baseline_counts: np.ndarray,
        alarm_threshold: float = -math.inf,
        beta: float | None = None,
    ) -> None:
        self.config = config
        # The motion model's b: the config's, or the fitted one (``learn_beta``).
        self.beta = float(config.beta if beta is None else beta)
        self.spec = config.spec
        self.action_space = action_space
        self.feature_mean = np.asarray(feature_mean, dtype=np.float64)
        self.feature_std = np.asarray(feature_std, dtype=np.float64)
        self.baseline_counts = np.asarray(baseline_counts, dtype=np.float64)
        self.alarm_threshold = float(alarm_threshold)
        self.meta: dict[str, Any] = {}
        self.physics = SurgicalPhysics(
            self.spec,
            action_space.accelerations,
            gamma=config.gamma,
            feature_mean=torch.as_tensor(self.feature_mean),
            feature_std=torch.as_tensor(np.where(self.feature_std > 0, self.feature_std, 1.0)),
            max_memory_mb=config.max_memory_mb,
            rotation_frame=config.rotation_frame,
        )
        self.vr = VRModel(
            self.physics,
            hidden=config.hidden,
            activation=config.activation,
            device=config.device,
            seed=config.seed,
        )
        self.gesture_vr: dict[int, VRModel] = {}
        self.gesture_beta: dict[int, float] = {}
        # Per head key, the counts its pi0 was fitted against where a hold-out kept some
        # trajectories' actions out of them: scored with the same pi0, the model scored is
        # the one fitted (b was calibrated against it too).
        self.reference_counts: dict[int, np.ndarray] = {}

    def _new_vr(self) -> VRModel:
        """A VR function on this model's physics with the config's network."""
        cfg = self.config
        return VRModel(
            self.physics,
            hidden=cfg.hidden,
            activation=cfg.activation,
            device=cfg.device,
            seed=cfg.seed,
        )

    # ------------------------------------------------------------------ construction
    @classmethod
    def build(
        cls,
        config: SurgicalConfig,
        train_trials: Sequence[Trial],
        action_space: ActionSpace,
    ) -> SurgicalModel:
        """A fresh model whose feature scaling and baseline come from ``train_trials``.

        ``action_space``'s centroids are ``[A, m]`` with ``m = config.spec.action_dim`` (6
        per arm); each trial of ``T`` frames gives ``T - 1`` (state, action) pairs.

        Raises:
            ValueError: naming ``train_trials`` when there is none or no trial has two
                frames, or ``action_space`` when its ``m`` is not the config's.
        """
        if not train_trials:
            raise ValueError("train_trials: need at least one training trial")
        spec = config.spec
        width = action_space.centroids.shape[1]
        if width != spec.action_dim:
            raise ValueError(
                f"action_space: its centroids have {width} acceleration numbers, but the "
                f"config's {len(spec.manipulators)} arm(s) {spec.manipulators} give "
                f"{spec.action_dim} (6 per arm)"
            )
        # A trial of T frames gives T - 1 (state, action) pairs: one frame gives none.
        if all(t.kinematics.shape[0] < 2 for t in train_trials):
            names = ", ".join(repr(t.name) for t in train_trials[:3])
            if len(train_trials) > 3:
                names += f" and {len(train_trials) - 3} more"
            raise ValueError(
                f"train_trials: no trial has two frames, so none gives a (state, action) "
                f"pair ({names})"
            )
        x = np.concatenate([trial_pairs(t, spec)[0] for t in train_trials])
        acts = np.concatenate([action_space.assign(trial_pairs(t, spec)[1]) for t in train_trials])
        counts = np.bincount(acts, minlength=action_space.n_actions).astype(np.float64)
        return cls(config, action_space, x.mean(0), x.std(0), counts)

    # ---------------------------------------------------------------------- data
    def pairs(self, trial: Trial) -> tuple[torch.Tensor, torch.Tensor]:
        """Float32 states ``[T-1, d]`` and action indices ``[T-1]`` of a trial."""
        x, acc = trial_pairs(trial, self.spec, self.physics.dt)
        return (
            torch.as_tensor(x, dtype=torch.float32),
            torch.as_tensor(self.action_space.assign(acc), dtype=torch.int64),
        )

    @property
    def baseline_logp(self) -> np.ndarray:
        """State-free log-probabilities of each action: expert frequencies, add-one smoothed."""
        return baseline_log_prob(self.baseline_counts)

    def motion(
        self,
        fit: bool = False,
        beta: float | None = None,
        counts: np.ndarray | None = None,
        key: int = SHARED,
    ) -> MotionModel:
        """The motion model at this model's b (or ``beta``): eq. 9 (``"boltzmann"``), or
        eq. 9 against ``pi0`` = the training experts' action frequencies (``"reference"``;
        ``pi0`` is ``baseline_logp``, fit on the training trials only). ``fit``: the one to
        train with, which learns b when ``config.learn_beta``. ``counts [A]``: the action
        counts ``pi0`` is read from instead (a fit that holds trajectories out passes its
        kept trajectories', ``_kept_counts``); None: head ``key``'s own (those its fit
        used, ``reference_counts``, else ``baseline_counts``)."""
        learn = fit and self.config.learn_beta
        b = self.beta if beta is None else float(beta)
        if self.config.motion == "reference":
            if counts is None:
                counts = self.reference_counts.get(key, self.baseline_counts)
            logp = baseline_log_prob(counts)
            log_pi0 = torch.as_tensor(logp, dtype=torch.float32)
            return Reference(b, learn_beta=learn, log_pi0=log_pi0).to(self.vr.device)
        if learn:  # uniform pi0: eq. 9 with a learned b
            uniform = torch.zeros(self.action_space.n_actions)
            return Reference(b, learn_beta=True, log_pi0=uniform).to(self.vr.device)
        return Boltzmann(b)

    def heads(self) -> dict[int, Head]:
        """Every VR function by key: ``SHARED`` (0) and each gesture's, with its motion."""
        out = {SHARED: Head(self.vr, self.beta, self.motion())}
        for k, vr in self.gesture_vr.items():
            b = self.gesture_beta[k]
            out[k] = Head(vr, b, self.motion(beta=b, key=k))
        return out

    @property
    def gesture_vocabulary(self) -> tuple[int, ...]:
        """The gestures with their own VR function (empty without ``per_gesture``)."""
        return tuple(sorted(self.gesture_vr))

    def trial_gestures(self, trial: Trial) -> np.ndarray:
        """The gesture of each pair of ``trial``, ``int64 [T-1]`` (``pair_gestures``);
        ``ValueError`` naming the trial when a per-gesture model meets no transcription."""
        if self.config.per_gesture:
            require_transcription(trial)
        return pair_gestures(trial)

    # ----------------------------------------------------------------------- fit
    def fit(
        self,
        trials: Sequence[Trial],
        eval_fn: Callable[[SurgicalModel], dict[str, Any]] | None = None,
        callback: Callable[[dict[str, Any]], None] | None = None,
        eval_every_epochs: int = 1,
    ) -> FitResult:
        """Maximum-likelihood IRL on the trials' (state, action) pairs (eqs. 9, 11).

        Runs ``config.epochs`` passes of ``config.batch_size`` frames under ``motion(fit=
        True)``; ``eval_fn(self)`` is merged into a history row every ``eval_every_epochs``
        epochs (rows also carry ``epoch``), at the b being fit. With ``config.learn_beta`` the
        fitted b becomes ``self.beta``; with a hold-out (``config.holdout``) b is then re-fit
        on the held-out trials alone, Q fixed (``_calibrate_beta``). Afterwards the alarm
        threshold is set to ``config.alarm_quantile`` of the training frames'
        log-likelihoods.
        """
        cfg = self.config
        states, actions = self._training_pairs(trials)
        gestures = self._training_gestures(trials) if cfg.per_gesture else []
        self.gesture_vr, self.gesture_beta = {}, {}
        vocabulary = gesture_vocabulary(gestures, cfg.gesture_min_frames)
        # Progress in epochs of the whole work (frames x epochs), the heads' included.
        n_all = sum(len(a) for a in actions)
        n_heads = {k: sum(int((g == k).sum()) for g in gestures) for k in vocabulary}
        total = n_all + sum(n_heads.values())
        held = self._held_out(len(actions), cfg.holdout)
        batch, per_epoch = epoch_schedule(_kept_frames(actions, held), cfg.batch_size)
        self.reference_counts = {}
        counts = self._kept_counts(actions, held)
        if counts is not None:
            # Before the fit: its learning-curve points (eval_fn) score with this pi0 too.
            self.reference_counts[SHARED] = counts
        motion = self.motion(fit=True, counts=counts)

        def wrapped(_vr: VRModel) -> dict[str, Any]:
            # Evaluate at the b being fit now (self.beta is the starting one until the end).
            start, self.beta = self.beta, float(getattr(motion, "beta", self.beta))
            try:
                return eval_fn(self) if eval_fn is not None else {}
            finally:
                self.beta = start

        result = fit_irl_continuous(
            self.vr,
            states,
            actions,
            motion=motion,
            steps=cfg.epochs * per_epoch,
            lr=cfg.lr,
            batch_size=batch,
            holdout=cfg.holdout,
            eval_fn=None if eval_fn is None else wrapped,
            eval_every=per_epoch * max(1, int(eval_every_epochs)),
            seed=cfg.seed,
            callback=_scaled(callback, 0.0, n_all / total),
            max_memory_mb=cfg.max_memory_mb,
        )
        if cfg.learn_beta:
            self.beta = float(result.motion.beta)
            self._calibrate_beta(states, actions, held, getattr(motion, "log_pi0", None))
        done = n_all
        for k in vocabulary:
            step = _scaled(callback, cfg.epochs * done / total, n_heads[k] / total)
            self._fit_gesture(k, states, actions, gestures, step)
            done += n_heads[k]
        labels = gestures if cfg.per_gesture else [None] * len(actions)
        logp = torch.cat(
            [self.log_prob(x, a, g) for x, a, g in zip(states, actions, labels, strict=True)]
        )
        self.alarm_threshold = alarm_threshold(logp, cfg.alarm_quantile)
        return result

    def _held_out(self, n: int, holdout: float) -> list[int]:
        """The trajectories (of ``n``) a fit with ``holdout`` holds out: the fit's own draw
        (``vrirl.demos.holdout_mask``, one group per trajectory, ``config.seed``)."""
        mask = holdout_mask(torch.arange(n), holdout, self.config.seed)
        return [] if mask is None else [i for i, h in enumerate(mask.tolist()) if h]

    def _kept_counts(self, actions: list[torch.Tensor], held: list[int]) -> np.ndarray | None:
        """Action counts ``[A]`` of the trajectories outside ``held``, for a fit's ``pi0``:
        the held-out ones judge the fit (early stopping, b's calibration), so their actions
        stay out of its reference measure. None without a hold-out (``baseline_counts``)."""
        if not held:
            return None
        out = set(held)
        kept = torch.cat([a for i, a in enumerate(actions) if i not in out])
        n_actions = self.action_space.n_actions
        return np.bincount(kept.numpy(), minlength=n_actions).astype(np.float64)

    def _calibrate_beta(
        self,
        states: list[torch.Tensor],
        actions: list[torch.Tensor],
        held: list[int],
        log_pi0: torch.Tensor | None,
    ) -> None:
        """With a hold-out, b re-fit on the held-out trajectories ``held`` with Q fixed
        (``pooled_rationality``, against the fit's ``log_pi0``, which those trajectories'
        actions are not in): the b that trials f never saw support. The training frames'
        b is larger, since f partly memorises its own trials, and it is the unseen
        operators' trials that the model scores."""
        if not held:
            return
        beta = pooled_rationality(
            self.vr,
            [states[i] for i in held],
            [actions[i] for i in held],
            self.config.max_memory_mb,
            log_pi0,
        )
        if math.isfinite(beta):
            # b = 0 (Q explains no held-out action beyond pi0) is kept just above 0, where
            # the motion model is pi0 itself to float precision.
            self.beta = max(beta, _BETA_FLOOR)

    def _fit_gesture(
        self,
        k: int,
        states: list[torch.Tensor],
        actions: list[torch.Tensor],
        gestures: list[np.ndarray],
        callback: Callable[[dict[str, Any]], None] | None,
    ) -> FitResult:
        """Gesture k's VR function: eqs. 9, 11 on the pairs labelled k (one sequence per
        trial, so a hold-out keeps trials apart), starting from the shared f and b and
        early-stopped on ``config.gesture_holdout`` of those trials: it keeps the best
        held-out parameters, the shared f's included (which saw those trials, so the
        choice leans toward the shared f)."""
        cfg = self.config
        sel = [torch.as_tensor(g == k) for g in gestures]
        xs = [x[m] for x, m in zip(states, sel, strict=True) if bool(m.any())]
        acts = [a[m] for a, m in zip(actions, sel, strict=True) if bool(m.any())]
        head = self._new_vr()
        head.load_state_dict(self.vr.state_dict())
        # A hold-out needs two trials at least (one to fit, one to judge).
        holdout = cfg.gesture_holdout if len(acts) > 1 else 0.0
        held_acts = self._held_out(len(acts), holdout)
        batch, per_epoch = epoch_schedule(_kept_frames(acts, held_acts), cfg.batch_size)
        # pi0 over every gesture's frames of every training trial but this head's held-out
        # ones (what judges this head stays out of it); the head is scored with it too.
        with_k = [i for i, m in enumerate(sel) if bool(m.any())]
        held = [with_k[j] for j in held_acts]
        counts = self._kept_counts(actions, held)
        if counts is not None:
            self.reference_counts[k] = counts
        result = fit_irl_continuous(
            head,
            xs,
            acts,
            # key=k: without a hold-out of its own, every training trial's counts (not the
            # shared head's kept ones), as its scoring reads them.
            motion=self.motion(fit=True, counts=counts, key=k),
            steps=cfg.epochs * per_epoch,
            lr=cfg.lr,
            batch_size=batch,
            holdout=holdout,
            eval_every=per_epoch,
            seed=cfg.seed,
            callback=callback,
            max_memory_mb=cfg.max_memory_mb,
        )
        self.gesture_vr[k] = head
        self.gesture_beta[k] = float(result.motion.beta) if cfg.learn_beta else self.beta
        return result

    def _training_gestures(self, trials: Sequence[Trial]) -> list[np.ndarray]:
        """The gesture of each pair ``[T_i-1]`` of the trials that have frames, in
        ``_training_pairs``' order; untranscribed trials' pairs are all unlabelled."""
        return [pair_gestures(t) for t in trials if t.n_frames >= 2]

    def _training_pairs(
        self, trials: Sequence[Trial]
    ) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        """States ``[T_i-1, d]`` and actions ``[T_i-1]`` of the trials that have frames."""
        pairs = [self.pairs(t) for t in trials]
        states = [p[0] for p in pairs if len(p[1])]
        actions = [p[1] for p in pairs if len(p[1])]
        if not actions:
            raise ValueError("trials: no (state, action) pairs to fit")
        return states, actions

    # --------------------------------------------------------------------- scoring
    def log_prob(
        self, states: torch.Tensor, actions: torch.Tensor, gestures: np.ndarray | None = None
    ) -> torch.Tensor:
        """The motion model at the taken actions, ``log P(a_t | x_t)`` per frame ``[M]`` (CPU).

        ``gestures [M]`` (each pair's label): each pair under its gesture's VR function
        where it has one (``head_keys``); None: the shared f for every pair.
        """
        mem = self.config.max_memory_mb
        if gestures is None or not self.gesture_vr:
            return taken_log_prob(self.vr, states, actions, self.beta, mem, self.motion())
        keys = head_keys(gestures, self.gesture_vocabulary)
        return head_log_prob(self.heads(), keys, states, actions, mem)

    def trial_log_prob(self, trial: Trial) -> torch.Tensor:
        """``log P(a_t | x_t)`` per pair of ``trial`` ``[T-1]``, under its gestures' VR
        functions with ``per_gesture`` (``trial_gestures``), else the shared f's."""
        x, a = self.pairs(trial)
        return self.log_prob(x, a, self.trial_gestures(trial) if self.config.per_gesture else None)

    def score(self, trial: Trial, ks: Sequence[int] = (1, 10, 100)) -> TrialScore:
        """Per-frame and summary scores of one trial under this model.

        The summary's keys (NLL and its state-free baseline, ``top<k>`` hit rates for the
        ``ks`` below A, rank, acceleration errors, alarms) are listed in
        ``vrirl.surgical.scoring.summarise``. With ``per_gesture`` each pair is scored
        under its gesture's VR function and the per-gesture keys of
        ``vrirl.surgical.gestures.gesture_summary`` are added; the trial then needs its
        transcription (``ValueError`` naming it otherwise).
        """
        x, a = self.pairs(trial)
        _, acc = trial_pairs(trial, self.spec, self.physics.dt)
        if self.config.per_gesture:
            gestures = self.trial_gestures(trial)
            return score_by_gesture(
                self.heads(),
                head_keys(gestures, self.gesture_vocabulary),
                gestures,
                self.action_space,
                x,
                a,
                acc,
                self.baseline_logp,
                self.log_prob(x, a),
                threshold=self.alarm_threshold,
                max_memory_mb=self.config.max_memory_mb,
                name=trial.name,
                ks=ks,
            )
        return score_frames(
            self.vr,
            self.action_space,
            x,
            a,
            acc,
            self.baseline_logp,
            beta=self.beta,
            threshold=self.alarm_threshold,
            max_memory_mb=self.config.max_memory_mb,
            name=trial.name,
            ks=ks,
            motion=self.motion(),
        )

    # ---------------------------------------------------------------- persistence
    SAVED_FILES = ("model.pt", "pipeline.pt", "pipeline.json", GESTURES_FILE)
    """Every file ``save`` may write into its directory (``gestures.pt`` only with
    ``per_gesture``)."""

    def save(self, directory: str | Path) -> Path:
        """Write ``model.pt`` (the VR function), ``pipeline.pt`` and ``pipeline.json``, and
        with ``per_gesture`` ``gestures.pt`` (each gesture's VR function and b).

        ``self.meta`` (JSON-ready, e.g. the task name) is saved with it.
        """
        saved = SavedPipeline(
            self.config,
            self.action_space,
            self.feature_mean,
            self.feature_std,
            self.baseline_counts,
            self.alarm_threshold,
            self.meta,
            # A fitted b is saved; a fixed one is the config's (the v1 format unchanged).
            self.beta if self.config.learn_beta else None,
            dict(self.reference_counts),
        )
        out = save_pipeline(directory, saved, self.vr)
        if self.config.per_gesture:
            save_heads(out, self.gesture_beta, self.gesture_vr)
        return out

    @classmethod
    def load(cls, directory: str | Path, device: str = "auto") -> SurgicalModel:
        """Rebuild a model written by ``save`` (``ValueError`` if it is not one)."""
        saved, f_state = load_pipeline(directory, device)
        model = cls(
            saved.config,
            saved.action_space,
            saved.feature_mean,
            saved.feature_std,
            saved.baseline_counts,
            saved.alarm_threshold,
            saved.beta,
        )
        model.meta = saved.meta
        model.reference_counts = dict(saved.reference_counts)
        try:
            model.vr.load_state_dict(f_state)
        except RuntimeError:  # torch's message runs over many lines
            raise ValueError(
                f"{Path(directory) / 'model.pt'}: parameters of another model (they do not fit "
                "this pipeline's VR function)"
            ) from None
        if saved.config.per_gesture:
            for k, (beta, state) in load_heads(directory).items():
                head = model._new_vr()
                try:
                    head.load_state_dict(state)
                except RuntimeError:
                    raise ValueError(
                        f"{Path(directory) / 'gestures.pt'}: gesture {k}'s parameters do not "
                        "fit this pipeline's VR function"
                    ) from None
                model.gesture_vr[k], model.gesture_beta[k] = head, beta
        return model


def _scaled(
    callback: Callable[[dict[str, Any]], None] | None, offset: float, weight: float
) -> Callable[[dict[str, Any]], None] | None:
    """``callback`` seeing one fit's ``epoch`` as ``offset + weight * epoch``: its share of
    a fit in several parts (the shared f, then each gesture's), in epochs of the whole."""
    if callback is None:
        return None
    return lambda row: callback(row | {"epoch": offset + weight * row["epoch"]})


def _kept_frames(actions: list[torch.Tensor], held: list[int]) -> int:
    """The frames of the trials outside ``held``: what a fit trains on."""
    out = set(held)
    return sum(len(a) for i, a in enumerate(actions) if i not in out)


def epoch_schedule(n_train: int, batch_size: int) -> tuple[int, int]:
    """Frames per update and updates per epoch for ``n_train`` frames to train on:
    ``batch_size``, or fewer if fewer frames are left. ``n_train`` counts the frames of
    the trials a fit keeps, after its hold-out (which holds out whole trials, so not a
    fixed fraction of the frames: ``SurgicalModel`` counts the fit's own draw)."""
    n_train = int(n_train)
    batch = min(batch_size, max(n_train, 1))
    return batch, max(1, n_train // batch)
