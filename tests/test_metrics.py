"""Metrics on hand-made inputs."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from vrirl import (
    VRModel,
    expected_value_difference,
    nll_per_step,
    pearson,
    policy_agreement,
    policy_evaluation,
    q_error,
    spearman,
    value_iteration,
)
from vrirl.backups import GeneralizedSoftmax
from vrirl.envs import ObjectGrid
from vrirl.solvers import greedy_policy


def test_correlations_are_shift_and_scale_invariant():
    x = np.array([1.0, 2.0, 4.0, 3.0])
    assert pearson(x, 3 * x - 7) == pytest.approx(1.0)
    assert pearson(x, -x) == pytest.approx(-1.0)
    assert spearman(x, x**3) == pytest.approx(1.0)
    assert spearman([1, 2, 3], [3, 1, 2]) == pytest.approx(-0.5)
    assert np.isnan(pearson([1, 1, 1], [1, 2, 3]))


def test_spearman_equals_scipys_average_ranks_with_ties():
    from scipy import stats

    gen = np.random.default_rng(0)
    for _ in range(20):
        x = gen.integers(0, 6, size=40).astype(float)  # many ties
        y = x + gen.integers(0, 4, size=40)
        want = float(np.corrcoef(stats.rankdata(x), stats.rankdata(y))[0, 1])
        assert spearman(x, y) == pytest.approx(want, abs=1e-12)
    assert spearman([1.0, 1.0, 2.0], [3.0, 1.0, 2.0]) == pytest.approx(0.0, abs=1e-12)
    assert np.isnan(spearman([1.0, np.nan, 2.0], [3.0, 1.0, 2.0]))


def test_q_error_and_policy_agreement():
    q_ref = torch.tensor([[1.0, 2.0], [3.0, -4.0]])
    assert q_error(q_ref, q_ref) == 0.0
    assert q_error(q_ref + 0.5, q_ref) == pytest.approx(0.5 / 2.5)
    assert policy_agreement(torch.tensor([[0.0, 1.0], [0.0, 1.0]]), q_ref) == 0.5


def test_evd_is_zero_for_the_true_reward_and_positive_for_its_negation():
    grid = ObjectGrid(dims=2, size=5, n_objects=3, seed=0)
    assert expected_value_difference(grid.mdp, grid.reward, grid.reward) == pytest.approx(
        0.0, abs=1e-9
    )
    assert expected_value_difference(grid.mdp, grid.reward, 2 * grid.reward + 1) == pytest.approx(
        0.0, abs=1e-9
    )
    assert expected_value_difference(grid.mdp, grid.reward, -grid.reward) > 0.1


@pytest.mark.parametrize("backup", ["logsumexp", GeneralizedSoftmax(3.0)])
def test_evd_under_a_soft_backup_compares_returns_not_soft_values(backup):
    # The optimal value is the hard max's whatever the planning backup: a soft V* holds
    # an entropy bonus no policy's return has (the true reward once scored 6.96 against
    # itself). What remains is the soft-planned greedy policy's true shortfall.
    grid = ObjectGrid(dims=2, size=4, n_objects=2, seed=1)
    v_hard, _ = value_iteration(grid.mdp, grid.reward)
    _, q_soft = value_iteration(grid.mdp, grid.reward, backup=backup)
    v_pi = policy_evaluation(grid.mdp, grid.reward, greedy_policy(q_soft))
    want = float((v_hard - v_pi).mean())
    got = expected_value_difference(grid.mdp, grid.reward, grid.reward, backup)
    assert got == pytest.approx(want, abs=1e-9) and 0.0 <= got < 0.05
    assert expected_value_difference(grid.mdp, grid.reward, -grid.reward, backup) > 0.1


def test_evd_from_a_known_v_and_a_vr_models_own_q_equals_the_solved_one():
    # A VR model's Q satisfies the Bellman optimality equation of its own reward (eqs. 6-8),
    # so it stands in for the recovered reward's value iteration; V* for the true one's.
    grid = ObjectGrid(dims=2, size=5, n_objects=3, seed=0)
    model = VRModel(grid.mdp, hidden=(8,), device="cpu", seed=3)
    with torch.no_grad():
        r, q = model.reward().double(), model.q()
    solved = expected_value_difference(grid.mdp, grid.reward, r)
    assert solved > 0.05  # a random f: far from optimal, so the check is not vacuous
    given = expected_value_difference(grid.mdp, grid.reward, r, v_opt=grid.v, q_recovered=q)
    assert given == pytest.approx(solved, abs=1e-9)
    with pytest.raises(ValueError, match="q_recovered: expected shape"):
        expected_value_difference(grid.mdp, grid.reward, r, q_recovered=q[:, :2])
    with pytest.raises(ValueError, match="v_opt: expected shape"):
        expected_value_difference(grid.mdp, grid.reward, r, v_opt=grid.v[:3])


def test_nll_per_step_by_hand():
    logp = torch.log(torch.tensor([[0.5, 0.5], [0.9, 0.1]]))
    assert nll_per_step(logp, [0, 1, 1], [1, 0, 1]) == pytest.approx(
        -(np.log(0.5) + np.log(0.9) + np.log(0.1)) / 3
    )


def test_a_large_offset_changes_neither_epic_nor_evd():
    """EPIC read a reward of spread 0.2 on an offset of 1e12 as constant (nan: its
    constant test scaled with the offset), and EVD drifted 1.8% (the offset rode the
    float32 probabilities' round-off into V); Spearman gave a number for an infinity."""
    from vrirl.envs import ObjectGrid
    from vrirl.metrics import epic, expected_value_difference, spearman

    grid = ObjectGrid(dims=2, size=6, n_objects=3, slip=0.1, seed=0)
    r_true = grid.reward.double()
    r_other = torch.from_numpy(np.random.default_rng(0).normal(size=grid.mdp.n_states))
    r_other = 0.5 * r_true + 0.1 * r_other
    want_epic = epic(r_true, r_other, grid.mdp)
    want_evd = expected_value_difference(grid.mdp, r_true, r_other)
    # Tolerances: float64 holds a reward of 0.1 on an offset of 1e12 to about 1e-4 (the
    # inputs themselves lose those digits).
    for offset in (1e12, 1e13):
        got = epic(r_true + offset, r_other + offset, grid.mdp)
        assert got == pytest.approx(want_epic, rel=1e-3), offset
        evd = expected_value_difference(grid.mdp, r_true + offset, r_other + offset)
        assert evd == pytest.approx(want_evd, rel=offset * 2e-15), offset
    # A given V* (a solver's, carrying its own round-off of the offset) is matched by V^pi
    # of the same reward: the reward is not shifted then (a shifted one gave EVD -2.19).
    for offset in (1e3, 1e6):
        v_opt, _ = value_iteration(grid.mdp, r_true + offset)
        evd = expected_value_difference(grid.mdp, r_true + offset, r_other, v_opt=v_opt)
        assert evd == pytest.approx(want_evd, rel=1e-4), offset
    # A constant reward is still one, whatever its offset.
    assert math.isnan(epic(torch.full_like(r_true, 1e12), r_other, grid.mdp))
    assert math.isnan(spearman([1.0, 2.0, math.inf], [1.0, 2.0, 3.0]))
