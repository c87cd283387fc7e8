"""Fuzzing ``TabularMDP``, ``from_dense`` and ``from_scipy`` with generated arrays.

The contract: a valid model (in any container and dtype that holds it exactly) is
accepted and gives finite values; an invalid one raises ``ValueError`` or ``TypeError``
on one line that names the argument and, for a bad entry, its index.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
import scipy.sparse as sp
import torch
from hypothesis import given
from hypothesis import strategies as st

from test_fuzz_settings import SCALES, assert_one_line, fuzz
from vrirl import TabularMDP, VRModel


@st.composite
def mdp_arrays(draw: st.DrawFn, full: bool = False) -> tuple[np.ndarray, ...]:
    """Valid ``(successors, probs, features, gamma)`` numpy arrays of a small MDP: some
    zero-probability padding, and (unless ``full``) extra feature rows (a partial model)."""
    n_states = draw(st.integers(1, 6))
    n_actions = draw(st.integers(1, 4))
    k = draw(st.integers(1, 4))
    n_rows = n_states + (0 if full else draw(st.integers(0, 3)))
    d = draw(st.integers(1, 4))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    succ = rng.integers(0, n_rows, size=(n_states, n_actions, k))
    keep = rng.random((n_states, n_actions, k)) < draw(st.floats(0.2, 1.0))
    keep[..., 0] = True  # every (s, a) has a successor
    w = rng.random((n_states, n_actions, k)) * keep + keep * 1e-3
    probs = w / w.sum(-1, keepdims=True)
    scale = draw(st.sampled_from([1e-3, 1.0, 1e3]))
    feats = rng.normal(size=(n_rows, d)) * scale
    gamma = draw(st.floats(0.0, 0.999))
    return succ, probs, feats, np.float64(gamma)


def _index_containers(succ: np.ndarray) -> list[Any]:
    """``succ`` in every container and dtype that holds its values exactly."""
    out: list[Any] = [succ, succ.astype(np.int32), succ.astype(np.uint8), succ.astype(">i8")]
    out += [succ.astype(np.uint64), succ.astype(np.float64), succ.tolist()]
    return [*out, torch.as_tensor(succ), torch.as_tensor(succ, dtype=torch.float64)]


def _float_containers(x: np.ndarray) -> list[Any]:
    return [x, x.astype(">f8"), x.tolist(), torch.as_tensor(x), torch.as_tensor(x).float()]


@st.composite
def valid_mdp_inputs(draw: st.DrawFn) -> tuple[Any, ...]:
    succ, probs, feats, gamma = draw(mdp_arrays())
    return (
        draw(st.sampled_from(_index_containers(succ))),
        draw(st.sampled_from(_float_containers(probs))),
        draw(st.sampled_from([*_float_containers(feats), feats.astype(np.float32)])),
        draw(st.sampled_from([float(gamma), gamma, np.array(gamma), torch.tensor(float(gamma))])),
        (succ, probs, feats),
    )


@SCALES
def test_valid_mdps_are_accepted_and_give_finite_values(scale: int) -> None:
    @fuzz(150, scale)
    @given(valid_mdp_inputs())
    def check(case: tuple[Any, ...]) -> None:
        succ_in, probs_in, feats_in, gamma_in, (succ, probs, feats) = case
        mdp = TabularMDP(succ_in, probs_in, feats_in, gamma_in)
        assert (mdp.n_states, mdp.n_actions, mdp.n_successors) == succ.shape
        assert (mdp.n_rows, mdp.n_features) == feats.shape
        assert mdp.successors.dtype == torch.int64 and mdp.probs.dtype == torch.float32
        live = probs > 0  # padding may be redirected to row 0; weighted entries are kept
        assert np.array_equal(mdp.successors.numpy()[live], succ[live])
        np.testing.assert_allclose(mdp.probs.numpy(), probs, rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose(mdp.to_dense().sum(-1).numpy(), 1.0, atol=1e-5)
        with torch.no_grad():
            model = VRModel(mdp, hidden=(3,), device="cpu")
            assert bool(torch.isfinite(model.q()).all() & torch.isfinite(model.reward()).all())

    check()


# Each mutation makes one thing wrong; it returns the inputs, the argument the message must
# name and, where one entry is wrong, the index it must name.
Case = tuple[tuple[Any, Any, Any, Any], str, str | None]


@st.composite
def invalid_mdp_inputs(draw: st.DrawFn) -> Case:
    succ, probs, feats, gamma = draw(mdp_arrays())
    n_states, n_actions, k = succ.shape
    n_rows, d = feats.shape
    i = (draw(st.integers(0, n_states - 1)), draw(st.integers(0, n_actions - 1)))
    i3 = (*i, draw(st.integers(0, k - 1)))
    r = (draw(st.integers(0, n_rows - 1)), draw(st.integers(0, d - 1)))
    at3, at2, at_r = str(list(i3)), str(list(i)), str(list(r))
    kind = draw(st.sampled_from(MUTATIONS))
    succ, probs, feats = succ.copy(), probs.copy(), feats.copy()
    name, index = kind.split(":")[0], None
    if kind == "successors:negative":
        succ[i3], index = -draw(st.integers(1, 2**62)), at3
    elif kind == "successors:past the rows":
        succ[i3], index = n_rows + draw(st.integers(0, 2**62)), at3
    elif kind == "successors:beyond int64":
        succ = succ.astype(np.uint64)
        succ[i3], index = 2**63 + draw(st.integers(0, 2**63 - 1)), at3
    elif kind == "successors:fraction":
        succ = succ.astype(np.float64)
        succ[i3] += draw(st.floats(0.001, 0.999))
        index = at3
    elif kind == "successors:not finite":
        succ = succ.astype(np.float64)
        succ[i3], index = draw(st.sampled_from([math.nan, math.inf, -math.inf, 1e30])), at3
    elif kind == "successors:wrong dtype":
        succ = draw(st.sampled_from([succ > 0, succ.astype(str), succ.astype(complex)]))
    elif kind == "successors:ragged":
        succ = [[[0]], [[0], [1]]]
    elif kind == "successors:wrong ndim":
        succ = draw(st.sampled_from([succ.reshape(-1), succ[..., None], succ[0, 0, 0]]))
    elif kind == "successors:empty":
        cut = draw(st.sampled_from([np.s_[:0], np.s_[:, :0], np.s_[:, :, :0]]))
        succ, probs = succ[cut], probs[cut]
    elif kind == "probs:negative":
        probs[i3], index = -draw(st.floats(1e-3, 10.0)), at3
    elif kind == "probs:not finite":
        probs[i3], index = draw(st.sampled_from([math.nan, math.inf, -math.inf])), at3
    elif kind == "probs:overflows float32":
        probs[i3], index = draw(st.floats(1e39, 1e300)), at3
    elif kind == "probs:sum is not 1":
        f = draw(st.one_of(st.floats(0.0, 0.999), st.floats(1.001, 10.0)))
        probs[i] *= f
        index = at2
    elif kind == "probs:shape":
        probs = probs[..., :-1] if k > 1 else np.concatenate([probs, probs * 0], -1)
    elif kind == "probs:wrong dtype":
        probs = draw(st.sampled_from([probs.astype(str), probs.astype(complex)]))
    elif kind == "features:not finite":
        feats[r], index = draw(st.sampled_from([math.nan, math.inf, -math.inf])), at_r
    elif kind == "features:overflows float32":
        feats[r], index = draw(st.floats(1e39, 1e300)) * draw(st.sampled_from([1, -1])), at_r
    elif kind == "features:fewer rows than states":
        feats = feats[: n_states - 1]
    elif kind == "features:no columns":
        feats = feats[:, :0]
    elif kind == "features:wrong ndim":
        feats = feats[None]
    elif kind == "features:wrong dtype":
        feats = feats.astype(str)
    elif kind == "gamma:bad value":
        gamma = draw(st.sampled_from(BAD_GAMMAS))
    else:  # pragma: no cover - MUTATIONS and the branches above are one list
        raise AssertionError(kind)
    if draw(st.booleans()) and isinstance(succ, np.ndarray) and succ.dtype.kind in "iuf":
        succ = torch.as_tensor(succ)  # the same data as a tensor
    return (succ, probs, feats, gamma), name, index


MUTATIONS = [
    "successors:negative",
    "successors:past the rows",
    "successors:beyond int64",
    "successors:fraction",
    "successors:not finite",
    "successors:wrong dtype",
    "successors:ragged",
    "successors:wrong ndim",
    "successors:empty",
    "probs:negative",
    "probs:not finite",
    "probs:overflows float32",
    "probs:sum is not 1",
    "probs:shape",
    "probs:wrong dtype",
    "features:not finite",
    "features:overflows float32",
    "features:fewer rows than states",
    "features:no columns",
    "features:wrong ndim",
    "features:wrong dtype",
    "gamma:bad value",
]
BAD_GAMMAS = [1.0, -0.1, math.nan, math.inf, None, "0.9", True, np.array([0.5, 0.5]), 0.5j, [0.9]]


@SCALES
def test_invalid_mdps_are_refused_naming_argument_and_index(scale: int) -> None:
    @fuzz(300, scale)
    @given(invalid_mdp_inputs())
    def check(case: Case) -> None:
        (succ, probs, feats, gamma), name, index = case
        with pytest.raises((ValueError, TypeError)) as info:
            TabularMDP(succ, probs, feats, gamma)
        message = str(info.value)
        # A uint64 beyond int64 in a tensor has already wrapped: only numpy keeps the value.
        wrapped = isinstance(succ, torch.Tensor) and "int64" in str(case[0][0].dtype)
        assert_one_line(message, name, *([index] if index and not wrapped else []))

    check()


# ----------------------------------------------------------------------------- from_dense
@st.composite
def dense_model(draw: st.DrawFn) -> tuple[np.ndarray, np.ndarray, float]:
    succ, probs, feats, gamma = draw(mdp_arrays(full=True))
    dense = TabularMDP(succ, probs, feats, gamma).to_dense().numpy()
    return dense, feats, float(gamma)


@SCALES
def test_from_dense_round_trips_valid_arrays(scale: int) -> None:
    @fuzz(60, scale)
    @given(dense_model(), st.sampled_from(["numpy", "tensor", "list"]))
    def check(case: tuple[np.ndarray, np.ndarray, float], container: str) -> None:
        dense, feats, gamma = case
        given_dense = {"numpy": dense, "tensor": torch.as_tensor(dense), "list": dense.tolist()}
        mdp = TabularMDP.from_dense(given_dense[container], feats, gamma)
        np.testing.assert_allclose(mdp.to_dense().numpy(), dense, atol=1e-6)

    check()


@st.composite
def invalid_dense(draw: st.DrawFn) -> tuple[Any, np.ndarray, str | None]:
    dense, feats, _ = draw(dense_model())
    n_states, n_actions, _ = dense.shape
    i = (draw(st.integers(0, n_states - 1)), draw(st.integers(0, n_actions - 1)))
    i3 = (*i, draw(st.integers(0, n_states - 1)))
    kind = draw(
        st.sampled_from(
            ["negative", "not finite", "sum", "not square", "ndim", "empty", "dtype", "ragged"]
        )
    )
    dense = dense.copy()
    if kind == "negative":
        dense[i3] = -draw(st.floats(1e-3, 10.0))
        return dense, feats, str(list(i3))
    if kind == "not finite":
        dense[i3] = draw(st.sampled_from([math.nan, math.inf, -math.inf]))
        return dense, feats, str(list(i3))
    if kind == "sum":
        dense[i] *= draw(st.one_of(st.floats(0.0, 0.999), st.floats(1.001, 10.0)))
        return dense, feats, str(list(i))
    if kind == "not square":
        return dense[:, :, :-1], feats, None
    if kind == "ndim":
        return draw(st.sampled_from([dense[0], dense[None], dense.reshape(-1)])), feats, None
    if kind == "empty":
        return draw(st.sampled_from([dense[:0, :, :0], dense[:, :0]])), feats, None
    if kind == "dtype":
        return draw(st.sampled_from([dense.astype(str), dense + 0j])), feats, None
    return [[[1.0]], [[1.0], [0.0]]], feats, None


@SCALES
def test_from_dense_refuses_invalid_arrays_naming_the_entry(scale: int) -> None:
    @fuzz(100, scale)
    @given(invalid_dense())
    def check(case: tuple[Any, np.ndarray, str | None]) -> None:
        dense, feats, index = case
        with pytest.raises((ValueError, TypeError)) as info:
            TabularMDP.from_dense(dense, feats, 0.9)
        assert_one_line(str(info.value), "transitions", *([index] if index else []))

    check()


# ----------------------------------------------------------------------------- from_scipy
def _as_format(m: np.ndarray, fmt: str, rng: np.random.Generator) -> Any:
    """One action's ``[S, S]`` matrix ``m`` in the storage format ``fmt``."""
    if fmt == "dense":
        return m
    if fmt == "coo-duplicates":  # each entry split in two: scipy sums duplicates
        rows, cols = np.nonzero(m)
        part = m[rows, cols] * rng.random(rows.size)
        data = np.concatenate([part, m[rows, cols] - part])
        return sp.coo_matrix((data, (np.tile(rows, 2), np.tile(cols, 2))), shape=m.shape)
    if fmt == "csr-explicit-zeros":  # every entry stored: from_scipy drops zeros from its copy
        out = sp.csr_matrix(np.ones_like(m))
        out.data[:] = m.reshape(-1)
        return out
    convert = {"csr": sp.csr_matrix, "csc": sp.csc_matrix, "lil": sp.lil_matrix}
    return convert.get(fmt, sp.csr_array)(m)


SPARSE_FORMATS = ["dense", "csr", "csc", "lil", "array", "coo-duplicates", "csr-explicit-zeros"]


def _snapshot(m: Any) -> Any:
    """Everything of ``m`` that a converter could modify in place."""
    if sp.issparse(m):
        parts = [getattr(m, a, None) for a in ("data", "indices", "indptr", "row", "col")]
        return m.format, m.shape, [None if p is None else np.array(p, copy=True) for p in parts]
    return np.array(m, copy=True)


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, np.ndarray):
        return np.array_equal(a, b)
    if a[:2] != b[:2]:
        return False
    return all(
        (x is None and y is None) or (x is not None and y is not None and np.array_equal(x, y))
        for x, y in zip(a[2], b[2], strict=True)
    )


@SCALES
def test_from_scipy_round_trips_valid_matrices_and_leaves_them_unchanged(scale: int) -> None:
    @fuzz(60, scale)
    @given(dense_model(), st.lists(st.sampled_from(SPARSE_FORMATS), min_size=4, max_size=4))
    def check(case: tuple[np.ndarray, np.ndarray, float], formats: list[str]) -> None:
        dense, feats, gamma = case
        rng = np.random.default_rng(0)
        mats = [_as_format(dense[:, a], formats[a % 4], rng) for a in range(dense.shape[1])]
        before = [_snapshot(m) for m in mats]
        mdp = TabularMDP.from_scipy(mats, feats, gamma)
        np.testing.assert_allclose(mdp.to_dense().numpy(), dense, atol=1e-6)
        assert all(_same(b, _snapshot(m)) for b, m in zip(before, mats, strict=True))

    check()


@st.composite
def invalid_sparse(draw: st.DrawFn) -> tuple[Any, np.ndarray, str, str | None]:
    dense, feats, _ = draw(dense_model())
    n_states, n_actions, _ = dense.shape
    a = draw(st.integers(0, n_actions - 1))
    s, t = draw(st.integers(0, n_states - 1)), draw(st.integers(0, n_states - 1))
    mats: list[Any] = [sp.csr_matrix(dense[:, b]) for b in range(n_actions)]
    kind = draw(
        st.sampled_from(
            ["negative", "not finite", "sum", "shape", "ndim", "dtype", "none", "single", "int"]
        )
    )
    m = dense[:, a].copy()
    if kind in ("negative", "not finite"):
        m[s, t] = -draw(st.floats(1e-3, 10.0)) if kind == "negative" else math.nan
        mats[a] = sp.csr_matrix(m)
        return mats, feats, "transitions", f"transitions[{a}][{s}, {t}]"
    if kind == "sum":
        m[s] *= draw(st.one_of(st.floats(0.0, 0.999), st.floats(1.001, 10.0)))
        mats[a] = sp.csr_matrix(m)
        return mats, feats, "transitions", f"transitions[{a}] row {s}"
    if kind == "shape":
        mats[a] = sp.csr_matrix(np.zeros((n_states + 1, n_states)))
        return mats, feats, f"transitions[{a}]", None
    if kind == "ndim":
        mats[a] = m.reshape(-1) if draw(st.booleans()) else m[None]
        return mats, feats, f"transitions[{a}]", None
    if kind == "dtype":
        mats[a] = draw(st.sampled_from([m.astype(str), m + 0j, None]))
        return mats, feats, f"transitions[{a}]", None
    if kind == "none":
        return [], feats, "transitions", None
    if kind == "single":
        return mats[0], feats, "transitions", None
    return 5, feats, "transitions", None


@SCALES
def test_from_scipy_refuses_invalid_matrices_naming_the_entry(scale: int) -> None:
    @fuzz(100, scale)
    @given(invalid_sparse())
    def check(case: tuple[Any, np.ndarray, str, str | None]) -> None:
        mats, feats, name, where = case
        with pytest.raises((ValueError, TypeError)) as info:
            TabularMDP.from_scipy(mats, feats, 0.9)
        assert_one_line(str(info.value), name, *([where] if where else []))

    check()
