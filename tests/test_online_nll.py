"""The one-pass likelihood kernel for frames whose actions span several tiles (the online
softmax of ``vrirl.factored._online_tanh_nll``) equals the materialised likelihood under
autograd: loss, mean Q, mean Q^2 and every gradient, a learned b's included."""

from __future__ import annotations

import pytest
import torch

from vrirl import VRModel, dynamics, factored
from vrirl.continuous import AffineModel, memory_plan, nll_backward

pytestmark = pytest.mark.usefixtures("one_thread")

D, M, A = 6, 2, 37


class _OwnOffsets(AffineModel):
    """The same dynamics with ``offsets`` overridden: the kernel then takes them whole."""

    def offsets(self) -> torch.Tensor:
        return self.u @ self.G.T


def _mdp(cls: type = AffineModel) -> AffineModel:
    gen = torch.Generator().manual_seed(7)
    w = torch.randn(D, D, generator=gen) * 0.3
    g_mat = torch.randn(D, M, generator=gen)
    u = torch.randn(A, M, generator=gen) * 2.0
    std = torch.rand(D, generator=gen) + 0.5
    return cls(lambda x: x + torch.tanh(x @ w.T), g_mat, u, 0.9, torch.zeros(D), std)


def _run(mdp, materialise: bool, log_pi0, calls: list[int]):
    from vrirl.motion import Reference

    model = VRModel(mdp, hidden=(16, 8), device="cpu", seed=0)
    with torch.no_grad():
        for p in model.f_net.parameters():
            p.add_(0.5 * torch.randn(p.shape, generator=torch.Generator().manual_seed(1)))
    gen = torch.Generator().manual_seed(2)
    x, a = torch.randn(13, D, generator=gen), torch.randint(A, (13,), generator=gen)
    mot = Reference(1.4, learn_beta=True, log_pi0=log_pi0)
    plan = memory_plan(model, chunk_frames=5, tile_rows=8, materialise=materialise)
    q_sq: list[float] = []
    loss, q_mean = nll_backward(model, x, a, motion=mot, plan=plan, q_sq=q_sq)
    grads = [p.grad.clone() for p in model.parameters()]
    with torch.no_grad():  # the evaluation path: forward tiles only
        before = len(calls)
        held, _ = nll_backward(model, x, a, motion=mot, plan=plan, backward=False)
        assert materialise or len(calls) > before
    q = dynamics.continuous_q(model, x, materialise=True).detach()
    return loss, q_mean, q_sq[0], grads, mot.log_beta.grad.clone(), held, q


@pytest.mark.parametrize("cls", [AffineModel, _OwnOffsets])
@pytest.mark.parametrize("reference", [False, True])
def test_online_kernel_equals_the_materialised_likelihood(monkeypatch, cls, reference):
    calls: list[int] = []
    online = factored._online_tanh_nll

    def counted(*args, **kwargs):
        calls.append(1)
        return online(*args, **kwargs)

    monkeypatch.setattr(factored, "_online_tanh_nll", counted)
    log_pi0 = torch.log_softmax(torch.randn(A), 0) if reference else torch.zeros(A)
    fast = _run(_mdp(cls), False, log_pi0, calls)
    assert calls, "37 actions in tiles of 8: the online kernel runs"
    ref = _run(_mdp(cls), True, log_pi0, calls)
    # The running maximum moves after a frame's first tile in some frames, so the
    # accumulators' rescaling is exercised, not only the first tile's.
    s = 1.4 * ref[6] + log_pi0
    assert bool((s.argmax(1) >= 8).any())
    assert fast[0] == pytest.approx(ref[0], rel=1e-5)
    assert fast[5] == pytest.approx(ref[5], rel=1e-5)  # the no-gradient pass
    assert fast[1] == pytest.approx(ref[1], rel=1e-4, abs=1e-6)
    assert fast[2] == pytest.approx(ref[2], rel=1e-5)
    assert abs(float(fast[4])) > 1e-4
    torch.testing.assert_close(fast[4], ref[4], atol=1e-6, rtol=1e-4)
    for g, r in zip(fast[3], ref[3], strict=True):
        torch.testing.assert_close(g, r, atol=1e-6, rtol=1e-4)


def _kernel_inputs(n_frames: int = 11, n_actions: int = A):
    gen = torch.Generator().manual_seed(3)
    h1, h2, m, d = 16, 8, M, D
    a = torch.randn(n_frames, h1, generator=gen)
    u = torch.randn(n_actions, m, generator=gen)
    gt = torch.randn(m, d, generator=gen)
    w1 = torch.randn(h1, d, generator=gen) * 0.3
    params = [
        torch.randn(h2, h1, generator=gen) * 0.4,
        torch.randn(h2, generator=gen) * 0.1,
        torch.randn(1, h2, generator=gen),
        torch.randn(1, generator=gen),
    ]
    actions = torch.randint(n_actions, (n_frames,), generator=gen)
    log_pi0 = torch.log_softmax(torch.randn(n_actions, generator=gen), 0)
    return a, u, gt, w1, actions, torch.tensor(1.3), log_pi0, params


@pytest.mark.parametrize("workers", [2, 3, 11, 40])
def test_frame_shares_on_threads_equal_one_thread(workers):
    """Shares of frames run on threads of their own (tiles of tile_rows / workers pairs)
    give the single thread's loss, sums and gradients to float32 rounding (rtol 1e-5: the
    same sums in another order; atol 1e-5 for the output bias's zero), and the intra-op
    thread count is restored afterwards."""
    args = _kernel_inputs()
    one = factored._online_tanh_nll(*args[:7], args[7], 16, True, workers=1)
    threads = torch.get_num_threads()
    many = factored._online_tanh_nll(*args[:7], args[7], 16, True, workers=workers)
    assert torch.get_num_threads() == threads
    for x, y in zip(one[:3], many[:3], strict=True):
        torch.testing.assert_close(x, y, rtol=1e-5, atol=1e-5)
    assert len(one[3]) == len(many[3]) == 7
    for x, y in zip(one[3], many[3], strict=True):
        assert x.shape == y.shape
        torch.testing.assert_close(x, y, rtol=1e-5, atol=1e-5)
    # Every block carries signal but the output bias's: a shift of every Q leaves the
    # softmax unchanged, so its gradient sum_t b (sum_a p - 1) is zero.
    assert all(float(g.abs().max()) > 1e-3 for g in one[3][:-1])
    assert float(one[3][-1].abs().max()) < 1e-4


def test_threads_default_to_the_intra_op_count_and_match_the_materialised_likelihood(
    monkeypatch,
):
    """With two intra-op threads the fit's call splits the frames over two threads by
    default, and the result still equals the materialised likelihood (the first test's
    tolerances)."""
    shares: list[int] = []
    frames = factored._online_frames

    def counted(a, *rest):
        shares.append(int(a.shape[0]))
        return frames(a, *rest)

    monkeypatch.setattr(factored, "_online_frames", counted)
    log_pi0 = torch.zeros(A)
    torch.set_num_threads(2)
    try:
        fast = _run(_mdp(), False, log_pi0, shares)
    finally:
        torch.set_num_threads(1)
    assert sorted(set(shares)) == [1, 2, 3], "chunks of 5, 5 and 3 frames, each cut in two"
    ref = _run(_mdp(), True, log_pi0, [])
    assert fast[0] == pytest.approx(ref[0], rel=1e-5)
    assert fast[5] == pytest.approx(ref[5], rel=1e-5)
    assert fast[2] == pytest.approx(ref[2], rel=1e-5)
    torch.testing.assert_close(fast[4], ref[4], atol=1e-6, rtol=1e-4)
    for g, r in zip(fast[3], ref[3], strict=True):
        torch.testing.assert_close(g, r, atol=1e-6, rtol=1e-4)
