"""EPIC (Gleave et al. 2021): the sparse canonicalisation against a dense brute force of the
paper's formula, and the invariances that make it a reward distance."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from conftest import dense_reward, random_mdp
from vrirl.envs import ObjectGrid
from vrirl.metrics import TransitionReward, canonicalize_reward, epic, shaped


def _brute_force(r1, r2, mdp, d_s=None, d_a=None) -> tuple[float, np.ndarray]:
    """The paper's Definition 4.1 and eq. 2 with plain loops over (s, a, s').

    Returns the distance and the canonical ``C(r1)`` as ``[S, A, S]``.
    """
    n_s, n_a, gamma = mdp.n_states, mdp.n_actions, mdp.gamma
    d_s = np.full(n_s, 1 / n_s) if d_s is None else np.asarray(d_s, dtype=np.float64)
    d_a = np.full(n_a, 1 / n_a) if d_a is None else np.asarray(d_a, dtype=np.float64)
    p = mdp.to_dense().numpy()

    def canonical(r: np.ndarray) -> np.ndarray:
        c = np.empty_like(r)
        # E over S ~ D_S, A ~ D_A, S' ~ D_S, all independent.
        e_all = sum(
            d_s[x] * d_a[b] * d_s[y] * r[x, b, y]
            for x in range(n_s)
            for b in range(n_a)
            for y in range(n_s)
        )
        for s in range(n_s):
            for a in range(n_a):
                for s2 in range(n_s):
                    e_next = sum(
                        d_a[b] * d_s[y] * r[s2, b, y] for b in range(n_a) for y in range(n_s)
                    )
                    e_here = sum(
                        d_a[b] * d_s[y] * r[s, b, y] for b in range(n_a) for y in range(n_s)
                    )
                    c[s, a, s2] = r[s, a, s2] + gamma * e_next - e_here - gamma * e_all
        return c

    c1 = canonical(dense_reward(r1, n_s, n_a))
    c2 = canonical(dense_reward(r2, n_s, n_a))
    w = d_s[:, None, None] * d_a[None, :, None] * p  # the model's transitions
    w = w / w.sum()  # the stored float32 probabilities sum to 1 only to round-off
    m1, m2 = (w * c1).sum(), (w * c2).sum()
    cov = (w * (c1 - m1) * (c2 - m2)).sum()
    rho = cov / np.sqrt((w * (c1 - m1) ** 2).sum() * (w * (c2 - m2) ** 2).sum())
    return float(np.sqrt((1 - rho) / 2)), c1


@pytest.fixture
def tiny():
    return random_mdp(n_states=5, n_actions=3, k=2, d=2, gamma=0.8, seed=3)


def _rewards(mdp, seed: int):
    rng = np.random.default_rng(seed)
    n_s, n_a = mdp.n_states, mdp.n_actions
    return {
        "arrival": rng.normal(size=n_s),
        "state-action": rng.normal(size=(n_s, n_a)),
        "dense": rng.normal(size=(n_s, n_a, n_s)),
        "parts": TransitionReward(
            departure=rng.normal(size=n_s),
            action=rng.normal(size=(n_s, n_a)),
            arrival=rng.normal(size=n_s),
        ),
    }


@pytest.mark.parametrize("form1", ["arrival", "state-action", "dense", "parts"])
@pytest.mark.parametrize("form2", ["arrival", "dense", "parts"])
def test_epic_equals_the_papers_formula_by_brute_force(tiny, form1, form2):
    r1, r2 = _rewards(tiny, 0)[form1], _rewards(tiny, 1)[form2]
    want, _ = _brute_force(r1, r2, tiny)
    assert epic(r1, r2, tiny) == pytest.approx(want, abs=1e-12)


def test_epic_with_stated_distributions_equals_the_brute_force(tiny):
    rng = np.random.default_rng(5)
    d_s = rng.dirichlet(np.ones(tiny.n_states))
    d_a = rng.dirichlet(np.ones(tiny.n_actions))
    r = _rewards(tiny, 2)
    want, canonical = _brute_force(r["parts"], r["dense"], tiny, d_s, d_a)
    got = epic(r["parts"], r["dense"], tiny, state_dist=d_s, action_dist=d_a)
    assert got == pytest.approx(want, abs=1e-12)
    # The canonical reward itself, at every (s, a, successors[s, a, k]).
    c = canonicalize_reward(r["parts"], tiny, state_dist=d_s, action_dist=d_a)
    s, a = np.meshgrid(np.arange(tiny.n_states), np.arange(tiny.n_actions), indexing="ij")
    at_slots = canonical[s[..., None], a[..., None], tiny.successors.numpy()]
    np.testing.assert_allclose(c.numpy(), at_slots, atol=1e-12)


def test_epic_is_zero_for_identical_rewards_and_symmetric(tiny):
    r = _rewards(tiny, 0)
    for value in r.values():
        assert epic(value, value, tiny) == pytest.approx(0.0, abs=1e-7)
    d12 = epic(r["arrival"], r["dense"], tiny)
    assert d12 > 0.05
    assert epic(r["dense"], r["arrival"], tiny) == pytest.approx(d12, abs=1e-14)


@pytest.mark.parametrize("form", ["arrival", "state-action", "dense", "parts"])
def test_epic_is_invariant_to_potential_shaping_and_positive_scale(tiny, form):
    rewards = _rewards(tiny, 0)
    r, other = rewards[form], rewards["dense"] if form != "dense" else rewards["arrival"]
    phi = np.random.default_rng(9).normal(size=tiny.n_states) * 3.0
    if form == "dense":
        moved = 2.5 * (r + tiny.gamma * phi[None, None, :] - phi[:, None, None])
    else:
        s = shaped(r, phi, tiny.gamma)
        moved = TransitionReward(
            *(None if p is None else 2.5 * p for p in (s.departure, s.action, s.arrival))
        )
    assert epic(r, moved, tiny) == pytest.approx(0.0, abs=1e-7)
    assert epic(moved, other, tiny) == pytest.approx(epic(r, other, tiny), abs=1e-12)
    # A shaping with another discount is a different reward; a negative scale is opposite.
    assert epic(r, shaped(r, phi, 0.3), tiny) > 0.01
    neg = -dense_reward(r, tiny.n_states, tiny.n_actions)
    assert epic(r, neg, tiny) == pytest.approx(1.0, abs=1e-12)


def test_shaping_on_a_stochastic_grid_is_epic_equivalent():
    grid = ObjectGrid(dims=2, size=6, n_objects=3, slip=0.2, seed=0)
    r = grid.reward
    phi = torch.linspace(-2.0, 2.0, grid.mdp.n_states, dtype=torch.float64)
    # The shaped reward is no longer a reward of the arrival state alone ...
    assert epic(r, shaped(r, phi, grid.mdp.gamma), grid.mdp) == pytest.approx(0.0, abs=1e-7)
    # ... while a reward that differs is far.
    assert epic(r, torch.roll(r, 7), grid.mdp) > 0.3


def test_epic_of_constant_rewards_is_nan_and_bad_input_is_named(tiny):
    rewards = _rewards(tiny, 0)
    assert np.isnan(epic(np.full(tiny.n_states, 2.0), rewards["arrival"], tiny))
    # A pure shaping term is equivalent to zero.
    assert np.isnan(
        epic(shaped(np.zeros(tiny.n_states), np.arange(5.0), 0.8), rewards["dense"], tiny)
    )
    with pytest.raises(ValueError, match="r2: expected"):
        epic(rewards["arrival"], np.zeros((2, 2, 2, 2)), tiny)
    with pytest.raises(ValueError, match=r"r1: a dense reward must have shape \[S, A, S\]"):
        epic(np.zeros((5, 3, 4)), rewards["arrival"], tiny)
    with pytest.raises(ValueError, match=r"r1\.action: expected shape"):
        epic(TransitionReward(action=np.zeros(5)), rewards["arrival"], tiny)
    with pytest.raises(ValueError, match="state_dist: expected shape"):
        epic(rewards["arrival"], rewards["dense"], tiny, state_dist=np.ones(4) / 4)
    with pytest.raises(ValueError, match="action_dist: the probabilities do not sum to 1"):
        epic(rewards["arrival"], rewards["dense"], tiny, action_dist=np.ones(3))
    partial = random_mdp(n_states=5, n_actions=2, k=2, n_extra_rows=3, seed=0)
    with pytest.raises(ValueError, match="epic needs a full model"):
        epic(np.zeros(5), np.ones(5), partial)


def test_epic_per_state_action_distribution_keeps_the_invariance(tiny):
    rng = np.random.default_rng(1)
    d_a = rng.dirichlet(np.ones(tiny.n_actions), size=tiny.n_states)
    r = _rewards(tiny, 0)["parts"]
    phi = rng.normal(size=tiny.n_states)
    assert epic(r, shaped(r, phi, tiny.gamma), tiny, action_dist=d_a) == pytest.approx(
        0.0, abs=1e-7
    )
