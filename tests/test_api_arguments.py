"""The public API on arguments of every reasonable kind: the right number, or a
``ValueError`` that names the argument (never a wrong number, never torch's own error)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from vrirl import TabularMDP, VRModel, fit_irl, fit_rl, k_schedule
from vrirl import metrics as M
from vrirl.baselines.maxent import empirical_visitation, trajectory_log_likelihood
from vrirl.demos import as_pairs
from vrirl.envs import ObjectGrid
from vrirl.envs.changes import without_actions
from vrirl.equations import neumann_terms
from vrirl.estimate import estimate_tabular, transition_triples
from vrirl.solvers import policy_evaluation, value_iteration


@pytest.fixture(scope="module")
def grid():
    return ObjectGrid(dims=2, size=4, n_objects=2, seed=0)


# ------------------------------------------------------------------------------ metrics
@pytest.mark.parametrize("value", [0.1, 0.3, 1 / 3, 0.7, 123.456])
@pytest.mark.parametrize("n", [3, 7, 10])
def test_pearson_of_a_constant_is_nan_in_float64_as_in_float32(value, n):
    # The mean of [0.1] * 7 is not exactly 0.1: centred deviations of ~1e-17 are round-off.
    assert math.isnan(M.pearson(np.full(n, value), np.arange(n.__float__())))
    assert math.isnan(M.pearson(torch.full((n,), value), torch.arange(float(n))))
    assert math.isnan(M.pearson_sharded(torch.full((n,), value, dtype=torch.float64),
                                        torch.arange(float(n))))  # fmt: skip
    assert math.isnan(M.spearman(np.full(n, value), np.arange(float(n))))
    # A real spread far below the values' size is still a correlation.
    tiny = 300 + 1e-10 * np.random.default_rng(n).normal(size=1000)
    assert M.pearson(tiny, tiny) == pytest.approx(1.0, abs=1e-9)
    assert M.pearson_sharded(torch.as_tensor(tiny), torch.as_tensor(tiny)) == pytest.approx(1.0)
    x = 1e6 + np.arange(n) * 1e-3
    assert M.pearson(x, np.arange(n) ** 2) == pytest.approx(
        np.corrcoef(np.arange(n), np.arange(n) ** 2)[0, 1], abs=1e-6
    )


def test_nll_per_step_weighs_weighted_pairs_as_the_fit_does(grid):
    s, a = grid.sample_demos(4, 5, 2.0, seed=0)
    lp = torch.log_softmax(torch.randn(16, 9, generator=torch.Generator().manual_seed(0)), -1)
    pairs = as_pairs(s, a, 16, 9)
    taken = lp[s[:, :-1], a].double()  # [4, 5]
    assert M.nll_per_step(lp, pairs, None) == pytest.approx(float(-taken.mean()), rel=1e-12)
    w = torch.tensor([1.0, 0.0, 0.0, 3.0])
    want = float(-(w[:, None] * taken).sum() / (5 * w.sum()))
    assert M.nll_per_step(lp, pairs.weighted(w), None) == pytest.approx(want, rel=1e-6)
    assert M.nll_per_step(lp, pairs.weighted([1, 0, 0, 0]), None) == pytest.approx(
        float(-taken[0].mean()), rel=1e-6
    )


def test_weights_are_one_per_trajectory_exactly(grid):
    s, a = grid.sample_demos(6, 8, 2.0, seed=0)
    pairs = as_pairs(s, a, 16, 9)
    for n in (5, 7, 48):  # 48: one per pair, misread as one per trajectory before
        with pytest.raises(
            ValueError, match=rf"weights: expected one per trajectory \(6\), got {n}"
        ):
            pairs.weighted(np.ones(n))
    with pytest.raises(ValueError, match="weights: expected one per trajectory"):
        fit_irl(VRModel(grid.mdp, device="cpu"), s, a, steps=2, weights=np.ones(48))
    with pytest.raises(ValueError, match="weights: expected numbers"):
        pairs.weighted(["a"] * 6)
    # A trajectory without pairs still counts: its weight is its own.
    s2, a2 = s.clone(), a.clone()
    s2[-1, 1:], a2[-1, :] = -1, -1
    assert as_pairs(s2, a2, 16, 9).weighted(np.ones(6)).weight.shape == (40,)


def test_greedy_metrics_refuse_nan_q(grid):
    nan = torch.full((16, 9), float("nan"))
    with pytest.raises(ValueError, match="q_recovered: contains NaN"):
        M.expected_value_difference(grid.mdp, grid.reward, grid.reward, q_recovered=nan)
    with pytest.raises(ValueError, match="q: contains NaN"):
        M.policy_agreement(torch.full((3, 2), float("nan")), torch.tensor([[1.0, 0]] * 3))
    with pytest.raises(ValueError, match=r"q: expected shape \[S, A\]"):
        M.policy_agreement(torch.tensor([1.0, 0.0]), torch.tensor([1.0, 0.0]))
    ruled_out = torch.tensor([[0.0, -math.inf], [-math.inf, 1.0]])  # -inf is a value
    assert M.policy_agreement(ruled_out, torch.tensor([[1.0, 0.0], [0.0, 1.0]])) == 1.0


def test_q_error_against_a_zero_reference_is_inf_or_nan():
    assert M.q_error(np.ones((2, 2)), np.zeros((2, 2))) == math.inf
    assert math.isnan(M.q_error(np.zeros((2, 2)), np.zeros((2, 2))))


def test_shaping_checks_the_potential_against_the_reward():
    rng = np.random.default_rng(0)
    r, ra, phi = rng.normal(size=5), rng.normal(size=(5, 3)), rng.normal(size=3)
    for reward in (r, ra, rng.normal(size=(5, 3, 5))):
        with pytest.raises(
            ValueError, match=r"potential: expected one value per state of reward \(5\), got 3"
        ):
            M.shaped(reward, phi, 0.9)
    shaped = M.shaped(r, rng.normal(size=5), 0.9)
    assert shaped.departure.shape == (5,) and shaped.arrival.shape == (5,)
    # A scalar part broadcasts over any S, as before.
    scalar = M.TransitionReward(departure=torch.tensor(1.0), arrival=torch.ones(4))
    assert torch.allclose(M.shaped(scalar, torch.zeros(4), 0.9).departure, torch.ones(4).double())


# ------------------------------------------------------------------------------ fits
def test_fit_seeds_of_any_integer_kind_and_bad_seeds_named(grid):
    s, a = grid.sample_demos(6, 4, 2.0, seed=0)
    runs = [fit_irl(VRModel(grid.mdp, device="cpu"), s, a, steps=3, seed=seed)
            for seed in (1, np.int64(1), torch.tensor(1))]  # fmt: skip
    assert runs[0].history[-1]["loss"] == runs[1].history[-1]["loss"] == runs[2].history[-1]["loss"]
    whole = fit_irl(VRModel(grid.mdp, device="cpu"), s, a, steps=3, seed=1.0)  # int() took it
    assert whole.history[-1]["loss"] == runs[0].history[-1]["loss"]
    for bad in (1.5, None, True, -1, "1"):
        with pytest.raises(ValueError, match="seed: expected an integer >= 0"):
            fit_irl(VRModel(grid.mdp, device="cpu"), s, a, steps=2, seed=bad)
    for bad in (1.5, None, True, "1"):
        with pytest.raises(ValueError, match="seed: expected an integer"):
            VRModel(grid.mdp, device="cpu", seed=bad)
    # torch's generator takes a negative seed, and a model saved with one must load.
    assert VRModel(grid.mdp, device="cpu", seed=-1).seed == -1
    with pytest.raises(ValueError, match="seed: expected an integer >= 0"):
        fit_rl(VRModel(grid.mdp, device="cpu"), rewards=grid.reward, steps=2, seed=-1)


@pytest.mark.parametrize("holdout", ["x", None, True, float("nan"), 1.0])
def test_fit_holdout_must_be_a_fraction(grid, holdout):
    s, a = grid.sample_demos(6, 4, 2.0, seed=0)
    with pytest.raises(ValueError, match=r"holdout: expected a fraction in \[0, 1\)"):
        fit_irl(VRModel(grid.mdp, device="cpu"), s, a, steps=2, holdout=holdout)


def test_holdout_of_numpy_and_tensor_kinds_is_the_same_split(grid):
    s, a = grid.sample_demos(20, 4, 2.0, seed=0)
    runs = [fit_irl(VRModel(grid.mdp, device="cpu"), s, a, steps=3, holdout=h)
            for h in (0.25, np.float32(0.25), torch.tensor(0.25))]  # fmt: skip
    held = [r.history[-1]["holdout_loss"] for r in runs]
    assert held[0] == held[1] == held[2]


def test_k_schedule_reads_numbers_of_any_kind():
    for k in (5, 5.0, np.float32(5), np.int64(5), torch.tensor(5.0)):
        assert k_schedule(k)(0.3) == 5.0
    assert k_schedule(math.inf)(0.3) is None
    assert k_schedule(np.array([1.0, 100.0]))(0.5) == pytest.approx(10.0)
    for bad in (True, (1, 2, 3), "x", (1, math.inf)):
        with pytest.raises(ValueError, match="k: expected"):
            k_schedule(bad)


def test_neumann_terms_of_a_numpy_integer():
    assert neumann_terms(0.9, np.int64(2)) == 2
    with pytest.raises(ValueError, match="precondition: expected 'auto' or a non-negative"):
        neumann_terms(0.9, 2.5)


# --------------------------------------------------------------------------- solvers
def test_solvers_take_tol_0_as_round_off_and_refuse_bad_tol(grid):
    v, _ = value_iteration(grid.mdp, grid.reward, tol=0.0)
    assert torch.allclose(v, grid.v, atol=1e-9)
    policy = grid.q.argmax(-1)
    assert torch.allclose(policy_evaluation(grid.mdp, grid.reward, policy, tol=0.0), grid.v,
                          atol=1e-9)  # fmt: skip
    zero, _ = value_iteration(grid.mdp, np.zeros(16), tol=0.0)  # converged at sweep one
    assert torch.equal(zero, torch.zeros(16, dtype=torch.float64))
    near_one = dataclasses.replace(grid.mdp, gamma=0.99999)
    with pytest.raises(
        ValueError, match=r"gamma: 0\.99999 is too close to 1: value_iteration would need about"
    ):
        value_iteration(near_one, grid.reward, tol=0.0)
    for tol in (-1.0, math.nan, "x"):
        with pytest.raises(ValueError, match="tol: expected a finite number >= 0"):
            value_iteration(grid.mdp, grid.reward, tol=tol)
        with pytest.raises(ValueError, match="tol: expected a finite number >= 0"):
            policy_evaluation(grid.mdp, grid.reward, policy, tol=tol)
    for bad in (2.5, True, 0):
        with pytest.raises(ValueError, match="max_iter: expected a positive integer"):
            value_iteration(grid.mdp, grid.reward, max_iter=bad)


# ------------------------------------------------------------------ environments, models
def test_grid_counts_and_widths_are_named(grid):
    for bad in (2.5, True):
        with pytest.raises(ValueError, match="n_trajectories: expected a positive integer"):
            grid.sample_demos(bad, 5, 1.0)
    assert grid.intention_rewards(np.int64(2)).shape == (2, 16)
    for hidden in (8, (8, 2.5), (0,), "64"):
        with pytest.raises(ValueError, match="hidden: expected a sequence of positive widths"):
            VRModel(grid.mdp, hidden=hidden, device="cpu")
    assert VRModel(grid.mdp, hidden=np.array([4, 4]), device="cpu").f_net.hidden == (4, 4)
    with pytest.raises(ValueError, match="removed: expected integer action indices"):
        without_actions(grid.mdp, [2.7])
    assert without_actions(grid.mdp, [np.int64(2)])[1] == [0, 1, 3, 4, 5, 6, 7, 8]


def test_estimate_tabular_checks_its_counts_and_prior(grid):
    s, a = grid.sample_demos(20, 5, 2.0, seed=0)
    triples = transition_triples(s, a, 16, 9)
    feats = grid.mdp.features
    with pytest.raises(ValueError, match="n_actions: expected a positive integer"):
        estimate_tabular(triples, 9.0, feats, 0.9)
    with pytest.raises(ValueError, match=r"transitions: expected \(states, actions, next_states\)"):
        estimate_tabular(triples[:2], 9, feats, 0.9)
    with pytest.raises(ValueError, match="max_successors: expected a positive integer"):
        estimate_tabular(triples, 9, feats, 0.9, max_successors=2.5)
    for bad in (True, "x", -1.0):
        with pytest.raises(ValueError, match="alpha: expected a finite positive prior mass"):
            estimate_tabular(triples, 9, feats, 0.9, alpha=bad)
    plain = estimate_tabular(triples, 9, feats, 0.9, alpha=1.0).mdp.probs
    lazily = estimate_tabular((t for t in triples), 9, feats, 0.9, alpha=1.0).mdp.probs
    assert torch.equal(lazily, plain)
    for alpha in (np.float32(1.0), np.int64(1)):
        assert torch.equal(estimate_tabular(triples, 9, feats, 0.9, alpha=alpha).mdp.probs, plain)


def test_maxent_trajectory_helpers_keep_float64_and_name_terminal(grid):
    s, a = grid.sample_demos(3, 4, 2.0, seed=0)
    lp = np.log(np.full((4, 16, 9), 1 / 9))
    out = trajectory_log_likelihood(lp, s, a)
    assert out.dtype == torch.float64
    assert torch.allclose(out, torch.full((3,), 4 * math.log(1 / 9), dtype=torch.float64),
                          rtol=1e-14)  # fmt: skip
    with pytest.raises(ValueError, match="terminal: expected one flag per state"):
        trajectory_log_likelihood(lp, s, a, terminal=torch.zeros(3, dtype=torch.bool))
    with pytest.raises(ValueError, match="terminal: expected one flag per state"):
        empirical_visitation(s, 16, terminal=torch.zeros(3, dtype=torch.bool))


def test_bools_are_no_rates_and_fit_rl_leaves_the_global_rng_alone(grid):
    s, a = grid.sample_demos(6, 4, 2.0, seed=0)
    for kwargs, name in ((dict(beta=True), "beta"), (dict(lr=np.True_), "lr")):
        with pytest.raises(ValueError, match=f"{name}: expected a finite positive"):
            fit_irl(VRModel(grid.mdp, device="cpu"), s, a, steps=2, **kwargs)
    torch.manual_seed(5)
    want = torch.rand(3)
    torch.manual_seed(5)
    fit_rl(VRModel(grid.mdp, device="cpu"), rewards=grid.reward, steps=3, seed=11)
    assert torch.equal(torch.rand(3), want)  # fit_rl reseeded it with its own seed before


def test_numbers_given_as_strings_are_refused_by_name(grid):
    # float() takes "0.1"; a caller who passed a string meant something else (the CLI
    # parses its own words), so each is refused by name, not read as the number.
    s, a = grid.sample_demos(6, 4, 2.0, seed=0)
    for kwargs, name in (
        (dict(lr="0.01"), "lr"),
        (dict(beta="2"), "beta"),
        (dict(holdout="0.2"), "holdout"),
        (dict(betas=("0.9", 0.999)), r"betas\[0\]"),
        (dict(betas=(0.9, 1.0)), r"betas\[1\]"),
    ):
        with pytest.raises(ValueError, match=f"{name}: expected"):
            fit_irl(VRModel(grid.mdp, device="cpu"), s, a, steps=2, **kwargs)
    with pytest.raises(ValueError, match="beta: expected a finite number >= 0"):
        grid.sample_demos(2, 2, "2.0", seed=0)


@pytest.mark.parametrize("bad", ["0.1", True, float("nan"), 1.0, -0.5])
def test_every_half_open_fraction_goes_through_one_check(grid, bad):
    from vrirl.dynamics import AffineModel
    from vrirl.envs.changes import added_slip
    from vrirl.surgical import SurgicalConfig

    with pytest.raises(ValueError, match=r"slip: expected a probability in \[0, 1\)"):
        ObjectGrid(dims=2, size=3, n_objects=1, slip=bad)
    with pytest.raises(ValueError, match=r"slip: expected a probability in \[0, 1\)"):
        added_slip(grid.mdp, bad)
    with pytest.raises(ValueError, match=r"gamma: expected a value in \[0, 1\)"):
        AffineModel(None, torch.eye(2), torch.eye(2), gamma=bad)
    with pytest.raises(ValueError, match=r"gesture_holdout: expected a fraction in \[0, 1\)"):
        SurgicalConfig(gesture_holdout=bad)
    with pytest.raises(ValueError, match=r"^holdout: expected a fraction in \[0, 1\)"):
        SurgicalConfig(holdout=bad)
    with pytest.raises(ValueError, match=r"gamma: expected a value in \[0, 1\)"):
        ObjectGrid(dims=2, size=3, n_objects=1, gamma=bad)
    # Numbers of numpy and torch kinds are numbers.
    assert ObjectGrid(dims=2, size=3, n_objects=1, slip=np.float32(0.5)).slip == 0.5
    assert added_slip(grid.mdp, torch.tensor(0.25)).probs[..., -1].max() == 0.25
    cfg = SurgicalConfig(gesture_holdout=np.float64(0.5), n_actions=np.int64(8))
    assert (cfg.gesture_holdout, cfg.n_actions) == (0.5, 8) and type(cfg.n_actions) is int


def test_a_one_element_array_is_a_number_as_a_one_element_tensor_is():
    from vrirl import checks

    for one in (np.array([0.25]), torch.tensor([0.25]), np.array([[0.25]]), np.float32(0.25)):
        assert checks.fraction(one, "slip") == 0.25
        assert checks.positive_float(one, "lr") == 0.25
    # Several numbers, or a bool array, are still no number.
    for bad in (np.array([0.1, 0.2]), torch.tensor([0.1, 0.2]), np.array([True]), [0.25]):
        with pytest.raises(ValueError, match="slip: expected a fraction"):
            checks.fraction(bad, "slip")


def test_successors_given_as_s_by_a_say_so_when_probs_disagree():
    succ = np.zeros((4, 2), int)
    with pytest.raises(
        ValueError, match=r"\(successors \[S, A\], read as K = 1\), got \(4, 2, 3\)"
    ):
        TabularMDP(succ, np.ones((4, 2, 3)) / 3, np.ones(4), 0.9)
    with pytest.raises(ValueError, match=r"successors \(4, 2, 1\), got"):  # given [S, A, 1]
        TabularMDP(succ[..., None], np.ones((4, 2, 3)) / 3, np.ones(4), 0.9)
    assert TabularMDP(succ, np.ones((4, 2)), np.ones(4), 0.9).features.shape == (4, 1)


def test_meta_tensors_are_refused_by_the_argument_they_came_in():
    """A 'meta' tensor (shapes without data) failed deep inside torch ("Cannot copy out of
    meta tensor", "Tensor.item() cannot be called on meta tensors")."""
    mdp = TabularMDP(np.array([[0, 1], [0, 1]]), np.ones((2, 2)), np.eye(2), 0.9)
    model = VRModel(mdp, hidden=(4,), device="cpu")
    meta = {"device": "meta"}
    with pytest.raises(ValueError, match=r"^states: a tensor on the 'meta' device"):
        fit_irl(model, torch.tensor([0, 1], **meta), torch.tensor([0, 1]))
    with pytest.raises(ValueError, match=r"^rewards: a tensor on the 'meta' device"):
        fit_rl(model, torch.zeros(2, **meta))
    with pytest.raises(ValueError, match=r"^successors: a tensor on the 'meta' device"):
        TabularMDP(torch.zeros(2, 2, dtype=torch.long, **meta), np.ones((2, 2)), np.eye(2), 0.9)
    with pytest.raises(ValueError, match=r"^device: 'meta' holds no values"):
        VRModel(mdp, device="meta")


# ------------------------------------------------------------------------------ JIGSAWS
@pytest.mark.parametrize(
    ("changes", "message"),
    [
        # A bare string once passed the planning step ("UserOut" in "UserOut") and failed
        # with KeyError 'U' after every model was fitted.
        ({"schemes": "Userout"}, "schemes: expected SuperTrialOut and/or UserOut, got 'Userout'"),
        ({"schemes": ("SuperTrialOut", "Userout")}, "got 'Userout'"),
        ({"schemes": ()}, "schemes: expected SuperTrialOut and/or UserOut, got none"),
        ({"schemes": ("UserOut", "UserOut")}, "names a scheme twice"),
        ({"ks": (1, 0)}, "ks: expected"),
        ({"eval_every_epochs": 0}, "eval_every_epochs: expected"),
        ({"workers": 1.5}, "workers: expected"),
        ({"vocabulary": "everything"}, "vocabulary: expected one of"),
        ({"user_out": "mean"}, "user_out: expected one of"),
    ],
)
def test_a_jigsaws_config_refuses_bad_settings_before_any_fit(changes, message):
    from vrirl.experiments.jigsaws_config import JigsawsConfig

    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        JigsawsConfig(**changes)
    assert JigsawsConfig(schemes="UserOut").schemes == ("UserOut",)


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"lr": -1.0}, "lr: expected a finite positive value"),
        ({"beta": 0.0}, "beta: expected a finite positive value"),
        ({"gamma": 1.0}, r"gamma: expected a discount in \[0, 1\)"),
        ({"max_memory_mb": float("nan")}, "max_memory_mb: expected a finite positive value"),
        ({"seed": -1}, "seed: expected an integer >= 0"),
    ],
)
def test_a_surgical_config_refuses_bad_settings_before_any_work(changes, message):
    # Each was first read by a fit, after the action vocabulary's k-means and the pairs.
    from vrirl.surgical.config import SurgicalConfig

    with pytest.raises(ValueError, match=message):
        SurgicalConfig(**changes)


def test_a_surgical_config_keeps_none_for_the_default_memory_bound_and_bounds_lr():
    # A saved pipeline's config may hold max_memory_mb=None (the default bound): loading it
    # rebuilds the config, which must not refuse it.
    from vrirl.surgical.config import SurgicalConfig

    assert SurgicalConfig(max_memory_mb=None).max_memory_mb is None
    with pytest.raises(ValueError, match="lr: expected a learning rate of at most"):
        SurgicalConfig(lr=1e39)


def test_the_jigsaws_module_keeps_its_public_constants():
    from vrirl.datasets import jigsaws

    for name in ("COLUMNS_PER_MANIPULATOR", "GRS_RANGE", "GRS_ITEM_RANGE", "N_GESTURES"):
        assert name in jigsaws.__all__ and hasattr(jigsaws, name)
    assert jigsaws.N_GESTURES == 15 and jigsaws.GRS_RANGE == (6.0, 30.0)


def test_a_bench_config_takes_a_numpy_integer_peer_size():
    from vrirl.experiments.bench.config import BenchConfig

    BenchConfig(peer_size=np.int64(5)).validate()
    with pytest.raises(ValueError, match="peer_size: expected at least 2 cells"):
        BenchConfig(peer_size=np.int64(1)).validate()


def test_plausible_mistakes_get_a_clear_error_naming_the_argument(grid):
    """Each raised from deep inside (an AttributeError, torch's list of device types, an
    unpacked property) or passed silently (probabilities read as log-probabilities gave a
    negative NLL; [model] * 3 fitted one network as three intentions)."""
    from vrirl import MaxEnt, fit_irl_mixture
    from vrirl.fit import fit_irl_continuous, sgd_irl, sgd_rl

    s, a = grid.sample_demos(4, 3, 2.0, seed=0)
    for fit, args in ((fit_irl, (s, a)), (fit_rl, (grid.reward,)), (sgd_irl, (s, a))):
        with pytest.raises(TypeError, match=r"model: \w+ fits a VRModel, got TabularMDP"):
            fit(grid.mdp, *args, **({"beta": 1.0, "steps": 1} if fit is sgd_irl else {}))
    with pytest.raises(TypeError, match="model: sgd_rl fits a VRModel"):
        sgd_rl(grid.mdp, grid.reward, steps=1)
    with pytest.raises(TypeError, match="model: fit_irl_continuous fits a VRModel"):
        fit_irl_continuous(grid.mdp, s, a)
    with pytest.raises(ValueError, match="device: expected 'auto', 'cpu', 'cuda' or 'cuda:N'"):
        VRModel(grid.mdp, device="bogus")
    model = VRModel(grid.mdp, hidden=(4,), device="cpu")
    with pytest.raises(ValueError, match="motion: expected"):
        fit_irl(model, s, a, motion=MaxEnt, steps=1)
    policy = torch.softmax(torch.randn(grid.mdp.n_states, grid.mdp.n_actions), 1)
    with pytest.raises(ValueError, match=r"log_policy: expected log-probabilities .*their log"):
        M.nll_per_step(policy, s, a)
    assert M.nll_per_step(policy.log(), s, a) > 0
    with pytest.raises(ValueError, match=r"models\[1\] is models\[0\]: expected K distinct"):
        fit_irl_mixture([model] * 2, s, a, iterations=1)
    other = ObjectGrid(dims=2, size=4, n_objects=3, seed=1)  # the same sizes, other features
    assert other.mdp.n_states == grid.mdp.n_states
    with pytest.raises(ValueError, match=r"models\[1\]: its MDP differs"):
        fit_irl_mixture([model, VRModel(other.mdp, hidden=(4,))], s, a, iterations=1)


def test_estimating_dynamics_from_no_transitions_or_non_finite_ones_is_refused():
    """No transitions gave a singular solve's LinAlgError (or, uncorrected, NaN noise), and
    a NaN an all-NaN correction or an error naming an inner array."""
    from vrirl import AffineModel
    from vrirl.estimate import fit_linear_gaussian, fit_residual

    rng = np.random.default_rng(0)
    x = rng.normal(size=(50, 2)).astype(np.float32)
    acts, x_next = rng.integers(3, size=50), x + 0.1
    base = AffineModel(lambda v: v, torch.eye(2), torch.tensor([[1.0, 0], [0, 1], [-1, 0]]), 0.9)
    with pytest.raises(ValueError, match=r"states: no transitions to fit \(M = 0\)"):
        fit_linear_gaussian(x[:0], acts[:0], x_next[:0], 3, 0.9)
    for correct in (True, False):
        with pytest.raises(ValueError, match="states: no transitions"):
            fit_residual(base, x[:0], acts[:0], x_next[:0], correct=correct)
    holed = np.where(np.arange(50)[:, None] == 3, np.nan, x)
    with pytest.raises(ValueError, match="next_states"):
        fit_residual(base, x, acts, holed)
    with pytest.raises(ValueError, match=r"^states: contains"):
        fit_linear_gaussian(holed, acts, x_next, 3, 0.9)
    assert torch.isfinite(fit_residual(base, x, acts, x_next).W).all()
