"""Fuzzing demonstrations: ``vrirl.demos.as_pairs`` and what ``fit_irl`` accepts.

The contract: valid pairs or trajectories, in any container and integer-valued dtype, give
the same pairs and a finite fit; anything else raises ``ValueError`` or ``TypeError`` on
one line naming ``states`` or ``actions``, and a refused fit leaves the model untouched.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from conftest import random_mdp
from test_fuzz_settings import SCALES, assert_one_line, fuzz
from vrirl import VRModel, fit_irl
from vrirl.demos import as_pairs

N_STATES, N_ACTIONS = 7, 3


@st.composite
def demos(draw: st.DrawFn) -> tuple[np.ndarray, np.ndarray, str]:
    """Valid ``(states, actions, layout)``: flat pairs ``[M]``, pairs ``[n, L]`` or
    trajectories ``[n, L+1]`` with actions ``[n, L]``."""
    layout = draw(st.sampled_from(["flat", "pairs", "trajectories"]))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    n, length = draw(st.integers(1, 6)), draw(st.integers(1, 5))
    shape = (n * length,) if layout == "flat" else (n, length)
    actions = rng.integers(0, N_ACTIONS, size=shape)
    s_shape = (n, length + 1) if layout == "trajectories" else shape
    states = rng.integers(0, N_STATES, size=s_shape)
    return states, actions, layout


def _containers(x: np.ndarray) -> list[Any]:
    """``x`` in every container and dtype that holds its values exactly."""
    return [
        x,
        x.astype(np.int8),
        x.astype(np.uint16),
        x.astype(">i4"),
        x.astype(np.uint64),
        x.astype(np.float32),
        x.tolist(),
        torch.as_tensor(x),
        torch.as_tensor(x, dtype=torch.int32),
        torch.as_tensor(x, dtype=torch.bfloat16),  # small integers are exact in bfloat16
    ]


@SCALES
def test_valid_demonstrations_give_the_same_pairs_in_any_container(scale: int) -> None:
    @fuzz(150, scale)
    @given(demos(), st.data())
    def check(case: tuple[np.ndarray, np.ndarray, str], data: st.DataObject) -> None:
        states, actions, layout = case
        s_in = data.draw(st.sampled_from(_containers(states)))
        a_in = data.draw(st.sampled_from(_containers(actions)))
        pairs = as_pairs(s_in, a_in, N_STATES, N_ACTIONS)
        used = states[:, :-1] if layout == "trajectories" else states
        assert np.array_equal(pairs.states.numpy(), used.reshape(-1))
        assert np.array_equal(pairs.actions.numpy(), actions.reshape(-1))
        assert pairs.states.dtype == torch.int64 and len(pairs) == actions.size
        rows = np.arange(actions.shape[0]) if layout != "flat" else None
        if rows is not None:  # one group per trajectory, whole trajectories together
            assert np.array_equal(pairs.group.numpy(), np.repeat(rows, actions.shape[1]))

    check()


# Each mutation returns (states, actions, the name the message must contain).
Case = tuple[Any, Any, str]


@st.composite
def invalid_demos(draw: st.DrawFn) -> Case:
    states, actions, layout = draw(demos())
    states, actions = states.copy(), actions.copy()
    kind = draw(st.sampled_from(MUTATIONS))
    target = draw(st.sampled_from(["states", "actions"]))
    arr = states if target == "states" else actions
    n = N_STATES if target == "states" else N_ACTIONS
    # An entry that is used as a pair: not the final state of a trajectory.
    cols = arr.shape[-1] - (1 if target == "states" and layout == "trajectories" else 0)
    pos = tuple(draw(st.integers(0, m - 1)) for m in (*arr.shape[:-1], cols))
    if kind == "out of range":  # -1 is the padding of 2-D arrays: below it
        arr[pos] = draw(st.one_of(st.integers(-(2**62), -2), st.integers(n, 2**62)))
    elif kind == "padding":
        if arr.ndim == 1:  # flat pairs have no padding
            arr[pos] = -1
        else:  # a padded state whose action is not padding
            states[pos] = -1
            return states, actions, "states"
    elif kind == "fraction":
        arr = arr.astype(np.float64)
        arr[pos] += draw(st.floats(0.001, 0.999))
    elif kind == "not finite":
        arr = arr.astype(np.float64)
        arr[pos] = draw(st.sampled_from([math.nan, math.inf, -math.inf, 1e30, -1e300]))
    elif kind == "beyond int64":
        arr = arr.astype(np.uint64)
        arr[pos] = 2**63 + draw(st.integers(0, 2**63 - 1))
    elif kind == "wrong dtype":
        arr = draw(st.sampled_from([arr > 0, arr.astype(str), arr + 0j, arr.astype(object)]))
    elif kind == "ragged":  # variable-length trajectories as nested lists
        arr = [[0] * draw(st.integers(1, 3)), [0] * draw(st.integers(4, 6))]
    elif kind == "empty":
        arr = arr[..., :0] if draw(st.booleans()) else arr[:0]
        states, actions = (arr, arr.copy()) if draw(st.booleans()) else (arr, actions)
        return states, actions, "states"
    elif kind == "scalar":
        return np.int64(1), np.int64(1), "states"
    elif kind == "too many dimensions":
        return states[..., None, None], actions[..., None, None], "states"
    elif kind == "mismatched lengths":
        extra = draw(st.integers(1, 3))
        actions = np.concatenate([actions, actions[..., :1].repeat(extra, -1)], -1)
        if layout == "trajectories":
            actions = np.concatenate([actions, actions[..., :1]], -1)
        return states, actions, "states"
    elif kind == "not an array":
        arr = draw(st.sampled_from([None, "0 1 2", {"s": 1}]))
    else:  # pragma: no cover - MUTATIONS and the branches above are one list
        raise AssertionError(kind)
    if isinstance(arr, np.ndarray) and arr.dtype.kind in "iuf" and draw(st.booleans()):
        arr = torch.as_tensor(arr.astype(np.float64 if arr.dtype.kind == "f" else np.int64))
    return (arr, actions, target) if target == "states" else (states, arr, target)


MUTATIONS = [
    "out of range",
    "padding",
    "fraction",
    "not finite",
    "beyond int64",
    "wrong dtype",
    "ragged",
    "empty",
    "scalar",
    "too many dimensions",
    "mismatched lengths",
    "not an array",
]


@SCALES
def test_invalid_demonstrations_are_refused_naming_the_argument(scale: int) -> None:
    @fuzz(300, scale)
    @given(invalid_demos())
    def check(case: Case) -> None:
        states, actions, name = case
        with pytest.raises((ValueError, TypeError)) as info:
            as_pairs(states, actions, N_STATES, N_ACTIONS)
        assert_one_line(str(info.value), name)

    check()


# ---------------------------------------------------------------------------- fit_irl
MDP = random_mdp(n_states=N_STATES, n_actions=N_ACTIONS, k=2, d=3, seed=4)


def _params(model: VRModel) -> list[torch.Tensor]:
    return [p.detach().clone() for p in model.parameters()]


@SCALES
def test_fit_irl_fits_valid_demonstrations_to_finite_values(scale: int) -> None:
    @fuzz(20, scale)
    @given(demos(), st.sampled_from([0.0, 0.3]), st.sampled_from([None, 4]))
    def check(case: tuple[np.ndarray, np.ndarray, str], holdout: float, batch: Any) -> None:
        states, actions, _ = case
        model = VRModel(MDP, hidden=(4,), device="cpu")
        result = fit_irl(
            model, states, actions, steps=3, eval_every=1, holdout=holdout, batch_size=batch
        )
        assert result.history and all(math.isfinite(row["loss"]) for row in result.history)
        with torch.no_grad():
            assert bool(torch.isfinite(model.reward()).all())

    check()


@SCALES
def test_fit_irl_refuses_invalid_demonstrations_and_leaves_the_model_alone(scale: int) -> None:
    model = VRModel(MDP, hidden=(4,), device="cpu")
    before = _params(model)

    @fuzz(40, scale)
    @given(invalid_demos())
    def check(case: Case) -> None:
        states, actions, name = case
        with pytest.raises((ValueError, TypeError)) as info:
            fit_irl(model, states, actions, steps=2)
        assert_one_line(str(info.value), name)
        assert all(torch.equal(a, b) for a, b in zip(before, _params(model), strict=True))

    check()
