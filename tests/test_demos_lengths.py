"""Demonstrations of different lengths: lists of per-trajectory arrays and -1 padding give
the same pairs, and the hold-out keeps each trajectory whole."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from vrirl import VRModel, fit_irl
from vrirl.demos import PAD, as_pairs, demo_moves, holdout_mask, split_holdout
from vrirl.envs import ObjectGrid

STATES = [np.array([0, 1, 2, 3]), np.array([4, 5]), np.array([6]), np.array([7, 8, 9])]
ACTIONS = [np.array([1, 1, 0]), np.array([2]), np.array([], dtype=np.int64), np.array([0, 2])]


def _padded() -> tuple[np.ndarray, np.ndarray]:
    s = np.full((4, 4), PAD)
    a = np.full((4, 3), PAD)
    for i, (s_i, a_i) in enumerate(zip(STATES, ACTIONS, strict=True)):
        s[i, : len(s_i)] = s_i
        a[i, : len(a_i)] = a_i
    return s, a


def test_a_list_of_trajectories_gives_their_pairs_and_one_group_each():
    pairs = as_pairs(STATES, ACTIONS, 10, 3)
    assert pairs.states.tolist() == [0, 1, 2, 4, 7, 8]
    assert pairs.actions.tolist() == [1, 1, 0, 2, 0, 2]
    assert pairs.group.tolist() == [0, 0, 0, 1, 3, 3]  # the empty trajectory has no pairs
    # States without the final one (L each) give the same pairs.
    same = as_pairs([s[:-1] for s in STATES], ACTIONS, 10, 3)
    for got, want in zip(
        (same.states, same.actions, same.group),
        (pairs.states, pairs.actions, pairs.group),
        strict=True,
    ):
        assert torch.equal(got, want)
    # Tensors and lists are accepted as entries.
    mixed = as_pairs([torch.as_tensor(s) for s in STATES], [list(a) for a in ACTIONS], 10, 3)
    assert torch.equal(mixed.states, pairs.states)


def test_padding_with_minus_one_gives_the_same_pairs_as_the_list():
    s, a = _padded()
    lists = as_pairs(STATES, ACTIONS, 10, 3)
    for states in (s, s[:, :-1]):  # [n, L+1] trajectories, or [n, L] beside the actions
        padded = as_pairs(states, a, 10, 3)
        assert torch.equal(padded.states, lists.states)
        assert torch.equal(padded.actions, lists.actions)
        assert torch.equal(padded.group, lists.group)


def test_unpadded_arrays_and_flat_lists_keep_their_meaning():
    s = np.arange(6).reshape(2, 3)
    a = np.ones((2, 2), dtype=np.int64)
    pairs = as_pairs(s, a, 6, 2)
    assert pairs.states.tolist() == [0, 1, 3, 4]
    assert pairs.group.tolist() == [0, 0, 1, 1]
    flat = as_pairs([0, 1, 2], [1, 0, 1], 3, 2)  # a flat list of indices, one group per pair
    assert flat.group.tolist() == [0, 1, 2]
    nested = as_pairs([[0, 1, 2], [3, 4, 5]], [[1, 1], [1, 1]], 6, 2)
    assert torch.equal(nested.states, pairs.states) and torch.equal(nested.group, pairs.group)


def test_the_holdout_keeps_variable_length_trajectories_whole():
    rng = np.random.default_rng(0)
    lengths = rng.integers(1, 12, size=40)
    states = [rng.integers(0, 20, size=n + 1) for n in lengths]
    actions = [rng.integers(0, 3, size=n) for n in lengths]
    train, held = split_holdout(as_pairs(states, actions, 20, 3), 0.25, seed=1)
    assert held is not None
    assert not set(train.group.tolist()) & set(held.group.tolist())
    for g in set(held.group.tolist()):
        assert int((held.group == g).sum()) == lengths[g]
    assert len(train) + len(held) == int(lengths.sum())


@pytest.mark.parametrize(
    ("states", "actions", "match"),
    [
        (STATES, ACTIONS[:3], "actions: expected a list of 4 per-trajectory arrays"),
        (STATES, np.zeros(3, dtype=np.int64), "actions: expected a list of 4"),
        ([np.array([0, 1, 2, 3])], [np.array([1])], r"states\[0\] has 4 entries and actions"),
        ([np.array([0, 1])], [np.array([0.5])], r"actions\[0\]: expected integer indices"),
        (np.array([[0, 1, 2]]), np.array([[1, -1, 1]]), r"actions\[0, 2\] = 1 follows the padding"),
        (np.array([[0, -1, 2]]), np.array([[1, 1]]), r"states\[0, 1\] is the padding -1"),
        (np.array([[-1, -1]]), np.array([[-1, -1]]), "no demonstrated pairs"),
        (np.array([0, -1]), np.array([1, 1]), r"states\[1\] = -1 is outside \[0, 10\)"),
        (np.array([[0, 1]]), np.array([[-2, 0]]), r"actions\[0, 0\] = -2 is outside"),
        # Indexed as given, not among the pairs left after the padding (it said index 2).
        (np.array([[0, 1, -1], [2, 3, 4]]), np.array([[1, -1], [3, 1]]), r"actions\[1, 0\] = 3"),
        # A trajectory's final state is a state too, though no pair reads it.
        (np.array([[0, 1, 99]]), np.array([[1, 1]]), r"states\[0, 2\] = 99 is outside"),
        (np.array([[0, 1, -7]]), np.array([[1, 1]]), r"states\[0, 2\] = -7 is outside"),
        (
            [np.array([0, 1, 2]), np.array([3, 10])],
            [np.array([0, 1]), np.array([2])],
            r"states\[1\]\[1\] = 10 is outside \[0, 10\)",
        ),
        ([np.array([0, 1])], [np.array([-1])], r"actions\[0\]\[0\] = -1 is outside"),
    ],
)
def test_bad_trajectories_are_refused_by_name(states, actions, match):
    with pytest.raises(ValueError, match=match):
        as_pairs(states, actions, 10, 3)


def test_fit_irl_on_a_list_equals_the_fit_on_padded_arrays():
    grid = ObjectGrid(dims=2, size=4, n_objects=2, seed=1)
    s, a = grid.sample_demos(30, 6, beta=3.0, seed=0)
    lengths = np.random.default_rng(0).integers(1, 7, size=30)
    states = [s[i, : n + 1] for i, n in enumerate(lengths)]
    actions = [a[i, :n] for i, n in enumerate(lengths)]
    s_pad, a_pad = s.clone(), a.clone()
    for i, n in enumerate(lengths):
        s_pad[i, n + 1 :] = PAD
        a_pad[i, n:] = PAD
    kwargs = dict(beta=3.0, steps=15, eval_every=5, holdout=0.2, seed=0)
    m1, m2 = VRModel(grid.mdp, hidden=(8,), seed=0), VRModel(grid.mdp, hidden=(8,), seed=0)
    r1 = fit_irl(m1, states, actions, **kwargs)
    r2 = fit_irl(m2, s_pad, a_pad, **kwargs)
    assert [row["loss"] for row in r1.history] == [row["loss"] for row in r2.history]
    for p1, p2 in zip(m1.parameters(), m2.parameters(), strict=True):
        assert torch.equal(p1, p2)


def test_the_first_pair_after_padding_is_the_one_named():
    # Against the definition: the first (row, step), row-major, of a pair after a -1.
    rng = np.random.default_rng(5)
    for _ in range(200):
        a = rng.integers(-1, 3, size=(4, 6))
        s = np.zeros((4, 6), dtype=np.int64)
        late = [(i, t) for i in range(4) for t in range(6) if a[i, t] != -1 and -1 in a[i, :t]]
        if not late:
            as_pairs(s, a, 1, 3)
            continue
        i, t = late[0]
        with pytest.raises(ValueError, match=rf"actions\[{i}, {t}\] = {a[i, t]} follows"):
            as_pairs(s, a, 1, 3)


@pytest.mark.parametrize(
    "group",
    [
        torch.arange(40).repeat_interleave(3),  # trajectory ids, each of 3 pairs
        torch.tensor([5, 5, 9, 2, 2, 2, 7, 9, 11, 0]),  # ids with gaps, unordered
        torch.tensor([10**12, 3, 3, -4, 10**12, 8]),  # ids a count table cannot hold
    ],
)
def test_holdout_mask_is_the_draw_over_sorted_unique_ids(group):
    # The definition: sorted unique ids, a seeded choice of round(h n) of them, membership.
    for seed in range(5):
        ids = torch.unique(group)
        n_hold = min(max(round(0.3 * len(ids)), 1), len(ids) - 1)
        held = ids[np.random.default_rng(seed).choice(len(ids), size=n_hold, replace=False)]
        assert torch.equal(holdout_mask(group, 0.3, seed), torch.isin(group, held))


def test_demo_moves_are_the_consecutive_entries_of_each_trajectory():
    # Lists of any lengths: L + 1 states give L moves, L states L - 1.
    moves = demo_moves([[0, 1, 2], [5, 6]], [[7, 8], [9, 4]])
    assert moves.states.tolist() == [0, 1, 5] and moves.next_states.tolist() == [1, 2, 6]
    assert moves.actions.tolist() == [7, 8, 9] and moves.trajectory.tolist() == [0, 0, 1]
    assert moves.step.tolist() == [0, 1, 0]
    # [n, L + 1] arrays with padding: a row's moves end where its padding begins.
    s = np.array([[0, 1, 2], [3, 4, PAD]])
    a = np.array([[5, 6], [7, PAD]])
    moves = demo_moves(s, a)
    assert list(zip(moves.states, moves.actions, moves.next_states, strict=True)) == [
        (0, 5, 1),
        (1, 6, 2),
        (3, 7, 4),
    ]
    # [n, L] arrays: the pair after a pair is its move; flat pairs show none.
    assert demo_moves(s[:, :2], a).next_states.tolist() == [1, 4]
    assert len(demo_moves(np.array([0, 1, 2]), np.array([0, 0, 0])).states) == 0


def test_boltzmann_demos_end_each_episode_in_its_terminal_state():
    """The sampler walked on past a terminal state, so that a fit trained on pairs of an
    episode that had ended (and started episodes in terminal states)."""
    from vrirl.envs.grid import boltzmann_demos
    from vrirl.mdp import TabularMDP

    # A chain 0 - 1 - 2 - 3, state 3 terminal; action 0 steps left, action 1 right.
    p = np.zeros((4, 2, 4))
    for s in range(4):
        p[s, 0, max(s - 1, 0)] = 1.0
        p[s, 1, min(s + 1, 3)] = 1.0
    terminal = np.array([False, False, False, True])
    mdp = TabularMDP.from_dense(p, np.eye(4), 0.9, terminal=terminal)
    q = torch.tensor([[0.0, 1.0]] * 4, dtype=torch.float64)
    s, a = boltzmann_demos(mdp, q, 4000, 6, beta=1.0, seed=0)
    assert s.shape == (4000, 7) and a.shape == (4000, 6)
    assert not terminal[s[:, 0].numpy()].any()  # no episode starts where it has ended
    for s_i, a_i in zip(s.tolist(), a.tolist(), strict=True):
        n = next((t for t, x in enumerate(s_i) if x == PAD), len(s_i))
        ends = [t for t in range(n) if terminal[s_i[t]]]
        # Padding begins right after the first terminal state, and only there.
        assert ends in ([], [n - 1]) and (not ends or n <= 7)
        assert all(x == PAD for x in s_i[n:]) and all(x == PAD for x in a_i[n - 1 :])
        assert all(x != PAD for x in a_i[: n - 1])
        if not ends:
            assert n == 7
    pairs = as_pairs(s, a, 4, 2)
    assert not terminal[pairs.states.numpy()].any()
    # Away from the terminal state the actions are the Boltzmann policy's: P(right) = e/(1+e).
    right = (pairs.actions[pairs.states == 0] == 1).double().mean().item()
    assert right == pytest.approx(np.e / (1 + np.e), abs=0.02)
    with pytest.raises(ValueError, match="every state is terminal"):
        everywhere = TabularMDP.from_dense(p, np.eye(4), 0.9, terminal=np.ones(4, bool))
        boltzmann_demos(everywhere, q, 2, 3, beta=1.0)


def test_a_trajectory_of_a_partial_model_may_end_in_a_state_without_transitions():
    """A partial model's trajectory that ends in a feature row beyond its S modelled
    states was refused, though no pair reads its final state; flat pairs went through."""
    from vrirl.mdp import TabularMDP

    mdp = TabularMDP(np.array([[0, 1], [0, 2]]), np.ones((2, 2)), np.eye(3), 0.9)  # S 2, N 3
    want = as_pairs(np.array([0, 1]), np.array([1, 1]), 2, 2)
    for s, a in (
        ([[0, 1, 2]], [[1, 1]]),
        ([np.array([0, 1, 2])], [np.array([1, 1])]),
        (np.array([[0, 1, 2], [0, 2, PAD]]), np.array([[1, 1], [1, PAD]])),
    ):
        pairs = as_pairs(s, a, mdp.n_states, mdp.n_actions, mdp.n_rows)
        assert pairs.states.tolist()[:2] == want.states.tolist()
        assert fit_irl(VRModel(mdp, hidden=(4,), seed=0), s, a, holdout=0.0, steps=2).steps == 2
    # A state a pair reads stays within S, and a final state within N.
    for s, a, message in (
        ([[0, 2, 2]], [[1, 1]], r"states\[0\]\[1\] = 2 is outside \[0, 2\)"),
        ([[0, 1, 3]], [[1, 1]], r"states\[0\]\[2\] = 3 is outside \[0, 3\)"),
        (np.array([[0, 1, 2], [0, 2, PAD]]), np.array([[1, 1], [1, 0]]), r"states\[1, 1\] = 2"),
    ):
        with pytest.raises(ValueError, match=message):
            fit_irl(VRModel(mdp, hidden=(4,), seed=0), s, a, holdout=0.0, steps=2)
    # Without n_rows, the final state is checked against S as before.
    with pytest.raises(ValueError, match=r"states\[0\]\[2\] = 2 is outside \[0, 2\)"):
        as_pairs([[0, 1, 2]], [[1, 1]], 2, 2)
