"""The reference-measure motion model ``P(a|s) ∝ pi0(a) exp(b Q(s, a))`` and its learned b.

Hand-derived log-probabilities, the rationality MLE against ``pi0``, ``pi0`` read from the
training pairs only (tabular and continuous fits), and the learned b: the rescaling that
pins f's scale leaves the likelihood unchanged, and b is then identified (fits started from
different b agree).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from vrirl import VRModel, fit_irl
from vrirl.demos import as_pairs, split_holdout
from vrirl.dynamics import StepModel
from vrirl.envs.grid import ObjectGrid
from vrirl.equations import (
    boltzmann_log_prob,
    counts_nll,
    frequency_log_prob,
    rationality_mle,
    reference_log_prob,
    softmax_counts_nll,
)
from vrirl.fit import fit_irl_continuous
from vrirl.fit.continuous import _split
from vrirl.motion import Boltzmann, Reference, counts_nll_of, get_motion


def test_reference_log_prob_by_hand():
    q = torch.tensor([[0.0, 1.0], [2.0, 0.0]])
    pi0 = torch.tensor([0.75, 0.25])
    got = reference_log_prob(q, 2.0, pi0.log())
    # Row 0: weights 0.75 and 0.25 e^2; row 1: 0.75 e^4 and 0.25.
    w0 = torch.tensor([0.75, 0.25 * math.exp(2.0)])
    w1 = torch.tensor([0.75 * math.exp(4.0), 0.25])
    want = torch.stack([(w0 / w0.sum()).log(), (w1 / w1.sum()).log()])
    torch.testing.assert_close(got, want)
    # b = 0 is pi0 itself; a uniform pi0 is eq. 9.
    torch.testing.assert_close(reference_log_prob(q, 0.0, pi0.log()), pi0.log().expand(2, 2))
    uniform = torch.full((2,), math.log(0.5))
    torch.testing.assert_close(reference_log_prob(q, 2.0, uniform), boltzmann_log_prob(q, 2.0))


def test_frequency_log_prob_is_add_one_smoothed():
    got = frequency_log_prob(torch.tensor([3.0, 0.0, 1.0]))
    torch.testing.assert_close(got, torch.tensor([4 / 7, 1 / 7, 2 / 7]).double().log())


def test_rationality_mle_recovers_beta_against_a_reference():
    gen = torch.Generator().manual_seed(0)
    q = torch.randn(20000, 5, generator=gen, dtype=torch.float64)
    pi0 = torch.tensor([0.5, 0.2, 0.15, 0.1, 0.05], dtype=torch.float64)
    probs = reference_log_prob(q, 1.7, pi0.log()).exp()
    actions = torch.multinomial(probs, 1, generator=gen).squeeze(1)
    assert rationality_mle(q, actions, log_pi0=pi0.log()) == pytest.approx(1.7, rel=0.05)
    # Actions drawn from pi0 alone carry no information about Q: beta_hat is about 0.
    plain = torch.multinomial(pi0.expand(20000, 5), 1, generator=gen).squeeze(1)
    assert rationality_mle(q, plain, log_pi0=pi0.log()) < 0.05


def test_get_motion_and_binding():
    mot = get_motion("reference", 2.0)
    assert isinstance(mot, Reference) and mot.log_pi0 is None and mot.beta == pytest.approx(2.0)
    with pytest.raises(ValueError, match="no reference measure"):
        mot.log_prob(torch.zeros(1, 3))
    bound = mot.bind(torch.tensor([0, 0, 2]), 3)
    torch.testing.assert_close(bound.log_pi0, torch.tensor([3 / 6, 1 / 6, 2 / 6]).log())
    assert bound.bind(torch.tensor([1, 1]), 3) is bound  # a given pi0 is kept


def _demos(seed: int = 1) -> tuple[ObjectGrid, torch.Tensor, torch.Tensor]:
    grid = ObjectGrid(dims=2, size=5, n_objects=3, seed=seed)
    s, a = grid.sample_demos(40, 8, beta=3.0, seed=seed)
    return grid, torch.as_tensor(s), torch.as_tensor(a)


def test_tabular_fit_reads_pi0_from_the_training_pairs_only():
    grid, s, a = _demos()
    model = VRModel(grid.mdp, hidden=(8,), device="cpu")
    res = fit_irl(model, s, a, motion="reference", steps=5, holdout=0.25, seed=3)
    pairs = as_pairs(s, a, grid.mdp.n_states, grid.mdp.n_actions)
    train, _ = split_holdout(pairs, 0.25, 3)
    n_actions = grid.mdp.n_actions
    want = frequency_log_prob(torch.bincount(train.actions, minlength=n_actions)).float()
    torch.testing.assert_close(res.motion.log_pi0, want)
    every = frequency_log_prob(torch.bincount(pairs.actions, minlength=n_actions)).float()
    assert not torch.allclose(res.motion.log_pi0, every)  # the held-out pairs are not in it


def test_rescale_leaves_the_likelihood_unchanged():
    grid, _, a = _demos()
    model = VRModel(grid.mdp, hidden=(8,), device="cpu")
    mot = Reference(1.5, learn_beta=True).bind(a, grid.mdp.n_actions)
    with torch.no_grad():
        before = mot.log_prob(model.q())
        mot.rescale(model.f_net.layers[-1], 0.37)
        after = mot.log_prob(model.q())
    torch.testing.assert_close(after, before, rtol=1e-5, atol=1e-5)
    assert mot.beta == pytest.approx(1.5 * 0.37, rel=1e-6)


def test_learned_beta_is_identified_from_any_start():
    """b and f's scale trade off; with f's scale pinned (unit RMS spread of Q), fits started
    at b = 0.3 and b = 5 find the same b and the same likelihood."""
    grid, s, a = _demos()
    fits = []
    for b0 in (0.3, 5.0):
        model = VRModel(grid.mdp, hidden=(16,), device="cpu", seed=0)
        mot = Reference(b0, learn_beta=True)
        res = fit_irl(model, s, a, motion=mot, steps=600, lr=1e-2, holdout=0.0, eval_every=100)
        with torch.no_grad():
            q = model.q()
        rows = torch.unique(s.reshape(-1))
        spread = float((q[rows] - q[rows].mean()).square().mean().sqrt())
        fits.append((res.motion.beta, res.history[-1]["loss"], spread))
    (b1, l1, s1), (b2, l2, s2) = fits
    assert b1 > 0.5 and b2 > 0.5
    assert b1 == pytest.approx(b2, rel=0.15), fits
    assert l1 == pytest.approx(l2, abs=0.02), fits
    assert s1 == pytest.approx(1.0, rel=0.1) and s2 == pytest.approx(1.0, rel=0.1), fits


def test_reference_fit_explains_more_than_pi0():
    grid, s, a = _demos()
    model = VRModel(grid.mdp, hidden=(16,), device="cpu", seed=0)
    res = fit_irl(model, s, a, motion=Reference(learn_beta=True), steps=400, holdout=0.0)
    pi0 = res.motion.log_pi0
    pi0_nll = float(-pi0[a.reshape(-1)].mean())
    assert res.history[-1]["loss"] < pi0_nll - 0.2  # the reward explains what pi0 does not


def test_continuous_fit_reads_pi0_from_the_training_frames_only():
    rng = np.random.default_rng(0)
    moves = torch.tensor([[0.1, 0.0], [0.0, 0.1]])

    def step(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        succ = (x[:, None, :] + moves[None])[:, :, None, :]  # [B, A, 1, d]
        return succ, torch.ones(x.shape[0], 2, 1)

    mdp = StepModel(step, 2, 2, 0.9)
    xs = [torch.as_tensor(rng.normal(size=(30, 2)), dtype=torch.float32) for _ in range(6)]
    group = torch.cat([torch.full((30,), i) for i in range(6)])
    train_idx, held_idx = _split(group, 0.34, 0)
    assert held_idx is not None
    held = set(group[held_idx].tolist())
    # The held-out trajectories take action 1 throughout, the others 0 (one of them 1).
    acts = [torch.full((30,), int(i in held or i == min(set(range(6)) - held))) for i in range(6)]
    model = VRModel(mdp, hidden=(4,), device="cpu")
    res = fit_irl_continuous(model, xs, acts, motion="reference", steps=3, holdout=0.34, seed=0)
    a = torch.cat(acts)
    want = frequency_log_prob(torch.bincount(a[train_idx], minlength=2)).float()
    torch.testing.assert_close(res.motion.log_pi0, want)
    every = frequency_log_prob(torch.bincount(a, minlength=2)).float()
    assert not torch.allclose(res.motion.log_pi0, every)


def _composed(q, counts, n, beta, log_pi0):
    return counts_nll(reference_log_prob(q, beta, log_pi0), counts, n), q.mean()


@pytest.mark.parametrize("pi0_shape", [None, "actions", "rows"])
@pytest.mark.parametrize("learn_beta", [False, True])
def test_softmax_counts_nll_matches_the_composition_and_its_gradients(pi0_shape, learn_beta):
    # The closed-form backward against autograd through log_softmax, in double precision:
    # Q's, b's and pi0's gradients, through both outputs (the centre term weights the mean).
    gen = torch.Generator().manual_seed(3)
    q = torch.randn(7, 5, generator=gen, dtype=torch.float64)
    counts = torch.randint(0, 4, (7, 5), generator=gen).double()
    counts[2] = 0  # a state without demonstrations
    shapes = {None: None, "actions": (5,), "rows": (7, 5)}
    pi0 = None
    if pi0_shape is not None:
        pi0 = torch.randn(shapes[pi0_shape], generator=gen, dtype=torch.float64)
        pi0 = pi0.log_softmax(-1).requires_grad_()
    inputs = [q.requires_grad_()] + ([pi0] if pi0 is not None else [])
    beta = torch.tensor(1.7, dtype=torch.float64, requires_grad=True) if learn_beta else 1.7
    if learn_beta:
        inputs.append(beta)
    got = softmax_counts_nll(q, counts, 11.0, beta, pi0)
    want = _composed(q, counts, 11.0, beta, pi0)
    torch.testing.assert_close(got, want)
    grads = [torch.autograd.grad(out[0] + 0.3 * out[1].square(), inputs) for out in (got, want)]
    for g, w in zip(*grads, strict=True):
        torch.testing.assert_close(g, w)
    b = torch.tensor(1.7, dtype=torch.float64, requires_grad=learn_beta)
    assert torch.autograd.gradcheck(
        lambda q, b: softmax_counts_nll(q, counts, 11.0, b, pi0), (q, b)
    )


def test_counts_nll_of_by_hand_and_for_a_plug_in_model():
    # Two actions, Q = [0, log 3] at b = 1: P = [1/4, 3/4]; counts [1, 2] over n = 3 pairs.
    q = torch.tensor([[0.0, math.log(3.0)]])
    counts = torch.tensor([[1.0, 2.0]])
    expected = -(math.log(0.25) + 2 * math.log(0.75)) / 3
    nll, mean = counts_nll_of(Boltzmann(1.0), q, counts, 3)
    assert nll.item() == pytest.approx(expected, rel=1e-6)
    assert mean.item() == pytest.approx(math.log(3.0) / 2, rel=1e-6)

    class Plugin:  # a motion model without softmax_logits: log_prob composed with eq. 11
        backup = None

        def log_prob(self, q):
            return torch.log_softmax(q, -1)

    nll, _ = counts_nll_of(Plugin(), q, counts, 3)
    assert nll.item() == pytest.approx(expected, rel=1e-6)
    with pytest.raises(ValueError, match="pi0 has 3"):
        counts_nll_of(Reference(1.0, log_pi0=torch.zeros(3)), q, counts, 3)


def test_continuous_fit_with_a_learned_b_pins_fs_scale_from_any_start():
    """As on the tabular path, b and f's scale trade off: the continuous fit rescales f's
    output layer once it ends, to a unit RMS spread of Q over the training frames, so fits
    started at b = 0.3 and b = 5 both end at Q's unit spread."""
    rng = np.random.default_rng(1)
    moves = torch.tensor([[0.2, 0.0], [0.0, 0.2], [-0.2, -0.2]])

    def step(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        succ = (x[:, None, :] + moves[None])[:, :, None, :]  # [B, A, 1, d]
        return succ, torch.ones(x.shape[0], 3, 1)

    mdp = StepModel(step, 3, 2, 0.9)
    xs = [torch.as_tensor(rng.normal(size=(40, 2)), dtype=torch.float32) for _ in range(5)]
    # A Boltzmann demonstrator toward (1, 1): Q = minus the successor's squared distance.
    gen = torch.Generator().manual_seed(0)
    logits = [-4.0 * ((x[:, None, :] + moves[None]) - 1.0).square().sum(-1) for x in xs]
    acts = [torch.multinomial(z.softmax(-1), 1, generator=gen).squeeze(1) for z in logits]
    fits = []
    for b0 in (0.3, 5.0):
        model = VRModel(mdp, hidden=(8,), device="cpu", seed=0)
        res = fit_irl_continuous(model, xs, acts, motion=Reference(b0, learn_beta=True),
                                 steps=400, lr=3e-2, holdout=0.0, eval_every=100)  # fmt: skip
        with torch.no_grad():
            q = model.q(torch.cat(xs))
        fits.append((res.motion.beta, float((q - q.mean()).square().mean().sqrt())))
    (_, s1), (_, s2) = fits
    assert s1 == pytest.approx(1.0, rel=1e-2) and s2 == pytest.approx(1.0, rel=1e-2), fits


def _weighted_problem():
    grid = ObjectGrid(dims=2, size=4, n_objects=2, seed=0)
    s, a = grid.sample_demos(30, 4, 3.0, seed=0)
    a = a.clone()
    a[15:] = 2  # the second half always takes action 2: its weight 0 must not count
    return grid, s, a


def test_pi0_counts_the_pairs_by_their_weights():
    """The likelihood was weighted but pi0 was not: trajectories of weight 0 still shaped
    it (pi0 of action 2: 0.667 with them, 0.344 without), so weighting them 0 was not
    dropping them."""
    grid, s, a = _weighted_problem()
    weights = torch.cat([torch.ones(15), torch.zeros(15)])
    fits = []
    for states, actions, w in ((s, a, weights), (s[:15], a[:15], None)):
        model = VRModel(grid.mdp, hidden=(8,), device="cpu", seed=0)
        res = fit_irl(model, states, actions, motion="reference", weights=w, steps=40,
                      holdout=0.0)  # fmt: skip
        fits.append((model.f().detach(), res.motion.log_pi0))
    torch.testing.assert_close(fits[0][1], fits[1][1])
    torch.testing.assert_close(fits[0][0], fits[1][0], rtol=1e-5, atol=1e-6)


def test_a_resume_compares_a_motion_objects_settings_not_its_text(tmp_path):
    """The checkpoint recorded str(motion): a motion object of the user's own held its
    memory address, so it never resumed; a Reference printed its pi0's size alone, so one
    with another pi0 resumed another fit."""
    from vrirl.checkpoint import CheckpointError

    grid, s, a = _weighted_problem()

    class Plain:  # a MotionModel of the user's own: eq. 9 at b = 2
        backup = None

        def log_prob(self, q):
            return torch.log_softmax(2.0 * q, dim=-1)

    def fit(motion, path, resume=False):
        model = VRModel(grid.mdp, hidden=(8,), device="cpu", seed=0)
        return fit_irl(model, s, a, motion=motion, steps=10, eval_every=5,
                       checkpoint=path, resume=resume)  # fmt: skip

    first = fit(Plain(), tmp_path / "plain.pt")
    again = fit(Plain(), tmp_path / "plain.pt", resume=True)  # another object, same model
    assert again.history == first.history
    pi0 = torch.log(torch.tensor([0.6] + [0.4 / 8] * 8))
    fit(Reference(1.0, log_pi0=pi0), tmp_path / "ref.pt")
    other = torch.log(torch.tensor([0.1] + [0.9 / 8] * 8))
    with pytest.raises(CheckpointError, match=r"motion\.log_pi0"):
        fit(Reference(1.0, log_pi0=other), tmp_path / "ref.pt", resume=True)


def test_scaling_every_weight_leaves_pi0_and_the_fit_as_they_are():
    """pi0 from weighted counts took weights of 0.01 as a hundredth of a pair each, so the
    add-one smoothing pulled it toward uniform (action 0: 0.475 against 0.696)."""
    grid, s, a = _weighted_problem()
    fits = []
    for scale in (None, 0.01, 100.0):
        w = None if scale is None else torch.full((30,), scale)
        model = VRModel(grid.mdp, hidden=(8,), device="cpu", seed=0)
        res = fit_irl(model, s, a, motion="reference", weights=w, steps=20, holdout=0.0)
        fits.append(res.motion.log_pi0)
    torch.testing.assert_close(fits[1], fits[0])
    torch.testing.assert_close(fits[2], fits[0])


def test_eq9_and_maxent_motion_objects_keep_the_text_their_files_recorded():
    """A checkpoint of Boltzmann(2.0) recorded 'boltzmann(beta=2.0)': it still resumes."""
    from vrirl.fit.irl import motion_config
    from vrirl.motion import MaxEnt

    assert motion_config(Boltzmann(2.0)) == "boltzmann(beta=2.0)"
    assert motion_config(MaxEnt(1.0)) == "maxent(beta=1.0)"
    assert motion_config("Reference") == "reference"
    assert motion_config(Reference(1.0))["class"].endswith("Reference")
