"""The settings of the JIGSAWS evaluation (``JigsawsConfig``), apart from the evaluation.

Kept in their own module so that building the command line reads them without loading the
evaluation's learning toolkit (scikit-learn); ``vrirl.experiments.jigsaws`` re-exports them.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import vrirl.checks as checks
from vrirl.config import option, positive_int
from vrirl.datasets.jigsaws import SCHEMES
from vrirl.surgical.config import SurgicalConfig, name_tuple

__all__ = ["USER_OUT_SCORERS", "VOCABULARIES", "JigsawsConfig"]

# Which trials a model's action vocabulary is fit on (see ``vrirl.experiments.jigsaws``).
VOCABULARIES = ("experts", "train", "all")

# Which models score a leave-one-user-out row (see ``vrirl.experiments.jigsaws``): one per
# expert user outside the excluded users, features averaged, or one on all of them.
USER_OUT_SCORERS = ("matched", "pooled")


@dataclass
class JigsawsConfig:
    """Settings of the evaluation; ``surgical`` holds the model's own (``vrirl jigsaws
    evaluate`` offers the fields of both that carry an ``option`` as flags)."""

    surgical: SurgicalConfig = field(default_factory=SurgicalConfig)
    """State, actions, network and optimiser (see ``SurgicalConfig``)."""
    schemes: tuple[str, ...] = field(
        default=("SuperTrialOut", "UserOut"),
        metadata=option(
            "classifier cross-validation: SuperTrialOut, UserOut or both (default both; "
            "each is nested, one fit per distinct set of expert training trials)",
            parse=name_tuple,
        ),
    )
    eval_every_epochs: int = field(
        default=2,
        metadata=option(
            "epochs between learning-curve points (each point scores every held-out frame) "
            "and, with --holdout, between the early-stopping checks",
            parse=positive_int,
        ),
    )
    """Epochs between learning-curve points. A point runs Q's forward pass over every
    frame the curve follows (the outer models' held-out trials), which at every epoch was
    the largest share of ``--task all``. Without a hold-out nothing else reads it, so the
    models and scores are the same at any cadence (``tests/test_surgical.py``); with one,
    the early-stopping checks come at the same epochs."""
    ks: tuple[int, ...] = (1, 10, 100)
    """Top-k hit rates to report (k below the number of actions)."""
    vocabulary: str = field(
        default="experts",
        metadata=option(
            "trials the action vocabulary is clustered on: experts (each model's own "
            "training trials), train (every trial outside the test group, labels unused) or "
            "all (test trials included, the paper's)",
            choices=VOCABULARIES,
        ),
    )
    """Which trials each model's action vocabulary is fit on (``VOCABULARIES``)."""
    user_out: str = field(
        default="matched",
        metadata=option(
            "models that score a user-out row: matched (one per expert user outside the "
            "excluded users, their features averaged) or pooled (one on all of them)",
            choices=USER_OUT_SCORERS,
        ),
    )
    """Which models score a leave-one-user-out row (``USER_OUT_SCORERS``)."""
    workers: int = field(
        default=1,
        metadata=option(
            "expert models fit at once, each in its own process of one torch thread (the "
            "fits are independent and seeded: the same results as --workers 1 at "
            "--threads 1; beside more threads, to float32 round-off)",
            parse=positive_int,
        ),
    )
    """Processes that fit the distinct models of a task side by side (1: in this one).
    A worker fits at one torch thread; the in-process fit at ``--threads``, whose tiles and
    frame shares follow the thread count, so there the sums are split otherwise: NLLs
    agree to about 1e-7 (measured 2.4e-7 on 40 trials at 2 threads against 2 workers)."""
    physics_residual: bool = field(
        default=False,
        metadata=option(
            "also fit a linear-Gaussian correction of the physics and report its held-out "
            "NLL per frame (leave-one-supertrial-out) against the pure physics"
        ),
    )

    def __post_init__(self) -> None:
        # The command line parses and checks its flags; a script's values are checked here,
        # before any fit (the evaluation reads schemes and ks only when it scores).
        schemes = (self.schemes,) if isinstance(self.schemes, str) else tuple(self.schemes)
        expected = " and/or ".join(SCHEMES)
        if not schemes:
            raise ValueError(f"schemes: expected {expected}, got none")
        for scheme in schemes:
            if scheme not in SCHEMES:
                raise ValueError(f"schemes: expected {expected}, got {scheme!r}")
        if len(set(schemes)) != len(schemes):
            raise ValueError(f"schemes: {','.join(schemes)} names a scheme twice")
        self.schemes = schemes
        self.ks = tuple(checks.positive_int(k, "ks") for k in self.ks)
        self.eval_every_epochs = checks.positive_int(self.eval_every_epochs, "eval_every_epochs")
        self.workers = checks.positive_int(self.workers, "workers")
        checks.choice(self.vocabulary, "vocabulary", VOCABULARIES)
        checks.choice(self.user_out, "user_out", USER_OUT_SCORERS)
