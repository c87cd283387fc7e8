"""MaxEnt and Deep MaxEnt IRL baselines against brute force on tiny MDPs.

The references enumerate every trajectory of a 3-4 state MDP: the Gibbs distribution
``P(tau | s_0) ~ exp(sum_t w_t r(s_{t+1}))`` for deterministic dynamics, and the causal
trajectory distribution ``D_0 prod_t pi_t P`` for stochastic ones, with ``pi`` from a dense
recursion written independently of the sparse passes.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch

from vrirl.baselines import (
    DeepMaxEntIRL,
    MaxEntIRL,
    empirical_visitation,
    expected_visitation,
    fit_maxent,
    soft_backward_pass,
    start_distribution,
    trajectory_log_likelihood,
)
from vrirl.mdp import TabularMDP

GAMMA = 0.9
HORIZON = 3


# ----------------------------------------------------------------------------- fixtures
def _stochastic_dense() -> np.ndarray:
    """``[S=3, A=2, S]`` with probabilities in {0, 1/2, 1} (so populations are integral)."""
    p = np.zeros((3, 2, 3))
    p[0, 0, [0, 1]] = 0.5
    p[0, 1, 2] = 1.0
    p[1, 0, 0] = 1.0
    p[1, 1, [1, 2]] = 0.5
    p[2, 0, [0, 2]] = 0.5
    p[2, 1, 1] = 1.0
    return p


def _features(n: int, d: int = 2, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).normal(size=(n, d))


@pytest.fixture
def stochastic_mdp() -> TabularMDP:
    return TabularMDP.from_dense(_stochastic_dense(), _features(3), GAMMA)


@pytest.fixture
def deterministic_mdp() -> TabularMDP:
    succ = np.array([[1, 2], [3, 0], [2, 3], [0, 1]])
    return TabularMDP(succ, np.ones((4, 2)), _features(4), GAMMA)


def _weights(discount: bool, horizon: int = HORIZON) -> list[float]:
    return [GAMMA**t if discount else 1.0 for t in range(horizon)]


def _reward(n: int, seed: int = 1) -> torch.Tensor:
    return torch.tensor(np.random.default_rng(seed).normal(size=n) * 1.5, dtype=torch.float64)


# ------------------------------------------------------------------------ brute force
def _dense_policy(p: np.ndarray, r: torch.Tensor, w: list[float]) -> list[torch.Tensor]:
    """The causal soft policy by the dense recursion ``pi_t [S, A]`` (differentiable in r)."""
    pt = torch.as_tensor(p, dtype=torch.float64)
    v = torch.zeros(p.shape[0], dtype=torch.float64)
    pis: list[torch.Tensor] = [torch.empty(0)] * len(w)
    for t in reversed(range(len(w))):
        q = torch.einsum("sak,k->sa", pt, w[t] * r + v)
        v = torch.log(torch.exp(q).sum(-1))
        pis[t] = torch.exp(q - v[:, None])
    return pis


def _causal_trajectories(
    p: np.ndarray, pis: list[torch.Tensor], s0: int
) -> list[tuple[tuple[int, ...], tuple[int, ...], torch.Tensor]]:
    """Every ``(states, actions, probability)`` from ``s0`` under ``prod_t pi_t P``."""
    n_s, n_a, _ = p.shape
    out = []
    for acts in itertools.product(range(n_a), repeat=len(pis)):
        for nxt in itertools.product(range(n_s), repeat=len(pis)):
            states = (s0, *nxt)
            prob = torch.ones((), dtype=torch.float64)
            for t, a in enumerate(acts):
                prob = prob * pis[t][states[t], a] * p[states[t], a, states[t + 1]]
            if float(prob) > 0:
                out.append((states, acts, prob))
    return out


def _gibbs_log_prob(
    succ: np.ndarray, r: torch.Tensor, w: list[float], states: np.ndarray, actions: np.ndarray
) -> torch.Tensor:
    """``log P(tau | s_0)`` of each demo under ``P ~ exp(sum_t w_t r(s_{t+1}))``, enumerated."""
    n_a = succ.shape[1]

    def returns(s0: int) -> dict[tuple[int, ...], torch.Tensor]:
        table = {}
        for acts in itertools.product(range(n_a), repeat=len(w)):
            s, ret = s0, torch.zeros((), dtype=torch.float64)
            for t, a in enumerate(acts):
                s = int(succ[s, a])
                ret = ret + w[t] * r[s]
            table[acts] = ret
        return table

    out = []
    for s_row, a_row in zip(states, actions, strict=True):
        table = returns(int(s_row[0]))
        log_z = torch.logsumexp(torch.stack(list(table.values())), 0)
        out.append(table[tuple(int(a) for a in a_row)] - log_z)
    return torch.stack(out)


def _deterministic_demos(succ: np.ndarray, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    actions = rng.integers(succ.shape[1], size=(n, HORIZON))
    states = np.zeros((n, HORIZON + 1), dtype=np.int64)
    states[:, 0] = rng.integers(succ.shape[0], size=n)
    for t in range(HORIZON):
        states[:, t + 1] = succ[states[:, t], actions[:, t]]
    return states, actions


# -------------------------------------------------------------------- (4) normalisation
@pytest.mark.parametrize("discount", [True, False])
def test_policy_is_normalised_and_matches_dense_recursion(stochastic_mdp, discount):
    r = _reward(3)
    lp = soft_backward_pass(stochastic_mdp, r, HORIZON, discount=discount)
    assert lp.shape == (HORIZON, 3, 2) and lp.dtype == torch.float64
    torch.testing.assert_close(lp.exp().sum(-1), torch.ones(HORIZON, 3, dtype=torch.float64))
    ref = torch.stack(_dense_policy(_stochastic_dense(), r, _weights(discount)))
    torch.testing.assert_close(lp.exp(), ref)


def test_float32_default_and_large_rewards_stay_finite(stochastic_mdp):
    lp = soft_backward_pass(stochastic_mdp, np.array([3e4, -2e4, 1e4]), HORIZON)
    assert lp.dtype == torch.float32
    assert bool(torch.isfinite(lp).all())
    torch.testing.assert_close(lp.exp().sum(-1), torch.ones(HORIZON, 3))


# ----------------------------------------------------------------------- (1) likelihood
@pytest.mark.parametrize("discount", [True, False])
def test_likelihood_is_the_gibbs_trajectory_distribution(deterministic_mdp, discount):
    succ = deterministic_mdp.successors[..., 0].numpy()
    states, actions = _deterministic_demos(succ, 12, seed=2)
    r = _reward(4)
    w = _weights(discount)
    lp = soft_backward_pass(deterministic_mdp, r, HORIZON, discount=discount)
    ours = trajectory_log_likelihood(lp, states, actions)
    torch.testing.assert_close(ours, _gibbs_log_prob(succ, r, w, states, actions))


def test_likelihood_matches_enumerated_stochastic_trajectories(stochastic_mdp):
    p = _stochastic_dense()
    r = _reward(3)
    pis = _dense_policy(p, r, _weights(True))
    lp = soft_backward_pass(stochastic_mdp, r, HORIZON)
    for s0 in range(3):
        trajs = _causal_trajectories(p, pis, s0)
        total = torch.stack([prob for *_, prob in trajs]).sum()
        torch.testing.assert_close(total, torch.ones((), dtype=torch.float64))
        states = np.array([s for s, _, _ in trajs])
        actions = np.array([a for _, a, _ in trajs])
        dynamics = np.array(
            [
                sum(np.log(p[s[t], a[t], s[t + 1]]) for t in range(HORIZON))
                for s, a in zip(states, actions, strict=True)
            ]
        )
        ours = trajectory_log_likelihood(lp, states, actions) + torch.from_numpy(dynamics)
        torch.testing.assert_close(ours, torch.log(torch.stack([pr for *_, pr in trajs])))


def test_soft_policy_maximises_causal_entropy_objective(stochastic_mdp):
    # The model's defining property: pi maximises E[sum_t w_t r(s_{t+1}) + H(pi_t(.|s_t))]
    # (undiscounted entropy, discounted reward) over all time-indexed policies.
    p = _stochastic_dense()
    r = _reward(3)
    w = _weights(True)

    def objective(pis: list[torch.Tensor]) -> float:
        total = 0.0
        for s0 in range(3):
            for states, acts, prob in _causal_trajectories(p, pis, s0):
                gain = sum(
                    w[t] * float(r[states[t + 1]]) - float(torch.log(pis[t][states[t], acts[t]]))
                    for t in range(HORIZON)
                )
                total += float(prob) * gain
        return total

    lp = soft_backward_pass(stochastic_mdp, r, HORIZON)
    best = objective([lp[t].exp() for t in range(HORIZON)])
    gen = torch.Generator().manual_seed(0)
    for _ in range(5):
        noisy = [
            torch.softmax(lp[t] + 0.3 * torch.randn(3, 2, generator=gen, dtype=torch.float64), -1)
            for t in range(HORIZON)
        ]
        assert objective(noisy) < best


# ---------------------------------------------------------------------- (2) visitation
@pytest.mark.parametrize("discount", [True, False])
def test_expected_visitation_matches_enumeration(stochastic_mdp, discount):
    p = _stochastic_dense()
    r = _reward(3)
    w = _weights(discount)
    start = torch.tensor([0.5, 0.2, 0.3], dtype=torch.float64)
    pis = _dense_policy(p, r, w)
    ref = torch.zeros(3, dtype=torch.float64)
    for s0 in range(3):
        for states, _, prob in _causal_trajectories(p, pis, s0):
            for t in range(HORIZON):
                ref[states[t + 1]] += start[s0] * prob * w[t]
    lp = soft_backward_pass(stochastic_mdp, r, HORIZON, discount=discount)
    ours = expected_visitation(stochastic_mdp, lp, start, discount=discount)
    torch.testing.assert_close(ours, ref)
    torch.testing.assert_close(ours.sum(), torch.tensor(sum(w), dtype=torch.float64))


def test_empirical_visitation_counts_arrivals():
    states = np.array([[0, 1, 2], [2, 2, 0]])
    torch.testing.assert_close(empirical_visitation(states, 3), torch.tensor([0.5, 0.5, 1.0]))
    torch.testing.assert_close(
        empirical_visitation(states, 3, gamma=0.5), torch.tensor([0.25, 0.5, 0.75])
    )
    torch.testing.assert_close(start_distribution(states[:, 0], 3), torch.tensor([0.5, 0, 0.5]))


# ------------------------------------------------------------------------ (3) gradient
@pytest.mark.parametrize("discount", [True, False])
def test_gradient_is_visitation_difference_deterministic(deterministic_mdp, discount):
    succ = deterministic_mdp.successors[..., 0].numpy()
    states, actions = _deterministic_demos(succ, 9, seed=3)
    r = _reward(4).requires_grad_(True)
    _gibbs_log_prob(succ, r, _weights(discount), states, actions).mean().backward()
    lp = soft_backward_pass(deterministic_mdp, r.detach(), HORIZON, discount=discount)
    start = start_distribution(states[:, 0], 4, dtype=torch.float64)
    mu_d = empirical_visitation(states, 4, gamma=GAMMA if discount else 1.0, dtype=torch.float64)
    mu_pi = expected_visitation(deterministic_mdp, lp, start, discount=discount)
    torch.testing.assert_close(r.grad, mu_d - mu_pi)


def _population(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Every trajectory of a fixed behaviour policy, repeated in proportion to its
    probability, so that the demonstrations' transition frequencies equal ``p`` exactly."""
    behaviour = [[0, 1, 1], [1, 0, 0], [1, 1, 0]]  # [t][s] -> action
    states, actions = [], []
    for s0 in range(3):
        for nxt in itertools.product(range(3), repeat=HORIZON):
            traj = (s0, *nxt)
            acts = [behaviour[t][traj[t]] for t in range(HORIZON)]
            prob = np.prod([p[traj[t], acts[t], traj[t + 1]] for t in range(HORIZON)])
            copies = round(prob * 2**HORIZON)
            assert abs(copies - prob * 2**HORIZON) < 1e-12
            states += [traj] * copies
            actions += [acts] * copies
    return np.array(states), np.array(actions)


def test_gradient_is_visitation_difference_stochastic_population(stochastic_mdp):
    p = _stochastic_dense()
    states, actions = _population(p)
    r = _reward(3).requires_grad_(True)
    pis = _dense_policy(p, r, _weights(True))
    t = np.arange(HORIZON)
    ll = torch.stack([torch.log(pis[k][states[:, k], actions[:, k]]) for k in t]).sum(0)
    ll.mean().backward()
    lp = soft_backward_pass(stochastic_mdp, r.detach(), HORIZON)
    start = start_distribution(states[:, 0], 3, dtype=torch.float64)
    mu_d = empirical_visitation(states, 3, gamma=GAMMA, dtype=torch.float64)
    mu_pi = expected_visitation(stochastic_mdp, lp, start)
    torch.testing.assert_close(r.grad, mu_d - mu_pi)
    # Our own likelihood is differentiable too and agrees with the brute force.
    r2 = r.detach().clone().requires_grad_(True)
    lp2 = soft_backward_pass(stochastic_mdp, r2, HORIZON)
    trajectory_log_likelihood(lp2, states, actions).mean().backward()
    torch.testing.assert_close(r2.grad, r.grad)
    # One stochastic trajectory alone: mu_D - mu_pi is only an unbiased estimate.
    r3 = r.detach().clone().requires_grad_(True)
    lp3 = soft_backward_pass(stochastic_mdp, r3, HORIZON)
    trajectory_log_likelihood(lp3, states[:1], actions[:1]).sum().backward()
    one = empirical_visitation(states[:1], 3, gamma=GAMMA, dtype=torch.float64)
    one = one - expected_visitation(stochastic_mdp, lp, start_distribution(states[:1, 0], 3))
    assert not torch.allclose(r3.grad, one)


def test_first_step_moves_linear_weights_by_the_visitation_difference(stochastic_mdp):
    p = _stochastic_dense()
    states, actions = _population(p)
    model = MaxEntIRL(stochastic_mdp)
    fit_maxent(model, states, actions, steps=1, lr=0.1, optimizer="sgd")
    lp = soft_backward_pass(stochastic_mdp, torch.zeros(3), HORIZON)
    mu_d = empirical_visitation(states, 3, gamma=GAMMA)
    mu_pi = expected_visitation(stochastic_mdp, lp, start_distribution(states[:, 0], 3))
    torch.testing.assert_close(model.weights, 0.1 * model.phi.T @ (mu_d - mu_pi))


# ----------------------------------------------------------------------- (5)-(6) fitting
def _grid(side: int = 6, slip: float = 0.2, d: int = 4) -> tuple[TabularMDP, np.ndarray]:
    """A slippery grid: stay/up/down/left/right, slipping in place with prob ``slip``."""
    n = side * side
    moves = [(0, 0), (-1, 0), (1, 0), (0, -1), (0, 1)]
    succ = np.zeros((n, len(moves), 2), dtype=np.int64)
    for s in range(n):
        y, x = divmod(s, side)
        for a, (dy, dx) in enumerate(moves):
            ny, nx = min(max(y + dy, 0), side - 1), min(max(x + dx, 0), side - 1)
            succ[s, a] = [ny * side + nx, s]
    probs = np.broadcast_to([1 - slip, slip], succ.shape).copy()
    feats = np.random.default_rng(4).normal(size=(n, d))
    return TabularMDP(succ, probs, feats, GAMMA), feats


def _sample(mdp: TabularMDP, log_policy: torch.Tensor, n: int, seed: int):
    rng = np.random.default_rng(seed)
    pi = log_policy.double().exp().numpy()
    succ, probs = mdp.successors.numpy(), mdp.probs.double().numpy()
    horizon = pi.shape[0]
    states = np.zeros((n, horizon + 1), dtype=np.int64)
    actions = np.zeros((n, horizon), dtype=np.int64)
    states[:, 0] = rng.integers(mdp.n_states, size=n)
    for t in range(horizon):
        for i in range(n):
            s = states[i, t]
            a = rng.choice(mdp.n_actions, p=pi[t, s] / pi[t, s].sum())
            k = rng.choice(succ.shape[2], p=probs[s, a] / probs[s, a].sum())
            actions[i, t], states[i, t + 1] = a, succ[s, a, k]
    return states, actions


@pytest.fixture(scope="module")
def grid_demos():
    mdp, _ = _grid()
    truth = MaxEntIRL(mdp)
    with torch.no_grad():
        truth.net.weight.copy_(torch.tensor([[1.5, -1.0, 0.5, 1.0]]))
    r_true = truth.reward().detach()
    states, actions = _sample(mdp, truth.log_policy(8), 400, seed=5)
    return mdp, r_true, states, actions


def test_maxent_fit_recovers_linear_reward(grid_demos):
    mdp, r_true, states, actions = grid_demos
    model = MaxEntIRL(mdp)
    seen = []
    res = fit_maxent(model, states, actions, steps=150, eval_every=25, callback=seen.append)
    losses = res.column("loss")
    assert losses[-1] < losses[0] - 0.05
    assert res.history[-1]["trajectory_nll"] == pytest.approx(losses[-1] * 8)
    corr = np.corrcoef(model.reward().detach().numpy(), r_true.numpy())[0, 1]
    assert corr > 0.9
    assert seen == res.history


def test_deep_maxent_improves_likelihood(grid_demos):
    mdp, r_true, states, actions = grid_demos
    model = DeepMaxEntIRL(mdp, hidden=(32, 32), seed=1)
    res = fit_maxent(model, states, actions, steps=60, lr=1e-2, eval_every=20)
    losses = res.column("loss")
    assert losses[-1] < losses[0] - 0.05
    assert all(np.isfinite(losses))
    assert np.corrcoef(model.reward().detach().numpy(), r_true.numpy())[0, 1] > 0.8


# --------------------------------------------------------------------- conventions
def test_history_rows_and_eval_fn(stochastic_mdp):
    states, actions = _population(_stochastic_dense())
    model = MaxEntIRL(stochastic_mdp)
    res = fit_maxent(model, states, actions, steps=25, eval_every=10, eval_fn=lambda m: {"w0": 1.0})
    assert [row["step"] for row in res.history] == [0, 10, 20, 25]
    assert all({"step", "loss", "seconds", "w0"} <= set(row) for row in res.history)
    assert res.steps == res.best_step == 25 and not res.stopped_early
    uniform = fit_maxent(MaxEntIRL(stochastic_mdp), states, actions, steps=0)
    assert len(uniform.history) == 1
    assert uniform.history[0]["loss"] == pytest.approx(np.log(2))


def test_horizon_truncates_the_demonstrations(stochastic_mdp):
    states, actions = _population(_stochastic_dense())
    a = fit_maxent(MaxEntIRL(stochastic_mdp), states, actions, steps=3, horizon=2)
    b = fit_maxent(MaxEntIRL(stochastic_mdp), states[:, :3], actions[:, :2], steps=3)
    assert a.column("loss") == pytest.approx(b.column("loss"))


def test_inputs_as_numpy_lists_and_integral_floats(stochastic_mdp):
    states, actions = _population(_stochastic_dense())
    lp = soft_backward_pass(stochastic_mdp, [0.1, 0.2, 0.3], HORIZON)
    ref = trajectory_log_likelihood(lp, torch.from_numpy(states), torch.from_numpy(actions))
    torch.testing.assert_close(
        trajectory_log_likelihood(lp, states.astype(float), actions.tolist()), ref
    )


def test_zero_probability_padding_beyond_the_modelled_states():
    # A full model whose padding points at a feature row without transitions (row 3).
    succ = np.array([[[1, 3], [2, 3]], [[0, 3], [2, 3]], [[1, 3], [0, 3]]])
    probs = np.zeros((3, 2, 2))
    probs[..., 0] = 1.0
    padded = TabularMDP(succ, probs, _features(4), GAMMA)
    plain = TabularMDP(succ[..., :1], probs[..., :1], _features(4)[:3], GAMMA)
    r = _reward(3)
    torch.testing.assert_close(
        soft_backward_pass(padded, r, HORIZON), soft_backward_pass(plain, r, HORIZON)
    )
    assert MaxEntIRL(padded).reward().shape == (3,)


def test_model_reward_and_seeds(stochastic_mdp):
    deep = DeepMaxEntIRL(stochastic_mdp, activation="relu", seed=3)
    r = deep.reward()
    assert r.shape == (3,) and r.dtype == torch.float32 and r.requires_grad
    torch.testing.assert_close(deep.reward([[2, 0]]), r[torch.tensor([[2, 0]])])
    torch.testing.assert_close(DeepMaxEntIRL(stochastic_mdp, activation="relu", seed=3).reward(), r)
    assert not torch.allclose(DeepMaxEntIRL(stochastic_mdp, seed=4).reward(), r)
    phi = MaxEntIRL(stochastic_mdp).phi
    torch.testing.assert_close(phi.mean(0), torch.zeros(2), atol=1e-6, rtol=0)


# ---------------------------------------------------------------------- validation
@pytest.mark.parametrize(
    ("states", "actions", "match"),
    [
        (np.zeros(4, dtype=int), np.zeros((1, 3), dtype=int), "states"),
        (np.zeros((2, 4), dtype=int), np.zeros((2, 2), dtype=int), "actions"),
        (np.zeros((2, 4), dtype=int), np.zeros((3, 3), dtype=int), "actions"),
        (np.array([[0, 1, 3, 0]]), np.zeros((1, 3), dtype=int), r"states\[0, 2\] = 3"),
        (np.array([[0, 1, -1, 0]]), np.zeros((1, 3), dtype=int), "states"),
        (np.zeros((1, 4), dtype=int), np.array([[0, 2, 0]]), r"actions\[0, 1\] = 2"),
        (np.full((1, 4), 0.5), np.zeros((1, 3), dtype=int), "states"),
        (np.zeros((1, 4), dtype=int), np.ones((1, 3), dtype=bool), "actions"),
    ],
)
def test_bad_demonstrations_raise(stochastic_mdp, states, actions, match):
    with pytest.raises(ValueError, match=match):
        fit_maxent(MaxEntIRL(stochastic_mdp), states, actions, steps=1)
    lp = soft_backward_pass(stochastic_mdp, np.zeros(3), HORIZON)
    with pytest.raises(ValueError, match=match):
        trajectory_log_likelihood(lp, states, actions)


def test_bad_arguments_raise(stochastic_mdp):
    states, actions = _population(_stochastic_dense())
    model = MaxEntIRL(stochastic_mdp)
    lp = soft_backward_pass(stochastic_mdp, np.zeros(3), HORIZON)
    cases = [
        ("horizon", lambda: soft_backward_pass(stochastic_mdp, np.zeros(3), 0)),
        ("reward", lambda: soft_backward_pass(stochastic_mdp, np.zeros(4), 2)),
        ("reward", lambda: soft_backward_pass(stochastic_mdp, [0.0, np.nan, 0.0], 2)),
        ("log_policy", lambda: expected_visitation(stochastic_mdp, lp[:, :2], np.ones(3))),
        ("start_dist", lambda: expected_visitation(stochastic_mdp, lp, np.ones(2))),
        ("horizon", lambda: fit_maxent(model, states, actions, horizon=HORIZON + 1)),
        ("optimizer", lambda: fit_maxent(model, states, actions, optimizer="lbfgs")),
        ("lr", lambda: fit_maxent(model, states, actions, lr=-1.0)),
        ("steps", lambda: fit_maxent(model, states, actions, steps=-1)),
        ("eval_every", lambda: fit_maxent(model, states, actions, eval_every=0)),
        ("hidden", lambda: DeepMaxEntIRL(stochastic_mdp, hidden=(0,))),
        ("activation", lambda: DeepMaxEntIRL(stochastic_mdp, activation="gelu")),
        ("states", lambda: model.reward([3])),
    ]
    for match, call in cases:
        with pytest.raises(ValueError, match=match):
            call()


def test_partial_model_is_rejected():
    succ = np.array([[1, 3], [0, 2], [2, 1]])  # row 3 has features but no transitions
    partial = TabularMDP(succ, np.ones((3, 2)), _features(4), GAMMA)
    with pytest.raises(ValueError, match="full model"):
        MaxEntIRL(partial)
    with pytest.raises(ValueError, match="full model"):
        soft_backward_pass(partial, np.zeros(3), 2)


def test_the_discounted_recursion_is_soft_value_iteration_with_the_likelihoods_gradient():
    # Q_t = sum_k p (r(s'_k) + gamma V_{t+1}(s'_k)), V_t = logsumexp_a Q_t, V_L = 0: by
    # hand in loops, against the passes' discounted recursion; its gradient (autograd
    # through the passes) against central differences of the same likelihood.
    from vrirl.baselines.maxent import _Tables

    succ = torch.tensor([[[0, 1], [2, 2]], [[1, 2], [0, 0]], [[2, 0], [1, 2]]])
    probs = torch.tensor(
        [[[0.3, 0.7], [1.0, 0.0]], [[0.5, 0.5], [1.0, 0.0]], [[0.9, 0.1], [0.4, 0.6]]]
    )
    mdp = TabularMDP(succ, probs, torch.eye(3), gamma=0.8)
    r0 = torch.tensor([0.4, -1.1, 0.7], dtype=torch.float64)
    horizon, gamma = 3, 0.8
    v = np.zeros(3)
    expect = np.zeros((horizon, 3, 2))
    for t in range(horizon - 1, -1, -1):
        q = np.zeros((3, 2))
        for s_, a_, k in itertools.product(range(3), range(2), range(2)):
            nxt = int(succ[s_, a_, k])
            q[s_, a_] += float(probs[s_, a_, k]) * (float(r0[nxt]) + gamma * v[nxt])
        v = np.log(np.exp(q).sum(1))
        expect[t] = q - v[:, None]
    tables = _Tables(mdp)
    got = tables.backward(r0, [1.0] * horizon, gamma)
    np.testing.assert_allclose(got.numpy(), expect, rtol=0, atol=1e-12)

    s_now, a_now = torch.tensor([0, 2, 1]), torch.tensor([1, 0, 1])

    def loglik(r: torch.Tensor) -> torch.Tensor:
        return tables.backward(r, [1.0] * horizon, gamma)[torch.arange(horizon), s_now, a_now].sum()

    r = r0.clone().requires_grad_(True)
    (grad,) = torch.autograd.grad(loglik(r), r)
    eps = 1e-6
    fd = [
        (loglik(r0 + eps * e) - loglik(r0 - eps * e)).item() / (2 * eps)
        for e in torch.eye(3, dtype=torch.float64)
    ]
    np.testing.assert_allclose(grad.numpy(), fd, rtol=1e-6, atol=1e-8)


def test_the_discounted_peer_fits_a_boltzmann_demonstrator_better_than_the_weighted_one():
    # The demonstrations come from a stationary softmax(beta Q*) policy (gamma 0.9): the
    # weighted recursion's gamma^t reward weights model an ever noisier demonstrator, so
    # its best fit of them is worse, in likelihood and in the reward it recovers.
    from vrirl.envs import ObjectGrid
    from vrirl.metrics import pearson

    grid = ObjectGrid(2, 10, 6, 0.0, 1.5, 0.9, seed=3)
    s, a = grid.sample_demos(20000, 10, 5.0, seed=0)
    out = {}
    for recursion in ("weighted", "discounted"):
        model = DeepMaxEntIRL(grid.mdp, seed=0, activation="relu")
        res = fit_maxent(
            model,
            s,
            a,
            steps=150,
            lr=3e-2,
            recursion=recursion,
            eval_fn=lambda m: {"p": pearson(m.reward(), grid.reward)},
            eval_every=5,
        )
        out[recursion] = (res.history[-1]["loss"], max(r["p"] for r in res.history))
    (loss_w, best_w), (loss_d, best_d) = out["weighted"], out["discounted"]
    assert loss_d < loss_w - 0.02  # measured 1.713 against 1.751 per step
    assert best_d > 0.955 and best_d > best_w + 0.01  # measured 0.964 against 0.944
    with pytest.raises(ValueError, match="recursion: expected one of"):
        fit_maxent(DeepMaxEntIRL(grid.mdp, seed=0), s, a, steps=1, recursion="stationary")


def _living_cost_chain() -> tuple[TabularMDP, torch.Tensor, np.ndarray, np.ndarray]:
    """A 5-state chain (left, right) whose last state ends the episode, a living cost of 1
    before it, and 4 000 soft-optimal demonstrations of 8 steps from the other states."""
    n_states, length = 5, 8
    succ = np.zeros((n_states, 2, 1), int)
    for s in range(n_states):
        succ[s, 0, 0], succ[s, 1, 0] = max(s - 1, 0), min(s + 1, n_states - 1)
    succ[-1] = n_states - 1
    terminal = np.arange(n_states) == n_states - 1
    mdp = TabularMDP(succ, np.ones((n_states, 2, 1)), np.eye(n_states), 0.9, terminal=terminal)
    r_true = torch.tensor([-1.0, -1.0, -1.0, -1.0, 0.0], dtype=torch.float64)
    log_pi = soft_backward_pass(mdp, r_true, length)
    rng = np.random.default_rng(0)
    states = np.zeros((4000, length + 1), int)
    actions = np.zeros((4000, length), int)
    for i in range(len(states)):
        s = states[i, 0] = rng.integers(0, n_states - 1)
        for t in range(length):
            a = 0 if terminal[s] else int(rng.random() < np.exp(log_pi[t, s, 1].item()))
            actions[i, t] = a
            s = states[i, t + 1] = s if terminal[s] else succ[s, a, 0]
    return mdp, r_true, states, actions


def test_linear_maxent_fits_a_living_cost_where_episodes_end():
    """The features are standardised to mean 0, and the linear reward had no bias, on the
    grounds that a constant moves every return alike. With terminal states episodes end at
    different times: r* + 1 is 0.84 nats per trajectory less likely than r*, and the fit
    stopped 0.036 nats short of the best reward there is. It now has a bias there (and
    keeps none without terminal states, where a constant is unidentified)."""
    mdp, r_true, states, actions = _living_cost_chain()

    def nll(r: torch.Tensor) -> float:
        log_pi = soft_backward_pass(mdp, r, states.shape[1] - 1)
        return -float(trajectory_log_likelihood(log_pi, states, actions, mdp.terminal).mean())

    assert nll(r_true + 1.0) > nll(r_true) + 0.5
    model = MaxEntIRL(mdp)
    assert set(dict(model.named_parameters())) == {"net.weight", "net.bias"}
    fit_maxent(model, states, actions, steps=1500, lr=0.05)
    r_fit = model.reward().detach().double()
    # Any reward on 5 states: its maximum likelihood by autograd, from the fit.
    r = r_fit.clone().requires_grad_(True)
    opt = torch.optim.Adam([r], lr=0.05)
    for _ in range(500):
        opt.zero_grad()
        log_pi = soft_backward_pass(mdp, r, states.shape[1] - 1)
        (-trajectory_log_likelihood(log_pi, states, actions, mdp.terminal).mean()).backward()
        opt.step()
    assert nll(r_fit) == pytest.approx(nll(r.detach()), abs=1e-5)
    assert nll(r_fit) < nll(r_true)  # the sample's own optimum
    assert float(r_fit.mean()) == pytest.approx(-0.8, abs=0.05)  # the living cost
    plain = TabularMDP(mdp.successors, mdp.probs, mdp.features, 0.9)
    assert set(dict(MaxEntIRL(plain).named_parameters())) == {"net.weight"}


def test_models_are_float32_whatever_torchs_default_dtype():
    """With torch's default dtype float64 the layers came out float64 beside float32
    features: MaxEntIRL(mdp).reward() and every fit raised a matmul dtype error."""
    from vrirl import VRModel, fit_irl

    mdp, _, states, actions = _living_cost_chain()
    results = []
    for dtype in (torch.float32, torch.float64):
        previous = torch.get_default_dtype()
        torch.set_default_dtype(dtype)
        try:
            models = [MaxEntIRL(mdp), DeepMaxEntIRL(mdp, hidden=(4,)), VRModel(mdp, hidden=(4,))]
            fit_maxent(models[0], states[:50], actions[:50], steps=3)
            fit_maxent(models[1], states[:50], actions[:50], steps=3)
            fit_irl(models[2], states[:50], actions[:50], steps=3)
            results.append([m.reward().detach() for m in models])
        finally:
            torch.set_default_dtype(previous)
    for a, b in zip(*results, strict=True):
        assert a.dtype == b.dtype == torch.float32
        torch.testing.assert_close(a, b)


def test_maxent_takes_trajectories_of_different_lengths_that_end_in_terminal_states():
    """fit_irl takes per-trajectory lists and -1 padding (from_imitation, from_minari give
    such demonstrations); fit_maxent refused both, one with numpy's "inhomogeneous shape".
    A trajectory that ends in a terminal state is the full-horizon one continued there,
    exactly; one cut short elsewhere is refused, since its missing steps are no data."""
    mdp, _, states, actions = _living_cost_chain()
    states, actions = states[:300], actions[:300]
    ends = [int(np.argmax(mdp.terminal.numpy()[row])) if mdp.terminal[row].any() else 8
            for row in states]  # fmt: skip
    assert len(set(ends)) > 3  # lengths 1 to 8
    s_list = [row[: e + 1] for row, e in zip(states, ends, strict=True)]
    a_list = [row[:e] for row, e in zip(actions, ends, strict=True)]
    s_pad, a_pad = np.full_like(states, -1), np.full_like(actions, -1)
    for i, e in enumerate(ends):
        s_pad[i, : e + 1], a_pad[i, :e] = states[i, : e + 1], actions[i, :e]
    log_pi = soft_backward_pass(mdp, torch.randn(5, dtype=torch.float64), 8)
    want = trajectory_log_likelihood(log_pi, states, actions, mdp.terminal)
    for s, a in ((s_list, a_list), (s_pad, a_pad)):
        torch.testing.assert_close(trajectory_log_likelihood(log_pi, s, a, mdp.terminal), want)
    fits = []
    for s, a in ((states, actions), (s_list, a_list), (s_pad, a_pad)):
        model = MaxEntIRL(mdp)
        fit_maxent(model, s, a, steps=20, lr=0.05)
        fits.append(model.reward().detach())
    assert torch.equal(fits[0], fits[1]) and torch.equal(fits[0], fits[2])
    cut = [*s_list[:5], states[5][:4]], [*a_list[:5], actions[5][:3]]
    assert not mdp.terminal[states[5][3]]
    with pytest.raises(ValueError, match=r"states\[5\]: 3 steps, fewer than the horizon 8"):
        fit_maxent(MaxEntIRL(mdp), *cut, steps=1)
    plain = TabularMDP(mdp.successors, mdp.probs, mdp.features, 0.9)
    with pytest.raises(ValueError, match="no terminal states were given"):
        fit_maxent(MaxEntIRL(plain), s_list, a_list, steps=1)
    with pytest.raises(ValueError, match=r"actions\[0, 2\] follows the padding"):
        fit_maxent(MaxEntIRL(mdp), np.array([[0, 1, 2, 3]]), np.array([[1, -1, 1]]), steps=1)


def test_maxent_reads_lists_beside_an_array_and_cuts_to_the_horizon_first():
    """Equal-length lists of states beside an array of actions are an array written as
    lists (fit_irl reads them so); fit_maxent refused them once it took lists. And a
    trajectory padded after 2 steps was refused even with horizon=2, which the message
    itself suggested: the horizon cut came after the check."""
    mdp, _, states, actions = _living_cost_chain()
    full = [row for row in states[:20] if not mdp.terminal[row].any()][:2]
    assert len(full) == 2
    log_pi = soft_backward_pass(mdp, torch.randn(5, dtype=torch.float64), 8)
    rows = np.stack(full)
    acts = np.stack([actions[i] for i in range(20) if not mdp.terminal[states[i]].any()][:2])
    want = trajectory_log_likelihood(log_pi, rows, acts, mdp.terminal)
    got = trajectory_log_likelihood(log_pi, [r for r in rows], acts, mdp.terminal)
    torch.testing.assert_close(got, want)
    cut_s, cut_a = rows.copy(), acts.copy()
    cut_s[1, 3:], cut_a[1, 2:] = -1, -1  # 2 steps, ending in a state that is not terminal
    assert not mdp.terminal[cut_s[1, 2]]
    with pytest.raises(ValueError, match="pass a horizon= they all reach"):
        fit_maxent(MaxEntIRL(mdp), cut_s, cut_a, steps=1)
    a = MaxEntIRL(mdp)
    fit_maxent(a, cut_s, cut_a, steps=3, horizon=2)
    b = MaxEntIRL(mdp)
    fit_maxent(b, rows[:, :3], acts[:, :2], steps=3)
    assert torch.equal(a.reward(), b.reward())
