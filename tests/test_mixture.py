"""Mixtures of VR functions (EM over trajectories): the E-step against brute force, the
weighted M-step objective, EM's monotone likelihood, k-means, recovery and the choice of K."""

from __future__ import annotations

import copy
import itertools
import math

import numpy as np
import pytest
import torch
from sklearn.metrics import adjusted_rand_score

from conftest import free_port, join_gloo, random_mdp
from vrirl import VRModel, fit_irl, fit_irl_mixture, pearson, select_intentions
from vrirl.demos import as_pairs
from vrirl.envs.grid import ObjectGrid
from vrirl.experiments.mixture import default_split, intention_demos, match_intentions
from vrirl.fit.irl import TabularNLL
from vrirl.fit.mixture import (
    e_step,
    kmeans,
    linear_start,
    trajectory_log_likelihoods,
    trajectory_scores,
)
from vrirl.fit.mixture.likelihood import _compact
from vrirl.motion import Boltzmann
from vrirl.solvers import value_iteration

# EM is a chain of fits: one thread keeps its float32 round-off, and so its path, the
# same on every machine (and spares a busy one).
pytestmark = pytest.mark.usefixtures("one_thread")


def _policy_by_hand(model: VRModel, beta: float) -> list[list[float]]:
    """softmax_a(beta sum_k p f(s_k)) by plain loops over states, actions and successors."""
    mdp = model.mdp
    with torch.no_grad():
        f = model.f().double().tolist()
    succ, probs = mdp.successors.tolist(), mdp.probs.double().tolist()
    out = []
    for s in range(mdp.n_states):
        q = [
            sum(p * f[j] for j, p in zip(succ[s][a], probs[s][a], strict=True))
            for a in range(mdp.n_actions)
        ]
        z = sum(math.exp(beta * v) for v in q)
        out.append([math.exp(beta * v) / z for v in q])
    return out


def test_e_step_equals_brute_force_on_a_tiny_mdp():
    mdp = random_mdp(n_states=4, n_actions=3, k=2, d=3, seed=2)
    models = [VRModel(mdp, hidden=(5,), device="cpu", seed=s) for s in (1, 2, 3)]
    beta, weights = 2.0, torch.tensor([0.5, 0.3, 0.2], dtype=torch.float64)
    # Trajectories of different lengths, padded with -1.
    states = [[0, 1, 3, 2], [2, 2, -1, -1], [3, 0, 1, -1]]
    actions = [[1, 0, 2, 1], [0, 2, -1, -1], [2, 2, 1, -1]]
    pairs = as_pairs(np.array(states), np.array(actions), 4, 3)
    log_lik = trajectory_log_likelihoods(models, pairs, 3, Boltzmann(beta))
    resp, marginal = e_step(log_lik, weights)
    policies = [_policy_by_hand(m, beta) for m in models]
    for i, (s_i, a_i) in enumerate(zip(states, actions, strict=True)):
        lik = []
        for pi in policies:
            p = 1.0
            for s, a in zip(s_i, a_i, strict=True):
                if a >= 0:
                    p *= pi[s][a]
            lik.append(p)
        joint = [float(w) * p for w, p in zip(weights, lik, strict=True)]
        total = sum(joint)
        assert marginal[i].item() == pytest.approx(math.log(total), rel=1e-5, abs=1e-5)
        for k in range(3):
            assert log_lik[i, k].item() == pytest.approx(math.log(lik[k]), rel=1e-5, abs=1e-5)
            assert resp[i, k].item() == pytest.approx(joint[k] / total, rel=1e-5, abs=1e-6)
    assert torch.allclose(resp.sum(1), torch.ones(3, dtype=torch.float64))


def test_e_step_gives_a_zero_weight_intention_no_responsibility():
    log_lik = torch.tensor([[-1.0, -0.5], [-3.0, -9.0]], dtype=torch.float64)
    resp, marginal = e_step(log_lik, torch.tensor([1.0, 0.0], dtype=torch.float64))
    assert resp[:, 1].abs().max().item() == 0.0
    assert torch.allclose(marginal, log_lik[:, 0])


def test_weighted_counts_are_the_weighted_likelihood():
    mdp = random_mdp(n_states=10, n_actions=4, seed=3)
    model = VRModel(mdp, hidden=(6,), device="cpu", seed=0)
    rng = np.random.default_rng(1)
    s, a = rng.integers(0, 10, (7, 5)), rng.integers(0, 4, (7, 5))
    w = rng.uniform(0, 2, 7)
    pairs = as_pairs(s, a, 10, 4).weighted(w)
    gen = torch.Generator().manual_seed(0)
    loss = float(TabularNLL(model, pairs, None, Boltzmann(1.5), 0.0, None, gen).start().loss)
    with torch.no_grad():
        logp = model.log_policy(1.5)
    by_hand = -sum(w[i] * float(logp[s[i, t], a[i, t]]) for i in range(7) for t in range(5)) / (
        5 * w.sum()
    )
    assert loss == pytest.approx(by_hand, rel=1e-5)


def test_a_sharded_fit_refuses_weighted_pairs_it_would_count_unweighted():
    """A weighted DemoPairs given as states to a chunked fit was fitted as if unweighted
    (its first loss the all-trajectory value): the sharded counts have no weights."""
    grid = ObjectGrid(dims=2, size=4, n_objects=2, seed=0)
    s, a = grid.sample_demos(6, 4, beta=2.0, seed=0)
    pairs = as_pairs(s, a, grid.mdp.n_states, grid.mdp.n_actions)
    weighted = pairs.weighted(torch.tensor([1.0, 1.0, 0.0, 0.0, 0.0, 0.0]))
    model = VRModel(grid.mdp, hidden=(4,), device="cpu", seed=0)
    with pytest.raises(ValueError, match=r"^states: a weighted DemoPairs: supported in single"):
        fit_irl(model, weighted, None, steps=2, holdout=0.0, chunk_rows=8)
    with pytest.raises(ValueError, match=r"^weights: supported in single"):
        fit_irl(model, pairs, None, steps=2, holdout=0.0, chunk_rows=8, weights=np.ones(6))
    assert fit_irl(model, pairs, None, steps=2, holdout=0.0, chunk_rows=8).steps == 2


def test_an_integer_weight_equals_repeating_the_trajectory():
    grid = ObjectGrid(dims=2, size=5, n_objects=3, seed=1)
    s, a = grid.sample_demos(6, 4, beta=3.0, seed=1)
    w = torch.tensor([2.0, 1.0, 0.0, 3.0, 1.0, 1.0])
    reps = torch.repeat_interleave(torch.arange(6), w.long())
    kw = {"beta": 3.0, "steps": 30, "holdout": 0.0, "center": 0.0}
    weighted = VRModel(grid.mdp, hidden=(8,), device="cpu", seed=4)
    repeated = VRModel(grid.mdp, hidden=(8,), device="cpu", seed=4)
    fit_irl(weighted, s, a, weights=w, **kw)
    fit_irl(repeated, s[reps], a[reps], **kw)
    for p, q in zip(weighted.parameters(), repeated.parameters(), strict=True):
        assert torch.allclose(p, q, atol=1e-5)


def test_weights_are_checked():
    grid = ObjectGrid(dims=2, size=4, n_objects=2, seed=0)
    s, a = grid.sample_demos(4, 3, beta=1.0)
    model = VRModel(grid.mdp, hidden=(4,), device="cpu")
    with pytest.raises(ValueError, match="weights: expected one per trajectory"):
        fit_irl(model, s, a, weights=[1.0, 1.0], steps=1)
    with pytest.raises(ValueError, match="weights: expected finite non-negative"):
        fit_irl(model, s, a, weights=[1.0, -1.0, 1.0, 1.0], steps=1)
    with pytest.raises(ValueError, match="weight 0"):
        fit_irl(model, s, a, weights=[0.0] * 4, steps=1)


def test_kmeans_is_scikit_learns_and_separates_blobs():
    from sklearn.cluster import KMeans

    rng = np.random.default_rng(0)
    centres = np.array([[0.0, 0.0], [6.0, 0.0], [0.0, 6.0]])
    truth = rng.integers(0, 3, 600)
    x = centres[truth] + rng.normal(size=(600, 2))
    ours = kmeans(torch.from_numpy(x), 3, seed=7).numpy()
    theirs = KMeans(3, n_init=4, random_state=7).fit_predict(x)
    np.testing.assert_array_equal(ours, theirs)
    assert adjusted_rand_score(truth, ours) > 0.95


def test_kmeans_of_fewer_distinct_points_than_clusters_leaves_one_empty_without_a_warning():
    # Identical trajectories' scores: two distinct points for three intentions.
    x = torch.tensor([[0.0, 0.0]] * 4 + [[1.0, 1.0]] * 4, dtype=torch.float64)
    labels = kmeans(x, 3, seed=0)  # the suite turns warnings into errors
    assert len(set(labels.tolist())) == 2
    assert labels[:4].unique().numel() == 1 and labels[4:].unique().numel() == 1


def test_trajectory_scores_equal_loops():
    mdp = random_mdp(n_states=6, n_actions=3, k=2, d=2, seed=5)
    states, actions = [[0, 5, 2], [4, 4, -1]], [[1, 0, 2], [2, 1, -1]]
    got = trajectory_scores(as_pairs(np.array(states), np.array(actions), 6, 3), 2, mdp, block=4)
    phi, succ, probs = mdp.features.double(), mdp.successors, mdp.probs.double()

    def bar(s: int, a: int) -> torch.Tensor:
        return sum(probs[s, a, k] * phi[succ[s, a, k]] for k in range(succ.shape[2]))

    for i in range(2):
        want = torch.zeros(2, dtype=torch.float64)
        for s, a in zip(states[i], actions[i], strict=True):
            if a >= 0:
                want += bar(s, a) - sum(bar(s, b) for b in range(3)) / 3
        assert torch.allclose(got[i], want)


def test_default_split_and_matching():
    assert default_split(3) == (0.6, 0.3, 0.1)
    assert sum(default_split(4)) == pytest.approx(1.0)
    assert default_split(2) == pytest.approx((2 / 3, 1 / 3))
    corr = np.array([[0.1, 0.9], [0.8, 0.2], [0.3, 0.3]])
    assert match_intentions(corr) == [1, 0, None]
    # An empty component (weight 0: never fitted) takes no true intention, though its
    # random reward correlates best with one; a fitted one gets it.
    corr = np.array([[0.7, 0.2], [0.1, 0.35], [0.2, 0.5]])
    assert match_intentions(corr) == [0, None, 1]
    assert match_intentions(corr, [0.5, 0.5, 0.0]) == [0, 1, None]
    assert match_intentions(np.array([[np.nan, 0.2], [0.4, 0.1]])) == [1, 0]


def _two_intentions(n: int, seed: int = 0):
    grid = ObjectGrid(dims=2, size=10, n_objects=8, seed=seed)
    rewards = grid.intention_rewards(2)
    s, a, labels = intention_demos(grid, rewards, (0.7, 0.3), n, 10, 5.0, seed)
    return grid, rewards, s, a, labels


def test_em_log_likelihood_never_decreases():
    grid, _, s, a, _ = _two_intentions(400)
    models = [VRModel(grid.mdp, hidden=(16,), device="cpu", seed=j) for j in range(2)]
    res = fit_irl_mixture(
        models,
        s,
        a,
        beta=5.0,
        iterations=5,
        tol=0.0,
        first_steps=100,
        steps=40,
        fit_options={"eval_every": 10},
    )
    ll = [row["log_likelihood"] for row in res.history]
    assert len(ll) == 5
    assert all(b >= a - 1e-9 * abs(a) for a, b in itertools.pairwise(ll))
    assert ll[-1] > ll[0]
    assert res.weights.sum().item() == pytest.approx(1.0)
    assert res.responsibilities.shape == (400, 2)


def test_em_recovers_two_intentions_on_a_small_grid():
    # Seed 0's two rewards are distinct (Pearson 0.34 with each other).
    grid, rewards, s, a, labels = _two_intentions(2000)
    models = [VRModel(grid.mdp, hidden=(32,), device="cpu", seed=j) for j in range(2)]
    res = fit_irl_mixture(models, s, a, beta=5.0, iterations=10, first_steps=600, steps=150)
    ari = adjusted_rand_score(labels.numpy(), res.assignments.numpy())
    corr = np.array([[pearson(m.reward(), rewards[j]) for j in range(2)] for m in models])
    match = match_intentions(corr)
    assert ari >= 0.9
    assert min(corr[i, j] for i, j in enumerate(match)) >= 0.9
    assert sorted(res.weights.tolist()) == pytest.approx([0.3, 0.7], abs=0.05)


def _bayes_ari(grid: ObjectGrid, rewards: torch.Tensor, s, a, labels, beta: float) -> float:
    """The ARI of the best possible assignment: each trajectory's posterior under the true
    Q* and the true mixing weights (what no fit can beat, in expectation)."""
    pairs, n = _compact(as_pairs(s, a, grid.mdp.n_states, grid.mdp.n_actions))
    log_lik = torch.zeros(n, rewards.shape[0], dtype=torch.float64)
    for j in range(rewards.shape[0]):
        _, q = value_iteration(grid.mdp, rewards[j])
        logp = torch.log_softmax(beta * q, -1)
        log_lik[:, j].index_add_(0, pairs.group, logp[pairs.states, pairs.actions])
    weights = torch.bincount(labels).double() / len(labels)
    return adjusted_rand_score(labels.numpy(), e_step(log_lik, weights)[0].argmax(1).numpy())


@pytest.mark.parametrize("seed", [1, 2])
def test_em_recovers_two_intentions_from_its_own_start(seed):
    # These seeds' k-means starts (scores clustered) led EM to the wrong split (ARI 0.66 and
    # 0.24, one reward at Pearson 0.25 / 0.71); the linear mixture's restarts find the
    # right one. Their trajectories are ambiguous (the best possible assignment, under the
    # true rewards, has ARI 0.79 and 0.52), so the ARI is measured against that.
    grid, rewards, s, a, labels = _two_intentions(2000, seed)
    models = [VRModel(grid.mdp, hidden=(32,), device="cpu", seed=j) for j in range(2)]
    res = fit_irl_mixture(models, s, a, beta=5.0, iterations=10, first_steps=600, steps=150)
    ari = adjusted_rand_score(labels.numpy(), res.assignments.numpy())
    corr = np.array([[pearson(m.reward(), rewards[j]) for j in range(2)] for m in models])
    match = match_intentions(corr)
    assert ari >= _bayes_ari(grid, rewards, s, a, labels, 5.0) - 0.1
    assert min(corr[i, j] for i, j in enumerate(match)) >= 0.85
    assert sorted(res.weights.tolist()) == pytest.approx([0.3, 0.7], abs=0.05)
    assert res.start is not None and res.start.chosen == int(np.argmax(res.start.log_likelihoods))


def test_the_start_sees_the_demonstrations_alone():
    # The start is chosen by training likelihood: the same trajectories give the same
    # start whatever their true intentions are said to be (eval_fn reads the labels) ...
    grid, _, s, a, labels = _two_intentions(400, seed=1)
    starts = []
    for told in (labels, 1 - labels, torch.zeros_like(labels)):
        models = [VRModel(grid.mdp, hidden=(8,), device="cpu", seed=j) for j in range(2)]

        def eval_fn(_models, res, told=told):
            return {"ari": adjusted_rand_score(told.numpy(), res.assignments.numpy())}

        res = fit_irl_mixture(
            models, s, a, beta=5.0, iterations=1, first_steps=5, restarts=3, eval_fn=eval_fn
        )
        starts.append(res.start)
    for other in starts[1:]:
        assert torch.equal(other.responsibilities, starts[0].responsibilities)
        assert other.log_likelihoods == starts[0].log_likelihoods
    # ... and it is the restart of highest likelihood, as linear_start finds on its own.
    pairs, n = _compact(as_pairs(s, a, grid.mdp.n_states, grid.mdp.n_actions))
    alone = linear_start(pairs, n, grid.mdp, 2, restarts=3, seed=0)
    assert alone.log_likelihoods == starts[0].log_likelihoods
    assert alone.chosen == int(np.argmax(alone.log_likelihoods))
    assert torch.equal(alone.responsibilities, starts[0].responsibilities)
    assert alone.responsibilities.sum(1).sub(1).abs().max() < 1e-12


def _select(n_intentions: int, k_values: tuple[int, ...]):
    grid = ObjectGrid(dims=2, size=10, n_objects=2 * n_intentions, seed=0)
    rewards = grid.intention_rewards(n_intentions)
    split = (0.7, 0.3) if n_intentions == 2 else (1.0,)
    s, a, _ = intention_demos(grid, rewards, split, 2000, 10, 5.0, 0)

    def make(k: int) -> list[VRModel]:
        return [VRModel(grid.mdp, hidden=(32,), device="cpu", seed=j) for j in range(k)]

    return select_intentions(
        make, s, a, k_values=k_values, beta=5.0, iterations=6, first_steps=600, steps=150
    )


def test_one_intention_is_not_counted_twice():
    sel = _select(1, (1, 2))
    # Two networks fit one intention's trajectories better, region by region, but their
    # rewards are the same: K = 2 does not compete.
    assert sel.reward_correlation[1] > 0.9 and not sel.distinct[1]
    assert sel.chosen == 1


@pytest.mark.slow
def test_held_out_likelihood_chooses_two_intentions():
    sel = _select(2, (1, 2, 3))
    assert sel.chosen == 2
    assert sel.heldout_ll[1] > sel.heldout_ll[0] + 4 * sel.heldout_se[0]


def test_weighted_demonstrations_keep_their_weights_in_the_mixture():
    # A weighted DemoPairs: the E-step's trajectory likelihoods and the M-step's fit both
    # weigh each pair (responsibilities multiply the pairs' own weights, not replace them).
    mdp = random_mdp(n_states=6, n_actions=3, k=2, d=2, seed=5)
    pairs = as_pairs(np.array([[0, 5, 2], [4, 4, 1]]), np.array([[1, 0, 2], [2, 1, 0]]), 6, 3)
    w = torch.tensor([0.0, 3.0]).index_select(0, pairs.group)
    weighted = type(pairs)(pairs.states, pairs.actions, pairs.group, w)
    model = VRModel(mdp, hidden=(4,), device="cpu", seed=0)
    plain = trajectory_log_likelihoods([model], pairs, 2, Boltzmann(1.0))
    got = trajectory_log_likelihoods([model], weighted, 2, Boltzmann(1.0))
    torch.testing.assert_close(got, plain * torch.tensor([[0.0], [3.0]], dtype=torch.float64))
    both = weighted.weighted(torch.tensor([0.5, 2.0]))
    torch.testing.assert_close(
        both.weight, w * torch.tensor([0.5, 2.0]).index_select(0, pairs.group)
    )


def test_a_mixture_refuses_a_motion_model_its_components_would_share():
    grid, _, s, a, _ = _two_intentions(20)
    models = [VRModel(grid.mdp, hidden=(4,), device="cpu", seed=j) for j in range(2)]
    with pytest.raises(ValueError, match="motion: fit_irl_mixture takes"):
        fit_irl_mixture(models, s, a, motion="reference", iterations=1)


def test_a_weighted_fit_whose_weight_is_all_held_out_fits_every_pair():
    # All the weight on the trajectories the hold-out draws (a mixture's rare intention):
    # the fit takes every pair instead of dividing by a training weight of 0.
    grid, _, s, a, _ = _two_intentions(20)
    pairs = as_pairs(s, a, grid.mdp.n_states, grid.mdp.n_actions)
    from vrirl.demos import holdout_mask

    held = holdout_mask(torch.arange(20), 0.1, 0)
    assert held is not None
    model = VRModel(grid.mdp, hidden=(4,), device="cpu", seed=0)
    res = fit_irl(model, pairs, None, beta=5.0, steps=5, holdout=0.1, seed=0,
                  weights=held.float())  # fmt: skip
    assert all(math.isfinite(r["loss"]) for r in res.history)
    assert "holdout_loss" not in res.history[-1]


def test_a_start_with_a_trajectory_in_no_intention_is_refused():
    grid = ObjectGrid(dims=2, size=4, n_objects=2, seed=0)
    s, a = grid.sample_demos(6, 4, beta=3.0, seed=0)
    init = np.full((6, 2), 0.5)
    init[2] = 0.0  # the mixing weights of the first E-step would sum to 5/6
    models = [VRModel(grid.mdp, hidden=(4,), device="cpu", seed=i) for i in range(2)]
    with pytest.raises(ValueError, match="init: row 2 sums to 0"):
        fit_irl_mixture(models, s, a, beta=3.0, init=init, iterations=1)


class _Stop(Exception):
    pass


def _stop_at(row_count: int):
    """A callback that interrupts EM once it has reported ``row_count`` rows (after that
    iteration's state is saved, as a killed process would be)."""
    rows = []

    def callback(row):
        rows.append(row)
        if len(rows) == row_count:
            raise _Stop

    return callback


def test_an_interrupted_mixture_resumes_to_the_uninterrupted_result(tmp_path):
    """EM saved after every iteration: continued from its file (into models of other
    initial parameters, which the file replaces), it takes the same path to the same
    mixture; a finished file gives its result whole; other settings are refused."""
    grid, _, s, a, _ = _two_intentions(60)
    opts = {"iterations": 4, "first_steps": 60, "steps": 20, "restarts": 2, "tol": 0.0}

    def models(k, seed=0):
        return [VRModel(grid.mdp, hidden=(16,), device="cpu", seed=seed + j) for j in range(k)]

    want = fit_irl_mixture(models(2), s, a, seed=0, **opts)
    path = tmp_path / "em.pt"
    with pytest.raises(_Stop):
        fit_irl_mixture(models(2), s, a, seed=0, checkpoint=path, callback=_stop_at(2), **opts)
    rows = []
    got_models = models(2, seed=50)
    got = fit_irl_mixture(
        got_models, s, a, seed=0, checkpoint=path, resume=True, callback=rows.append, **opts
    )
    assert got.iterations == want.iterations == 4 and len(rows) == 4  # 2 replayed, 2 new
    assert [r["log_likelihood"] for r in got.history] == [r["log_likelihood"] for r in want.history]
    assert torch.equal(got.weights, want.weights)
    assert torch.equal(got.responsibilities, want.responsibilities)
    again = fit_irl_mixture(models(2, seed=70), s, a, seed=0, checkpoint=path, resume=True, **opts)
    assert again.log_likelihood == want.log_likelihood and again.iterations == 4
    with pytest.raises(ValueError, match=r"settings\.steps: saved 20, now 30"):
        fit_irl_mixture(
            models(2), s, a, seed=0, checkpoint=path, resume=True, **{**opts, "steps": 30}
        )


def test_an_interrupted_choice_of_k_resumes_to_the_same_choice(tmp_path):
    """select_intentions keeps every K's EM state in one file: a resumed selection takes
    the finished K whole and continues the one interrupted."""
    grid, _, s, a, _ = _two_intentions(60)
    opts = {"iterations": 3, "first_steps": 60, "steps": 20, "restarts": 2, "tol": 0.0}

    def models(k, seed=0):
        return [VRModel(grid.mdp, hidden=(16,), device="cpu", seed=seed + j) for j in range(k)]

    want = select_intentions(models, s, a, k_values=(1, 2), seed=0, **opts)
    path = tmp_path / "em.pt"
    with pytest.raises(_Stop):  # K = 1's three iterations, then K = 2's first
        select_intentions(
            models, s, a, k_values=(1, 2), seed=0, checkpoint=path, callback=_stop_at(4), **opts
        )
    got = select_intentions(
        lambda k: models(k, 40), s, a, k_values=(1, 2), seed=0, checkpoint=path, resume=True, **opts
    )
    assert got.heldout_ll == want.heldout_ll and got.chosen == want.chosen
    for k in (1, 2):
        assert got.results[k].log_likelihood == want.results[k].log_likelihood


def test_one_intention_reports_no_start_no_pair_and_no_agreement():
    """K = 1 reported a start of log-likelihood 0.0 after 0 iterations, a largest reward
    correlation of 0.0 and (with one true intention) an ARI of 1.0: measurements of
    nothing, now None."""
    from vrirl.experiments.mixture import assignment_ari
    from vrirl.fit.mixture.select import _largest_correlation

    grid, _, s, a, labels = _two_intentions(40)
    models = [VRModel(grid.mdp, hidden=(8,), device="cpu", seed=0)]
    res = fit_irl_mixture(models, s, a, iterations=1, first_steps=5)
    assert res.start is None
    assert _largest_correlation(models) is None
    one = torch.zeros(5, dtype=torch.int64)
    assert assignment_ari(one, one) is None
    assert assignment_ari(labels, torch.zeros_like(labels)) == pytest.approx(0.0)


def test_the_em_checkpoints_arguments_are_checked(tmp_path):
    """resume without a checkpoint ran a fresh fit; numpy-typed fit options were left out
    of the saved settings, so a resume with others was accepted; select_intentions took
    a models= keyword and dropped it."""
    grid, _, s, a, _ = _two_intentions(40)

    def models(k):
        return [VRModel(grid.mdp, hidden=(8,), device="cpu", seed=j) for j in range(k)]

    opts = {"iterations": 1, "first_steps": 5, "restarts": 1}
    with pytest.raises(ValueError, match=r"^resume: needs the checkpoint file"):
        fit_irl_mixture(models(2), s, a, resume=True, **opts)
    with pytest.raises(ValueError, match=r"^resume: needs the checkpoint file"):
        select_intentions(models, s, a, k_values=(1,), resume=True, **opts)
    path = tmp_path / "em.pt"
    fit_irl_mixture(models(2), s, a, checkpoint=path, fit_options={"lr": np.float32(0.01)}, **opts)
    with pytest.raises(ValueError, match=r"fit_options\.lr: saved 0\.00999"):
        fit_irl_mixture(
            models(2), s, a, checkpoint=path, resume=True, fit_options={"lr": 0.5}, **opts
        )
    with pytest.raises(TypeError, match="unexpected keyword 'models'"):
        select_intentions(models, s, a, k_values=(1,), models=models(1), **opts)


def _mixture_under_a_group(rank: int, world: int, port: int, folder: str) -> None:
    from pathlib import Path

    import torch.distributed as dist

    join_gloo(rank, world, port)
    try:
        grid, _, s, a, _ = _two_intentions(20)
        models = [VRModel(grid.mdp, hidden=(8,), device="cpu", seed=j) for j in range(2)]
        try:
            fit_irl_mixture(models, s, a, iterations=1, first_steps=2)
            said = "fitted"
        except ValueError as exc:
            said = str(exc)
        Path(folder, f"rank{rank}.txt").write_text(said)
    finally:
        dist.destroy_process_group()


def test_a_mixture_under_a_process_group_is_refused_on_every_rank(tmp_path):
    """Each M-step's weighted fit was sharded without its weights: every rank failed with
    "weights: supported in single-process fits only (no shard)", which named no cause."""
    import torch.multiprocessing as mp

    mp.spawn(_mixture_under_a_group, args=(2, free_port(), str(tmp_path)), nprocs=2, join=True)
    for rank in range(2):
        said = (tmp_path / f"rank{rank}.txt").read_text()
        assert said.startswith("models: a mixture is fitted in one process; this is rank"), said


def test_kmeans_of_fewer_points_than_clusters_leaves_the_rest_empty():
    # select_intentions fits K on four-fifths of the trajectories: with 5 trajectories and
    # K = 5, scikit-learn's KMeans refused 4 samples for 5 clusters.
    x = torch.tensor([[0.0], [1.0], [2.0], [3.0]], dtype=torch.float64)
    labels = kmeans(x, 5, seed=0)
    assert sorted(labels.tolist()) == [0, 1, 2, 3]


def _one_intention_demos():
    """80 trajectories of one intention on a 5² grid (a fast select_intentions)."""
    grid = ObjectGrid(dims=2, size=5, n_objects=2, seed=0)
    s, a, _ = intention_demos(grid, grid.intention_rewards(1), (1.0,), 80, 6, 5.0, 0)

    def make(k: int) -> list[VRModel]:
        return [VRModel(grid.mdp, hidden=(8,), device="cpu", seed=j) for j in range(k)]

    opts = {"beta": 5.0, "iterations": 1, "first_steps": 30, "restarts": 1, "duplicate": 1.0}
    return grid, s, a, make, opts


def test_the_chosen_k_does_not_depend_on_the_order_of_k_values():
    """chosen was the first K listed within two SE of the best, not the smallest: on one
    intention, (1, 2) chose 1 and (2, 1) chose 2 from the same numbers. The candidates are
    now fitted and reported ascending, and a repeated K is refused."""
    _, s, a, make, opts = _one_intention_demos()
    up = select_intentions(make, s, a, k_values=(1, 2), **opts)
    down = select_intentions(make, s, a, k_values=(2, 1), **opts)
    best = max(ll for ll, d in zip(up.heldout_ll, up.distinct, strict=True) if d)
    rows = zip(up.k_values, up.heldout_ll, up.heldout_se, up.distinct, strict=True)
    smallest = min(k for k, ll, se, d in rows if d and best - ll <= 2.0 * se)
    assert up.chosen == down.chosen == smallest
    assert up.k_values == down.k_values == [1, 2]
    assert down.heldout_ll == up.heldout_ll and down.heldout_se == up.heldout_se
    with pytest.raises(ValueError, match=r"^k_values: expected distinct .*\[1\] twice"):
        select_intentions(make, s, a, k_values=(1, 2, 1), **opts)


def test_select_intentions_fits_on_the_training_trajectories_alone():
    """The protocol: the held-out trajectories are scored, never fitted. Other actions on
    them change their score and nothing the fits found (models, responsibilities,
    likelihoods), and every result covers the training trajectories alone."""
    grid, s, a, make, opts = _one_intention_demos()
    want = select_intentions(make, s, a, k_values=(1, 2), **opts)
    held = want.heldout
    assert 0 < int(held.sum()) < len(held)
    other = a.clone()
    other[held] = (other[held] + 1) % grid.mdp.n_actions  # every held-out action changed
    got = select_intentions(make, s, other, k_values=(1, 2), **opts)
    assert torch.equal(got.heldout, held)
    assert got.heldout_ll != want.heldout_ll  # the perturbation reached the scoring
    for k in (1, 2):
        assert want.results[k].responsibilities.shape == (len(held) - int(held.sum()), k)
        assert got.results[k].log_likelihood == want.results[k].log_likelihood
        assert torch.equal(got.results[k].responsibilities, want.results[k].responsibilities)
        for m_got, m_want in zip(got.models[k], want.models[k], strict=True):
            for name, p in m_want.state_dict().items():
                assert torch.equal(m_got.state_dict()[name], p), name


def test_a_resume_on_other_pair_weights_is_refused(tmp_path):
    """The EM checkpoint did not fingerprint the pairs' own weights: a resume with other
    weights was accepted and returned the first fit. It is refused, naming the weights,
    as fit_irl's checkpoint refuses it."""
    from vrirl.checkpoint import CheckpointError

    grid, _, s, a, _ = _two_intentions(20)
    pairs = as_pairs(s, a, grid.mdp.n_states, grid.mdp.n_actions)

    def weighted(w: torch.Tensor):
        return type(pairs)(pairs.states, pairs.actions, pairs.group, w, pairs.n_groups)

    ones = weighted(torch.ones(len(pairs)))
    other = weighted((pairs.group % 2 == 0).float() * 3.0)

    def models():
        return [VRModel(grid.mdp, hidden=(4,), device="cpu", seed=j) for j in range(2)]

    opts = {"beta": 5.0, "iterations": 1, "first_steps": 5, "restarts": 1}
    path = tmp_path / "em.pt"
    first = fit_irl_mixture(models(), ones, None, checkpoint=path, **opts)
    again = fit_irl_mixture(models(), ones, None, checkpoint=path, resume=True, **opts)
    assert again.log_likelihood == first.log_likelihood
    with pytest.raises(CheckpointError, match=r"weights\.hash: the values differ"):
        fit_irl_mixture(models(), other, None, checkpoint=path, resume=True, **opts)


def test_a_weight_0_trajectory_does_not_pull_the_start():
    """trajectory_scores and linear_start read no pair weight: a weight-0 trajectory
    pulled the start like any other. Its scores are now 0, its actions change nothing,
    and its posterior is the prior (its likelihood is 1 under every intention)."""
    grid = ObjectGrid(dims=2, size=5, n_objects=4, seed=0)
    s, a, _ = intention_demos(grid, grid.intention_rewards(2), (0.5, 0.5), 40, 6, 5.0, 0)
    pairs, n = _compact(as_pairs(s, a, grid.mdp.n_states, grid.mdp.n_actions))
    odd = pairs.group % 2 == 1
    w = torch.where(odd, 0.0, 5.0)
    weighted = type(pairs)(pairs.states, pairs.actions, pairs.group, w, n)
    moved = torch.where(odd, (pairs.actions + 1) % grid.mdp.n_actions, pairs.actions)
    other = type(pairs)(pairs.states, moved, pairs.group, w, n)
    plain_scores = trajectory_scores(pairs, n, grid.mdp)
    scores = trajectory_scores(weighted, n, grid.mdp)
    per_traj = torch.tensor([0.0, 5.0], dtype=torch.float64)[(torch.arange(n) + 1) % 2]
    torch.testing.assert_close(scores, plain_scores * per_traj[:, None])
    assert torch.equal(trajectory_scores(other, n, grid.mdp), scores)
    got = linear_start(weighted, n, grid.mdp, 2, restarts=2)
    moved_start = linear_start(other, n, grid.mdp, 2, restarts=2)
    torch.testing.assert_close(moved_start.responsibilities, got.responsibilities)
    assert moved_start.log_likelihoods == pytest.approx(got.log_likelihoods, rel=1e-12)
    prior = got.responsibilities[1::2]  # the weight-0 (odd) trajectories
    torch.testing.assert_close(prior, prior[:1].expand_as(prior))


def test_a_component_whose_mass_lies_on_weight_0_pairs_is_left_empty():
    """The empty-component test read the responsibilities alone: a component whose mass
    sat on weight-0 pairs went to fit_irl with all-zero weights, and EM raised mid-fit
    ("every demonstrated pair has weight 0"). It is skipped, as one with no mass is."""
    grid = ObjectGrid(dims=2, size=4, n_objects=2, seed=0)
    s, a = grid.sample_demos(3, 4, beta=3.0, seed=0)
    p = as_pairs(s, a, grid.mdp.n_states, grid.mdp.n_actions)
    w = torch.tensor([1.0, 1.0, 0.0])[p.group]
    weighted = type(p)(p.states, p.actions, p.group, w, p.n_groups)
    init = np.array([[1.0, 0.0], [1.0, 0.0], [0.0, 1.0]])  # intention 1: trajectory 2 alone
    models = [VRModel(grid.mdp, hidden=(4,), device="cpu", seed=j) for j in range(2)]
    before = copy.deepcopy(models[1].state_dict())
    res = fit_irl_mixture(
        models, weighted, None, beta=3.0, init=init, iterations=1, first_steps=5, steps=5
    )
    assert res.history[0]["m_steps"] == [5, 0]  # intention 1 not fitted
    for name, value in models[1].state_dict().items():
        assert torch.equal(value, before[name]), name
    assert bool(torch.isfinite(res.responsibilities).all())


def test_a_resume_into_models_of_another_activation_or_backup_is_refused(tmp_path):
    """The EM checkpoint recorded a component's parameter shapes alone: a resume into
    ReLU models (same shapes) continued a tanh fit with another network, and one into
    a LogSumExp backup read other rewards (eq. 8) from the same f. Both are refused,
    naming the setting, as fit_irl's checkpoint refuses them; other seeds still resume."""
    from vrirl.checkpoint import CheckpointError

    grid, _, s, a, _ = _two_intentions(20)

    def models(seed=0, **kw):
        return [VRModel(grid.mdp, hidden=(4,), device="cpu", seed=seed + j, **kw) for j in (0, 1)]

    opts = {"beta": 5.0, "iterations": 1, "first_steps": 5, "restarts": 1}
    path = tmp_path / "em.pt"
    first = fit_irl_mixture(models(), s, a, checkpoint=path, **opts)
    again = fit_irl_mixture(models(seed=9), s, a, checkpoint=path, resume=True, **opts)
    assert again.log_likelihood == first.log_likelihood
    with pytest.raises(CheckpointError, match=r"component\.activation: saved 'tanh', now 'relu'"):
        fit_irl_mixture(models(activation="relu"), s, a, checkpoint=path, resume=True, **opts)
    with pytest.raises(CheckpointError, match=r"component\.backup: saved 'Max'"):
        fit_irl_mixture(models(backup="logsumexp"), s, a, checkpoint=path, resume=True, **opts)


@pytest.mark.parametrize("name", ["steps", "holdout", "beta", "seed", "weights", "motion"])
def test_fit_options_the_m_step_sets_itself_are_refused_before_any_fit(name):
    """fit_options={"steps": 50} raised fit_irl's bare TypeError ("multiple values for
    keyword argument"), and only after the linear start had run."""
    grid, _, s, a, _ = _two_intentions(10)
    models = [VRModel(grid.mdp, hidden=(4,), device="cpu", seed=j) for j in (0, 1)]
    with pytest.raises(ValueError, match=rf"fit_options: '{name}' is set by the mixture fit"):
        fit_irl_mixture(models, s, a, fit_options={name: 1})


def test_a_constant_reward_does_not_make_the_duplicate_check_depend_on_order():
    """A component with a constant reward (f = 0: never fitted) has no Pearson with the
    others (NaN), and max over a list holding NaN depends on where the NaN stands: the K
    counted as distinct in one order and as a duplicate in the other."""
    from vrirl.fit.mixture.select import _largest_correlation

    grid, *_ = _two_intentions(2)
    a, b = (VRModel(grid.mdp, hidden=(8,), device="cpu", seed=j) for j in (1, 2))
    flat = VRModel(grid.mdp, hidden=(8,), device="cpu", seed=3, out_scale=0.0)
    with torch.no_grad():
        want = pearson(a.reward(), b.reward())
    assert abs(want) < 0.9
    for order in itertools.permutations([a, b, flat]):
        assert _largest_correlation(list(order)) == want
    assert _largest_correlation([a, flat]) is None  # a varying and a constant: no pair
    flat2 = VRModel(grid.mdp, hidden=(8,), device="cpu", seed=4, out_scale=0.0)
    assert _largest_correlation([flat, a, flat2]) == 1.0  # two constants: one intention


def test_an_em_file_from_before_the_component_was_recorded_still_resumes(tmp_path, monkeypatch):
    import vrirl.fit.mixture.em as em_module

    grid, _, s, a, _ = _two_intentions(20)

    def models():
        return [VRModel(grid.mdp, hidden=(4,), device="cpu", seed=j) for j in range(2)]

    opts = {"beta": 5.0, "iterations": 1, "first_steps": 5, "restarts": 1}
    path = tmp_path / "em.pt"
    real = em_module.em_config

    def older(*args):  # the configuration the version before wrote
        return {k: v for k, v in real(*args).items() if k != "component"}

    monkeypatch.setattr(em_module, "em_config", older)
    first = fit_irl_mixture(models(), s, a, checkpoint=path, **opts)
    monkeypatch.setattr(em_module, "em_config", real)
    again = fit_irl_mixture(models(), s, a, checkpoint=path, resume=True, **opts)
    assert again.log_likelihood == first.log_likelihood
