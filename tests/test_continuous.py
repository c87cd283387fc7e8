"""Continuous models: fast Q paths equal slow references, chunked gradients equal full-batch
ones, the memory bound holds, Bellman by construction, and the fit learns."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from vrirl import VRModel, fit_irl
from vrirl.continuous import (
    AffineModel,
    StepModel,
    continuous_q,
    factored_q,
    fit_irl_continuous,
    log_prob_actions,
    memory_plan,
    nll_backward,
)

D, M, A = 5, 3, 23


pytestmark = pytest.mark.usefixtures("one_thread")


def _affine(seed: int = 0, n_actions: int = A) -> AffineModel:
    gen = torch.Generator().manual_seed(seed)
    w = torch.randn(D, D, generator=gen) * 0.3
    g_mat = torch.randn(D, M, generator=gen)
    u = torch.randn(n_actions, M, generator=gen)
    mean = torch.randn(D, generator=gen) * 0.1
    std = torch.rand(D, generator=gen) + 0.5
    return AffineModel(lambda x: x + torch.tanh(x @ w.T), g_mat, u, 0.9, mean, std)


def _model(mdp, hidden=(16, 8), activation="tanh", seed=0) -> VRModel:
    model = VRModel(mdp, hidden=hidden, activation=activation, device="cpu", seed=seed)
    with torch.no_grad():  # parameters away from the initialisation, so Q varies over actions
        for p in model.f_net.parameters():
            p.add_(0.3 * torch.randn_like(p))
    return model


def _loop_q(model: VRModel, x: torch.Tensor) -> torch.Tensor:
    """The slow reference of eq. 6: one action, one successor at a time."""
    succ, probs = model.mdp.step(x)
    cols = []
    for a in range(succ.shape[1]):
        q_a = sum(probs[:, a, k] * model.f_net(succ[:, a, k]) for k in range(succ.shape[2]))
        cols.append(q_a)
    return torch.stack(cols, 1)


def _grads(model: VRModel) -> list[torch.Tensor]:
    return [p.grad.detach().clone() for p in model.parameters()]


def _full_batch_grads(model: VRModel, x, a, beta=1.0) -> tuple[float, list[torch.Tensor]]:
    model.zero_grad()
    succ, _ = model.mdp.step(x)
    q = model.f_net(succ).squeeze(-1) if succ.shape[2] == 1 else _loop_q(model, x)
    loss = -torch.log_softmax(beta * q, -1).gather(1, a[:, None]).mean()
    loss.backward()
    return float(loss.detach()), _grads(model)


@pytest.mark.parametrize("activation", ["tanh", "relu"])
@pytest.mark.parametrize("hidden", [(), (16,), (16, 8)])
def test_factored_q_equals_loop_and_materialised(hidden, activation):
    mdp = _affine()
    model = _model(mdp, hidden, activation)
    x = torch.randn(17, D)
    ref = _loop_q(model, x)
    with torch.no_grad():
        fast = continuous_q(model, x, tile_rows=7)  # tiles split frames and actions
        mat = continuous_q(model, x, materialise=True)
    assert fast.shape == (17, A)
    torch.testing.assert_close(fast, ref, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(mat, ref, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(model.q(x), ref, atol=1e-5, rtol=1e-5)  # the VRModel hook


def test_stochastic_step_model_equals_loop():
    gen = torch.Generator().manual_seed(3)
    shifts = torch.randn(A, 3, D, generator=gen) * 0.2
    probs = torch.softmax(torch.randn(A, 3, generator=gen), -1)

    def step(x):
        return x[:, None, None, :] + shifts[None], probs.expand(x.shape[0], -1, -1)

    mdp = StepModel(step, A, D, 0.8)
    model = _model(mdp)
    x = torch.randn(9, D)
    torch.testing.assert_close(model.q(x), _loop_q(model, x), atol=1e-5, rtol=1e-5)


def test_step_model_refuses_a_step_it_cannot_read():
    """Probabilities summing to 0.5 halved Q (eq. 6) silently; shapes went unchecked."""
    shifts = torch.zeros(A, 2, D)
    half = torch.full((A, 2), 0.25)

    def halved(x):
        return x[:, None, None, :] + shifts[None], half.expand(x.shape[0], -1, -1)

    def flat(x):
        return x[:, None, :].expand(-1, A, -1), torch.ones(x.shape[0], A)

    x = torch.randn(4, D)
    with pytest.raises(ValueError, match="step's probabilities"):
        _model(StepModel(halved, A, D, 0.8)).q(x)
    # The memory plan reads K off the first frame's step: B is 1 there.
    with pytest.raises(ValueError, match=rf"step: expected successors \[B=1, A={A}, K, d={D}\]"):
        _model(StepModel(flat, A, D, 0.8)).q(x)


@pytest.mark.parametrize("activation", ["tanh", "silu"])
@pytest.mark.parametrize("materialise", [False, True])
def test_chunked_gradient_equals_full_batch(activation, materialise):
    mdp = _affine(1)
    model = _model(mdp, (16, 8), activation)
    x, a = torch.randn(29, D), torch.randint(A, (29,))
    loss_ref, g_ref = _full_batch_grads(model, x, a, beta=1.7)
    model.zero_grad()
    plan = memory_plan(model, chunk_frames=4, tile_rows=11, materialise=materialise)
    sizes: list[int] = []
    loss, _ = nll_backward(model, x, a, beta=1.7, plan=plan, chunk_log=sizes)
    assert sizes == [4] * 7 + [1]
    assert loss == pytest.approx(loss_ref, rel=1e-5)
    for g, ref in zip(_grads(model), g_ref, strict=True):
        torch.testing.assert_close(g, ref, atol=1e-6, rtol=1e-4)


@pytest.mark.parametrize("activation", ["tanh", "silu"])
@pytest.mark.parametrize(("hidden", "tile_rows"), [((16, 8), 11), ((16, 8), 100), ((12,), 23)])
def test_fused_reference_with_learned_beta_equals_autograd(activation, hidden, tile_rows):
    """The fused kernel under pi0 exp(b Q) (eq. 9 against a reference measure), b learned:
    its loss, mean Q, mean Q^2 and gradients (f's and log b's) equal the materialised
    likelihood's under autograd, whether tiles split a frame's actions (11 < A) or hold
    several frames (100 > A)."""
    from vrirl.motion import Reference

    mdp = _affine(4)
    x, a = torch.randn(19, D), torch.randint(A, (19,))
    counts = torch.bincount(a, minlength=A)
    start = _model(mdp, hidden, activation).state_dict()
    out = []
    for materialise in (False, True):
        model = _model(mdp, hidden, activation)
        model.load_state_dict(start)
        mot = Reference.from_counts(counts, beta=1.3, learn_beta=True)
        plan = memory_plan(model, chunk_frames=6, tile_rows=tile_rows, materialise=materialise)
        assert plan.factored is not materialise
        q_sq: list[float] = []
        loss, q_mean = nll_backward(model, x, a, motion=mot, plan=plan, q_sq=q_sq)
        out.append((loss, q_mean, q_sq[0], _grads(model), mot.log_beta.grad.clone()))
    (loss, q_mean, q_sq, grads, g_beta), ref = out
    assert loss == pytest.approx(ref[0], rel=1e-5)
    assert q_mean == pytest.approx(ref[1], rel=1e-4, abs=1e-6)
    assert q_sq == pytest.approx(ref[2], rel=1e-5)
    assert abs(float(g_beta)) > 1e-4  # b's gradient is not trivially zero here
    torch.testing.assert_close(g_beta, ref[4], atol=1e-6, rtol=1e-4)
    for g, r in zip(grads, ref[3], strict=True):
        torch.testing.assert_close(g, r, atol=1e-6, rtol=1e-4)


def test_recomputing_q_backward_equals_autograd():
    """Gradients through continuous_q's tiled recomputation (any loss of Q) are exact."""
    mdp = _affine(2)
    model = _model(mdp)
    x = torch.randn(13, D)
    weights = torch.randn(13, A)
    model.zero_grad()
    (continuous_q(model, x, tile_rows=5) * weights).sum().backward()
    fast = _grads(model)
    model.zero_grad()
    (continuous_q(model, x, materialise=True) * weights).sum().backward()
    for g, ref in zip(fast, _grads(model), strict=True):
        torch.testing.assert_close(g, ref, atol=1e-5, rtol=1e-4)


def test_memory_bound_sets_the_chunks():
    mdp = _affine(0, n_actions=2000)
    model = _model(mdp, (64, 64))
    plan = memory_plan(model, max_memory_mb=8.0, tile_rows=512)
    budget = 8 * 2**20
    assert plan.chunk_frames >= 1
    assert plan.workspace_bytes + plan.chunk_frames * plan.bytes_per_frame <= budget
    x, a = torch.randn(100, D), torch.randint(2000, (100,))
    sizes: list[int] = []
    nll_backward(model, x, a, plan=plan, chunk_log=sizes)
    assert max(sizes) <= plan.chunk_frames and sum(sizes) == 100
    # The softmax spans every action, so the bound is in frames: more actions, fewer frames.
    small = memory_plan(
        _model(_affine(0, n_actions=200), (64, 64)), max_memory_mb=8.0, tile_rows=512
    )
    assert small.chunk_frames > plan.chunk_frames
    with pytest.raises(ValueError, match="max_memory_mb"):
        memory_plan(model, max_memory_mb=0.01)
    mat = memory_plan(model, max_memory_mb=64.0, materialise=True)
    assert mat.chunk_frames * mat.bytes_per_frame <= 64 * 2**20


def test_bellman_identity_by_construction():
    mdp = _affine(4)
    for backup in ("max", "logsumexp"):
        model = VRModel(mdp, hidden=(16,), backup=backup, device="cpu", seed=1)
        x = torch.randn(11, D)
        with torch.no_grad():
            q, r, f = model.q(x), model.reward(x), model.f_net(x)
            v = model.backup(q, dim=-1)
        torch.testing.assert_close(r, f - mdp.gamma * v)  # eq. 8
        # eq. 6: Q is f at the successor, so r(x) + gamma V(x) recovers f(x) (eq. 5).
        torch.testing.assert_close(r + mdp.gamma * v, f, atol=1e-5, rtol=1e-5)
        succ, _ = mdp.step(x)
        with torch.no_grad():
            torch.testing.assert_close(q[:, 5], model.f_net(succ[:, 5, 0]), atol=1e-5, rtol=1e-5)


def _servo_demos(n_traj: int, length: int, seed: int):
    """A 1-D point mass whose demonstrator is Boltzmann in a known VR function.

    ``f*(x') = -5 (p'^2 + v'^2)``, so P(a|x) = softmax_a f*(x'_a) (eqs. 6, 9) and the
    demonstrations are exactly of the form the fit assumes. Returns the model, per-trajectory
    states and actions, and the true model's NLL per frame.
    """
    rng = np.random.default_rng(seed)
    accel = np.linspace(-3.0, 3.0, 9)
    dt = 0.1
    g = torch.tensor([[1.0, dt], [0.0, 1.0]])
    mdp = AffineModel(
        lambda x: x @ g.T, torch.tensor([[0.5 * dt**2], [dt]]), torch.tensor(accel)[:, None], 0.9
    )
    states, actions, nll = [], [], []
    for _ in range(n_traj):
        s = rng.normal(size=2)
        xs, acts = [], []
        for _ in range(length):
            p_next = s[0] + s[1] * dt + 0.5 * accel * dt**2
            v_next = s[1] + accel * dt
            logits = -5.0 * (p_next**2 + v_next**2)
            logp = logits - logits.max() - np.log(np.exp(logits - logits.max()).sum())
            a = rng.choice(accel.size, p=np.exp(logp))
            xs.append(s.copy())
            acts.append(a)
            nll.append(-logp[a])
            s = np.array([p_next[a], v_next[a]]) + rng.normal(size=2) * 0.3
        states.append(torch.tensor(np.array(xs), dtype=torch.float32))
        actions.append(torch.tensor(acts))
    return mdp, states, actions, float(np.mean(nll))


def test_fit_learns_and_keeps_q_centred():
    mdp, states, actions, true_nll = _servo_demos(40, 30, seed=0)
    model = VRModel(mdp, hidden=(16, 16), device="cpu", seed=0)
    rows = []
    result = fit_irl(
        model,
        states,
        actions,
        steps=200,
        lr=2e-2,
        batch_size=256,
        holdout=0.25,
        eval_every=25,
        seed=0,
        callback=rows.append,
        eval_fn=lambda m: {"extra": 1.0},
    )
    assert rows == result.history
    first, best = result.history[0], min(r["holdout_loss"] for r in result.history)
    assert {"step", "epoch", "loss", "holdout_loss", "seconds", "extra"} <= set(first)
    # From uniform (log 9 = 2.20 nats) to near the demonstrator's own NLL.
    assert first["holdout_loss"] == pytest.approx(np.log(9), abs=0.05)
    assert best < true_nll + 0.1
    x = torch.cat(states)
    with torch.no_grad():
        assert abs(float(model.q(x).mean())) < 0.5
    logp = log_prob_actions(model, x, torch.cat(actions), chunk_frames=37)
    assert logp.shape == (x.shape[0],) and bool((logp <= 0).all())


def test_fit_input_errors():
    mdp = _affine()
    model = VRModel(mdp, hidden=(4,), device="cpu")
    x = torch.randn(10, D)
    with pytest.raises(ValueError, match="actions"):
        fit_irl_continuous(model, x, torch.full((10,), A), steps=1)
    with pytest.raises(ValueError, match="states"):
        fit_irl_continuous(model, torch.randn(10, D + 1), torch.zeros(10, dtype=torch.long))
    with pytest.raises(ValueError, match="steps"):
        fit_irl_continuous(model, x, torch.zeros(10, dtype=torch.long), steps=0)
    with pytest.raises(ValueError, match="actions"):
        fit_irl_continuous(model, x, torch.zeros(10), steps=1)


@pytest.mark.parametrize("n_actions", [3, 9])
def test_log_prob_actions_needs_one_action_per_state(n_actions):
    """More actions than states read past the scored frames (uninitialised memory came
    back as log-probabilities), fewer dropped frames: both are refused."""
    model = VRModel(_affine(), hidden=(4,), device="cpu")
    x = torch.randn(6, D)
    with pytest.raises(ValueError, match=rf"states \[6, d\] and actions \[{n_actions}\]"):
        log_prob_actions(model, x, torch.zeros(n_actions, dtype=torch.long))


def test_factored_q_needs_no_successor_tensor():
    """The fast path never calls step(): a model without it still gives Q."""
    mdp = _affine()

    class NoStep(AffineModel):
        def step(self, x):  # pragma: no cover - must not be called
            raise AssertionError("materialised")

    fast = NoStep(mdp._g, mdp.G, mdp.u, mdp.gamma, mdp.feature_mean, mdp.feature_std)
    model = _model(fast)
    x = torch.randn(6, D)
    with torch.no_grad():
        assert factored_q(model, x).shape == (6, A)
    plan = memory_plan(model, chunk_frames=2)
    nll_backward(model, x, torch.zeros(6, dtype=torch.long), plan=plan)


def _short_fit(model, states, actions, **kw):
    return fit_irl(model, states, actions, steps=40, lr=2e-2, eval_every=10, seed=0, **kw)


def test_fit_irl_honours_weight_decay_and_center_on_a_continuous_model():
    mdp, states, actions, _ = _servo_demos(10, 20, seed=1)
    x = torch.cat(states)

    def fitted(**kw):
        model = VRModel(mdp, hidden=(8,), device="cpu", seed=0)
        with torch.no_grad():
            model.f_net.layers[-1].bias.fill_(3.0)  # a constant the likelihood cannot see
        _short_fit(model, states, actions, holdout=0.0, **kw)
        with torch.no_grad():
            return model, float(model.q(x).mean())

    base, q_centred = fitted()
    decayed, _ = fitted(weight_decay=0.5)
    _, q_loose = fitted(center=0.0)
    norm = lambda m: sum(float(p.detach().square().sum()) for p in m.f_net.parameters())  # noqa: E731
    assert norm(decayed) < 0.9 * norm(base)  # weight_decay takes effect
    assert abs(q_centred) < 0.1 and abs(q_loose) > 1.0  # center takes effect; 0 turns it off


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        (dict(checkpoint="x.pt"), "checkpoint"),
        (dict(checkpoint_every=5), "checkpoint_every"),
        (dict(resume=True), "resume"),
        (dict(chunk_rows=4), "chunk_rows"),
        (dict(center=-1.0), "center"),
        (dict(weight_decay=float("nan")), "weight_decay"),
        (dict(patience=0), "patience"),
        (dict(warmup=50), "warmup"),  # was ignored: the continuous Adam has no warm-up
    ],
)
def test_fit_irl_refuses_what_a_continuous_model_cannot_honour(kwargs, name):
    mdp = _affine()
    model = VRModel(mdp, hidden=(4,), device="cpu")
    with pytest.raises(ValueError, match=f"^{name}: "):
        fit_irl(model, torch.randn(10, D), torch.zeros(10, dtype=torch.long), steps=1, **kwargs)


def test_fit_rl_refuses_a_continuous_model():
    from vrirl import fit_rl

    model = VRModel(_affine(), hidden=(4,), device="cpu")
    with pytest.raises(ValueError, match="fit_rl needs a tabular model"):
        fit_rl(model, torch.zeros(10))


def test_continuous_and_tabular_fits_hold_out_the_same_trajectories():
    from vrirl.continuous import _split
    from vrirl.demos import as_pairs, split_holdout

    group = torch.arange(5).repeat_interleave(4)  # 5 trajectories of 4 frames
    _, held = _split(group, 0.1, seed=3)
    assert held is not None and held.numel() == 4  # 0.1 of 5 still holds one out
    pairs = as_pairs(np.zeros((5, 4), int), np.zeros((5, 4), int), 1, 1)
    _, held_pairs = split_holdout(pairs, 0.1, seed=3)
    assert torch.equal(held_pairs.group, group[held])
    for seed in range(5):
        t, h = _split(torch.arange(50).repeat_interleave(3), 0.2, seed)
        assert h.numel() == 30 and t.numel() == 120


@pytest.mark.parametrize("tile_rows", [7, 23, 100])
def test_fused_tanh_with_learned_offsets_equals_autograd(tile_rows):
    """Offsets that carry a gradient (u learned) keep the fused tanh kernel on its kept
    blocks, whether a frame's actions span several tiles (7 < A), fill one (23 = A) or a
    tile holds several frames (100 > A): the loss and the gradients of f and of u equal
    the materialised likelihood's under autograd (eq. 9, 11)."""
    from vrirl.dynamics import factored_nll, materialised_q
    from vrirl.equations import boltzmann_log_prob, taken_log_prob

    x, a = torch.randn(13, D), torch.randint(A, (13,))
    start = _model(_affine(2), (16, 8), "tanh").state_dict()
    out = []
    for fused in (True, False):
        mdp = _affine(2)
        mdp.u.requires_grad_(True)
        model = _model(mdp, (16, 8), "tanh")
        model.load_state_dict(start)
        if fused:
            loss, _ = factored_nll(model, x, a, 1.4, tile_rows=tile_rows)
        else:
            logp = boltzmann_log_prob(materialised_q(model, x), 1.4)
            loss = -taken_log_prob(logp, a).sum()
        loss.backward()
        out.append((float(loss.detach()), _grads(model), mdp.u.grad.clone()))
    (loss, grads, g_u), ref = out
    assert loss == pytest.approx(ref[0], rel=1e-5)
    assert g_u.abs().max() > 1e-3  # the offsets' gradient is not trivially zero
    torch.testing.assert_close(g_u, ref[2], atol=1e-5, rtol=1e-4)
    # The loss sums 13 frames; the output bias's gradient is 0 up to round-off.
    for g, r in zip(grads, ref[1], strict=True):
        torch.testing.assert_close(g, r, atol=1e-5, rtol=1e-4)


def test_gamma_moves_the_reward_alone_not_q_or_the_likelihood():
    # Q = sum P f (eq. 6) has no gamma: the likelihood (eq. 11) and every score built on
    # it are the same at any discount; r = f - gamma V* (eq. 8) is what gamma decides.
    x = torch.randn(40, D, generator=torch.Generator().manual_seed(3))
    models = []
    for gamma in (0.5, 0.9):
        affine = _affine()
        affine.gamma = gamma
        torch.manual_seed(5)  # _model's move away from the initialisation draws from it
        models.append(_model(affine, seed=4))
    low, high = models
    with torch.no_grad():
        torch.testing.assert_close(low.q(x), high.q(x), rtol=0, atol=0)
        v = high.backup(high.q(x), dim=-1)
        gap = low.reward(x) - high.reward(x)
    torch.testing.assert_close(gap, 0.4 * v, rtol=1e-5, atol=1e-5)
    assert float(gap.abs().max()) > 1e-2


def _stochastic(k: int, declared: int | None = None) -> StepModel:
    shifts = torch.randn(A, k, D, generator=torch.Generator().manual_seed(k)) * 0.2
    probs = torch.full((A, k), 1.0 / k)

    def step(x):
        return x[:, None, None, :] + shifts[None], probs.expand(x.shape[0], -1, -1)

    return StepModel(step, A, D, 0.8, n_successors=declared)


def test_the_memory_plan_counts_every_successor_of_a_step_model():
    # The bound read K from n_successors, which StepModel did not have: K = 16 got the
    # chunk of K = 1 and used 5.5x the memory asked for.
    x = torch.randn(7, D)
    one = memory_plan(_model(_stochastic(1)), 8.0, states=x)
    many = memory_plan(_model(_stochastic(16)), 8.0, states=x)
    assert many.bytes_per_frame == 16 * one.bytes_per_frame
    assert many.chunk_frames == 8 * 2**20 // many.bytes_per_frame < one.chunk_frames // 15
    declared = _stochastic(16, declared=16)
    calls = []
    probed = declared._step
    declared._step = lambda s: calls.append(len(s)) or probed(s)
    assert memory_plan(_model(declared), 8.0) == many and calls == []  # no probe needed
    assert memory_plan(_model(_stochastic(16)), 8.0) == one  # no frames to ask: K = 1
    # No frames: nothing is probed and nothing is computed (a step that cannot take the
    # zero state is never asked about one).
    empty = StepModel(lambda s: _stochastic(2).step(s / s.norm(dim=1, keepdim=True)), A, D, 0.8)
    assert _model(empty).q(torch.zeros(0, D)).shape == (0, A)
    # A count from numpy (gymnasium's Discrete.n is a numpy integer) is a count.
    base = _stochastic(2)
    assert (
        StepModel(base._step, np.int64(A), np.int64(D), 0.8, n_successors=np.int64(2)).n_actions
        == A
    )
    with pytest.raises(ValueError, match=r"step: expected K=3 successors \(n_successors\), got 2"):
        _model(_stochastic(2, declared=3)).q(x)


def test_continuous_models_refuse_what_they_cannot_read():
    x = torch.randn(4, D)
    model = _model(_affine())
    for bad in (float("nan"), float("inf")):
        y = x.clone()
        y[1, 2] = bad
        for call in (model.q, model.reward, lambda s: log_prob_actions(model, s, [0] * 4)):
            with pytest.raises(ValueError, match="states: contains non-finite values"):
                call(y)
    with pytest.raises(TypeError, match="states: expected a numeric array, got dtype <U3"):
        model.q("abc")
    with pytest.raises(TypeError, match=r"actions: expected integer indices \[M\], got None"):
        log_prob_actions(model, x, None)
    with pytest.raises(ValueError, match="states: no demonstrated frames"):
        fit_irl_continuous(model, [], [], steps=1)

    def step(x):
        return x[:, None, None, :].expand(-1, A, 1, -1), torch.ones(x.shape[0], A, 1)

    for kwargs, match in (
        (dict(n_actions=0), "n_actions: expected a positive integer"),
        (dict(state_dim=0), "state_dim: expected a positive integer"),
        (dict(feature_mean=torch.zeros(3)), rf"feature_mean: expected \[d={D}\], got shape \(3,\)"),
        (dict(feature_std=[1.0] * D + [float("nan")]), "feature_std: contains non-finite"),
    ):
        with pytest.raises(ValueError, match=match):
            StepModel(step, **{"n_actions": A, "state_dim": D, "gamma": 0.9, **kwargs})
    g_mat, u = torch.randn(D, M), torch.randn(A, M)
    with pytest.raises(ValueError, match="G: contains non-finite values"):
        AffineModel(None, g_mat.where(g_mat > 0, torch.nan), u, 0.9)
    with pytest.raises(ValueError, match="expected at least one state dimension"):
        AffineModel(None, g_mat, u[:0], 0.9)


def test_a_step_or_drift_of_the_wrong_kind_is_named():
    x = torch.randn(3, D)
    flat = _model(AffineModel(lambda s: s[:, :2], torch.randn(D, M), torch.randn(A, M), 0.9))
    with pytest.raises(ValueError, match=rf"drift: expected g\(x\) \[B=3, d={D}\], got \(3, 2\)"):
        flat.q(x)
    base = _stochastic(2)
    returns = {
        "numpy": lambda s: tuple(t.numpy() for t in base.step(s)),
        "triple": lambda s: (*base.step(s), None),
        "nan": lambda s: (base.step(s)[0] * torch.nan, base.step(s)[1]),
    }
    for name, match in (
        ("numpy", "step: expected tensors, got ndarray and ndarray"),
        ("triple", r"step: expected a pair \(successors, probabilities\)"),
        ("nan", "step's successors: contains non-finite values"),
    ):
        with pytest.raises((TypeError, ValueError), match=match):
            _model(StepModel(returns[name], A, D, 0.8)).q(x)
    # Float64 successors are read at the states' precision: the same Q as float32 ones.
    double = StepModel(lambda s: (base.step(s)[0].double(), base.step(s)[1]), A, D, 0.8)
    ref, model = _model(base), _model(double)
    model.load_state_dict(ref.state_dict())
    torch.testing.assert_close(model.q(x), ref.q(x))


class _OwnModel:
    """A ContinuousModel of a user's own (no StepModel): a 1-D walk, actions -1, 0, +1."""

    n_actions, state_dim, gamma = 3, 1, 0.9

    def __init__(self, step) -> None:
        self._step = step

    def step(self, x):
        return self._step(x)


def _walk(x):
    succ = x[:, None, None, :] + torch.tensor([-1.0, 0.0, 1.0])[None, :, None, None]
    return succ, torch.ones(succ.shape[:3])


def test_a_users_own_continuous_model_is_checked_as_step_model_checks_its_step():
    """Only StepModel checked a step: a model implementing the protocol directly gave Q
    [B] and V the batch's max without the K axis, a doubled Q from probabilities summing
    to 2, NaN rewards from NaN successors, and an IndexError deep in a fit from offsets of
    2 of 3 actions."""
    x = torch.linspace(-1.0, 1.0, 5)[:, None]
    good = VRModel(_OwnModel(_walk), hidden=(4,), device="cpu", seed=0)
    with torch.no_grad():
        q = good.q(x)
        assert q.shape == (5, 3)
        torch.testing.assert_close(q[:, 2], good.f(x + 1.0))
    cases = {
        "no K axis": (lambda x: (_walk(x)[0][:, :, 0], _walk(x)[1][:, :, 0]), r"successors \[B=5"),
        "sums to 2": (lambda x: (_walk(x)[0].expand(-1, -1, 2, -1), torch.ones(5, 3, 2)), "sum"),
        "NaN": (lambda x: (_walk(x)[0] * torch.nan, _walk(x)[1]), "step's successors"),
        "8 actions": (lambda x: (_walk(x)[0][:, :2], _walk(x)[1][:, :2]), r"A=3"),
    }
    for name, (step, message) in cases.items():
        bad = VRModel(_OwnModel(step), hidden=(4,), device="cpu", seed=0)
        with pytest.raises(ValueError, match=message), torch.no_grad():
            bad.q(x)
        assert name


class _Affine(_OwnModel):
    """The walk as AffineDynamics by its members alone: drift and offsets (and its step)."""

    def drift(self, x):
        return self._drift(x)

    def offsets(self):
        return self._offsets


def test_affine_members_are_checked_and_a_noisy_step_is_not_planned_on_its_mean():
    """An object with drift and offsets took the factored path whatever its step gave: a
    noisy one's Q was f of the mean successor (30% off the model's own eq. 6); a NaN drift
    came out of the fit as a divergence blaming the learning rate."""
    x = torch.linspace(-1.0, 1.0, 5)[:, None]
    s, a = x[:4], torch.tensor([0, 1, 2, 1])

    def model(drift=lambda v: v, offsets=None, step=_walk):
        m = _Affine(step)
        m._drift = drift
        m._offsets = torch.tensor([[-1.0], [0.0], [1.0]]) if offsets is None else offsets
        return VRModel(m, hidden=(4,), device="cpu", seed=0)

    with torch.no_grad():
        vr = model()
        want = torch.stack([vr.f(x - 1.0), vr.f(x), vr.f(x + 1.0)], 1)
        torch.testing.assert_close(vr.q(x), want)
    with pytest.raises(ValueError, match="drift: contains"):
        fit_irl(model(drift=lambda v: v * torch.nan), s, a, steps=1)
    with pytest.raises(ValueError, match=r"offsets: expected G u_a \[A=3, d=1\], got \(2, 1\)"):
        fit_irl(model(offsets=torch.tensor([[-1.0], [1.0]])), s, a, steps=1)

    def noisy(v):
        succ = _walk(v)[0].expand(-1, -1, 3, -1) + torch.tensor([-0.3, 0.0, 0.3])[:, None]
        return succ, torch.full(succ.shape[:3], 1.0 / 3)

    with pytest.raises(ValueError, match=r"its step gives K = 3"):
        fit_irl(model(step=noisy), s, a, steps=1)
    assert fit_irl(model(), s, a, steps=2).steps == 2


def test_an_affine_model_subclass_with_a_noisy_step_of_its_own_is_refused():
    """An AffineModel subclass was taken at its word: one whose own step gave two
    successors was planned on its mean (Q [0.316, 0.038] against eq. 6's [0.359, 0.111])."""

    class Noisy(AffineModel):
        def step(self, x):
            mean = super().step(x)[0]
            succ = torch.cat([mean - 0.3, mean + 0.3], dim=2)
            return succ, torch.full(succ.shape[:3], 0.5)

    base = _affine()
    noisy = Noisy(base.drift, base.G, base.u, gamma=0.9)
    model = VRModel(noisy, hidden=(4,), device="cpu", seed=0)
    x = torch.randn(6, D, generator=torch.Generator().manual_seed(1))
    with pytest.raises(ValueError, match=r"its step gives K = 2"):
        fit_irl(model, x, torch.zeros(6, dtype=torch.int64), steps=1)
    plain = VRModel(AffineModel(base.drift, base.G, base.u, gamma=0.9), hidden=(4,), device="cpu")
    assert fit_irl(plain, x, torch.zeros(6, dtype=torch.int64), steps=2).steps == 2
