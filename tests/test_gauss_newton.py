"""Gauss-Newton (Levenberg-Marquardt, matrix-free): the solve and the step equal dense
linear algebra on tiny problems; fit_rl with it recovers Q, stops on its own test and
resumes bitwise."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from interrupt import Stop, interrupt_at, params
from vrirl import VRModel, fit_irl, fit_rl, q_error
from vrirl.checkpoint import load_checkpoint
from vrirl.envs import ObjectGrid
from vrirl.fit.gauss_newton import GaussNewton, LeastSquares, conjugate_gradient, module_outputs


def test_conjugate_gradient_equals_the_dense_solve():
    g = torch.Generator().manual_seed(0)
    m = torch.randn(6, 6, generator=g, dtype=torch.float64)
    a = m @ m.T + 0.1 * torch.eye(6, dtype=torch.float64)
    b = torch.randn(6, generator=g, dtype=torch.float64)
    x, used = conjugate_gradient(lambda v: [a @ v[0]], [b], iters=50, rtol=1e-12)
    assert used <= 7  # exact in n steps, up to rounding
    torch.testing.assert_close(x[0], torch.linalg.solve(a, b), rtol=1e-9, atol=1e-9)


def _tiny() -> tuple[nn.Module, torch.Tensor]:
    torch.manual_seed(3)
    net = nn.Sequential(nn.Linear(2, 3), nn.Tanh(), nn.Linear(3, 1)).double()
    x = torch.randn(7, 2, dtype=torch.float64)
    return net, x


def test_a_step_equals_the_dense_levenberg_marquardt_solve():
    net, x = _tiny()
    outputs = module_outputs(nn.Sequential(net, nn.Flatten(0)), x)
    theta = tuple(p.detach().clone() for p in net.parameters())
    delta = 0.3 * torch.randn(7, dtype=torch.float64)
    lr, lam = 0.7, 0.05
    # Dense: J [M, P], (2/M J^T J + lam I) step = (2/M) J^T (lr delta).
    jac = torch.func.jacrev(outputs, argnums=tuple(range(len(theta))))(*theta)
    j = torch.cat([t.reshape(7, -1) for t in jac], dim=1)
    a = 2.0 / 7 * j.T @ j + lam * torch.eye(j.shape[1], dtype=torch.float64)
    step = torch.linalg.solve(a, 2.0 / 7 * j.T @ (lr * delta))
    opt = GaussNewton(list(net.parameters()), lr=lr, damping=lam, cg_iters=200, rtol=1e-13)
    opt.step(LeastSquares(outputs, delta))
    assert opt.trials == 1  # accepted at once: a small, well-damped step
    moved = torch.cat(
        [(t - p.detach()).reshape(-1) for t, p in zip(theta, net.parameters(), strict=True)]
    )
    torch.testing.assert_close(moved, step, rtol=1e-7, atol=1e-10)
    # The surrogate fell as Levenberg-Marquardt's ratio said: the damping went down.
    assert opt.param_groups[0]["damping"] == pytest.approx(lam / 3.0)


def test_on_a_linear_f_the_undamped_step_reaches_its_target():
    torch.manual_seed(1)
    lin = nn.Linear(3, 1).double()
    x = torch.randn(9, 3, dtype=torch.float64)
    outputs = module_outputs(nn.Sequential(lin, nn.Flatten(0)), x)
    before = outputs(*[p.detach() for p in lin.parameters()]).detach()
    delta = x @ torch.tensor([0.5, -1.0, 2.0], dtype=torch.float64) + 0.25  # in J's range
    opt = GaussNewton(list(lin.parameters()), lr=1.0, damping=1e-12, cg_iters=20, rtol=1e-14)
    opt.step(LeastSquares(outputs, delta))
    with torch.no_grad():
        torch.testing.assert_close(lin(x).squeeze(-1), before - delta, rtol=1e-9, atol=1e-9)


@pytest.fixture(scope="module")
def grid():
    return ObjectGrid(dims=2, size=6, n_objects=3, slip=0.1, gamma=0.9, seed=0)


def test_fit_rl_with_gauss_newton_recovers_q_and_stops_on_its_newton_step(grid):
    model = VRModel(grid.mdp, hidden=(16, 16), device="cpu", seed=0)
    res = fit_rl(model, grid.reward, optimizer="gn", eval_every=5)
    last = res.history[-1]
    assert res.stopped_early and res.steps < 100
    assert last["newton_step"] <= 1e-2 and last["k"] == float("inf")
    assert last["evaluations"] >= res.steps  # trials count as evaluations
    with torch.no_grad():
        assert q_error(model.q(), grid.q) < 0.02


def test_fit_rl_gauss_newton_resumes_bitwise(tmp_path, grid):
    kw = dict(optimizer="gn", steps=30, eval_every=5, tol=1e-9)
    ref = VRModel(grid.mdp, hidden=(8,), device="cpu", seed=1)
    ref_res = fit_rl(ref, grid.reward, **kw)
    path = tmp_path / "rl.pt"
    model = VRModel(grid.mdp, hidden=(8,), device="cpu", seed=1)
    with pytest.raises(Stop):
        fit_rl(model, grid.reward, checkpoint=path, checkpoint_every=10,
               callback=interrupt_at(15), **kw)  # fmt: skip
    assert load_checkpoint(path)["step"] == 10
    fresh = VRModel(grid.mdp, hidden=(8,), device="cpu", seed=1)
    res = fit_rl(fresh, grid.reward, checkpoint=path, checkpoint_every=10, resume=True, **kw)
    assert torch.equal(params(fresh), params(ref))
    keys = ("loss", "newton_step", "evaluations")
    assert [[r[k] for k in keys] for r in res.history] == [
        [r[k] for k in keys] for r in ref_res.history
    ]


def test_gauss_newton_refuses_what_it_cannot_fit(grid):
    model = VRModel(grid.mdp, hidden=(4,), device="cpu")
    with pytest.raises(ValueError, match="residual: gn"):
        fit_rl(model, grid.reward, optimizer="gn", residual=0.5)
    with pytest.raises(ValueError, match="tol"):
        fit_rl(model, grid.reward, optimizer="gn", tol=0.0)
    s, a = grid.sample_demos(50, 3, beta=3.0, seed=0)
    with pytest.raises(ValueError, match="optimizer"):
        fit_irl(model, s, a, optimizer="gn", steps=2)


def test_gauss_newton_near_gamma_1_takes_the_whole_series_and_is_not_the_default():
    # At gamma 0.999 the Newton step needs 4 603 Neumann terms; capped at 1 000 (the
    # gradient fits' cap) the step was too small, the test passed after 3 steps, Q 219% off.
    import numpy as np

    from vrirl import TabularMDP, value_iteration

    rng = np.random.default_rng(0)
    p = rng.random((6, 3, 3))
    p /= p.sum(-1, keepdims=True)
    mdp = TabularMDP(successors=rng.integers(0, 6, (6, 3, 3)), probs=p, features=np.eye(6),
                     gamma=0.999)  # fmt: skip
    rewards = rng.normal(size=6)
    _, q_ref = value_iteration(mdp, rewards)
    model = VRModel(mdp, hidden=(), device="cpu")
    result = fit_rl(model, rewards, optimizer="gn")
    assert result.optimizer == "gn" and q_error(model.q().detach(), q_ref) < 0.02
    # Above RL_GN_GAMMA its steps can cycle on a network f (58% Q error on a 20^2 grid at
    # gamma 0.97): fit_rl chooses Adam there by itself.
    assert fit_rl(VRModel(mdp, hidden=(), device="cpu"), rewards, steps=3).optimizer == "adam"
    near = TabularMDP(successors=mdp.successors, probs=mdp.probs, features=mdp.features,
                      gamma=0.95)  # fmt: skip
    assert fit_rl(VRModel(near, hidden=(), device="cpu"), rewards, steps=3).optimizer == "gn"
