"""Property-based tests: invariants of the VR model, the metrics and ``fit_rl`` on random
tabular MDPs, each checked against a float64 numpy reference written here on the dense
``P [S, A, S]`` of the model's stored (float32) probabilities.

The equations are the seed's (``vrirl.vr``, ``vrirl.equations``): with the reward received
on arrival and ``T`` the terminal mask,

    Q*(s, a) = sum_s' P(s'|s, a) f(s')          (eq. 6)
    V*(s)    = (1 - T(s)) max_a Q*(s, a)         (eq. 7)
    r(s)     = f(s) - gamma V*(s)                (eq. 8)

EPIC is Gleave et al. 2021 (Definition 4.1, the canonical shaping, and their eq. 2, the
Pearson distance). Every test runs a fixed, derandomized sample (``-m slow``: 20 times as
many examples, as the fuzz tests' ``SCALES``).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
import pytest
import torch
from hypothesis import assume, given
from hypothesis import strategies as st

from conftest import dense_reward
from test_fuzz_settings import SCALES, fuzz
from vrirl import TabularMDP, VRModel, expected_value_difference, fit_rl, value_iteration
from vrirl.fit.reward_scale import RewardScale
from vrirl.metrics import TransitionReward, epic, pearson, shaped, spearman

pytestmark = pytest.mark.usefixtures("one_thread")


# ------------------------------------------------------------------------- strategies
@dataclasses.dataclass
class Case:
    """A random MDP, the generator that made it (for the test's own random draws), and its
    dense float64 transition tensor and terminal mask."""

    mdp: TabularMDP
    rng: np.random.Generator
    p: np.ndarray  # [S, A, N] dense P(s'|s, a) of the stored float32 probabilities
    ends: np.ndarray  # bool [S]: T(s), all False without a mask


@st.composite
def mdps(
    draw: st.DrawFn,
    min_states: int = 1,
    terminal: str = "maybe",
    extra_rows: bool = False,
) -> Case:
    """A random MDP: S <= 12 states, A <= 4 actions, K <= 4 successor slots (some padding
    of probability 0, duplicated successors), features of random scale, gamma in
    [0, 0.95]; ``terminal`` "never" (no mask), "maybe" or "always" (a mask with at least
    one terminal state); ``extra_rows``: perhaps a partial model (feature rows past S)."""
    n_states = draw(st.integers(min_states, 12))
    n_actions = draw(st.integers(1, 4))
    k = draw(st.integers(1, 4))
    n_rows = n_states + (draw(st.integers(0, 3)) if extra_rows else 0)
    d = draw(st.integers(1, 4))
    gamma = draw(st.floats(0.0, 0.95))
    with_mask = terminal == "always" or (terminal == "maybe" and draw(st.booleans()))
    feature_scale = draw(st.sampled_from([1e-2, 1.0, 1e2]))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    succ = rng.integers(0, n_rows, size=(n_states, n_actions, k))
    keep = rng.random((n_states, n_actions, k)) < 0.7
    keep[..., 0] = True  # every (s, a) has a successor
    w = (rng.random((n_states, n_actions, k)) + 1e-3) * keep
    probs = w / w.sum(-1, keepdims=True)
    feats = rng.normal(size=(n_rows, d)) * feature_scale
    mask = None
    if with_mask:
        mask = rng.random(n_states) < 0.3
        mask[rng.integers(n_states)] = True
    mdp = TabularMDP(succ, probs, feats, gamma, terminal=mask)
    return Case(mdp, rng, _dense_p(mdp), _ends(mdp))


def _dense_p(mdp: TabularMDP) -> np.ndarray:
    """``P [S, A, N]`` (float64) from the stored successor table and float32 probabilities."""
    succ = mdp.successors.numpy()
    probs = mdp.probs.double().numpy()
    n_s, n_a, k = succ.shape
    p = np.zeros((n_s, n_a, mdp.n_rows))
    s_idx = np.broadcast_to(np.arange(n_s)[:, None, None], (n_s, n_a, k))
    a_idx = np.broadcast_to(np.arange(n_a)[None, :, None], (n_s, n_a, k))
    np.add.at(p, (s_idx, a_idx, succ), probs)
    return p


def _ends(mdp: TabularMDP) -> np.ndarray:
    if mdp.terminal is None:
        return np.zeros(mdp.n_states, dtype=bool)
    return mdp.terminal.numpy().astype(bool)


# ------------------------------------------------------------------ numpy references
def _vi_ref(p: np.ndarray, r: np.ndarray, gamma: float, ends: np.ndarray):
    """Value iteration to float64 convergence: ``Q = P (r + gamma (1 - T) V)`` (eqs. 6-7
    with ``f = r + gamma (1 - T) V``), ``V = (1 - T) max_a Q``. Returns ``(V, Q)``."""
    v = np.zeros(len(r))
    for _ in range(20_000):
        q = p @ (r + gamma * np.where(ends, 0.0, v))
        v_new = np.where(ends, 0.0, q.max(-1))
        done = np.abs(v_new - v).max() <= 1e-15 * max(1.0, np.abs(v_new).max())
        v = v_new
        if done:
            break
    return v, p @ (r + gamma * np.where(ends, 0.0, v))


def _policy_value_ref(p, r, gamma, ends, actions) -> np.ndarray:
    """``V^pi`` of deterministic ``actions [S]`` by a linear solve:
    ``V = (1 - T) P_pi (r + gamma V)``."""
    n = len(r)
    p_pi = p[np.arange(n), actions] * np.where(ends, 0.0, 1.0)[:, None]
    return np.linalg.solve(np.eye(n) - gamma * p_pi, p_pi @ r)


def _evd_ref(p, r_true, r_rec, gamma, ends) -> float:
    """EVD: mean over the states where an episode can start (the non-terminal ones; all
    without terminal states) of ``V*`` minus the value (under the true reward) of the
    recovered reward's greedy policy (first of tied actions, as ``argmax``); 0 where every
    state is terminal."""
    v_opt, _ = _vi_ref(p, r_true, gamma, ends)
    _, q_rec = _vi_ref(p, r_rec, gamma, ends)
    v_pi = _policy_value_ref(p, r_true, gamma, ends, q_rec.argmax(-1))
    starts = ~np.asarray(ends, dtype=bool)
    return float((v_opt - v_pi)[starts].mean()) if starts.any() else 0.0


def _canonical_ref(dense: np.ndarray, gamma: float, ends: np.ndarray) -> np.ndarray:
    """Definition 4.1 with uniform ``D_S, D_A`` on a dense ``R [S, A, S]``, in the form
    that keeps an episodic problem's shaping ``gamma (1 - T(s')) Phi(s') - Phi(s)``:
    ``C = R + gamma (1 - T(s')) Phi(s') - Phi(s)`` with ``Phi = m - k``,
    ``m(s) = E_{A, S'} R(s, A, S')`` and
    ``k = -gamma E_S[(1 - T) m] / (1 - gamma E_S[1 - T])`` (without terminal states this
    is ``R + gamma m(s') - m(s) - gamma E m``)."""
    m = dense.mean(axis=(1, 2))
    going_on = np.where(ends, 0.0, 1.0)
    k = -gamma * (going_on * m).mean() / (1.0 - gamma * going_on.mean())
    phi = m - k
    return dense + gamma * (going_on * phi)[None, None, :] - phi[:, None, None]


def _epic_ref(dense1, dense2, case: Case) -> tuple[float, float]:
    """EPIC (their eq. 2) over the coverage ``D(s, a, s') = D_S(s) D_A(a) P(s'|s, a)``
    (uniform ``D_S, D_A``) in float64: ``(distance, smallest relative spread)``, the
    spread being each canonical reward's coverage std over its reward's largest
    ``|R - R[0, 0, 0]|`` (0: equivalent to a constant, where EPIC is undefined)."""
    gamma = case.mdp.gamma
    w = case.p / case.p.sum()
    c1 = _canonical_ref(dense1, gamma, case.ends)
    c2 = _canonical_ref(dense2, gamma, case.ends)
    c1, c2 = c1 - (w * c1).sum(), c2 - (w * c2).sum()
    var1, var2, cov = (w * c1 * c1).sum(), (w * c2 * c2).sum(), (w * c1 * c2).sum()
    spreads = [
        math.sqrt(var) / max(np.abs(d - d.flat[0]).max(), 1e-300)
        for var, d in ((var1, dense1), (var2, dense2))
    ]
    rho = np.clip(cov / math.sqrt(var1 * var2), -1.0, 1.0) if min(var1, var2) > 0 else np.nan
    return float(np.sqrt((1.0 - rho) / 2.0)), min(spreads)


# --------------------------------------------------------------------- reward helpers
FORMS = ("arrival", "action", "transition", "dense")


def _random_reward(rng: np.random.Generator, form: str, n_s: int, n_a: int) -> Any:
    """A random reward in one of EPIC's accepted forms."""
    if form == "arrival":
        return rng.normal(size=n_s)
    if form == "action":
        return rng.normal(size=(n_s, n_a))
    if form == "dense":
        return rng.normal(size=(n_s, n_a, n_s))
    parts = [rng.normal(size=n_s), rng.normal(size=(n_s, n_a)), rng.normal(size=n_s)]
    parts[rng.integers(3)] = None  # one part absent
    return TransitionReward(*parts)


def _affine(reward: Any, scale: float, offset: float = 0.0) -> Any:
    """``scale R + offset`` in ``R``'s own form (a ``TransitionReward``'s offset goes on
    its first present part)."""
    if isinstance(reward, TransitionReward):
        parts = [None if x is None else np.asarray(x, np.float64) * scale for x in
                 (reward.departure, reward.action, reward.arrival)]  # fmt: skip
        first = next(i for i, x in enumerate(parts) if x is not None)
        parts[first] = parts[first] + offset
        return TransitionReward(*parts)
    return np.asarray(reward, dtype=np.float64) * scale + offset


def _close_or_both_nan(a: float, b: float, tol: float) -> bool:
    return (math.isnan(a) and math.isnan(b)) or abs(a - b) <= tol


# ------------------------------------------------------------------------ 1. VRModel
@st.composite
def vr_models(draw: st.DrawFn) -> tuple[Case, VRModel]:
    """A random (perhaps partial, perhaps episodic) MDP and a VR model on it with random
    parameters: seed, widths, nonlinearity and output scale."""
    case = draw(mdps(extra_rows=True))
    model = VRModel(
        case.mdp,
        hidden=draw(st.sampled_from([(), (4,), (8, 8)])),
        activation=draw(st.sampled_from(["tanh", "relu", "elu", "gelu", "silu"])),
        device="cpu",
        seed=draw(st.integers(0, 2**31 - 1)),
        out_scale=draw(st.sampled_from([0.1, 1.0, 10.0])),
    )
    return case, model


@SCALES
def test_vr_reward_is_f_minus_gamma_max_expected_f(scale: int) -> None:
    """Eq. 8 with eqs. 6-7: ``model.reward() = f - gamma (1 - T) max_a P f`` and
    ``model.q() = P f``, ``model.value() = (1 - T) max_a P f``, against a dense float64
    reference, for every parameter value (``r = f`` on terminal states)."""

    @fuzz(30, scale, deadline=None)
    @given(vr_models())
    def check(drawn: tuple[Case, VRModel]) -> None:
        case, model = drawn
        with torch.no_grad():
            f = model.f().double().numpy()  # [N]: every feature row
            q, v, r = model.q(), model.value(), model.reward()
        assert f.shape == (case.mdp.n_rows,)
        q_ref = case.p @ f  # eq. 6
        v_ref = np.where(case.ends, 0.0, q_ref.max(-1))  # eq. 7
        r_ref = f[: case.mdp.n_states] - case.mdp.gamma * v_ref  # eq. 8
        atol = 1e-6 * max(np.abs(f).max(), 1e-30)  # float32 round-off of eq. 6's sums
        np.testing.assert_allclose(q.double().numpy(), q_ref, rtol=1e-6, atol=atol)
        np.testing.assert_allclose(v.double().numpy(), v_ref, rtol=1e-6, atol=atol)
        np.testing.assert_allclose(r.double().numpy(), r_ref, rtol=1e-6, atol=atol)

    check()


@SCALES
def test_value_iteration_on_the_vr_reward_recovers_the_model_q(scale: int) -> None:
    """The Bellman optimality equation holds by construction (eqs. 6-8): value iteration
    on ``r = model.reward()`` (eq. 8) returns ``Q* = model.q()`` (eq. 6) and
    ``V* = model.value()`` (eq. 7) to float32 tolerance, terminal states included."""

    @fuzz(30, scale, deadline=None)
    @given(vr_models())
    def check(drawn: tuple[Case, VRModel]) -> None:
        case, model = drawn
        assume(case.mdp.n_rows == case.mdp.n_states)  # value iteration needs a full model
        with torch.no_grad():
            q, v, r = model.q().double(), model.value().double(), model.reward()
            f = model.f().double()
        v_vi, q_vi = value_iteration(case.mdp, reward=r)
        # float32 round-off of r, amplified by at most 1 / (1 - gamma) <= 20.
        atol = 1e-6 / (1.0 - case.mdp.gamma) * max(float(f.abs().max()), 1e-30)
        torch.testing.assert_close(q_vi, q, rtol=1e-5, atol=atol)
        torch.testing.assert_close(v_vi, v, rtol=1e-5, atol=atol)
        # The float64 reference solves the same equation for the same reward, to the
        # solver's documented accuracy (its last sweep's change, 1e-10, times
        # gamma / (1 - gamma)).
        v_ref, q_ref = _vi_ref(case.p, r.double().numpy(), case.mdp.gamma, case.ends)
        vi_tol = 2e-10 / (1.0 - case.mdp.gamma) + 1e-12 * atol
        np.testing.assert_allclose(q_vi.numpy(), q_ref, rtol=1e-12, atol=vi_tol)
        np.testing.assert_allclose(v_vi.numpy(), v_ref, rtol=1e-12, atol=vi_tol)

    check()


# --------------------------------------------------------------------------- 2. EPIC
@SCALES
def test_epic_is_zero_for_a_shaped_and_scaled_reward(scale: int) -> None:
    """EPIC (Gleave et al. Definition 4.1, eq. 2) is 0 between ``R`` and
    ``c (R + gamma (1 - T(s')) Phi(s') - Phi(s))`` for a random potential ``Phi`` and
    ``c > 0``, built densely here and by ``shaped``, on models with and without terminal
    states; the two constructions agree."""

    @fuzz(30, scale, deadline=None)
    @given(
        mdps(min_states=2),
        st.sampled_from(FORMS),
        st.floats(1e-3, 1e3),
        st.sampled_from([1e-2, 1.0, 1e2]),
    )
    def check(case: Case, form: str, c: float, phi_scale: float) -> None:
        mdp, rng = case.mdp, case.rng
        n_s, n_a, gamma = mdp.n_states, mdp.n_actions, mdp.gamma
        r = _random_reward(rng, form, n_s, n_a)
        phi = rng.normal(size=n_s) * phi_scale
        dense = dense_reward(r, n_s, n_a)
        phi_next = np.where(case.ends, 0.0, phi)
        by_hand = c * (dense + gamma * phi_next[None, None, :] - phi[:, None, None])
        _, spread = _epic_ref(dense, by_hand, case)
        assume(spread > 1e-6)  # EPIC is undefined for a reward equivalent to a constant
        by_lib = _affine(shaped(r, phi, gamma, terminal=mdp.terminal), c)
        if isinstance(by_lib, torch.Tensor):
            by_lib = by_lib.numpy()
        np.testing.assert_allclose(
            dense_reward(by_lib, n_s, n_a), by_hand, rtol=1e-12, atol=1e-12 * np.abs(by_hand).max()
        )
        for other in (by_hand, by_lib):
            assert epic(r, other, mdp) == pytest.approx(0.0, abs=1e-6)
            assert epic(other, r, mdp) == pytest.approx(0.0, abs=1e-6)

    check()


@SCALES
def test_epic_is_symmetric_bounded_and_matches_the_reference(scale: int) -> None:
    """EPIC (Gleave et al. eq. 2 on Definition 4.1's canonical rewards) of two random
    rewards lies in ``[0, 1]``, is symmetric, and equals the dense float64 reference."""

    @fuzz(30, scale, deadline=None)
    @given(mdps(min_states=2), st.sampled_from(FORMS), st.sampled_from(FORMS))
    def check(case: Case, form1: str, form2: str) -> None:
        mdp, rng = case.mdp, case.rng
        n_s, n_a = mdp.n_states, mdp.n_actions
        r1 = _random_reward(rng, form1, n_s, n_a)
        # Sometimes a reward correlated with the first, to reach distances near 0.
        r2 = _random_reward(rng, form2, n_s, n_a)
        if rng.random() < 0.3:
            r2 = dense_reward(r1, n_s, n_a) + 0.1 * dense_reward(r2, n_s, n_a)
        ref, spread = _epic_ref(dense_reward(r1, n_s, n_a), dense_reward(r2, n_s, n_a), case)
        assume(spread > 1e-6)
        d12, d21 = epic(r1, r2, mdp), epic(r2, r1, mdp)
        assert 0.0 <= d12 <= 1.0
        # The distance is sqrt((1 - rho) / 2): near 0 it is the square root of round-off,
        # so its square is what agrees to float64 precision.
        assert d12**2 == pytest.approx(d21**2, abs=1e-12)
        assert d12**2 == pytest.approx(ref**2, abs=1e-12)

    check()


@SCALES
def test_epic_is_unchanged_by_a_constant_offset(scale: int) -> None:
    """Without terminal states a constant is a potential shaping (``Phi = -b / (1 -
    gamma)``), so EPIC (Gleave et al. Definition 4.1, eq. 2) is unchanged when ``b`` is
    added to either reward."""

    @fuzz(30, scale, deadline=None)
    @given(
        mdps(min_states=2, terminal="never"),
        st.sampled_from(FORMS),
        st.sampled_from(FORMS),
        st.floats(-1e3, 1e3),
    )
    def check(case: Case, form1: str, form2: str, b: float) -> None:
        mdp, rng = case.mdp, case.rng
        n_s, n_a = mdp.n_states, mdp.n_actions
        r1 = _random_reward(rng, form1, n_s, n_a)
        r2 = _random_reward(rng, form2, n_s, n_a)
        ref, spread = _epic_ref(dense_reward(r1, n_s, n_a), dense_reward(r2, n_s, n_a), case)
        assume(spread > 1e-6)
        d = epic(r1, r2, mdp)
        assert d**2 == pytest.approx(ref**2, abs=1e-12)
        for shifted in (epic(_affine(r1, 1.0, b), r2, mdp), epic(r1, _affine(r2, 1.0, b), mdp)):
            assert shifted**2 == pytest.approx(d**2, abs=1e-9)

    check()


# ---------------------------------------------------------------------------- 3. EVD
@st.composite
def evd_cases(draw: st.DrawFn, terminal: str = "maybe") -> tuple[Case, np.ndarray, np.ndarray]:
    """A random MDP, a true reward, and a recovered one: noise, or the true reward with
    some noise (to reach optimal and near-optimal policies)."""
    case = draw(mdps(terminal=terminal))
    rng, n = case.rng, case.mdp.n_states
    r_true = rng.normal(size=n)
    weight = draw(st.sampled_from([0.0, 0.5, 1.0]))
    noise = draw(st.sampled_from([0.0, 0.1, 1.0]))
    r_rec = weight * r_true + noise * rng.normal(size=n)
    return case, r_true, r_rec


@SCALES
def test_evd_is_nonnegative_and_matches_the_reference(scale: int) -> None:
    """EVD, ``V*(s) - V^pi(s)`` averaged over the non-terminal states, with ``V*`` of
    eq. 7 under the true reward and ``pi`` greedy in the recovered reward's Q* (eq. 6),
    is ``>= 0`` (to 1e-9) and equals
    the dense float64 reference (value iteration and a linear solve of ``V^pi``)."""

    @fuzz(25, scale, deadline=None)
    @given(evd_cases())
    def check(drawn: tuple[Case, np.ndarray, np.ndarray]) -> None:
        case, r_true, r_rec = drawn
        evd = expected_value_difference(case.mdp, r_true, r_rec)
        assert evd >= -1e-9
        ref = _evd_ref(case.p, r_true, r_rec, case.mdp.gamma, case.ends)
        # The stored float32 rows sum to 1 only within about 1e-7: a recovered Q that ties
        # in exact arithmetic (a constant recovered reward) may rank its actions by that
        # round-off, worth up to about 1e-7 max |r| / (1 - gamma) in value.
        atol = 1e-6 * np.abs(r_true).max() / (1.0 - case.mdp.gamma)
        assert evd == pytest.approx(ref, rel=1e-6, abs=atol)

    check()


@SCALES
def test_evd_is_zero_for_the_true_reward(scale: int) -> None:
    """EVD is 0 when the recovered reward is the true one: its greedy policy is optimal
    (eq. 7's max), with and without terminal states."""

    @fuzz(25, scale, deadline=None)
    @given(evd_cases())
    def check(drawn: tuple[Case, np.ndarray, np.ndarray]) -> None:
        case, r_true, _ = drawn
        assert expected_value_difference(case.mdp, r_true, r_true) == pytest.approx(0, abs=1e-9)

    check()


@SCALES
def test_evd_is_invariant_to_positive_scale_and_shift_of_the_recovered_reward(
    scale: int,
) -> None:
    """The recovered reward's greedy policy under eqs. 6-7 is unchanged by ``c r + b``
    (``c > 0``; a constant ``b`` only without terminal states: it moves every Q* by
    ``b / (1 - gamma)``), so EVD is unchanged (rel 1e-6)."""

    @fuzz(25, scale, deadline=None)
    @given(evd_cases(terminal="never"), st.floats(1e-3, 1e3), st.floats(-1e3, 1e3))
    def check(drawn: tuple[Case, np.ndarray, np.ndarray], c: float, b: float) -> None:
        case, r_true, r_rec = drawn
        base = expected_value_difference(case.mdp, r_true, r_rec)
        for other in (c * r_rec, r_rec + b, c * r_rec + b):
            got = expected_value_difference(case.mdp, r_true, other)
            assert got == pytest.approx(base, rel=1e-6, abs=1e-9)

    check()


@SCALES
def test_evd_is_invariant_to_a_shift_of_the_true_reward(scale: int) -> None:
    """Without terminal states a constant ``b`` added to the true reward moves ``V*`` and
    every ``V^pi`` (eq. 7's values) by ``b / (1 - gamma)``, so EVD is unchanged (rel
    1e-6)."""

    @fuzz(25, scale, deadline=None)
    @given(evd_cases(terminal="never"), st.floats(-1e3, 1e3))
    def check(drawn: tuple[Case, np.ndarray, np.ndarray], b: float) -> None:
        case, r_true, r_rec = drawn
        base = expected_value_difference(case.mdp, r_true, r_rec)
        got = expected_value_difference(case.mdp, r_true + b, r_rec)
        assert got == pytest.approx(base, rel=1e-6, abs=1e-9)

    check()


# ---------------------------------------------------------------- 4. Pearson, Spearman
@st.composite
def paired_vectors(draw: st.DrawFn) -> tuple[np.ndarray, np.ndarray]:
    """Two random vectors of 2-40 entries, continuous or integer-valued (ties)."""
    n = draw(st.integers(2, 40))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))

    def one() -> np.ndarray:
        if draw(st.booleans()):
            return rng.integers(-3, 4, size=n).astype(np.float64)
        return rng.normal(size=n)

    x = one()
    y = one() + draw(st.sampled_from([0.0, 1.0])) * x  # sometimes correlated
    return x, y


def _pearson_ref(x: np.ndarray, y: np.ndarray) -> float:
    if np.ptp(x) == 0 or np.ptp(y) == 0:
        return math.nan
    return float(np.corrcoef(x, y)[0, 1])


def _ranks_ref(x: np.ndarray) -> np.ndarray:
    """Average ranks 1..n: ``#{x_j < x_i} + (#{x_j = x_i} + 1) / 2``."""
    less = (x[None, :] < x[:, None]).sum(1)
    equal = (x[None, :] == x[:, None]).sum(1)
    return less + (equal + 1) / 2.0


INCREASING = {
    "exp": np.exp,
    "cube": lambda x: x**3 + x,
    "arctan": np.arctan,
    "affine": lambda x: 3.0 * x - 7.0,
}


@SCALES
def test_pearson_is_invariant_to_positive_affine_maps(scale: int) -> None:
    """Pearson's r (the shift- and scale-free comparison of eq. 8's rewards, identifiable
    only up to ``c r + b``) is unchanged by ``a x + b``, ``c y + d`` with ``a, c > 0``,
    equals ``np.corrcoef``, and is nan for a constant side; so is Spearman's."""

    @fuzz(30, scale, deadline=None)
    @given(
        paired_vectors(),
        st.floats(1e-3, 1e3),
        st.floats(-1e3, 1e3),
        st.floats(1e-3, 1e3),
        st.floats(-1e3, 1e3),
    )
    def check(xy: tuple[np.ndarray, np.ndarray], a: float, b: float, c: float, d: float):
        x, y = xy
        base = pearson(x, y)
        assert _close_or_both_nan(base, _pearson_ref(x, y), 1e-12)
        assert _close_or_both_nan(pearson(a * x + b, c * y + d), base, 1e-9)
        assert _close_or_both_nan(pearson(y, x), base, 1e-12)
        rank = spearman(x, y)
        assert _close_or_both_nan(spearman(a * x + b, c * y + d), rank, 1e-12)

    check()


@SCALES
def test_spearman_is_invariant_to_strictly_increasing_maps(scale: int) -> None:
    """Spearman's rank correlation depends only on the order (ties at average ranks):
    unchanged by strictly increasing maps of either side, equal to Pearson's r of the
    reference average ranks."""

    @fuzz(30, scale, deadline=None)
    @given(
        paired_vectors(), st.sampled_from(sorted(INCREASING)), st.sampled_from(sorted(INCREASING))
    )
    def check(xy: tuple[np.ndarray, np.ndarray], g: str, h: str) -> None:
        x, y = xy
        gx, hy = INCREASING[g](x), INCREASING[h](y)
        assert np.array_equal(_ranks_ref(gx), _ranks_ref(x))  # the maps keep the order
        assert np.array_equal(_ranks_ref(hy), _ranks_ref(y))
        base = spearman(x, y)
        assert _close_or_both_nan(base, _pearson_ref(_ranks_ref(x), _ranks_ref(y)), 1e-12)
        assert _close_or_both_nan(spearman(gx, hy), base, 1e-12)

    check()


# ------------------------------------------------------------- 5. fit_rl reward scale
OCTAVES = (-40, -30, 20, 30)


@SCALES
def test_fit_rl_is_equivariant_under_power_of_two_reward_scales(scale: int) -> None:
    """Algorithm 1 fits eq. 8's residual, linear in f (eqs. 6-8 with the hard max): rewards
    ``R 2^k`` and ``R 2^k'`` both outside ``RewardScale``'s tuned band are fitted on the
    same numbers, so from ``out_scale=0`` the fitted f, Q* (eq. 6) and r (eq. 8) are
    exactly ``2^(k - k')`` apart and the losses ``4^(k - k')``."""

    @fuzz(10, scale, deadline=None)
    @given(
        mdps(terminal="maybe"),
        st.sampled_from(OCTAVES),
        st.sampled_from(OCTAVES),
        st.sampled_from(["adam", "gn"]),
    )
    def check(case: Case, k1: int, k2: int, optimizer: str) -> None:
        mdp, rng = case.mdp, case.rng
        r = rng.normal(size=mdp.n_states)
        r = r / math.sqrt((r**2).mean())  # RMS 1: 2^20 and 2^-30 are far outside the band
        fits = {}
        for octaves in (k1, k2):
            rewards = r * 2.0**octaves
            assert RewardScale(torch.as_tensor(rewards).float(), mdp.n_states).changed
            model = VRModel(mdp, hidden=(4,), device="cpu", seed=0, out_scale=0.0)
            if optimizer == "adam":
                result = fit_rl(model, rewards, optimizer="adam", steps=5, k=math.inf)
            else:
                result = fit_rl(model, rewards, optimizer="gn", steps=3)
            with torch.no_grad():
                fits[octaves] = (model.f(), model.q(), model.reward(), result.history)
        (f1, q1, r1, h1), (f2, q2, r2, h2) = fits[k1], fits[k2]
        ratio = 2.0 ** (k1 - k2)
        assert torch.equal(f2 * ratio, f1)
        assert torch.equal(q2 * ratio, q1)
        assert torch.equal(r2 * ratio, r1)
        assert len(h1) == len(h2)
        for row1, row2 in zip(h1, h2, strict=True):
            assert row1["loss"] == row2["loss"] * ratio**2

    check()
