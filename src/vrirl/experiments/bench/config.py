"""What the benchmark runs: ``BenchConfig``, its quick and tiny presets, and the row types
every part of ``vrirl bench`` returns."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from vrirl.checks import as_integer
from vrirl.experiments.config import GridProblem, option, positive_floats, positive_int

__all__ = [
    "MCE_LR_MAX",
    "BenchConfig",
    "Row",
    "Stage",
    "mce_rates",
    "peer_side",
    "quick_config",
    "tiny_config",
]

Row = dict[str, Any]
"""A JSON-ready result row."""
Stage = Callable[[str], None]
"""Progress callback: called with a short description of the stage starting."""

MCE_LR_MAX = 3.4e37
"""The largest MCE IRL learning rate: imitation's ``MCEIRL`` steps with torch's Adam at
its default ``beta1 = 0.9``, whose first step is ``lr / (1 - beta1)``, which must be a
float32 number (past ``vrirl.fit.loop.LR_MAX`` it is a ``RuntimeError`` inside
``Adam.step``, not a divergence). ``LR_MAX * 0.1`` rounded down: at that product itself
the step, divided by ``1 - 0.9 = 0.09999999999999998``, lands one rounding past
``LR_MAX``."""
_WHY_MCE_MAX = "Adam's first step, lr / (1 - 0.9), must be a float32 number"


def peer_side(text: str) -> int:
    """The peers' cells per dimension: an integer >= 2 (one cell leaves no move to make,
    and ``ObjectGrid`` refuses it only after the comparison's other parts have run)."""
    value = positive_int(text)
    if value < 2:
        raise ValueError("expected at least 2 cells")
    return value


def mce_rates(text: str) -> tuple[float, ...]:
    """MCE IRL's learning rates: comma-separated positive numbers of at most
    ``MCE_LR_MAX``."""
    rates = positive_floats(text)
    if any(lr > MCE_LR_MAX for lr in rates):
        raise ValueError(f"expected learning rates of at most {MCE_LR_MAX:.4g} ({_WHY_MCE_MAX})")
    return rates


@dataclass
class BenchConfig(GridProblem):
    """What the benchmark runs (defaults: the full benchmark on the paper's grid).

    The comparison's grid and its Boltzmann demonstrations are ``GridProblem``'s (the
    paper's), followed by the fits, the tuning grids and the scaling and roofline series.
    ``vrirl bench`` offers ``trajectories``, ``vr_steps``, ``deep_steps``, ``peer_size``,
    ``mce_steps`` and ``mce_lrs`` as flags; the other fields are set by its presets
    (``quick_config``, ``tiny_config``).
    """

    target: float = 0.9
    """Pearson level for the time-to-accuracy figure."""
    vr_hidden: tuple[int, ...] = (64, 64)
    """Hidden widths of the VR function (VRModel's default)."""
    vr_steps: int = field(
        default=600,
        metadata=option(
            "VR-IRL updates: fit_irl, full batch, no early stopping", parse=positive_int
        ),
    )
    vr_lrs: tuple[float | None, ...] = (None, 1e-2, 3e-2, 1e-1)
    """VR learning rates tried with fit_irl's default optimiser, Adam: None is fit_irl's
    default recipe (0.05 after a linear warm-up, ``IRL_WARMUP``), a number that rate from
    the first step (no warm-up); both cosine-decayed to a tenth over ``vr_steps``."""
    vr_optimizers: tuple[str, ...] = ("kfac",)
    """Further fit_irl optimisers tried, each at its own default rate (``IRL_LR``)."""
    vr_activations: tuple[str, ...] = ("tanh", "relu")
    """Hidden nonlinearities of the VR function, each tried with every rate and optimiser
    above (the default recipe's is VRModel's default, tanh)."""
    deep_hidden: tuple[int, ...] = (64, 64)
    """Hidden widths of the Deep MaxEnt reward network (the same as the VR function's)."""
    deep_steps: int = field(
        default=400,
        metadata=option("Deep MaxEnt updates per tuning configuration", parse=positive_int),
    )
    deep_lrs: tuple[float, ...] = (3e-3, 1e-2, 3e-2, 1e-1)
    """Deep MaxEnt Adam learning rates tried."""
    deep_scales: tuple[float, ...] = (1.0, -1.0)
    """Deep MaxEnt reward temperatures tried; -1 stands for beta."""
    deep_activations: tuple[str, ...] = ("tanh", "relu")
    """Hidden nonlinearities of the Deep MaxEnt reward network, each tried with every rate
    and temperature above (on the peers' grid its best Pearson is 0.863 with tanh, 0.878
    with ReLU at lr 0.1 and scale 1)."""
    linear_steps: int = 200
    """Linear MaxEnt updates per tuning configuration."""
    linear_lrs: tuple[float, ...] = (0.2, 1.0, 3.0, 10.0)
    """Linear MaxEnt Adam learning rates tried (its best on the peers' grid is at 10: 0.874,
    where 1, the top of an earlier grid, reached 0.805; 0.05 never led)."""
    peer_gib: float = 8.0
    """Memory the peers' dense model may take, GiB: the peers' grid is the largest with
    ``dims`` dimensions whose MCE IRL arrays (``peers.mce_bytes``) fit."""
    peer_size: int | None = field(
        default=None,
        metadata=option(
            "cells per dimension of the peers' grid (default: the largest whose dense "
            "S x A x S model fits 8 GiB; 7 for the 4-D grid)",
            parse=peer_side,
        ),
    )
    mce_steps: int = field(
        default=60,
        metadata=option("MCE IRL (imitation) updates per tuning configuration", parse=positive_int),
    )
    mce_lrs: tuple[float, ...] = field(
        default=(3e-2, 1e-1),
        metadata=option("MCE IRL Adam learning rates, comma-separated", parse=mce_rates),
    )
    """imitation's default is 1e-2. On the 4-D grid of 5 cells (20 000 trajectories) 1e-2,
    3e-2 and 1e-1 at reward scale 1 and b, 30 steps, and 1e-1 and 3e-1 at scale 1, 60
    steps, peaked at 1e-1 and scale 1; 1e-2, b and 3e-1 were each worse. On the 7-cell grid
    (6-8 CPU seconds a step) 1e-1 peaked at its first step and then swung between Pearson
    0.03 and 0.69, while 3e-2 was still climbing at step 30 (0.83)."""
    mce_scales: tuple[float, ...] = (1.0,)
    """MCE IRL reward temperatures tried; -1 stands for beta (see ``scales``)."""
    scaling_sizes: tuple[int, ...] = (10, 22, 46, 100)
    """Sides of the 3-D grids of the |S| series (10^3 to 10^6 states)."""
    scaling_dims: tuple[int, ...] = (2, 3, 4, 5, 6)
    """Dimensions of the |A| series (3^d actions), each with S near ``scaling_states``."""
    scaling_states: int = 10_000
    """S of the |A| series."""
    scaling_hidden: tuple[int, ...] = (64, 64)
    """Hidden widths in the scaling and roofline series."""
    timing_steps: int = 12
    """Timed VR steps per point (median of per-step times after one warm-up step)."""
    roofline_mib: int = 256
    """Array size of the copy-bandwidth microbenchmark."""
    evd: bool = True
    """Compute the expected value difference of each method's final reward."""
    seed: int = 0
    """Seeds the grid, the demonstrations and every initialisation."""
    device: str = "cpu"
    """'cpu', 'cuda' or 'auto'."""

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first flag-settable field out of range (what the
        CLI's parsers refuse, for a config built in Python), before any part runs."""
        size = None if self.peer_size is None else as_integer(self.peer_size)
        if self.peer_size is not None and not (size is not None and size >= 2):
            raise ValueError(f"peer_size: expected at least 2 cells, got {self.peer_size!r}")
        bad = [lr for lr in self.mce_lrs if not 0 < lr <= MCE_LR_MAX]  # NaN is bad too
        if bad:
            raise ValueError(
                f"mce_lrs: expected learning rates in (0, {MCE_LR_MAX:.4g}] ({_WHY_MCE_MAX}), "
                f"got {bad[0]!r}"
            )

    def scales(self, values: tuple[float, ...] | None = None) -> list[float]:
        """``values`` (default ``deep_scales``) with -1 replaced by ``beta``, no repeats."""
        out: list[float] = []
        for s in self.deep_scales if values is None else values:
            value = self.beta if s < 0 else float(s)
            if value not in out:
                out.append(value)
        return out


def quick_config(**overrides: Any) -> BenchConfig:
    """About two minutes on two cores: the paper's grid with 50 000 demonstrations, a
    smaller tuning grid and shorter fits, scaling up to 10^5 states and 243 actions (and
    the peers, when asked for, on the 4-D grid of 5 cells)."""
    base: dict[str, Any] = dict(
        trajectories=50_000,
        vr_steps=200,
        deep_steps=60,
        deep_lrs=(3e-2,),
        deep_scales=(1.0, -1.0),
        vr_activations=("tanh",),
        deep_activations=("tanh",),
        linear_steps=30,
        linear_lrs=(0.2, 1.0),
        scaling_sizes=(10, 22, 46),
        scaling_dims=(2, 3, 4, 5),
        timing_steps=6,
        roofline_mib=64,
        peer_size=5,
    )
    base.update(overrides)
    return BenchConfig(**base)


def tiny_config(**overrides: Any) -> BenchConfig:
    """Seconds: a 2-D grid of 6 cells, a few steps of everything (for tests)."""
    base: dict[str, Any] = dict(
        dims=2,
        size=6,
        n_objects=3,
        decay=1.2,
        trajectories=300,
        length=5,
        vr_steps=8,
        vr_lrs=(None,),
        vr_optimizers=(),
        vr_activations=("tanh",),
        deep_activations=("tanh",),
        vr_hidden=(8,),
        deep_hidden=(8,),
        deep_steps=4,
        deep_lrs=(1e-2,),
        deep_scales=(-1.0,),
        linear_steps=3,
        linear_lrs=(0.05,),
        scaling_sizes=(4, 6),
        scaling_dims=(2, 3),
        scaling_states=40,
        scaling_hidden=(8,),
        timing_steps=3,
        roofline_mib=1,
        peer_size=4,
        mce_steps=3,
        mce_lrs=(3e-2,),
    )
    base.update(overrides)
    return BenchConfig(**base)
