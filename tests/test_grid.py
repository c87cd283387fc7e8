"""ObjectGrid: structure, rewards and Boltzmann demonstrations."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from vrirl.envs import ObjectGrid
from vrirl.envs.grid import _inverse_cdf


def test_actions_moves_and_walls():
    grid = ObjectGrid(dims=2, size=3, n_objects=1, seed=0)
    mdp = grid.mdp
    assert (mdp.n_states, mdp.n_actions, mdp.n_successors) == (9, 9, 1)
    # moves are {-1,0,1}^2 in product order; state (0, 0) is index 0 and (1, 1) is 4
    centre = mdp.successors[4, :, 0].tolist()
    assert centre == [0, 1, 2, 3, 4, 5, 6, 7, 8]
    corner = mdp.successors[0, :, 0].tolist()  # moves off the grid are clipped
    assert corner == [0, 0, 1, 0, 0, 1, 3, 3, 4]


def test_slip_adds_a_stay_successor():
    grid = ObjectGrid(dims=2, size=4, n_objects=2, slip=0.25, seed=0)
    mdp = grid.mdp
    assert mdp.n_successors == 2
    assert torch.all(mdp.successors[:, :, 1] == torch.arange(16)[:, None])
    assert torch.allclose(mdp.probs[..., 0], torch.full((16, 9), 0.75))


def test_reward_is_the_sum_of_object_emissions():
    grid = ObjectGrid(dims=3, size=5, n_objects=3, decay=1.5, seed=2)
    s = 37
    coord = np.array(np.unravel_index(s, (5, 5, 5)))
    d = np.linalg.norm(grid.object_cells - coord, axis=1)
    expected = (grid.weights * np.exp(-d / 1.5)).sum()
    assert float(grid.reward[s]) == pytest.approx(expected)
    assert np.allclose(grid.mdp.features[s].numpy(), d, atol=1e-6)
    assert np.all(np.abs(grid.weights) <= 1)


def test_paper_grid_shape():
    grid = ObjectGrid(dims=4, size=10, n_objects=8, seed=0)
    assert grid.mdp.n_states == 10_000 and grid.mdp.n_actions == 81
    assert grid.q.shape == (10_000, 81)


def test_demos_follow_the_boltzmann_policy_and_the_dynamics():
    grid = ObjectGrid(dims=2, size=3, n_objects=2, slip=0.3, seed=1)
    states, actions = grid.sample_demos(40_000, 3, beta=2.0, seed=0)
    assert states.shape == (40_000, 4) and actions.shape == (40_000, 3)
    s, a = states[:, :-1].reshape(-1), actions.reshape(-1)
    counts = torch.bincount(s * 9 + a, minlength=81).view(9, 9).double()
    empirical = counts / counts.sum(1, keepdim=True)
    expected = torch.softmax(2.0 * grid.q, -1)
    assert torch.allclose(empirical, expected, atol=0.02)
    # every observed transition is one the model allows
    nxt = states[:, 1:].reshape(-1)
    allowed = (grid.mdp.successors[s, a] == nxt[:, None]).any(-1)
    assert bool(allowed.all())
    stayed = float((nxt == s).double().mean())
    assert stayed > 0.3  # slip alone keeps 30% in place


def test_demos_are_reproducible_with_the_seed():
    grid = ObjectGrid(dims=2, size=5, n_objects=2, seed=1)
    a1 = grid.sample_demos(100, 4, beta=1.0, seed=3)
    a2 = grid.sample_demos(100, 4, beta=1.0, seed=3)
    a3 = grid.sample_demos(100, 4, beta=1.0, seed=4)
    assert all(torch.equal(x, y) for x, y in zip(a1, a2, strict=True))
    assert not torch.equal(a1[1], a3[1])


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        (dict(dims=0), "dims: expected an integer >= 1"),
        (dict(size=1), "size: expected an integer >= 2"),
        (dict(slip=1.0), "slip: expected a probability"),
        (dict(decay=0.0), "decay: expected a finite positive"),
    ],
)
def test_bad_grid_arguments(kwargs, message):
    with pytest.raises(ValueError, match=message):
        ObjectGrid(**kwargs)


@pytest.mark.parametrize("spread", ["uniform", "one state"])
def test_inverse_cdf_draws_equal_the_gathered_rows(spread):
    # Both branches (the grouped table and, when it would be larger, the gathered rows)
    # against searchsorted on each draw's own CDF row, including draws at the row ends.
    gen = torch.Generator().manual_seed(4)
    cdf = torch.rand(50, 7, generator=gen, dtype=torch.float64).softmax(-1).cumsum(-1)
    cdf[:, -1] = 1.0
    n = 400
    s = torch.randint(50, (n,), generator=gen) if spread == "uniform" else torch.full((n,), 3)
    u = torch.rand(n, generator=gen, dtype=torch.float64)
    u[:5] = cdf[s[:5], 2]  # ties: right=True takes the next action
    u[5] = 0.0
    want = torch.searchsorted(cdf[s], u[:, None], right=True).squeeze(1)
    assert torch.equal(_inverse_cdf(cdf, s, u), want)


def test_the_report_scores_the_pairs_the_fit_held_out():
    """``nll`` counts every pair, most of them the fit's own; ``nll_holdout`` reads the
    trajectories the fit held out, so it equals the fit's own held-out loss at the step it
    kept (eq. 11 per pair, computed by the fit's objective)."""
    from vrirl.experiments.grid import GridConfig, run_grid

    cfg = GridConfig(dims=2, size=4, n_objects=2, trajectories=60, length=6, steps=40)
    cfg.holdout, cfg.eval_every = 0.25, 5
    run = run_grid(cfg)
    held = [row["holdout_loss"] for row in run.result.history if "holdout_loss" in row]
    kept = next(r for r in run.result.history if r["step"] == run.result.best_step)
    assert kept["holdout_loss"] == min(held)
    assert run.metrics["nll_holdout"] == pytest.approx(kept["holdout_loss"], rel=1e-5)
    # The held-out pairs are not the training pairs: the two NLLs differ.
    assert run.metrics["nll_holdout"] != pytest.approx(run.metrics["nll"], rel=1e-3)
    assert run.metrics["nll_true_holdout"] > 0
