"""Value iteration and policy evaluation on hand-solved MDPs."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from conftest import random_mdp
from vrirl import TabularMDP, policy_evaluation, soft_value_iteration, value_iteration


def test_value_iteration_two_state_chain_by_hand():
    # s0 -> {s0, s1} w.p. 1/2; s1 absorbing; r = [0, 1] on arrival, gamma 0.9:
    # V1 = 1 + 0.9 V1 = 10; V0 = 0.5 (0 + 0.9 V0) + 0.5 (1 + 9)  =>  V0 = 5 / 0.55.
    dense = np.zeros((2, 1, 2))
    dense[0, 0] = [0.5, 0.5]
    dense[1, 0, 1] = 1.0
    mdp = TabularMDP.from_dense(dense, np.eye(2), 0.9)
    v, q = value_iteration(mdp, [0.0, 1.0])
    assert v.tolist() == pytest.approx([5 / 0.55, 10.0], rel=1e-9)
    assert q[:, 0].tolist() == pytest.approx(v.tolist(), rel=1e-9)


def test_value_iteration_max_picks_the_better_action(two_state_mdp):
    # r = [1, 0]: staying in 0 earns 1 per step, V(0) = 1 / (1 - 0.9) = 10;
    # Q(1, switch) = r(0) + 0.9 V(0) = 10 and Q(1, stay) = 0 + 0.9 V(1) = 9.
    v, q = value_iteration(two_state_mdp, [1.0, 0.0])
    assert v.tolist() == pytest.approx([10.0, 10.0])
    np.testing.assert_allclose(q.numpy(), [[10.0, 9.0], [9.0, 10.0]], rtol=1e-9)


def test_soft_value_iteration_satisfies_soft_bellman():
    mdp = random_mdp(seed=4)
    r = torch.randn(mdp.n_states, dtype=torch.float64)
    v, q = soft_value_iteration(mdp, r, k=2.0)
    assert torch.allclose(v, torch.logsumexp(2.0 * q, -1) / 2.0, atol=1e-9)


def test_policy_evaluation_of_the_greedy_policy_is_v_star():
    mdp = random_mdp(seed=5)
    r = torch.randn(mdp.n_states, dtype=torch.float64)
    v, q = value_iteration(mdp, r)
    v_pi = policy_evaluation(mdp, r, q.argmax(-1))
    assert torch.allclose(v_pi, v, atol=1e-8)


def test_value_iteration_refuses_a_partial_model():
    with pytest.raises(ValueError, match="value_iteration needs a full model"):
        value_iteration(random_mdp(n_extra_rows=3), torch.zeros(30))
