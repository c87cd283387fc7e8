"""Value iteration and policy evaluation on hand-solved MDPs."""

from __future__ import annotations

import re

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


def test_policy_evaluation_takes_numpy_and_refuses_policies_it_cannot_read():
    """A [1] policy gave V of state 0 alone, a fraction was truncated to an action, and
    rows that are not distributions ran every sweep to NaN: each is refused by name."""
    mdp = random_mdp(seed=5)
    n, a = mdp.n_states, mdp.n_actions
    r = torch.randn(n, dtype=torch.float64)
    greedy = value_iteration(mdp, r)[1].argmax(-1)
    torch.testing.assert_close(
        policy_evaluation(mdp, r, greedy.numpy()), policy_evaluation(mdp, r, greedy)
    )
    one_hot = torch.nn.functional.one_hot(greedy, a).double()
    torch.testing.assert_close(
        policy_evaluation(mdp, r, one_hot.tolist()), policy_evaluation(mdp, r, greedy)
    )
    cases = [
        (greedy[:1], rf"policy: expected actions \[S={n}\] or probabilities"),
        (torch.full((n,), 0.7, dtype=torch.float64), r"policy\[0\] = 0.7 is not an integer index"),
        (torch.full((n,), a), rf"policy: indices must lie in \[0, A={a}\)"),
        (torch.ones(n, a), rf"policy\[0\] sums to {a}, expected 1"),
        (torch.ones(n, 1), "policy: expected actions"),
    ]
    for policy, match in cases:
        with pytest.raises(ValueError, match=match):
            policy_evaluation(mdp, r, policy)


def test_value_iteration_refuses_a_partial_model():
    with pytest.raises(ValueError, match="value_iteration needs a full model"):
        value_iteration(random_mdp(n_extra_rows=3), torch.zeros(30))


def _padded_beyond_s() -> tuple[TabularMDP, np.ndarray]:
    """A full 3-state MDP whose zero-probability padding points at feature rows >= S (the
    contract allows it: successors index feature rows, and N = 5 > S = 3)."""
    succ = np.array(
        [[[1, 4], [2, 3]], [[2, 4], [0, 1]], [[0, 3], [2, 4]]],
    )
    probs = np.array(
        [[[1.0, 0.0], [1.0, 0.0]], [[1.0, 0.0], [0.5, 0.5]], [[1.0, 0.0], [1.0, 0.0]]],
    )
    return TabularMDP(succ, probs, np.eye(5), 0.8), succ


def test_padding_beyond_s_works_in_value_iteration_and_evd():
    from vrirl.metrics import expected_value_difference

    mdp, succ = _padded_beyond_s()
    assert mdp.is_full
    r = torch.tensor([0.0, 1.0, -0.5], dtype=torch.float64)
    v, q = value_iteration(mdp, r)
    assert int(mdp.successors.max()) < mdp.n_states  # padding redirected to row 0
    assert succ.max() == 4  # the caller's array is left as it was
    # Dense reference: P [S, A, S] from the nonzero entries only.
    p = mdp.to_dense()[:, :, :3]
    v_ref = torch.zeros(3, dtype=torch.float64)
    for _ in range(500):
        v_ref = (p @ (r + 0.8 * v_ref)).amax(-1)
    assert torch.allclose(v, v_ref, atol=1e-9)
    assert torch.allclose(q, p @ (r + 0.8 * v_ref), atol=1e-9)
    assert expected_value_difference(mdp, r, r) == pytest.approx(0.0, abs=1e-8)
    assert policy_evaluation(mdp, r, q.argmax(-1)).allclose(v, atol=1e-9)


@pytest.mark.parametrize(
    ("gamma", "r"),
    [pytest.param(0.9998, 1.0, marks=pytest.mark.slow), (0.9, 1e9)],  # 5 000 sweeps: slow
)
def test_a_large_value_converges_to_the_closed_form(gamma, r):
    # One absorbing state paying r per arrival: V = r / (1 - gamma). Near gamma = 1 the
    # change shrinks slowly (more sweeps than the former fixed cap); with V = 1e10
    # float64 cannot resolve a change of 1e-10 (the stopping rule's floor, 4 eps |V|).
    mdp = TabularMDP(
        torch.zeros(1, 1, 1, dtype=torch.long), torch.ones(1, 1, 1), torch.zeros(1, 1), gamma
    )
    v, _ = value_iteration(mdp, torch.full((1,), r))
    assert float(v[0]) == pytest.approx(r / (1.0 - gamma), rel=1e-6)
    pv = policy_evaluation(mdp, torch.full((1,), r), torch.zeros(1, dtype=torch.long))
    assert float(pv[0]) == pytest.approx(r / (1.0 - gamma), rel=1e-6)


def test_too_few_sweeps_raise_a_value_error_naming_gamma():
    mdp = TabularMDP(
        torch.zeros(1, 1, 1, dtype=torch.long), torch.ones(1, 1, 1), torch.zeros(1, 1), 0.99
    )
    with pytest.raises(ValueError, match=r"no convergence in 10 sweeps at gamma 0\.99"):
        value_iteration(mdp, torch.ones(1), max_iter=10)


def test_a_gamma_too_near_one_is_refused_up_front_naming_it():
    """Value iteration's sweeps grow as 1 / (1 - gamma): past ``SWEEP_LIMIT`` (about
    0.99997 at the default tol) the solvers refuse at once instead of iterating for hours;
    the message names gamma and the largest that is solved."""
    from vrirl.solvers import SWEEP_LIMIT, max_sweeps

    r = torch.tensor([0.0, 1.0, -1.0])
    for g in (0.99999, 1 - 1e-7):
        slow = random_mdp(n_states=3, n_actions=2, k=2, d=2, gamma=g)
        with pytest.raises(
            ValueError, match=re.escape(f"gamma: {g!r} is too close to 1: value_iteration would")
        ):
            value_iteration(slow, r)
        with pytest.raises(
            ValueError, match=re.escape(f"gamma: {g!r} is too close to 1: policy_evaluation")
        ):
            policy_evaluation(slow, r, torch.zeros(3, dtype=torch.int64))
    # The bound is the sweeps' own: just inside it a cap is given, at most twice the limit.
    assert max_sweeps(0.99997, 1.0, 2) <= 2 * SWEEP_LIMIT + 10
    with pytest.raises(ValueError, match=re.escape("gamma up to about 0.99997")):
        max_sweeps(0.99998, 1.0, 2)
