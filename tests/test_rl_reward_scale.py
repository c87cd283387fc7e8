"""fit_rl at reward scales far from the one its defaults were chosen at: the same fit in
other units (``vrirl.fit.reward_scale``), exact for the powers of two it uses.

Measured before: the default fit of a grid's rewards times 1e6 ended at a Q error of 36%
(0.8% at scale 1)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from interrupt import Stop, interrupt_at, params
from vrirl import VRModel, fit_rl, value_iteration
from vrirl.envs import ObjectGrid
from vrirl.fit.reward_scale import RewardScale
from vrirl.metrics import q_error

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def grid() -> ObjectGrid:
    return ObjectGrid(dims=2, size=6, n_objects=3, slip=0.1, seed=0)


def _q_error(model: VRModel, grid: ObjectGrid, scale: float) -> float:
    _, q_ref = value_iteration(grid.mdp, grid.reward.double() * scale)
    with torch.no_grad():
        return q_error(model.q().double(), q_ref)


def test_rewards_at_the_tuned_scale_keep_their_units(grid: ObjectGrid) -> None:
    r = grid.reward.float()
    assert RewardScale(r, r.numel()).sigma == 1.0
    assert RewardScale(r * 8, r.numel()).sigma == 1.0  # within 2^3.5 of the reference
    assert RewardScale(r * 0, r.numel()).sigma == 1.0
    assert RewardScale(r * 2.0**20, r.numel()).sigma == 2.0 ** round(
        np.log2(float(r.pow(2).mean().sqrt()) * 2.0**20 / 0.25)
    )


@pytest.mark.parametrize("scale", [1e6, 2.0**-27])
def test_the_default_fit_reaches_its_accuracy_at_any_reward_scale(grid, scale) -> None:
    # f starts at 0 (out_scale=0): a fresh network's output of about 0.1 is itself
    # 10^7 times rewards of 1e-8, beyond what float32 can fit next to it.
    model = VRModel(grid.mdp, hidden=(16, 16), device="cpu", seed=0, out_scale=0.0)
    fit_rl(model, rewards=grid.reward.double() * scale)
    assert _q_error(model, grid, scale) < 0.02


def test_a_power_of_two_scale_is_the_same_fit_exactly(grid) -> None:
    """Rewards 2^24 and 2^28 times the grid's are fitted on the same numbers (the default
    fit, at the hard max), so their f differ by exactly 2^4; the rows and eval_fn's figures
    are in each rewards' own units."""
    fits = {}
    for octaves in (24, 28):
        scale = 2.0**octaves
        model = VRModel(grid.mdp, hidden=(8,), device="cpu", seed=0, out_scale=0.0)

        def eval_fn(m: VRModel, scale: float = scale) -> dict[str, float]:
            return {"q_error": _q_error(m, grid, scale)}

        rows: list[dict] = []
        result = fit_rl(
            model, rewards=grid.reward * scale, eval_every=2, eval_fn=eval_fn,
            callback=rows.append,
        )  # fmt: skip
        fits[octaves] = (model, result, rows)
    (m24, r24, rows24), (m28, r28, _) = fits[24], fits[28]
    with torch.no_grad():
        assert torch.equal(m28.f() / 16, m24.f())
    assert _q_error(m24, grid, 2.0**24) < 0.02  # and the same fit is a good one
    for a, b in zip(r24.history, r28.history, strict=True):
        assert b["loss"] == a["loss"] * 256  # the loss in the rewards' own units
        assert a["q_error"] == pytest.approx(b["q_error"], rel=1e-12)
    assert [row["loss"] for row in rows24] == [row["loss"] for row in r24.history]
    # eval_fn saw the model in the rewards' own units: its last figure is the result's.
    assert r24.history[-1]["q_error"] == pytest.approx(_q_error(m24, grid, 2.0**24), rel=1e-6)


def test_a_softmax_level_is_in_the_rewards_units(grid) -> None:
    # Level k on Q is level k sigma on Q / sigma: the fit's rows say the k asked for.
    model = VRModel(grid.mdp, hidden=(8,), device="cpu", seed=0, out_scale=0.0)
    result = fit_rl(model, rewards=grid.reward * 2.0**24, optimizer="adam", steps=4, k=5.0)
    assert {row["k"] for row in result.history} == {5.0}


def test_anneal_levels_are_the_defaults_in_the_fits_units(grid) -> None:
    """The levels of "anneal" (10 to 1000) were chosen at the reference scale like the
    other defaults, so a gradient fit of 2^-10 R runs them on R / sigma = R: the very fit
    of R, f divided by 2^10 exactly. They had been multiplied by sigma too (0.01 to 1 on Q
    at the reference scale): at 1 500 steps Adam ended 11.0% off Q*, the fit of R 0.50%."""
    fits = {}
    for octaves in (0, -10):
        model = VRModel(grid.mdp, hidden=(16, 16), device="cpu", seed=0, out_scale=0.0)
        rewards = grid.reward.double() * 2.0**octaves
        fits[octaves] = (model, fit_rl(model, rewards, optimizer="adam", steps=300))
    (m0, r0), (m10, r10) = fits[0], fits[-10]
    with torch.no_grad():
        assert torch.equal(m10.f() * 2.0**10, m0.f())
    # (to the reference value iteration's absolute tolerance at the smaller scale)
    assert _q_error(m10, grid, 2.0**-10) == pytest.approx(_q_error(m0, grid, 1.0), rel=1e-5)
    # The rows say the level on Q in the rewards' own units: 10 on R, 10 * 2^10 on 2^-10 R.
    assert r0.history[0]["k"] == 10.0 and r10.history[0]["k"] == 10.0 * 2.0**10


def test_a_rescaled_fit_resumes_bitwise(grid, tmp_path) -> None:
    kwargs = dict(rewards=grid.reward * 2.0**30, steps=30, eval_every=5, k="anneal")
    kwargs |= dict(optimizer="adam")
    ref = VRModel(grid.mdp, hidden=(8,), device="cpu")
    fit_rl(ref, **kwargs)
    path = tmp_path / "rl.pt"
    model = VRModel(grid.mdp, hidden=(8,), device="cpu")
    with pytest.raises(Stop):
        fit_rl(model, checkpoint=path, callback=interrupt_at(15), **kwargs)
    # The interrupted fit's model is back in the rewards' units, not left in the fit's.
    with torch.no_grad():
        assert model.f().abs().max() > 1e3
    fresh = VRModel(grid.mdp, hidden=(8,), device="cpu")
    fit_rl(fresh, checkpoint=path, resume=True, **kwargs)
    assert torch.equal(params(fresh), params(ref))
