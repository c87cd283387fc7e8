"""Extreme but valid inputs: no NaN, no inf; a fit that diverges stops and says where.

beta up to 1e3, gamma up to 0.999, features and rewards of scale 1e6 and 1e-6, a single
demonstration, one state, one action, K = 64 successors: every history row, Q and r stay
finite. A loss or gradient that does become non-finite stops the one training loop
(``vrirl.fit.loop.check_finite``) with the step and the quantity.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from conftest import random_mdp
from vrirl import TabularMDP, VRModel, fit_irl, fit_rl
from vrirl.envs import ObjectGrid
from vrirl.fit.loop import DivergenceError, check_finite

FIT = dict(steps=20, eval_every=10, holdout=0.0)


def _demos(mdp: TabularMDP, n: int = 40, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    rng = np.random.default_rng(seed)
    return (
        torch.as_tensor(rng.integers(0, mdp.n_states, n)),
        torch.as_tensor(rng.integers(0, mdp.n_actions, n)),
    )


def _finite(model: VRModel, history: list[dict]) -> None:
    for row in history:
        for key, value in row.items():
            if isinstance(value, float) and key != "k":  # k = inf is RL's hard max
                assert math.isfinite(value), (key, row)
    with torch.no_grad():
        assert bool(torch.isfinite(model.q()).all()) and bool(torch.isfinite(model.reward()).all())


def _scaled(mdp: TabularMDP, scale: float) -> TabularMDP:
    return TabularMDP(mdp.successors, mdp.probs, mdp.features * scale, mdp.gamma)


CASES = {
    "beta 1e3": (lambda: random_mdp(20, 4, 3, 5), dict(beta=1e3)),
    "beta 1e3 maxent": (lambda: random_mdp(20, 4, 3, 5), dict(beta=1e3, motion="maxent")),
    "beta 1e-3": (lambda: random_mdp(20, 4, 3, 5), dict(beta=1e-3)),
    "gamma 0.999": (lambda: random_mdp(20, 4, 3, 5, gamma=0.999), {}),
    "features 1e6": (lambda: _scaled(random_mdp(20, 4, 3, 5), 1e6), {}),
    "features 1e-6": (lambda: _scaled(random_mdp(20, 4, 3, 5), 1e-6), {}),
    "K 64, gamma 0.999, beta 1e3": (lambda: random_mdp(20, 4, 64, 5, gamma=0.999), dict(beta=1e3)),
    "one action": (lambda: random_mdp(20, 1, 3, 5), {}),
}


@pytest.mark.parametrize("case", list(CASES))
def test_irl_at_extremes_stays_finite(case):
    mdp, kwargs = CASES[case]
    mdp = mdp()
    s, a = _demos(mdp)
    model = VRModel(mdp, hidden=(8,), device="cpu")
    res = fit_irl(model, s, a, **FIT, **kwargs)
    _finite(model, res.history)


def test_one_state_and_a_single_demonstration():
    one = TabularMDP(np.zeros((1, 3, 1), int), np.ones((1, 3, 1)), np.ones((1, 2)), 0.9)
    model = VRModel(one, hidden=(4,), device="cpu")
    res = fit_irl(model, [0], [2], **FIT)
    _finite(model, res.history)
    # Every action of the one state leads back to it: Q is equal over actions, whatever f,
    # so the policy stays uniform (eq. 9) and the NLL log 3, without NaN.
    assert all(row["loss"] == pytest.approx(math.log(3), rel=1e-6) for row in res.history)
    grid = ObjectGrid(dims=2, size=4, n_objects=2, seed=0)
    model = VRModel(grid.mdp, hidden=(8,), device="cpu")
    _finite(model, fit_irl(model, [3], [1], **FIT).history)


@pytest.mark.parametrize(("scale", "gamma"), [(1e6, 0.9), (1e-6, 0.9), (1e6, 0.999), (1e-6, 0.999)])
def test_rl_at_reward_scales_stays_finite(scale, gamma):
    grid = ObjectGrid(dims=2, size=4, n_objects=2, seed=0)
    mdp = TabularMDP(grid.mdp.successors, grid.mdp.probs, grid.mdp.features, gamma)
    model = VRModel(mdp, hidden=(8,), device="cpu")
    res = fit_rl(model, grid.reward * scale, steps=10, eval_every=5)
    _finite(model, res.history)


class _Tiny(torch.nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.w = torch.nn.Parameter(torch.ones(3))


def test_check_finite_names_the_step_and_the_quantity():
    model = _Tiny()
    check_finite(4, torch.tensor(1.0), model)  # no gradient yet: only the loss counts
    with pytest.raises(DivergenceError) as info:
        check_finite(7, torch.tensor(float("nan")), model)
    assert (info.value.step, info.value.quantity) == (7, "loss") and math.isnan(info.value.value)
    assert str(info.value).startswith("the fit diverged at step 7: the loss became nan")
    model.w.grad = torch.tensor([0.0, float("inf"), 1.0])
    with pytest.raises(DivergenceError, match=r"step 9: the gradient of w became inf") as info:
        check_finite(9, 0.5, model)
    assert info.value.value == math.inf
    # +inf and -inf sum to nan, NaN among finite values too: both caught.
    for bad in ([float("inf"), float("-inf"), 0.0], [1.0, float("nan"), -1.0]):
        model.w.grad = torch.tensor(bad)
        with pytest.raises(DivergenceError, match="gradient of w"):
            check_finite(10, 0.5, model)
    # Finite elements whose float32 sum overflows are finite: no divergence.
    model.w.grad = torch.tensor([3e38, 3e38, 1.0])
    check_finite(11, 0.5, model)


def test_a_diverging_fit_stops_at_the_first_non_finite_step():
    grid = ObjectGrid(dims=2, size=4, n_objects=2, seed=0)
    s, a = grid.sample_demos(20, 4, beta=3.0, seed=0)
    model = VRModel(grid.mdp, hidden=(8,), device="cpu")
    with pytest.raises(DivergenceError) as info:
        fit_irl(model, s, a, lr=1e30, steps=50, holdout=0.0)
    assert 1 < info.value.step <= 50 and info.value.quantity in (
        "loss",
        *(f"gradient of {n}" for n, _ in model.named_parameters()),
    )
