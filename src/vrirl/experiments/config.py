"""The field groups that several experiments' configs share (``vrirl.config`` fields).

The groups (``Run``, ``GridProblem``, ``Activation``, ``Network``, ``Training``,
``SoftmaxLevel``) are inherited by the experiments' configs, so that e.g. the grid's fields
are declared once for ``GridConfig`` and ``SweepConfig``; inheritance, not nesting, keeps
``asdict(config)`` flat, as the reports have always saved it. The option mechanism and the
parsers of one word live in ``vrirl.config`` and are re-exported here.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from vrirl.config import (
    OPTION,
    Option,
    distinct_ints,
    finite_float,
    fraction,
    int_tuple,
    nonnegative_int,
    option,
    positive_float,
    positive_floats,
    positive_int,
    prior_mass,
    seed_int,
    softmax_level,
)
from vrirl.fit.irl import IRL_LR, IRL_STEPS, IRL_WARMUP
from vrirl.fit.loop import OPTIMIZERS
from vrirl.vr import ACTIVATIONS

__all__ = [
    "ACTIVATIONS",
    "OPTION",
    "Activation",
    "GridProblem",
    "IRLTraining",
    "Intentions",
    "Network",
    "Option",
    "Run",
    "SoftmaxLevel",
    "Training",
    "distinct_ints",
    "finite_float",
    "fraction",
    "fractions",
    "int_tuple",
    "intention_count",
    "nonnegative_int",
    "option",
    "positive_float",
    "positive_floats",
    "positive_int",
    "prior_mass",
    "softmax_level",
]


# ---------------------------------------------------------------------- shared groups
@dataclass
class Run:
    """Where a run's tensors live and what seeds it."""

    seed: int = field(default=0, metadata=option("random seed", parse=seed_int))
    device: str = field(
        default="auto",
        metadata=option(
            "where tensors live: auto = CUDA when present", choices=("auto", "cpu", "cuda")
        ),
    )


@dataclass
class GridProblem:
    """The seed paper's object grid and, for IRL, its Boltzmann demonstrations (the
    defaults are the paper's)."""

    dims: int = field(default=4, metadata=option("grid dimensions", parse=positive_int))
    size: int = field(default=10, metadata=option("cells per dimension", parse=positive_int))
    n_objects: int = field(
        default=8, metadata=option("reward-emitting objects", flag="--objects", parse=positive_int)
    )
    decay: float = field(
        default=2.0, metadata=option("emission length scale in cells", parse=positive_float)
    )
    gamma: float = field(default=0.9, metadata=option("discount", parse=fraction))
    trajectories: int = field(
        default=200_000, metadata=option("demonstrated trajectories (IRL)", parse=positive_int)
    )
    length: int = field(
        default=10, metadata=option("steps per trajectory (IRL)", parse=positive_int)
    )
    beta: float = field(
        default=5.0,
        metadata=option("demonstrator's inverse temperature b (IRL)", parse=positive_float),
    )


@dataclass
class Activation:
    """The VR function's hidden nonlinearity."""

    activation: str = field(
        default="tanh", metadata=option("hidden nonlinearity", choices=ACTIVATIONS)
    )


@dataclass
class Network(Activation):
    """The VR function's hidden layers and nonlinearity."""

    hidden: tuple[int, ...] = field(
        default=(64, 64),
        metadata=option("hidden widths of f, comma-separated, or 'linear'", parse=int_tuple),
    )


@dataclass
class Training:
    """The optimiser of a tabular fit (``fit_irl``, ``fit_rl``); None: the fit's own."""

    steps: int | None = field(
        default=None,
        metadata=option(
            "maximum optimiser updates (default: 1000 for irl; for rl 100 with gn, 8000 "
            "otherwise; a mixture's first M-step 3000)",
            parse=positive_int,
        ),
    )
    optimizer: str | None = field(
        default=None,
        metadata=option(
            "adam; sgd; lbfgs (L-BFGS, strong-Wolfe line search; irl, or rl's plain "
            "gradient); kfac (irl: K-FAC natural gradient on the likelihood's Fisher); gn "
            "(rl: Gauss-Newton, Levenberg-Marquardt, on the f-space Newton step). Default: "
            "the fit's own (adam for irl, gn for rl)",
            choices=OPTIMIZERS,
        ),
    )
    lr: float | None = field(
        default=None,
        metadata=option(
            "learning rate (default: the optimizer's own; adam 0.05 after a 100-step warm-up "
            "for irl, 3e-3 for rl; lbfgs and kfac 1; gn 0.5, its fraction of the Newton step; "
            "a mixture's M-steps adam 1e-2 without warm-up)",
            parse=positive_float,
        ),
    )
    batch_size: int | None = field(
        default=None,
        metadata=option(
            "pairs per IRL update (default: full batch over counts)", parse=positive_int
        ),
    )
    holdout: float = field(
        default=0.1,
        metadata=option(
            "fraction of trajectories held out for early stopping (IRL)", parse=fraction
        ),
    )
    eval_every: int = field(
        default=50, metadata=option("steps between history rows", parse=positive_int)
    )

    def given(self) -> dict[str, Any]:
        """``steps``, ``lr`` and ``optimizer`` where set, as ``fit_irl``/``fit_rl``
        keywords: an option left out takes the fit's own default."""
        opts = (("steps", self.steps), ("lr", self.lr), ("optimizer", self.optimizer))
        return {k: v for k, v in opts if v is not None}


@dataclass
class IRLTraining(Training):
    """``Training`` of a subcommand that fits IRL alone (``vrirl fit``, ``vrirl transfer``):
    the same fields, offered with ``fit_irl``'s optimisers and defaults only, so that
    ``--optimizer gn`` (RL's) is refused by the parser, before any work."""

    steps: int | None = field(
        default=None,
        metadata=option(f"maximum optimiser updates (default {IRL_STEPS})", parse=positive_int),
    )
    optimizer: str | None = field(
        default=None,
        metadata=option(
            "adam (default); sgd; lbfgs (L-BFGS, strong-Wolfe line search); kfac (K-FAC "
            "natural gradient on the likelihood's Fisher)",
            choices=tuple(IRL_LR),
        ),
    )
    lr: float | None = field(
        default=None,
        metadata=option(
            "learning rate (default: the optimizer's own: "
            + ", ".join(f"{name} {rate:g}" for name, rate in IRL_LR.items())
            + f"; adam's after a {IRL_WARMUP['adam']}-step warm-up)",
            parse=positive_float,
        ),
    )


@dataclass
class SoftmaxLevel:
    """The level k of the RL fit's generalized-softmax backup."""

    k: float | str | None = field(
        default=None,
        metadata=option(
            "RL generalized-softmax level: a number or 'anneal' (default: the fit's own, "
            "'anneal' for the gradient optimisers, the hard max for gn)",
            parse=softmax_level,
        ),
    )


# ------------------------------------------------------------------ multiple intentions
def intention_count(text: str) -> int | str:
    """A positive number of intentions, or ``auto`` (chosen by held-out likelihood)."""
    if text == "auto":
        return text
    try:
        return positive_int(text)
    except ValueError:
        raise ValueError("expected a positive integer or 'auto'") from None


def fractions(text: str) -> tuple[float, ...]:
    """Comma-separated positive fractions summing to 1, such as ``0.6,0.3,0.1``."""
    values = tuple(float(t) for t in text.replace(" ", "").split(","))
    if any(not (0 < v <= 1) for v in values) or abs(sum(values) - 1.0) > 1e-6:
        raise ValueError("expected comma-separated positive fractions summing to 1")
    return values


@dataclass
class Intentions:
    """Several reward functions behind one set of demonstrations, and the mixture of VR
    functions that ``vrirl grid`` fits to them (``vrirl.fit.fit_irl_mixture``)."""

    intentions: int = field(
        default=1,
        metadata=option(
            "reward functions behind the demonstrations, each emitted by its own --objects "
            "objects; above 1 the run fits a mixture of VR functions by EM",
            parse=positive_int,
        ),
    )
    fit_intentions: int | str | None = field(
        default=None,
        metadata=option(
            "VR functions fitted: a number, or auto to choose from 1..--max-intentions by "
            "held-out likelihood (default: --intentions)",
            parse=intention_count,
        ),
    )
    max_intentions: int = field(
        default=5,
        metadata=option(
            "the largest number of intentions --fit-intentions auto tries", parse=positive_int
        ),
    )
    intention_split: tuple[float, ...] | None = field(
        default=None,
        metadata=option(
            "fractions of the trajectories per intention, comma-separated (default: "
            "0.6,0.3,0.1 for 3 intentions; otherwise proportional to K, K-1, ..., 1)",
            parse=fractions,
        ),
    )
    em_iterations: int = field(
        default=20, metadata=option("the most EM iterations of a mixture", parse=positive_int)
    )
    em_restarts: int = field(
        default=8,
        metadata=option(
            "EM restarts of the cheap mixture (VR functions linear in the features) that "
            "chooses the start, by training likelihood",
            parse=positive_int,
        ),
    )
    em_steps: int = field(
        default=300,
        metadata=option(
            "the most optimiser updates of each warm-started M-step after the first (which "
            "takes --steps)",
            parse=positive_int,
        ),
    )
