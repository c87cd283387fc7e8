"""TabularMDP: validation with the first offending index, constructors, partial models."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
import torch

from conftest import random_mdp
from vrirl import TabularMDP, VRModel


def _parts():
    succ = np.array([[[0, 1], [1, 1]], [[1, 0], [0, 0]]])
    probs = np.array([[[0.5, 0.5], [1.0, 0.0]], [[0.25, 0.75], [1.0, 0.0]]])
    return succ, probs, np.eye(2)


def test_valid_mdp_has_expected_shapes_and_dtypes():
    mdp = TabularMDP(*_parts(), gamma=0.5)
    assert (mdp.n_states, mdp.n_actions, mdp.n_successors, mdp.n_rows) == (2, 2, 2, 2)
    assert mdp.successors.dtype == torch.int64 and mdp.probs.dtype == torch.float32
    assert mdp.features.dtype == torch.float32 and mdp.is_full


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda s, p, f: (s[..., :1], p, f), "probs: expected the shape of successors"),
        (lambda s, p, f: (np.where(s == 1, 7, s), p, f), r"successors\[0, 0, 1\] = 7 is outside"),
        (lambda s, p, f: (s, p * np.array([1, -1]), f), r"probs\[0, 0, 1\] = -0.5"),
        (lambda s, p, f: (s, p * 0.9, f), r"probs\[0, 0\] sums to 0.9"),
        (lambda s, p, f: (s, p, np.array([[1.0, np.nan], [0, 1]])), r"features\[0, 1\]"),
        (lambda s, p, f: (s, p, f[:1]), "features: need at least S=2 rows"),
    ],
)
def test_validation_names_problem_and_first_index(change, message):
    with pytest.raises(ValueError, match=message):
        TabularMDP(*change(*_parts()), gamma=0.9)


def _broken(kind: str, at: tuple[int, int, int]):
    """A valid 9-state model with one defect of ``kind`` at entry ``at``."""
    rng = np.random.default_rng(0)
    succ = rng.integers(0, 9, size=(9, 4, 3))
    probs = np.full((9, 4, 3), 1 / 3)
    if kind == "range":
        succ[at] = 11
    elif kind == "negative":
        probs[at] = -1.0
    else:  # a row off one
        probs[at] *= 0.5
    return succ, probs, np.zeros((9, 2))


@pytest.mark.parametrize("kind", ["range", "negative", "sum"])
@pytest.mark.parametrize("at", [(0, 0, 0), (4, 2, 1), (8, 3, 2)])
def test_blocked_checks_name_the_same_first_entry_as_one_pass(monkeypatch, kind, at):
    """The constructor checks in row blocks (CHECK_BLOCK entries) to bound its masks'
    memory; the message must still name the first offending entry of the whole array."""
    import vrirl.mdp as mdp_module

    with pytest.raises(ValueError) as whole:
        TabularMDP(*_broken(kind, at), gamma=0.9)
    for block in (1, 5, 12, 13):  # smaller than a row, a row and a bit, exact rows
        monkeypatch.setattr(mdp_module, "CHECK_BLOCK", block)
        with pytest.raises(ValueError) as blocked:
            TabularMDP(*_broken(kind, at), gamma=0.9)
        assert str(blocked.value) == str(whole.value)
    expected = list(at) if kind != "sum" else list(at[:2])
    assert str(expected) in str(whole.value)


def test_blocked_stray_padding_and_fullness_match_the_whole_array(monkeypatch):
    """Zero-probability successors beyond S are redirected to row 0 block by block."""
    import vrirl.mdp as mdp_module

    succ = np.array([[[0, 5], [1, 2]], [[3, 1], [0, 4]], [[2, 2], [1, 0]]])
    probs = np.array([[[1.0, 0.0], [0.5, 0.5]], [[0.0, 1.0], [1.0, 0.0]], [[0.5, 0.5], [1, 0]]])
    feats = np.zeros((6, 1))
    monkeypatch.setattr(mdp_module, "CHECK_BLOCK", 2)
    m = TabularMDP(succ, probs, feats, gamma=0.5)
    want = np.where((probs <= 0) & (succ >= 3), 0, succ)
    np.testing.assert_array_equal(m.successors.numpy(), want)
    assert m.is_full
    partial = TabularMDP(np.where(succ == 2, 4, succ), probs, feats, gamma=0.5)
    assert not partial.is_full


@pytest.mark.parametrize("gamma", [1.0, -0.1, float("nan")])
def test_gamma_outside_unit_interval_is_refused(gamma):
    with pytest.raises(ValueError, match=r"gamma: expected a value in \[0, 1\)"):
        TabularMDP(*_parts(), gamma=gamma)


def test_from_dense_and_from_scipy_agree_with_the_dense_array():
    rng = np.random.default_rng(1)
    dense = rng.random((6, 3, 6)) * (rng.random((6, 3, 6)) < 0.4)
    dense[..., 0] += 1e-3  # every row has a successor
    dense /= dense.sum(-1, keepdims=True)
    feats = rng.normal(size=(6, 2))
    a = TabularMDP.from_dense(dense, feats, 0.8)
    b = TabularMDP.from_scipy([sp.csr_matrix(dense[:, i, :]) for i in range(3)], feats, 0.8)
    assert a.n_successors == int((dense > 0).sum(-1).max())
    for m in (a, b):
        np.testing.assert_allclose(m.to_dense().numpy(), dense, atol=1e-7)


def test_partial_model_is_valid_but_not_full():
    mdp = random_mdp(n_states=10, n_extra_rows=5, seed=3)
    assert mdp.n_rows == 15 and mdp.n_states == 10
    assert not mdp.is_full
    with pytest.raises(ValueError, match="needs a full model"):
        mdp.require_full("value_iteration")


def test_zero_probability_padding_may_point_outside_modelled_states():
    succ = np.array([[[0, 2]], [[1, 2]]])  # row 2 exists only as padding target
    probs = np.array([[[1.0, 0.0]], [[1.0, 0.0]]])
    mdp = TabularMDP(succ, probs, np.zeros((3, 1)), 0.9)
    assert mdp.is_full


def test_probability_of_a_move_sums_the_slots_of_its_successor():
    # _parts by hand: P(1 | 0, 1) fills two slots (1.0 and 0.0), P(0 | 1, 0) is 0.75.
    succ, probs, feats = _parts()
    succ[0, 0] = [1, 1]  # two slots of one successor: 0.5 + 0.5
    mdp = TabularMDP(succ, probs, feats, 0.9)
    p = mdp.probability([0, 0, 0, 1, 1, 1], [0, 0, 1, 0, 0, 1], [1, 0, 1, 0, 1, 1])
    torch.testing.assert_close(p, torch.tensor([1.0, 0.0, 1.0, 0.75, 0.25, 0.0]))


@pytest.mark.parametrize(
    ("states", "actions", "next_states", "match"),
    [
        ([0], [-1], [1], r"actions: indices must lie in \[0, A=2\), got range \[-1, -1\]"),
        ([5], [0], [1], r"states: indices must lie in \[0, S=2\)"),
        ([0], [0], [2], r"next_states: indices must lie in \[0, N=2\)"),
        ([0.7], [0], [1], "states"),
        ([0, 1], [0], [1, 1], "expected equal lengths, got 2, 1, 2"),
        ([[0, 1]], [[0, 0]], [[1, 1]], "states: expected a 1-D array"),
    ],
)
def test_probability_refuses_moves_it_cannot_read(states, actions, next_states, match):
    """A negative action wrapped to the last one, a fraction was truncated, unequal
    lengths broadcast: each gave a number; each is now refused by name."""
    mdp = TabularMDP(*_parts(), 0.9)
    with pytest.raises(ValueError, match=match):
        mdp.probability(states, actions, next_states)


def test_model_refuses_a_state_array_of_two_dimensions_and_rows_out_of_range():
    mdp = TabularMDP(*_parts(), 0.9)
    model = VRModel(mdp, hidden=(4,), device="cpu")
    with pytest.raises(
        ValueError, match=r"states: expected a 1-D array of indices, got shape \(2, 1\)"
    ):
        model.q(torch.tensor([[0], [1]]))
    with pytest.raises(ValueError, match=r"rows: indices must lie in \[0, N=2\)"):
        model.f([2])
    assert model.q(torch.tensor(1)).shape == (1, 2)  # a scalar is one state
    for beta in (-1.0, float("nan")):
        with pytest.raises(ValueError, match="beta: expected a finite number >= 0"):
            model.policy(beta)
    torch.testing.assert_close(model.policy(0.0), torch.full((2, 2), 0.5))
