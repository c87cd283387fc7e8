"""What a sweep runs: ``SweepConfig``, its ``quick_config`` preset and its network
configurations (``configurations``: depth or width).
"""

from __future__ import annotations

import inspect
import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from vrirl.config import refuse_repeats
from vrirl.experiments.config import (
    Activation,
    GridProblem,
    Run,
    SoftmaxLevel,
    distinct_ints,
    nonnegative_int,
    option,
    positive_float,
    positive_int,
)
from vrirl.fit import RL_STEPS, fit_irl, fit_rl
from vrirl.fit.sgd import PAPER_BATCH, SGD_LR

DEPTHS: tuple[int, ...] = (3, 4, 5, 6, 7, 8)
"""Network depths of the depth sweep, counting the input and output layers."""
WIDTHS: tuple[int, ...] = (10, 20, 30, 40, 50)
"""Widths of the varied layer in the width sweep."""

Row = dict[str, Any]


def depth_hidden(depth: int, width: int) -> tuple[int, ...]:
    """Hidden widths of a ``depth``-layer network (input and output counted): ``depth - 2``
    layers of ``width``. ``depth = 2`` is the linear f ``()``."""
    if isinstance(depth, bool) or not isinstance(depth, int) or depth < 2:
        raise ValueError(f"depth: expected an integer >= 2 (input and output), got {depth!r}")
    if isinstance(width, bool) or not isinstance(width, int) or width < 1:
        raise ValueError(f"width: expected a positive integer, got {width!r}")
    return (width,) * (depth - 2)


def width_hidden(width: int, common: int) -> tuple[int, int]:
    """The paper's width-sweep shape: input -> ``common`` -> ``width`` -> output."""
    for name, value in (("width", width), ("common", common)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"{name}: expected a positive integer, got {value!r}")
    return (common, width)


def n_parameters(n_in: int, hidden: Sequence[int]) -> int:
    """Weights and biases of the MLP ``n_in -> hidden... -> 1``."""
    widths = [n_in, *hidden, 1]
    return sum((a + 1) * b for a, b in itertools.pairwise(widths))


MODE_ONLY: dict[str, tuple[str, ...]] = {
    "irl": ("trajectories", "length", "beta"),
    "rl": ("k", "precondition"),
}
"""The ``SweepConfig`` fields that one mode alone reads (IRL's demonstrations and their b;
RL's softmax level and preconditioner); the other mode ignores them."""


@dataclass
class SweepConfig(Run, SoftmaxLevel, Activation, GridProblem):
    """One sweep: the grid (``GridProblem``, with no slip), the configurations, the
    optimiser and the seeds (``vrirl sweep`` offers each field as a flag)."""

    mode: str = field(
        default="irl",
        metadata=option(
            "rl: Algorithm 1, Q error vs value iteration (Figs. 2, 3); irl: Algorithm 2, Pearson "
            "of the recovered reward (Figs. 4, 5)",
            choices=("rl", "irl"),
        ),
    )
    vary: str = field(
        default="depth",
        metadata=option(
            "depth: 3..8 layers (counting input and output) of --width nodes; width: input, a "
            "common hidden layer of --width nodes, the varied layer (10..50), output",
            choices=("depth", "width"),
        ),
    )
    values: tuple[int, ...] = field(
        default=(),
        metadata=option(
            "depths or widths, comma-separated, distinct (default 3..8 or 10,20,..,50)",
            parse=distinct_ints,
        ),
    )
    width: int = field(
        default=10,
        metadata=option(
            "hidden width of the depth sweep / the common layer of the width sweep",
            parse=positive_int,
        ),
    )
    optimizer: str = field(
        default="adam",
        metadata=option(
            "adam: the library's fits (fast); sgd: the paper's plain minibatch SGD",
            choices=("adam", "sgd"),
        ),
    )
    steps: int | None = field(
        default=None,
        metadata=option(
            "gradient iterations per fit (default: 1500 IRL / 2000 RL with adam, 20000 with sgd; "
            "quick_config, --quick: 300 / 400 / 2000)",
            parse=positive_int,
        ),
    )
    lr: float | None = field(
        default=None,
        metadata=option(
            f"learning rate (default: the fit's own for adam, {SGD_LR:g} for sgd)",
            parse=positive_float,
        ),
    )
    batch_size: int = field(
        default=PAPER_BATCH,
        metadata=option(
            "pairs (IRL) or states (RL) per SGD update; adam ignores it (full batch)",
            parse=positive_int,
        ),
    )
    eval_every: int | None = field(
        default=None,
        metadata=option(
            "iterations between curve points (default steps/60, at least 1)", parse=positive_int
        ),
    )
    precondition: int | None = field(
        default=None,
        metadata=option(
            "RL with adam: Neumann terms of fit_rl's preconditioner (default: fit_rl's own)",
            parse=nonnegative_int,
        ),
    )
    fit_defaults: bool = field(
        default=False,
        metadata=option(
            "with adam: call fit_irl/fit_rl with all their own defaults (iterations, learning "
            "rate, schedule, eval-every, hold-out early stopping) except the flags given; "
            "--steps then caps the fit's default iterations. Every variant starts from the "
            "sweep's one network per seed, PyTorch's initialisation (not the IRL commands' "
            "output layer at a tenth)"
        ),
    )
    seeds: int = field(
        default=3,
        metadata=option(
            "seeds, each a new grid, demonstrations and initialisation: --seed, --seed+1, ...",
            parse=positive_int,
        ),
    )

    def fit_default(self, name: str) -> Any:
        """The default of ``fit_irl``'s or ``fit_rl``'s argument ``name``, as fit.py says."""
        fit = fit_irl if self.mode == "irl" else fit_rl
        default = inspect.signature(fit).parameters[name].default
        if self.mode == "rl" and name == "steps" and default is None:
            return RL_STEPS  # the sweep's RL fits run Adam: fit_rl's steps for it
        return default

    def fit_steps(self) -> int | None:
        """With ``fit_defaults``: the ``steps`` to pass (``None``: leave the fit's own)."""
        default = self.fit_default("steps")
        if self.steps is None or not isinstance(default, int):
            return self.steps
        return min(self.steps, default)

    def resolved_steps(self) -> int:
        """``steps`` or its default for this mode and optimiser (with ``fit_defaults``, the
        most iterations the fit may run)."""
        if self.fit_defaults:
            steps = self.fit_steps()
            return steps if steps is not None else int(self.fit_default("steps"))
        if self.steps is not None:
            return self.steps
        if self.optimizer == "sgd":
            return 20_000
        return 1500 if self.mode == "irl" else 2000

    def resolved_eval_every(self) -> int:
        """``eval_every`` or about 60 points per curve (with ``fit_defaults``, the fit's)."""
        if self.fit_defaults and self.eval_every is None:
            return int(self.fit_default("eval_every"))
        return self.eval_every or max(1, self.resolved_steps() // 60)

    def problem(self) -> tuple[Any, ...]:
        """What decides the grids and demonstrations: sweeps that share it can share them."""
        demos = (self.trajectories, self.length, self.beta) if self.mode == "irl" else ()
        grid = (self.dims, self.size, self.n_objects, self.decay, self.gamma)
        return (self.mode, *grid, *demos, self.seeds, self.seed, self.device)

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first field that is out of range."""
        if self.mode not in ("rl", "irl"):
            raise ValueError(f"mode: expected 'rl' or 'irl', got {self.mode!r}")
        if self.vary not in ("depth", "width"):
            raise ValueError(f"vary: expected 'depth' or 'width', got {self.vary!r}")
        if self.optimizer not in ("adam", "sgd"):
            raise ValueError(f"optimizer: expected 'adam' or 'sgd', got {self.optimizer!r}")
        for name in ("seeds", "batch_size", "width"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name}: expected a positive integer, got {value!r}")
        for name in ("steps", "eval_every"):
            value = getattr(self, name)
            if value is not None and (not isinstance(value, int) or value < 1):
                raise ValueError(f"{name}: expected a positive integer or None, got {value!r}")
        if self.lr is not None and not (math.isfinite(self.lr) and self.lr > 0):
            raise ValueError(f"lr: expected a finite positive learning rate, got {self.lr!r}")
        if self.fit_defaults and self.optimizer != "adam":
            raise ValueError(f"fit_defaults: the library's fits use adam, not {self.optimizer!r}")
        try:
            refuse_repeats(self.values)
        except ValueError as exc:
            raise ValueError(f"values: {exc}") from None
        configurations(self)  # validates the values


def quick_config(**overrides: Any) -> SweepConfig:
    """A sweep that finishes in a few minutes on two cores: a 3-D grid of 8 cells (512
    states, 27 actions), 20 000 demonstrations, short fits, three seeds."""
    base: dict[str, Any] = dict(dims=3, size=8, n_objects=6, decay=1.6, trajectories=20_000)
    base.update(overrides)
    cfg = SweepConfig(**base)
    if cfg.steps is None:
        cfg.steps = 2000 if cfg.optimizer == "sgd" else (300 if cfg.mode == "irl" else 400)
    return cfg


def configurations(cfg: SweepConfig) -> list[tuple[str, tuple[int, ...]]]:
    """``[(label, hidden)]`` of the sweep, in order."""
    if cfg.vary == "depth":
        values = cfg.values or DEPTHS
        return [(f"{d} layers", depth_hidden(int(d), cfg.width)) for d in values]
    values = cfg.values or WIDTHS
    return [(f"width {w}", width_hidden(int(w), cfg.width)) for w in values]
