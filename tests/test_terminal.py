"""Terminal states (``TabularMDP.terminal``): arriving in one ends the episode, so V = 0
there and f = r. Hand-solved values on a 3-state chain, equivalences on random MDPs, and
an all-False mask that changes nothing, bit for bit."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from conftest import random_mdp
from vrirl import TabularMDP, VRModel, fit_irl, fit_rl, policy_evaluation, value_iteration
from vrirl.baselines import (
    MaxEntIRL,
    empirical_visitation,
    expected_visitation,
    fit_maxent,
    soft_backward_pass,
    start_distribution,
    trajectory_log_likelihood,
)
from vrirl.equations import neumann_series
from vrirl.metrics import epic, expected_value_difference, policy_agreement, shaped
from vrirl.solvers import greedy_policy, soft_value_iteration

GAMMA = 0.5
REWARD = [0.0, 0.2, 1.0]


def _chain(terminal=(False, False, True), features=None) -> TabularMDP:
    """States 0 - 1 - 2; action 0 stays, action 1 moves right (clipped at 2); state 2
    terminal; one-hot features; gamma 1/2."""
    succ = np.array([[0, 1], [1, 2], [2, 2]])
    feats = np.eye(3) if features is None else features
    return TabularMDP(succ, np.ones((3, 2)), feats, GAMMA, terminal=terminal)


def _with_f(mdp: TabularMDP, f: torch.Tensor, backup: str = "max") -> VRModel:
    """A linear VR model on one-hot features whose f equals ``f [S]`` (to float32)."""
    model = VRModel(mdp, hidden=(), backup=backup, device="cpu")
    net = model.f_net
    std = net.std.double()
    f = f.double()
    with torch.no_grad():
        # f_i = w . (e_i - mean) / std + b = (w_i - mean(w)) / std (equal std) + b.
        net.layers[0].weight.copy_((f * std).float()[None, :])
        net.layers[0].bias.fill_(float(f.mean()))
    return model


# ----------------------------------------------------------------------- by hand
def test_value_iteration_on_the_chain_by_hand():
    # V(2) = 0 (terminal). Q(1, right) = r(2) = 1; Q(1, stay) = 0.2 + V(1) / 2 = 0.7 at
    # V(1) = 1. Q(0, right) = 0.2 + 1/2 = 0.7 = V(0); Q(0, stay) = 0 + 0.7 / 2 = 0.35.
    # Q(2, .) = r(2) + 0 = 1 (an episode started in 2 arrives there again).
    v, q = value_iteration(_chain(), REWARD)
    assert v.tolist() == pytest.approx([0.7, 1.0, 0.0], abs=1e-9)
    np.testing.assert_allclose(q.numpy(), [[0.35, 0.7], [0.7, 1.0], [1.0, 1.0]], atol=1e-9)
    # Without the mask state 2 is absorbing and pays 1 at every step: V(2) = 1 / (1 - 1/2).
    v_abs, _ = value_iteration(_chain(terminal=None), REWARD)
    assert float(v_abs[2]) == pytest.approx(2.0, abs=1e-9)
    # The greedy policy's value is V*, and the terminal state's value is 0.
    assert torch.allclose(
        policy_evaluation(_chain(), REWARD, greedy_policy(q)), v, atol=1e-9, rtol=0
    )


def test_soft_value_iteration_on_the_chain_by_hand():
    # V(1) = log(e^{0.2 + V(1)/2} + e^1): with y = e^{V(1)/2}, y^2 = e^0.2 y + e, so
    # y = (e^0.2 + sqrt(e^0.4 + 4e)) / 2. Likewise V(0) = log(e^{V(0)/2} + e^{0.2 + V(1)/2}).
    y1 = (math.exp(0.2) + math.sqrt(math.exp(0.4) + 4 * math.e)) / 2
    v1 = 2 * math.log(y1)
    c = math.exp(0.2 + v1 / 2)
    y0 = (1 + math.sqrt(1 + 4 * c)) / 2
    v0 = 2 * math.log(y0)
    v, q = soft_value_iteration(_chain(), REWARD, k=1.0, tol=1e-13)
    assert v.tolist() == pytest.approx([v0, v1, 0.0], abs=1e-10)
    want = [[v0 / 2, 0.2 + v1 / 2], [0.2 + v1 / 2, 1.0], [1.0, 1.0]]
    np.testing.assert_allclose(q.numpy(), want, atol=1e-10)


def test_the_vr_models_reward_is_f_on_terminal_states():
    # f = [1, 2, 3]: Q = [[1, 2], [2, 3], [3, 3]], max_a Q = [2, 3, 3], and
    # r = f - gamma (1 - T) max Q = [1 - 1, 2 - 1.5, 3] = [0, 0.5, 3]; V = [2, 3, 0].
    f = torch.tensor([1.0, 2.0, 3.0])
    model = _with_f(_chain(), f)
    with torch.no_grad():
        assert model.f().tolist() == pytest.approx([1, 2, 3], abs=1e-5)
        np.testing.assert_allclose(model.q().numpy(), [[1, 2], [2, 3], [3, 3]], atol=1e-5)
        assert model.value().tolist() == pytest.approx([2, 3, 0], abs=1e-5)
        assert model.reward().tolist() == pytest.approx([0, 0.5, 3], abs=1e-5)
        assert model.reward(states=[2, 0]).tolist() == pytest.approx([3, 0], abs=1e-5)
        assert model.terminal().tolist() == [False, False, True]
        # Without the mask r(2) = 3 - 3 / 2.
        plain = _with_f(_chain(terminal=None), f)
        assert plain.reward().tolist() == pytest.approx([0, 0.5, 1.5], abs=1e-5)
        assert plain.terminal() is None


def test_fit_rl_recovers_the_episodic_q_on_the_chain():
    model = VRModel(_chain(), hidden=(16,), device="cpu", seed=0)
    res = fit_rl(model, REWARD, tol=1e-4)  # Gauss-Newton, stopped on its Newton step
    assert res.stopped_early and res.steps < 100
    with torch.no_grad():
        np.testing.assert_allclose(
            model.q().numpy(), [[0.35, 0.7], [0.7, 1.0], [1.0, 1.0]], atol=2e-3
        )
        assert model.reward().tolist() == pytest.approx(REWARD, abs=2e-3)
        assert model.f().tolist() == pytest.approx([0.35, 0.7, 1.0], abs=2e-3)


def test_fit_irl_on_the_chain_recovers_f_up_to_a_constant():
    # Boltzmann demonstrations at beta = 4 with exact frequencies (per 1000 pairs): the
    # likelihood pins f(0) - f(1) and f(1) - f(2), and r = f - gamma (1 - T) V then
    # moves by c (1 - gamma) on continuing states and by c on the terminal one.
    beta = 4.0
    q_true = torch.tensor([[0.35, 0.7], [0.7, 1.0]], dtype=torch.float64)
    pi = torch.softmax(beta * q_true, -1)
    counts = torch.round(1000 * pi).long()
    states = torch.cat([torch.full((int(n),), s) for s in (0, 1) for n in counts[s]])
    actions = torch.cat([torch.full((int(n),), a) for s in (0, 1) for a, n in enumerate(counts[s])])
    # The maximum-likelihood log-odds of the rounded counts.
    odds = torch.log(counts[:, 0].double() / counts[:, 1].double()) / beta
    model = VRModel(_chain(), hidden=(), device="cpu", seed=0)  # linear on one-hot rows
    fit_irl(model, states, actions, beta=beta, steps=400, holdout=0.0, lr=0.1, eval_every=100)
    with torch.no_grad():
        f = model.f().double()
        r = model.reward().double()
    assert float(f[0] - f[1]) == pytest.approx(float(odds[0]), abs=1e-3)
    assert float(f[1] - f[2]) == pytest.approx(float(odds[1]), abs=1e-3)
    c = f - torch.tensor([0.35, 0.7, 1.0], dtype=torch.float64)
    shift = (r - torch.tensor(REWARD, dtype=torch.float64)) / torch.tensor([0.5, 0.5, 1.0])
    assert shift.tolist() == pytest.approx([float(c.mean())] * 3, abs=1e-2)
    # Planned with the mask, the recovered reward is optimal.
    _, q = value_iteration(_chain(), r)
    assert greedy_policy(q)[:2].tolist() == [1, 1]


def test_maxent_passes_stop_at_terminal_states():
    mdp = _chain()
    log_pi = torch.full((3, 3, 2), math.log(0.5), dtype=torch.float64)
    # From state 1, half of the mass arrives in 2 at each step and stops there:
    # D_1 = [0, 1/2, 1/2], D_2 = [0, 1/4, 1/4], D_3 = [0, 1/8, 1/8].
    visits = expected_visitation(mdp, log_pi, [0.0, 1.0, 0.0], discount=False)
    assert visits.tolist() == pytest.approx([0.0, 0.875, 0.875], abs=1e-12)
    absorbing = expected_visitation(_chain(terminal=None), log_pi, [0, 1, 0], discount=False)
    assert float(absorbing[2]) == pytest.approx(0.5 + 0.75 + 0.875, abs=1e-12)
    # The backward pass: Q_t(1, right) = w_t r(2), with no value after the terminal state.
    lp = soft_backward_pass(mdp, torch.tensor(REWARD, dtype=torch.float64), 2, discount=False)
    v1 = math.log(math.exp(0.2) + math.exp(1.0))  # V_1(1) with V_2 = 0
    want = torch.log_softmax(torch.tensor([0.2 + v1, 1.0], dtype=torch.float64), -1)
    assert lp[0, 1].tolist() == pytest.approx(want.tolist(), abs=1e-12)


def test_maxent_ignores_the_steps_after_a_terminal_state():
    """A demonstration that reached the terminal state and went on (an absorbing rollout)
    fits as the one that stopped there."""
    mdp = _chain()
    ended = [[0, 1, 2, 2, 2], [1, 2, 2, 2, 2], [0, 0, 1, 2, 2]]
    acts = [[1, 1, 0, 1], [1, 0, 1, 0], [0, 1, 1, 1]]
    other_tail = [[0, 1, 2, 2, 2], [1, 2, 2, 2, 2], [0, 0, 1, 2, 2]]
    other_acts = [[1, 1, 1, 1], [1, 1, 1, 1], [0, 1, 1, 0]]
    a = MaxEntIRL(mdp)
    b = MaxEntIRL(mdp)
    ra = fit_maxent(a, ended, acts, steps=20)
    rb = fit_maxent(b, other_tail, other_acts, steps=20)
    assert torch.equal(a.reward(), b.reward())
    assert ra.history[-1]["loss"] == rb.history[-1]["loss"]


def test_maxent_gradient_is_the_likelihoods_when_a_trajectory_starts_in_a_terminal_state():
    """A trajectory that starts in the terminal state has ended: the likelihood and mu_D
    count none of its steps, and neither does the forward pass, so mu_D - mu_pi stays the
    exact gradient of the mean trajectory log-likelihood."""
    mdp = _chain()
    states = torch.tensor([[0, 1, 2, 2], [2, 2, 2, 2], [1, 1, 2, 2], [2, 2, 2, 2]])
    actions = torch.tensor([[1, 1, 0], [0, 1, 0], [0, 1, 1], [1, 1, 1]])
    for discount in (True, False):
        r = torch.tensor([0.3, -0.2, 0.5], dtype=torch.float64, requires_grad=True)
        lp = soft_backward_pass(mdp, r, 3, discount=discount)
        ll = trajectory_log_likelihood(lp, states, actions, terminal=mdp.terminal).mean()
        ll.backward()
        gamma = mdp.gamma if discount else 1.0
        mu_d = empirical_visitation(states, 3, gamma=gamma, dtype=torch.float64,
                                    terminal=mdp.terminal)  # fmt: skip
        start = start_distribution(states[:, 0], 3, torch.float64)
        mu_pi = expected_visitation(mdp, lp.detach(), start, discount=discount)
        torch.testing.assert_close(r.grad, mu_d - mu_pi, atol=1e-12, rtol=0)
    # Start mass on the terminal state takes no step (half the start mass here).
    uniform = torch.full((3, 3, 2), math.log(0.5), dtype=torch.float64)
    alone = expected_visitation(mdp, uniform, [0.0, 0.0, 1.0], discount=False)
    assert alone.tolist() == [0.0, 0.0, 0.0]


def test_epic_is_invariant_to_episodic_shaping():
    mdp = random_mdp(n_states=12, n_actions=3, k=2, seed=3)
    ends = torch.zeros(12, dtype=torch.bool)
    ends[[2, 7]] = True
    mdp = TabularMDP(mdp.successors, mdp.probs, mdp.features, mdp.gamma, terminal=ends)
    gen = torch.Generator().manual_seed(0)
    r = torch.randn(12, generator=gen, dtype=torch.float64)
    phi = torch.randn(12, generator=gen, dtype=torch.float64)
    assert epic(r, shaped(r, phi, mdp.gamma, terminal=ends), mdp) < 1e-6
    assert epic(r, 3.0 * r, mdp) < 1e-6
    # Shaping as if the episode went on is not a shaping of the episodic problem.
    assert epic(r, shaped(r, phi, mdp.gamma), mdp) > 1e-2
    # The dense [S, A, S] form of the same reward takes the other path to the same number.
    dense = r[None, None, :].expand(12, 3, 12)
    other = torch.randn(12, generator=gen, dtype=torch.float64)
    assert epic(dense, other, mdp) == pytest.approx(epic(r, other, mdp), abs=1e-9)
    dense_shaped = shaped(dense, phi, mdp.gamma, terminal=ends)
    assert epic(dense_shaped, r, mdp) < 1e-6


def test_neumann_series_cuts_terminal_rows():
    mdp = random_mdp(n_states=10, n_actions=1, k=2, seed=1)
    ends = torch.zeros(10, dtype=torch.bool)
    ends[[0, 4]] = True
    e = torch.randn(10, dtype=torch.float64)
    got = neumann_series(e, mdp.successors[:, 0], mdp.probs[:, 0].double(), 0.9, 400, terminal=ends)
    p = mdp.to_dense()[:, 0]
    keep = (~ends).double()[:, None]
    want = torch.linalg.solve(torch.eye(10, dtype=torch.float64) - 0.9 * keep * p, e)
    assert torch.allclose(got, want, atol=1e-12)


# ------------------------------------------------------------------ equivalences
@pytest.mark.parametrize("backup", ["max", "logsumexp"])
def test_the_vr_model_with_a_mask_equals_value_iteration_with_it(backup):
    base = random_mdp(n_states=25, n_actions=4, k=3, seed=7)
    ends = torch.zeros(25, dtype=torch.bool)
    ends[[1, 5, 6, 20]] = True
    mdp = TabularMDP(base.successors, base.probs, np.eye(25), 0.9, terminal=ends)
    r = torch.randn(25, dtype=torch.float64)
    v, q = value_iteration(mdp, r, backup=backup)
    assert bool((v[ends] == 0).all())
    f = r + 0.9 * v  # eq. 5: f = r on terminal states, where V = 0
    model = _with_f(mdp, f, backup=backup)
    with torch.no_grad():
        assert torch.allclose(model.q().double(), q, atol=1e-5)
        assert torch.allclose(model.value().double(), v, atol=1e-5)
        assert torch.allclose(model.reward().double(), r, atol=1e-5)
    assert expected_value_difference(mdp, r, r) == pytest.approx(0.0, abs=1e-8)


def test_evd_averages_over_the_states_where_an_episode_can_start():
    # The chain's V* = [0.7, 1, 0] by hand. r' = [0, 1, 0] plans "go to state 1 and stay":
    # under the true reward that is worth V = [0.4, 0.4, 0] (0.2 forever from state 1,
    # 0.2 + 0.4 / 2 from state 0). A start in state 2, terminal, has already ended and
    # is worth 0 to every policy, so it is no start: EVD = (0.3 + 0.6) / 2, not / 3.
    mdp = _chain()
    assert expected_value_difference(mdp, REWARD, [0.0, 1.0, 0.0]) == pytest.approx(0.45, abs=1e-9)
    v_opt, _ = value_iteration(mdp, torch.tensor(REWARD, dtype=torch.float64))
    got = expected_value_difference(mdp, REWARD, [0.0, 1.0, 0.0], v_opt=v_opt)
    assert got == pytest.approx(0.45, abs=1e-9)
    # Every state terminal: nothing can start, nothing is lost.
    assert expected_value_difference(_chain((True, True, True)), REWARD, [0.0, 1.0, 0.0]) == 0.0


def test_policy_agreement_counts_only_the_states_where_an_agent_acts():
    q = torch.tensor([[0.0, 1.0], [1.0, 0.0], [0.0, 1.0]])
    q_ref = torch.tensor([[0.0, 1.0], [1.0, 0.0], [1.0, 0.0]])  # differs on state 2 alone
    ends = _chain().terminal
    assert policy_agreement(q, q_ref) == pytest.approx(2 / 3)
    assert policy_agreement(q, q_ref, terminal=ends) == 1.0
    assert policy_agreement(q, q_ref, terminal=[False, False, False]) == pytest.approx(2 / 3)
    assert math.isnan(policy_agreement(q, q_ref, terminal=[True, True, True]))
    with pytest.raises(ValueError, match="terminal"):
        policy_agreement(q, q_ref, terminal=[True, False])


def test_the_mask_travels_with_the_model(tmp_path):
    mdp = _chain()
    assert mdp.to("cpu") is mdp
    path = tmp_path / "chain.npz"
    mdp.to_npz(str(path))
    with np.load(path) as data:
        assert data["terminal"].tolist() == [False, False, True]
    dense = TabularMDP.from_dense(mdp.to_dense(), np.eye(3), GAMMA, terminal=[0, 0, 1])
    assert dense.terminal.tolist() == [False, False, True]
    sp = pytest.importorskip("scipy.sparse")
    mats = [sp.csr_matrix(mdp.to_dense()[:, a].numpy()) for a in range(2)]
    assert TabularMDP.from_scipy(mats, np.eye(3), GAMMA, terminal=[0, 0, 1]).terminal[2]
    model = _with_f(mdp, torch.tensor([1.0, 2.0, 3.0]))
    model.save(tmp_path / "m.pt")
    loaded = VRModel.load(tmp_path / "m.pt")
    assert loaded.mdp.terminal.tolist() == [False, False, True]
    with torch.no_grad():
        assert torch.equal(loaded.reward(), model.reward())
    for bad, message in (
        ([0, 1], r"terminal: expected shape \[S=3\], got \(2,\)"),
        ([0, 0.5, 1], "terminal: expected a boolean mask"),
        ("yes", "terminal: expected a numeric array"),
    ):
        with pytest.raises((ValueError, TypeError), match=message):
            _chain(terminal=bad)


def test_an_all_false_mask_changes_nothing_bit_for_bit():
    base = random_mdp(n_states=20, n_actions=3, k=2, seed=2)
    none = TabularMDP(base.successors, base.probs, base.features, 0.9)
    false = TabularMDP(
        base.successors, base.probs, base.features, 0.9, terminal=torch.zeros(20, dtype=bool)
    )
    r = torch.randn(20, dtype=torch.float64)
    for solve in (value_iteration, soft_value_iteration):
        for x, y in zip(solve(none, r), solve(false, r), strict=True):
            assert torch.equal(x, y)
    pi = torch.softmax(torch.randn(20, 3, dtype=torch.float64), -1)
    assert torch.equal(policy_evaluation(none, r, pi), policy_evaluation(false, r, pi))
    other = torch.randn(20, dtype=torch.float64)
    assert epic(r, other, none) == epic(r, other, false)
    assert expected_value_difference(none, r, other) == expected_value_difference(false, r, other)
    states = torch.randint(20, (50, 6))
    actions = torch.randint(3, (50, 5))
    fits = []
    for mdp in (none, false):
        rl = VRModel(mdp, hidden=(8,), device="cpu", seed=0)
        fit_rl(rl, r, steps=30, eval_every=10)
        irl = VRModel(mdp, hidden=(8,), device="cpu", seed=0)
        fit_irl(irl, states, actions, steps=30, eval_every=10)
        maxent = MaxEntIRL(mdp)
        fit_maxent(maxent, states, actions, steps=5)
        with torch.no_grad():
            fits.append([rl.reward(), rl.value(), irl.reward(), irl.q(), maxent.reward()])
    for x, y in zip(*fits, strict=True):
        assert torch.equal(x, y)


def test_the_chunked_rl_step_honours_the_mask_as_the_single_process_one():
    """fit_rl through the sharded objective (chunk_rows) equals the plain one on a model
    with terminal states: the same r = f - gamma (1 - T) V and the same cut Neumann rows."""
    base = random_mdp(n_states=16, n_actions=3, k=2, seed=5)
    ends = torch.zeros(16, dtype=torch.bool)
    ends[[3, 9]] = True
    mdp = TabularMDP(base.successors, base.probs, base.features, 0.9, terminal=ends)
    r = torch.randn(16, dtype=torch.float64)
    out = []
    for chunk in (None, 5):
        model = VRModel(mdp, hidden=(8,), device="cpu", seed=0)
        fit_rl(model, r, steps=25, eval_every=5, chunk_rows=chunk, optimizer="adam")
        with torch.no_grad():
            out.append(model.reward())
    assert torch.allclose(out[0], out[1], atol=1e-5)


def test_vrirl_fit_reports_correlations_the_constant_in_f_cannot_move(tmp_path):
    """With terminal states among others, f + c moves r by c there and by c (1 - gamma)
    elsewhere: the same likelihood, another Pearson over all states. The report adds the
    correlations over the non-terminal states, which the constant leaves alone."""
    import json

    from vrirl.cli import main
    from vrirl.envs import ObjectGrid
    from vrirl.metrics import pearson

    grid = ObjectGrid(dims=2, size=5, n_objects=3, seed=0)
    terminal = np.zeros(grid.mdp.n_states, bool)
    terminal[[0, 7, 18]] = True
    mdp = TabularMDP(**{**grid.mdp.arrays(), "terminal": terminal})
    arrays = {k: np.asarray(v) for k, v in mdp.arrays().items()}
    np.savez(tmp_path / "m.npz", **arrays, true_reward=np.asarray(grid.reward))
    s, a = grid.sample_demos(200, 5, 3.0, seed=0)
    np.savez(tmp_path / "d.npz", states=np.asarray(s), actions=np.asarray(a))
    out = tmp_path / "o"
    argv = ["fit", "--mdp", str(tmp_path / "m.npz"), "--demos", str(tmp_path / "d.npz")]
    assert main([*argv, "--steps", "40", "--beta", "3", "--quiet", "--out", str(out)]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    with np.load(out / "arrays.npz") as saved:
        r, true_r = saved["r"].astype(np.float64), saved["true_r"]
    inner = ~terminal
    assert metrics["pearson_nonterminal"] == pytest.approx(pearson(r[inner], true_r[inner]))
    assert metrics["pearson"] == pytest.approx(pearson(r, true_r))
    # Another constant in f: the correlation over all states moves, the other does not.
    c = 5.0
    r_c = r + np.where(terminal, c, c * (1 - mdp.gamma))
    assert abs(pearson(r_c, true_r) - metrics["pearson"]) > 1e-3
    assert pearson(r_c[inner], true_r[inner]) == pytest.approx(metrics["pearson_nonterminal"])
