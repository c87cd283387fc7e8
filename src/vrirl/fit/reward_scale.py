"""The observed rewards' scale in ``fit_rl``: rewards far from the scale its defaults were
chosen at are fitted in units that bring them there.

``fit_rl``'s defaults (learning rates, f's initial output, the softmax levels of
``"anneal"``, the damping of the Gauss-Newton solve) were chosen on object grids whose
rewards have an RMS between 0.075 and 0.39 (``benchmarks/rl_defaults.py``). Without a
change of units the same fit of ``1e6 R`` ended at a Q error of 36% and of ``1e-8 R`` at
17 000%, against 0.8% for ``R``. Everything the fit computes is linear in f (eqs. 6-8,
with the hard max, and the generalized softmax at level ``k`` of ``Q / sigma`` is that of
``Q`` at level ``k / sigma``), and f's output layer is linear, so fitting ``R / sigma``
with the levels ``k sigma`` and multiplying the output layer by ``sigma`` afterwards is the
same fit in other units. That holds for levels the caller gives, in the rewards' units.
``"anneal"``'s levels (10 to 1000) are defaults chosen at the reference scale like the
rest, so they stay as they are in the fit's units: multiplied by ``sigma`` too, the fit of
``1e-3 R`` by Adam softened its backup a thousandfold (levels 0.01 to 1 on Q at the
reference scale) and ended 3.2% off Q* on a random 12-state MDP, against 0.0000% for
``R``; the hard-max phase could not undo the soft phase's offset.

``sigma`` is a power of two, so the change of units and its undoing are exact in floating
point, and it is 1 (no change) for rewards whose RMS is within a factor 2^3.5 (about 11)
of ``REFERENCE_RMS``: every fit at the tuned scale is the one it always was.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable, Iterator
from typing import Any

import torch

from vrirl.parallel import all_reduce_sum
from vrirl.result import FitResult

__all__ = ["REFERENCE_RMS", "RewardScale"]

REFERENCE_RMS = 0.25
"""The rewards' RMS ``fit_rl``'s defaults were chosen at (the object grids': 0.075-0.39)."""

_TUNED_OCTAVES = 3
"""Powers of two either side of ``REFERENCE_RMS`` within which rewards keep their units."""


class RewardScale:
    """Fitting rewards in units of ``sigma`` (a power of two; 1: their own units).

    Args:
        rewards: float ``[S]`` observed rewards, or a shard's own ``[S_own]``.
        n_total: the number of rewards of the whole problem (``S``).
        sharded: ``rewards`` is this rank's part: the RMS is the one over every rank.
    """

    def __init__(self, rewards: torch.Tensor, n_total: int, sharded: bool = False) -> None:
        sum_sq = float(rewards.double().pow(2).sum())
        if sharded:
            sum_sq = all_reduce_sum([sum_sq], rewards.device)[0]
        rms = math.sqrt(sum_sq / max(n_total, 1))
        octaves = round(math.log2(rms / REFERENCE_RMS)) if rms > 0 else 0
        self.sigma = 2.0**octaves if abs(octaves) > _TUNED_OCTAVES else 1.0

    @property
    def changed(self) -> bool:
        """Whether the fit runs in other units than the rewards'."""
        return self.sigma != 1.0

    def rewards(self, r: torch.Tensor) -> torch.Tensor:
        """``r / sigma``: the rewards the fit sees."""
        return r / self.sigma if self.changed else r

    def schedule(
        self, schedule: Callable[[float], float | None], *, defaults: bool = False
    ) -> Callable[[float], float | None]:
        """The softmax levels for ``Q / sigma``: ``k sigma`` (None, the hard max, stays)
        for levels given in the rewards' units; ``defaults``: the schedule is the
        library's own ``"anneal"``, chosen at the reference scale, so it is kept as it is
        in the fit's units."""
        if not self.changed or defaults:
            return schedule
        sigma = self.sigma

        def scaled(t: float) -> float | None:
            level = schedule(t)
            return None if level is None else level * sigma

        return scaled

    @contextlib.contextmanager
    def units(self, model: Any, sigma: float) -> Iterator[None]:
        """f (``model``'s output layer) multiplied by ``sigma`` inside the block, divided
        back after it, on an exception too; exact for a power of two."""
        if sigma == 1.0:
            yield
            return
        out = model.f_net.layers[-1]
        with torch.no_grad():
            out.weight.mul_(sigma)
            out.bias.mul_(sigma)
        try:
            yield
        finally:
            with torch.no_grad():
                out.weight.div_(sigma)
                out.bias.div_(sigma)

    def fitting(self, model: Any) -> contextlib.AbstractContextManager[None]:
        """The block in which ``model``'s f is in the fit's units (``R / sigma``)."""
        return self.units(model, 1.0 / self.sigma)

    def eval_fn(self, eval_fn: Callable[[Any], dict[str, Any]] | None) -> Any:
        """``eval_fn`` called on the model in the rewards' own units."""
        if eval_fn is None or not self.changed:
            return eval_fn

        def in_own_units(model: Any) -> dict[str, Any]:
            with self.units(model, self.sigma):
                return eval_fn(model)

        return in_own_units

    def row(self, row: dict[str, Any]) -> dict[str, Any]:
        """A history row in the rewards' own units: the loss times ``sigma^2``, the level
        ``k`` over ``sigma``."""
        if not self.changed:
            return row
        out = dict(row)
        if isinstance(out.get("loss"), float):
            out["loss"] *= self.sigma**2
        if isinstance(out.get("k"), float):
            out["k"] /= self.sigma
        return out

    def callback(self, callback: Callable[[dict[str, Any]], None] | None) -> Any:
        """``callback`` given rows in the rewards' own units."""
        if callback is None or not self.changed:
            return callback
        return lambda row: callback(self.row(row))

    def result(self, result: FitResult) -> FitResult:
        """``result`` with its history in the rewards' own units."""
        if self.changed:
            result.history = [self.row(row) for row in result.history]
        return result
