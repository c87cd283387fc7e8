"""Learned transition models: the tabular Dirichlet estimate, its total variation from the
true model, the continuous least-squares fits, and IRL on a learned model."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import torch

from vrirl.cli import main
from vrirl.datasets.synthetic import make_synthetic_jigsaws
from vrirl.dynamics import AffineModel, continuous_q
from vrirl.envs import ObjectGrid
from vrirl.estimate import (
    ALPHA_GRID,
    estimate_tabular,
    fit_linear_gaussian,
    fit_residual,
    gaussian_nll,
    loo_alpha,
    transition_triples,
)
from vrirl.experiments.grid import GridConfig, run_grid
from vrirl.mdp import AffineDynamics, ContinuousModel, TabularMDP
from vrirl.metrics import mean_total_variation, total_variation
from vrirl.plots import model_cost_figure
from vrirl.solvers import value_iteration
from vrirl.surgical import (
    StateSpec,
    SurgicalConfig,
    SurgicalModel,
    fit_action_space,
    trial_accelerations,
)
from vrirl.surgical.residual import physics_residual
from vrirl.vr import VRModel

pytestmark = pytest.mark.usefixtures("one_thread")


# ------------------------------------------------------------------------------ tabular
def test_deterministic_mdp_recovered_exactly_from_full_coverage():
    gen = torch.Generator().manual_seed(0)
    n_states, n_actions = 6, 3
    succ = torch.randint(n_states, (n_states, n_actions), generator=gen)
    true = TabularMDP(succ, torch.ones(n_states, n_actions), torch.randn(n_states, 2), 0.9)
    # Every (s, a) observed 3 times.
    s = torch.arange(n_states).repeat_interleave(n_actions).repeat(3)
    a = torch.arange(n_actions).repeat(n_states).repeat(3)
    est = estimate_tabular((s, a, succ[s, a]), n_actions, true.features, 0.9, alpha=1e-6)
    assert torch.equal(est.visits, torch.full((n_states, n_actions), 3))
    # The fallback's 1e-6 pseudo-transition to s itself is the only difference ...
    assert torch.allclose(est.mdp.to_dense(), true.to_dense(), atol=1e-6)
    # ... and keeping the most probable successor alone removes it: P exactly.
    top = estimate_tabular((s, a, succ[s, a]), n_actions, true.features, 0.9, max_successors=1)
    assert top.mdp.n_successors == 1
    assert torch.equal(top.mdp.to_dense(), true.to_dense())
    assert float(total_variation(top.mdp, true).max()) == 0.0


def _chain_transitions() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """A 1-D lattice of 5 cells, actions (-1, 0, +1) = (0, 1, 2); hand-picked data."""
    data = [(2, 2, 3)] * 3 + [(2, 2, 2), (3, 2, 4), (1, 1, 1), (1, 1, 1), (0, 0, 0)]
    s, a, s_next = (torch.tensor(col) for col in zip(*data, strict=True))
    return s, a, s_next


def test_offset_prior_by_hand():
    coords = torch.arange(5)[:, None]
    est = estimate_tabular(
        _chain_transitions(),
        3,
        torch.zeros(5, 1),
        0.9,
        alpha=2.0,
        fallback="offsets",
        coords=coords,
    )
    p = est.mdp.to_dense()
    # Displacements are pooled over cells 1..3 (one move from both walls): action +1 was
    # seen 4 times moving and once staying, b = {+1: 0.8, 0: 0.2}; action 0 stays (b = 1);
    # action -1 was only seen at the wall cell 0, so its fallback is staying put.
    assert p[0, 2, 1] == pytest.approx(0.8) and p[0, 2, 0] == pytest.approx(0.2)  # unseen
    assert p[4, 2, 4] == pytest.approx(1.0)  # unseen, clipped at the wall: both stay
    assert p[3, 2, 4] == pytest.approx((1 + 2 * 0.8) / (1 + 2))  # seen once
    assert p[3, 2, 3] == pytest.approx((0 + 2 * 0.2) / (1 + 2))
    assert p[2, 2, 3] == pytest.approx((3 + 2 * 0.8) / (4 + 2))  # seen 4 times
    assert p[2, 2, 2] == pytest.approx((1 + 2 * 0.2) / (4 + 2))
    assert p[2, 0, 2] == pytest.approx(1.0)  # -1 never seen inside: stay
    assert p[3, 1, 3] == pytest.approx(1.0)
    assert est.mdp.n_successors == 2
    assert torch.allclose(p.sum(-1), torch.ones(5, 3, dtype=torch.float64))


def test_stay_prior_by_hand():
    est = estimate_tabular(_chain_transitions(), 3, torch.zeros(5, 1), 0.9, alpha=2.0)
    p = est.mdp.to_dense()
    assert p[0, 2, 0] == pytest.approx(1.0)  # unseen: stays
    assert p[3, 2, 4] == pytest.approx(1 / 3) and p[3, 2, 3] == pytest.approx(2 / 3)
    assert p[2, 2, 3] == pytest.approx(3 / 6) and p[2, 2, 2] == pytest.approx(3 / 6)


def test_a_learned_model_keeps_the_terminal_states_it_is_given():
    # No transition can show where episodes end: without the mask a learned model plans on
    # past them (V after a terminal state), with it V is 0 there, as on the true model.
    ends = torch.tensor([False, False, False, False, True])
    est = estimate_tabular(_chain_transitions(), 3, torch.zeros(5, 1), 0.9, terminal=ends)
    assert torch.equal(est.mdp.terminal, ends)
    assert estimate_tabular(_chain_transitions(), 3, torch.zeros(5, 1), 0.9).mdp.terminal is None
    with pytest.raises(ValueError, match="terminal"):
        estimate_tabular(_chain_transitions(), 3, torch.zeros(5, 1), 0.9, terminal=ends[:3])


def test_loo_alpha_prefers_the_prior_only_when_it_predicts():
    # Two rows of counts (2, 2): a fallback b = (1/2, 1/2) predicts each held-out
    # transition with (1 + a/2) / (3 + a), increasing in a; a fallback on an entry never
    # observed predicts with 1 / (3 + a) at best, decreasing in a.
    rows = torch.tensor([0, 0, 1, 1])
    count = torch.tensor([2.0, 2.0, 2.0, 2.0], dtype=torch.float64)
    half = torch.full((4,), 0.5, dtype=torch.float64)
    assert loo_alpha(rows, count, half, 2) == max(ALPHA_GRID)
    rows = torch.tensor([0, 0, 0, 1, 1, 1])
    count = torch.tensor([2.0, 2.0, 0.0, 2.0, 2.0, 0.0], dtype=torch.float64)
    base = torch.tensor([0.0, 0.0, 1.0, 0.0, 0.0, 1.0], dtype=torch.float64)
    assert loo_alpha(rows, count, base, 2) == min(ALPHA_GRID)


def test_loo_alpha_takes_the_neutral_default_where_the_data_say_nothing_of_it():
    # Each row seen once, on the entry its fallback gives all its mass: (0 + a) / (0 + a)
    # for every a, so no alpha predicts better, and the choice is 1, not the grid's first.
    rows = torch.tensor([0, 1, 2])
    count = torch.ones(3, dtype=torch.float64)
    assert loo_alpha(rows, count, torch.ones(3, dtype=torch.float64), 3) == 1.0
    assert min(ALPHA_GRID) != 1.0


def test_loo_alpha_equals_refitting_without_each_transition():
    tr = _chain_transitions()
    grid = (0.1, 0.5, 1.0, 2.0, 5.0, 20.0)
    scores = []
    for alpha in grid:  # the slow reference: one estimate per held-out transition
        total = 0.0
        for t in range(len(tr[0])):
            keep = torch.arange(len(tr[0])) != t
            est = estimate_tabular([x[keep] for x in tr], 3, torch.zeros(5, 1), 0.9, alpha=alpha)
            p = float(est.mdp.to_dense()[tr[0][t], tr[1][t], tr[2][t]])
            total += math.log(p) if p > 0 else 0.0  # unpredictable whatever alpha
        scores.append(total)
    fast = estimate_tabular(tr, 3, torch.zeros(5, 1), 0.9, alpha="auto")
    s, a, s_next = tr
    key = (s * 3 + a) * 5 + s_next
    uniq, counts = torch.unique(key, return_counts=True)
    rows = uniq // 5
    stay = (uniq % 5 == rows // 3).double()
    # Entries of the fallback never observed add nothing to the score.
    chosen = loo_alpha(rows, counts.double(), stay, 15, grid=grid)
    assert chosen == grid[int(np.argmax(scores))]
    assert fast.alpha in ALPHA_GRID


def test_transition_triples_skip_padding():
    states = torch.tensor([[0, 1, 2], [3, 4, -1]])
    actions = torch.tensor([[1, 0], [2, -1]])
    s, a, s_next = transition_triples(states, actions, 5, 3)
    assert s.tolist() == [0, 1, 3] and a.tolist() == [1, 0, 2] and s_next.tolist() == [1, 2, 4]
    s, a, s_next = transition_triples([np.array([0, 1, 2]), np.array([3, 4])], [[1, 0], [2]], 5, 3)
    assert s_next.tolist() == [1, 2, 4]
    with pytest.raises(ValueError, match="states"):
        transition_triples(torch.tensor([[0, 9]]), torch.tensor([[0]]), 5, 3)
    # The user's own indices and lengths: read through states[:, 1:], the successors
    # were blamed one step early, and a list's states by their sliced length.
    for states, actions, match in (
        ([[0, 1, 2], [3, -1, -1]], [[0, 1], [1, -1]], r"states\[1, 1\] is the padding -1, but"),
        ([[0, 1, 9]], [[0, 1]], r"states\[0, 2\] = 9 is outside \[0, 5\)"),
        ([np.array([0, 1])], [np.array([0, 1])], r"states\[0\] has 2 entries and actions\[0\] 2"),
        ([np.array([0, 1, 7])], [np.array([0, 1])], r"states\[0\]\[2\] = 7 is outside"),
    ):
        with pytest.raises(ValueError, match=match):
            transition_triples(
                np.asarray(states) if not isinstance(states[0], np.ndarray) else states,
                np.asarray(actions) if not isinstance(actions[0], np.ndarray) else actions,
                5,
                3,
            )


def test_estimate_rejects_bad_input():
    tr = _chain_transitions()
    with pytest.raises(ValueError, match="alpha"):
        estimate_tabular(tr, 3, torch.zeros(5, 1), 0.9, alpha=0.0)
    with pytest.raises(ValueError, match="coords"):
        estimate_tabular(tr, 3, torch.zeros(5, 1), 0.9, fallback="offsets")
    with pytest.raises(ValueError, match="next_states"):
        estimate_tabular((tr[0], tr[1], tr[2] + 5), 3, torch.zeros(5, 1), 0.9)


def test_grid_fallback_is_the_true_model_up_to_pooling_noise():
    grid = ObjectGrid(dims=2, size=6, n_objects=2, slip=0.2, seed=0)
    states, actions = grid.sample_demos(3000, 6, beta=2.0, seed=1)
    tr = transition_triples(states, actions, grid.mdp.n_states, grid.mdp.n_actions)
    est = estimate_tabular(
        tr, 9, grid.mdp.features, 0.9, alpha="auto", fallback="offsets", coords=grid.coords
    )
    tv = total_variation(est.mdp, grid.mdp)
    assert est.alpha >= 100  # the pooled moves predict every row: a strong prior wins
    assert mean_total_variation(tv) < 0.02
    stay = estimate_tabular(tr, 9, grid.mdp.features, 0.9, alpha="auto")
    assert mean_total_variation(total_variation(stay.mdp, grid.mdp)) > 2 * mean_total_variation(tv)


# ----------------------------------------------------------------------------------- TV
def test_total_variation_by_hand():
    feats = torch.zeros(2, 1)
    # Model P: K = 2.
    p = TabularMDP(
        successors=[[[0, 1], [0, 1]], [[0, 0], [0, 1]]],
        probs=[[[0.5, 0.5], [0.2, 0.8]], [[1.0, 0.0], [0.3, 0.7]]],
        features=feats,
        gamma=0.5,
    )
    # Model Q: K = 3, slots in other orders, a successor split over two slots.
    q = TabularMDP(
        successors=[[[0, 1, 0], [1, 1, 0]], [[1, 0, 0], [0, 1, 0]]],
        probs=[[[1.0, 0.0, 0.0], [0.5, 0.3, 0.2]], [[1.0, 0.0, 0.0], [0.6, 0.4, 0.0]]],
        features=feats,
        gamma=0.5,
    )
    tv = total_variation(p, q)
    # (0,0): 1/2 (|0.5-1| + |0.5-0|) = 0.5; (0,1): same distribution = 0;
    # (1,0): all of its mass moved = 1; (1,1): 1/2 (0.3 + 0.3) = 0.3.
    expected = torch.tensor([[0.5, 0.0], [1.0, 0.3]], dtype=torch.float64)
    assert torch.allclose(tv, expected, atol=1e-7)
    assert torch.allclose(total_variation(q, p), expected, atol=1e-7)  # symmetric
    assert mean_total_variation(tv) == pytest.approx(0.45, abs=1e-7)
    w = torch.tensor([[1.0, 0.0], [0.0, 3.0]])
    assert mean_total_variation(tv, w) == pytest.approx((0.5 + 0.9) / 4, abs=1e-7)
    with pytest.raises(ValueError, match="weights"):
        mean_total_variation(tv, torch.ones(3))


# ------------------------------------------------------------------------ IRL on it
def test_learned_model_fit_close_to_known_model_fit():
    cfg = GridConfig(
        dims=2, size=5, n_objects=3, slip=0.2, trajectories=2000, length=5, steps=200,
        device="cpu", learn_model=True,
    )  # fmt: skip
    run = run_grid(cfg)
    learned = run.metrics["learned_model"]
    assert learned["pearson_known_model"] > 0.95
    # Tolerance 0.01 on the reward Pearson (measured gap: -2e-4, known 0.979).
    assert abs(learned["pearson_gap"]) < 0.01
    assert learned["tv_weighted"] < 0.03 and learned["fallback"] == "offsets"
    assert run.arrays["model_tv"].shape == (25, 9)
    assert run.model.mdp.n_successors == 2 and run.model.mdp is not run.grid.mdp


def test_a_learned_model_fit_judges_its_policy_on_the_true_dynamics():
    """EVD re-planned the recovered reward on the true model, but the policy agreement read
    the fitted model's own Q, planned on the learned dynamics (0.75 against 0.94)."""
    from vrirl.metrics import expected_value_difference, policy_agreement

    cfg = GridConfig(dims=2, size=4, n_objects=2, slip=0.3, trajectories=30, length=4,
                     steps=30, seed=1, device="cpu", learn_model=True)  # fmt: skip
    run = run_grid(cfg)
    with torch.no_grad():
        r = run.model.reward().double().cpu()
    _, q_true_dynamics = value_iteration(run.grid.mdp, r)
    want = policy_agreement(q_true_dynamics, run.grid.q)
    assert run.metrics["policy_agreement"] == want
    evd = expected_value_difference(run.grid.mdp, run.grid.reward, r)
    assert run.metrics["evd"] == pytest.approx(evd, rel=1e-6)  # V* given as grid.v there
    with torch.no_grad():
        on_learned = policy_agreement(run.model.q().cpu(), run.grid.q)
    assert on_learned != want  # this grid tells the two apart


def test_the_learned_model_never_saw_the_trajectories_that_early_stopping_holds_out():
    # The fit judges its steps on held-out trajectories: P is estimated from the others.
    from vrirl.demos import as_pairs, split_holdout
    from vrirl.experiments.grid import learn_grid_model

    cfg = GridConfig(dims=2, size=4, n_objects=2, slip=0.2, trajectories=40, length=5,
                     holdout=0.25, seed=3, device="cpu", learn_model=True)  # fmt: skip
    grid = ObjectGrid(cfg.dims, cfg.size, cfg.n_objects, cfg.slip, seed=cfg.seed)
    states, actions = grid.sample_demos(cfg.trajectories, cfg.length, cfg.beta, seed=cfg.seed)
    _, info = learn_grid_model(grid, states, actions, cfg)
    pairs = as_pairs(states, actions, grid.mdp.n_states, grid.mdp.n_actions)
    kept, held = split_holdout(pairs, cfg.holdout, cfg.seed)  # the fit's own split
    assert held is not None and info["held_out_trajectories"] == 10
    assert info["transitions"] == len(kept) == 30 * 5
    kept_rows = sorted(set(kept.group.tolist()))
    ref = estimate_tabular(
        transition_triples(states[kept_rows], actions[kept_rows], 16, grid.mdp.n_actions),
        grid.mdp.n_actions, grid.mdp.features, grid.mdp.gamma, alpha=cfg.model_alpha,
        fallback=cfg.model_fallback, coords=grid.coords,
    )  # fmt: skip
    estimate, _ = learn_grid_model(grid, states, actions, cfg)
    torch.testing.assert_close(estimate.mdp.probs, ref.mdp.probs)
    assert (
        learn_grid_model(grid, states, actions, replace(cfg, holdout=0.0))[1]["transitions"]
        == 40 * 5
    )


def test_learn_model_is_for_irl_only(tmp_path, capsys):
    with pytest.raises(ValueError, match="learn-model"):
        run_grid(GridConfig(dims=2, size=3, n_objects=1, mode="rl", learn_model=True))
    argv = ["grid", "--mode", "rl", "--learn-model", "--dims", "2", "--size", "3", "--quiet"]
    assert main([*argv, "--objects", "1", "--out", str(tmp_path / "g")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "learn-model" in err[0]


# --------------------------------------------------------------------------- continuous
def _linear_system(noise: float, n: int = 4000, seed: int = 0):
    d, m, n_actions = 3, 2, 4
    u = torch.randn(n_actions, m, generator=torch.Generator().manual_seed(123))
    gen = torch.Generator().manual_seed(seed)
    A = torch.tensor([[0.9, 0.1, 0.0], [0.0, 0.8, 0.2], [-0.1, 0.0, 0.95]])
    B = torch.tensor([[1.0, 0.0], [0.0, 0.5], [0.3, -0.2]])
    c = torch.tensor([0.1, -0.2, 0.05])
    x = torch.randn(n, d, generator=gen)
    a = torch.randint(n_actions, (n,), generator=gen)
    x_next = x @ A.T + c + u[a] @ B.T + noise * torch.randn(n, d, generator=gen)
    return A, B, c, u, x, a, x_next


def test_linear_gaussian_recovers_a_known_linear_system():
    A, B, c, u, x, a, x_next = _linear_system(noise=0.0)
    model = fit_linear_gaussian(x, a, x_next, 4, 0.9, action_vectors=u)
    assert isinstance(model, ContinuousModel) and isinstance(model, AffineDynamics)
    assert torch.allclose(model.A, A, atol=1e-4)
    assert torch.allclose(model.G, B, atol=1e-4) and torch.allclose(model.c, c, atol=1e-4)
    A, B, c, u, x, a, x_next = _linear_system(noise=0.1)
    model = fit_linear_gaussian(x, a, x_next, 4, 0.9, action_vectors=u)
    assert torch.allclose(model.A, A, atol=0.02) and torch.allclose(model.G, B, atol=0.02)
    assert torch.allclose(model.noise_cov, 0.01 * torch.eye(3, dtype=torch.float64), atol=2e-3)
    # The held-out NLL is that of N(0, 0.01 I) to sampling noise.
    *_, xt, at, xt_next = _linear_system(noise=0.1, seed=1)
    ideal = 0.5 * 3 * (math.log(2 * math.pi * 0.01) + 1)
    assert model.nll(xt, at, xt_next) == pytest.approx(ideal, abs=0.05)
    # One-hot actions: a free offset per action (the intercept folded in, c = 0).
    onehot = fit_linear_gaussian(x, a, x_next, 4, 0.9)
    assert torch.allclose(onehot.offsets(), c + u @ B.T, atol=0.02)
    assert torch.count_nonzero(onehot.c) == 0 and torch.allclose(onehot.A, A, atol=0.02)


def test_learned_affine_model_takes_the_factored_path_of_eq6():
    *_, u, x, a, x_next = _linear_system(noise=0.05)
    model = fit_linear_gaussian(x, a, x_next, 4, 0.9, action_vectors=u)
    vr = VRModel(model, hidden=(8,), seed=0)
    q_fast = continuous_q(vr, x[:50])
    q_ref = continuous_q(vr, x[:50], materialise=True)
    assert torch.allclose(q_fast, q_ref, atol=1e-5)


def test_residual_recovers_a_linear_correction_of_known_physics():
    A, B, c, u, x, a, x_next = _linear_system(noise=0.05)
    # The "known physics" misses part of A and all of c.
    physics = AffineModel(lambda z: z @ (0.5 * A).T, B, u, 0.9)
    pure = fit_residual(physics, x, a, x_next, correct=False)
    fixed = fit_residual(physics, x, a, x_next)
    assert torch.allclose(fixed.W, 0.5 * A, atol=0.01) and torch.allclose(fixed.c, c, atol=0.01)
    assert torch.count_nonzero(pure.W) == 0
    *_, xt, at, xt_next = _linear_system(noise=0.05, seed=1)
    assert fixed.nll(xt, at, xt_next) < pure.nll(xt, at, xt_next) - 1.0
    # Exact dynamics: the correction is ~0 and the two likelihoods agree.
    exact = AffineModel(lambda z: z @ A.T + c, B, u, 0.9)
    assert fit_residual(exact, x, a, x_next).nll(xt, at, xt_next) == pytest.approx(
        fit_residual(exact, x, a, x_next, correct=False).nll(xt, at, xt_next), abs=0.01
    )


def test_gaussian_nll_by_hand():
    res = torch.tensor([[1.0, 0.0], [0.0, 2.0]], dtype=torch.float64)
    cov = torch.diag(torch.tensor([1.0, 4.0], dtype=torch.float64))
    # Each row: 1/2 (z^2 + log det + 2 log 2 pi) with z^2 = 1 and log det = log 4.
    expected = 0.5 * (1.0 + math.log(4.0) + 2 * math.log(2 * math.pi))
    assert gaussian_nll(res, cov) == pytest.approx(expected)


# --------------------------------------------------------------------------- surgical
def test_surgical_physics_residual_on_held_out_supertrials():
    trials = make_synthetic_jigsaws(scale=0.05, seed=0, tasks="Suturing", subjects="BC")
    spec = StateSpec()
    space = fit_action_space([trial_accelerations(t, spec) for t in trials], 12, seed=0)
    model = SurgicalModel.build(
        SurgicalConfig(n_actions=12, hidden=(8,), device="cpu"), trials, space
    )
    out = physics_residual(model, trials, [t.trial for t in trials])
    assert out["frames"] == sum(t.n_frames - 1 for t in trials)
    pooled = sum(f["nll_residual"] * f["frames"] for f in out["folds"]) / out["frames"]
    assert out["nll_residual"] == pytest.approx(pooled)
    # The synthetic trials follow the physics with their true accelerations, so what the
    # physics misses is the acceleration's quantisation to 12 centroids; the correction
    # predicts part of it on held-out supertrials, its ridge chosen inside each fold
    # (measured: 1.0 nats per frame; 1e-6 everywhere would overfit, -16 nats).
    assert out["nll_gain"] > 0.5
    with pytest.raises(ValueError, match="two groups"):
        physics_residual(model, trials, [0] * len(trials))


def test_physics_residual_scores_each_group_under_its_own_model():
    # A mapping gives each held-out group the model of its fold (a vocabulary fit without
    # it): the folds follow the mapping, and a group without a model is not held out.
    trials = make_synthetic_jigsaws(scale=0.05, seed=0, tasks="Suturing", subjects="BC")
    spec = StateSpec()
    cfg = SurgicalConfig(n_actions=12, hidden=(8,), device="cpu")
    groups = [t.trial for t in trials]
    models = {}
    for g in sorted(set(groups)):
        outside = [t for t in trials if t.trial != g]
        space = fit_action_space([trial_accelerations(t, spec) for t in outside], 12, seed=0)
        models[g] = SurgicalModel.build(cfg, outside, space)
    per_fold = physics_residual(models, trials, groups)
    first = sorted(models)[0]
    for fold in per_fold["folds"]:
        alone = physics_residual(dict.fromkeys(models, models[int(fold["group"])]), trials, groups)
        same = next(f for f in alone["folds"] if f["group"] == fold["group"])
        assert same["nll_physics"] == pytest.approx(fold["nll_physics"], rel=1e-9)
    everyone = physics_residual(models[first], trials, groups)
    assert everyone["nll_physics"] != pytest.approx(per_fold["nll_physics"], rel=1e-6)
    partial = physics_residual({g: m for g, m in models.items() if g != first}, trials, groups)
    assert partial["groups_without_model"] == [str(first)]
    assert str(first) not in {f["group"] for f in partial["folds"]}
    assert partial["frames"] == sum(t.n_frames - 1 for t in trials if t.trial != first)


def test_model_cost_figure_draws_known_and_learned_rows():
    rows = [{"trajectories": n, "model": "known", "pearson": p} for n, p in ((10, 0.8), (100, 0.9))]
    fig = model_cost_figure(rows)  # only known rows: no TV panel lines, no warning
    assert len(fig.axes[0].lines) == 1 and not fig.axes[1].lines
    rows += [
        {"trajectories": n, "model": "learned (offsets)", "pearson": p, "tv_weighted": 0.01,
         "tv_mean": 0.02}
        for n, p in ((10, 0.7), (100, 0.88))
    ]  # fmt: skip
    fig = model_cost_figure(rows)
    assert len(fig.axes[0].lines) == 2 and len(fig.axes[1].lines) == 2
    assert list(fig.axes[0].lines[1].get_ydata()) == [0.7, 0.88]


def test_a_fold_with_one_training_group_takes_the_largest_ridge():
    """With two groups each fold trains on one, so no inner fold can choose the ridge: it
    took the smallest, which fits that group's own frames nearly unregularised (on two
    supertrials: a held-out NLL 15 600 nats per frame worse than the physics alone)."""
    from vrirl.surgical.residual import RIDGES

    trials = make_synthetic_jigsaws(scale=0.05, seed=0, tasks="Suturing", subjects="DEB")
    trials = [t for t in trials if t.trial in (1, 2)]
    spec = StateSpec()
    space = fit_action_space([trial_accelerations(t, spec) for t in trials], 16, seed=0)
    model = SurgicalModel.build(
        SurgicalConfig(n_actions=16, hidden=(8,), device="cpu"), trials, space
    )
    out = physics_residual(model, trials, [t.trial for t in trials])
    assert [f["ridge"] for f in out["folds"]] == [max(RIDGES)] * 2
    assert abs(out["nll_gain"]) < 1.0  # measured 0.22; -15 591 with the smallest ridge


def test_model_cost_figure_draws_an_exact_learned_model_on_a_linear_axis():
    """On a deterministic grid the learned model is exact (TV 0): the log panel was empty
    ("Data has no positive values") under a legend of two lines, and the learned model's
    Pearson line lay exactly over the known model's."""
    rows = [
        {"trajectories": n, "model": "known", "pearson": p}
        for n, p in ((1000, 0.99), (3000, 0.993))
    ] + [
        {"trajectories": n, "model": "learned", "pearson": p, "tv_weighted": 0.0, "tv_mean": 0.0}
        for n, p in ((1000, 0.99), (3000, 0.993))
    ]
    fig = model_cost_figure(rows)  # warnings are errors here: none is raised
    left, right = fig.axes
    assert right.get_yscale() == "linear"
    assert any("exact" in t.get_text() for t in right.texts)
    styles = {ln.get_label(): (ln.get_linewidth(), ln.get_linestyle()) for ln in left.get_lines()}
    assert styles["known"] != styles["learned"]
    for row in rows[2:]:
        row["tv_weighted"] = row["tv_mean"] = 0.01
    assert model_cost_figure(rows).axes[1].get_yscale() == "log"


def test_one_hot_linear_gaussian_refuses_actions_it_never_saw():
    """An action absent from the transitions got the others' frequency-weighted mean
    offset (-0.04 where the truth was +0.3), without a word."""
    from vrirl.estimate import fit_linear_gaussian

    rng = np.random.default_rng(0)
    x = rng.normal(size=(200, 2)).astype(np.float32)
    a = rng.integers(0, 3, size=200)  # action 3 of 4 never taken
    offsets = np.array([[0.1, 0.0], [0.0, 0.1], [-0.1, 0.0], [0.3, 0.3]], np.float32)
    x_next = x * 0.9 + offsets[a]
    with pytest.raises(ValueError, match=r"actions: 1 of the 4 actions never occur \(3\)"):
        fit_linear_gaussian(x, a, x_next, 4, 0.9)
    u = torch.as_tensor(offsets)  # with vectors the offset of action 3 is read off B
    model = fit_linear_gaussian(x, a, x_next, 4, 0.9, action_vectors=u)
    torch.testing.assert_close(model.offsets()[3], u[3], atol=1e-3, rtol=0)
