"""The settings of the surgical pipeline (``SurgicalConfig``) and their JSON form.

The settings a command line offers carry their flag's help and parser (``vrirl.config``'s
``option``), from which ``vrirl jigsaws`` generates its model flags.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from typing import Any

import vrirl.checks as checks
from vrirl.config import (
    at_least_two_actions,
    fraction,
    int_tuple,
    open_fraction,
    option,
    positive_float,
    positive_int,
)
from vrirl.datasets.jigsaws import FIELDS
from vrirl.fit.loop import LR_MAX
from vrirl.surgical.physics import ROTATION_FRAMES
from vrirl.surgical.state import StateSpec
from vrirl.vr import ACTIVATIONS

__all__ = ["SAVED_BEFORE", "SURGICAL_MOTIONS", "SurgicalConfig", "config_dict", "name_tuple"]

SAVED_BEFORE: dict[str, str] = {"rotation_frame": "body"}
"""Settings added since models, run options and evaluation folders were first saved, with
the value those saved before them ran with: read into what lacks them (a saved model, a
``--resume`` folder's options and its finished folds), so that they continue as they ran."""

SURGICAL_MOTIONS = ("boltzmann", "reference")
"""The motion models a surgical pipeline offers (``vrirl.motion``)."""


def name_tuple(text: str) -> tuple[str, ...]:
    """Comma-separated names such as ``pos,vel`` (spaces dropped, empty names skipped);
    which names are allowed is for the config that takes them to check."""
    return tuple(t for t in text.replace(" ", "").split(",") if t)


@dataclass
class SurgicalConfig:
    """Settings of the surgical pipeline (defaults follow the paper where it gives them)."""

    manipulators: tuple[str, ...] = ("PSML", "PSMR")
    """Arms whose kinematics form the state (the paper: the two slave arms)."""
    fields: tuple[str, ...] = field(
        default=tuple(FIELDS),
        metadata=option(
            "kinematics fields per arm, comma-separated (the paper: all, 19 numbers per arm)",
            parse=name_tuple,
        ),
    )
    """Kinematics fields per arm (the paper: all 19, 38 numbers for two arms)."""
    rotation_frame: str = field(
        default="base",
        metadata=option(
            "frame of the recorded angular velocity w in the rotation's update: base "
            "(R' = exp([w]x dt) R, the JIGSAWS recordings') or body (R' = R exp([w]x dt))",
            choices=ROTATION_FRAMES,
        ),
    )
    """Frame of the recorded angular velocity in the physics' rotation update
    (``SurgicalPhysics``): ``"base"``, as in the JIGSAWS recordings, or ``"body"``, which
    models saved before this setting existed assumed."""
    n_actions: int = field(
        default=256,
        metadata=option(
            "acceleration clusters, at least 2 (the paper: 10000)", parse=at_least_two_actions
        ),
    )
    """Acceleration clusters (the paper: 10 000)."""
    gamma: float = field(
        default=0.9,
        metadata=option(
            "discount of f = r + gamma V*: it sets the saved model's reward r = f - gamma V* "
            "alone; the likelihood and every score read Q = sum P f, which has no gamma",
            parse=fraction,
        ),
    )
    """Discount of the VR function f = r + gamma V* (eq. 5). Only the recovered reward
    r = f - gamma V* (eq. 8, ``vr.reward(x)``) depends on it: Q = sum P f (eq. 6), the
    Boltzmann likelihood (eqs. 9, 11) and so every score of ``jigsaws evaluate`` do not."""
    beta: float = field(
        default=1.0,
        metadata=option(
            "inverse temperature b of the motion model (its start unless --fixed-beta)",
            parse=positive_float,
        ),
    )
    """Inverse temperature b of the motion model (eq. 9); its starting value unless
    ``fixed_beta``."""
    motion: str = field(
        default="reference",
        metadata=option(
            "motion model: reference (pi0(a) exp(b Q), pi0 the training experts' action "
            "frequencies) or boltzmann (eq. 9)",
            choices=SURGICAL_MOTIONS,
        ),
    )
    """``"boltzmann"``: ``P(a|x) ∝ exp(b Q(x, a))`` (eq. 9); ``"reference"``:
    ``P(a|x) ∝ pi0(a) exp(b Q(x, a))`` with ``pi0`` the training experts' action frequencies
    (the state-free baseline), so that Q explains what the frequencies do not."""
    fixed_beta: bool = field(
        default=False,
        metadata=option("keep b at --beta instead of fitting it with f"),
    )
    """Keep b at ``beta``. By default ``log b`` is fit with f, f's scale pinned to a unit
    spread of Q (``vrirl.motion``), so that b is identified: with standardised features the
    paper's b = 1 is an arbitrary scale."""
    hidden: tuple[int, ...] = field(
        default=(64, 64), metadata=option("hidden widths of f, comma-separated", parse=int_tuple)
    )
    """Hidden widths of f."""
    activation: str = field(
        default="tanh", metadata=option("hidden nonlinearity", choices=ACTIVATIONS)
    )
    """Hidden nonlinearity of f."""
    epochs: int = field(default=20, metadata=option("training epochs", parse=positive_int))
    """Passes over the training frames."""
    batch_size: int = field(default=128, metadata=option("frames per update", parse=positive_int))
    """Frames per update."""
    lr: float = field(default=3e-3, metadata=option("Adam learning rate", parse=positive_float))
    """Adam learning rate (cosine-decayed to a tenth)."""
    holdout: float = field(
        default=0.0,
        metadata=option(
            "fraction of training trials held out for early stopping and, with a learned b, "
            "to re-fit b on",
            parse=fraction,
        ),
    )
    """Fraction of training trials held out for early stopping (0: fixed epochs); with a
    learned b, b is then re-fit on them with Q fixed (``SurgicalModel.fit``). The reference
    measure ``pi0`` counts the other training trials alone, in the fit and in scoring."""
    max_memory_mb: float = field(
        default=1024.0,
        metadata=option("memory bound of one update in MiB", parse=positive_float),
    )
    """Memory bound of one update (MiB); sets the frames per chunk."""
    alarm_quantile: float = field(
        default=0.01,
        metadata=option(
            "alarm below this quantile of the experts' log-likelihood", parse=open_fraction
        ),
    )
    """An alarm fires where log P(a|x) is below this quantile of the training frames."""
    per_gesture: bool = field(
        default=False,
        metadata=option(
            "one VR function per gesture of the transcriptions (each frame rewarded by its "
            "gesture's; unlabelled frames and rare gestures by the shared one) and the scores "
            "per gesture; every trial then needs its transcription"
        ),
    )
    """Fit one VR function per gesture (``vrirl.surgical.gestures``) beside the shared one,
    and score each frame under its gesture's. A trial scored then needs its transcription."""
    gesture_min_frames: int = 100
    """A gesture gets its own VR function when the training trials hold at least this many
    of its (state, action) pairs; rarer gestures fall back to the shared one."""
    gesture_holdout: float = 0.25
    """Fraction of a gesture's training trials held out to early-stop its VR function, which
    starts from the shared one: it ends at its best held-out point, the start included
    (0: fixed epochs)."""
    kmeans_batch: int = 4096
    """Mini-batch size of the k-means clustering."""
    seed: int = 0
    """Seeds k-means, the initialisation and the minibatches."""
    device: str = "auto"
    """'auto', 'cpu' or 'cuda'."""

    def __post_init__(self) -> None:
        self.manipulators = tuple(self.manipulators)
        self.fields = tuple(self.fields)
        self.hidden = tuple(int(h) for h in self.hidden)
        for name in ("n_actions", "epochs", "batch_size", "kmeans_batch", "gesture_min_frames"):
            setattr(self, name, checks.positive_int(getattr(self, name), name))
        try:
            at_least_two_actions(str(self.n_actions))
        except ValueError as exc:
            raise ValueError(f"n_actions: {exc}, got {self.n_actions}") from None
        if self.motion not in SURGICAL_MOTIONS:
            raise ValueError(f"motion: expected one of {SURGICAL_MOTIONS}, got {self.motion!r}")
        self.fixed_beta = bool(self.fixed_beta)
        self.per_gesture = bool(self.per_gesture)
        self.gesture_holdout = checks.fraction(self.gesture_holdout, "gesture_holdout")
        self.holdout = checks.fraction(self.holdout, "holdout")
        # Checked here, not first where a fit reads them (after the k-means and the pairs):
        # a script's typo is named before any work.
        self.gamma = checks.fraction(self.gamma, "gamma", "discount")
        self.beta = checks.positive_float(self.beta, "beta")
        self.lr = checks.positive_float(self.lr, "lr")
        if self.lr > LR_MAX:  # the fit's own check (fit.loop), before the k-means
            raise ValueError(
                f"lr: expected a learning rate of at most {LR_MAX:.4g}, got {self.lr!r}"
            )
        if self.max_memory_mb is not None:  # None: the default bound (dynamics)
            self.max_memory_mb = checks.positive_float(self.max_memory_mb, "max_memory_mb")
        self.seed = checks.seed_number(self.seed)
        checks.choice(self.rotation_frame, "rotation_frame", ROTATION_FRAMES)
        if not 0.0 < self.alarm_quantile < 1.0:
            raise ValueError(
                f"alarm_quantile: expected a fraction in (0, 1), got {self.alarm_quantile!r}"
            )
        StateSpec(self.manipulators, self.fields)  # validates manipulators and fields

    @property
    def learn_beta(self) -> bool:
        """Whether a fit learns b (``not fixed_beta``)."""
        return not self.fixed_beta

    @property
    def spec(self) -> StateSpec:
        """The state spec these settings select."""
        return StateSpec(self.manipulators, self.fields)


_PER_GESTURE = ("per_gesture", "gesture_min_frames", "gesture_holdout")


def config_dict(cfg: SurgicalConfig) -> dict[str, Any]:
    """The settings as plain JSON values (tuples as lists), as saved beside a model.

    The per-gesture settings are written only when ``per_gesture`` is on: a pipeline saved
    without them is the file an earlier version wrote, and reads there."""
    d = asdict(cfg)
    if not cfg.per_gesture:
        for name in _PER_GESTURE:
            d.pop(name)
    d["manipulators"] = list(cfg.manipulators)
    d["fields"] = list(cfg.fields)
    d["hidden"] = list(cfg.hidden)
    return json.loads(json.dumps(d))
