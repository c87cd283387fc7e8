"""The loop's optimisers: each fits, resumes bitwise, stops early, and counts evaluations."""

from __future__ import annotations

import itertools
import math

import pytest
import torch

from interrupt import Stop, interrupt_at, params
from vrirl import VRModel, fit_irl, fit_rl, pearson
from vrirl.checkpoint import load_checkpoint
from vrirl.envs import ObjectGrid
from vrirl.fit.kfac import KFAC
from vrirl.fit.loop import OPTIMIZERS, _Closure


@pytest.fixture(scope="module")
def problem():
    grid = ObjectGrid(dims=2, size=6, n_objects=3, slip=0.1, seed=0)
    s, a = grid.sample_demos(400, 5, beta=3.0, seed=0)
    return grid, s, a


IRL = dict(beta=3.0, steps=30, eval_every=5, holdout=0.2, patience=100)


@pytest.mark.parametrize("optimizer", ["adam", "lbfgs", "kfac"])
def test_irl_resume_is_bitwise_the_uninterrupted_fit_per_optimizer(tmp_path, problem, optimizer):
    grid, s, a = problem
    kw = dict(IRL, optimizer=optimizer)
    ref = VRModel(grid.mdp, hidden=(8,), device="cpu", seed=2)
    ref_res = fit_irl(ref, s, a, **kw)
    path = tmp_path / "ckpt.pt"
    model = VRModel(grid.mdp, hidden=(8,), device="cpu", seed=2)
    with pytest.raises(Stop):  # after the checkpoint of step 10, before step 15's row
        fit_irl(model, s, a, checkpoint=path, checkpoint_every=10, callback=interrupt_at(15), **kw)
    assert load_checkpoint(path)["step"] == 10
    fresh = VRModel(grid.mdp, hidden=(8,), device="cpu", seed=2)
    res = fit_irl(fresh, s, a, checkpoint=path, checkpoint_every=10, resume=True, **kw)
    assert torch.equal(params(fresh), params(ref))
    keys = ("loss", "holdout_loss", "evaluations")
    assert [[r[k] for k in keys] for r in res.history] == [
        [r[k] for k in keys] for r in ref_res.history
    ]
    # A checkpoint of another optimiser is refused, naming the difference.
    other = "adam" if optimizer != "adam" else "kfac"
    with pytest.raises(ValueError, match="optimizer"):
        fit_irl(fresh, s, a, checkpoint=path, resume=True, **dict(kw, optimizer=other))


def test_rl_refuses_kfac_and_resumes_bitwise_with_lbfgs(tmp_path):
    grid = ObjectGrid(dims=2, size=5, n_objects=2, seed=1)
    model = VRModel(grid.mdp, hidden=(8,), device="cpu", seed=1)
    with pytest.raises(ValueError, match="optimizer: expected one of adam, sgd, lbfgs"):
        fit_rl(model, grid.reward, optimizer="kfac")
    kw = dict(steps=30, eval_every=5, optimizer="lbfgs", residual=1.0, precondition=0)
    ref = VRModel(grid.mdp, hidden=(8,), device="cpu", seed=1)
    ref_res = fit_rl(ref, grid.reward, **kw)
    path = tmp_path / "rl.pt"
    with pytest.raises(Stop):
        fit_rl(model, grid.reward, checkpoint=path, checkpoint_every=10,
               callback=interrupt_at(15), **kw)  # fmt: skip
    fresh = VRModel(grid.mdp, hidden=(8,), device="cpu", seed=1)
    res = fit_rl(fresh, grid.reward, checkpoint=path, resume=True, **kw)
    assert torch.equal(params(fresh), params(ref))
    assert res.column("evaluations") == ref_res.column("evaluations")
    assert res.history[-1]["loss"] < ref_res.history[0]["loss"]


def test_every_optimizer_recovers_the_reward_and_counts_evaluations(problem):
    grid, s, a = problem
    scores, evals = {}, {}
    for optimizer in ("adam", "lbfgs", "kfac"):
        model = VRModel(grid.mdp, hidden=(16,), device="cpu", seed=0)
        res = fit_irl(model, s, a, beta=3.0, steps=100, eval_every=25, optimizer=optimizer)
        scores[optimizer] = pearson(model.reward(), grid.reward)
        evals[optimizer] = [r["evaluations"] for r in res.history]
        assert evals[optimizer] == sorted(evals[optimizer])  # a running count
    assert min(scores.values()) > 0.8, scores
    # One gradient per step for the first-order methods and K-FAC (its Fisher pass is a
    # separate, sampled one); L-BFGS adds its line search's trials, never fewer than one.
    assert all(e == r for e, r in zip(evals["adam"][1:], range(25, 101, 25), strict=False))
    steps = [25 * (i + 1) for i in range(len(evals["lbfgs"]) - 1)]
    assert all(e >= st for e, st in zip(evals["lbfgs"][1:], steps, strict=False))


@pytest.mark.parametrize("optimizer", ["adam", "lbfgs", "kfac"])
def test_a_rows_loss_is_where_its_update_started_for_every_optimizer(problem, optimizer):
    """Row k's loss is the training loss at the parameters after k - 1 updates (what
    update k's gradient was taken at), for L-BFGS as for the others; it reported the line
    search's last trial, which need not be any point the fit passed through."""
    from vrirl.metrics import nll_per_step

    grid, s, a = problem
    model = VRModel(grid.mdp, hidden=(8,), device="cpu", seed=3)
    states = []

    def snapshot(_row):
        states.append({k: v.clone() for k, v in model.state_dict().items()})

    kw = dict(beta=3.0, steps=8, eval_every=1, holdout=0.0, optimizer=optimizer)
    res = fit_irl(model, s, a, callback=snapshot, **kw)
    probe = VRModel(grid.mdp, hidden=(8,), device="cpu", seed=3)
    for k in range(1, len(res.history)):
        probe.load_state_dict(states[k - 1])  # the parameters after k - 1 updates
        with torch.no_grad():
            want = nll_per_step(probe.log_policy(3.0), s, a)
        assert res.history[k]["loss"] == pytest.approx(want, rel=1e-5, abs=1e-6), k


def test_lbfgs_closure_reuses_the_accepted_points_evaluation(problem):
    grid = problem[0]
    model = VRModel(grid.mdp, hidden=(8,), device="cpu", seed=0)
    calls = []

    class Counting:
        def backward(self, step):
            calls.append(step)
            from vrirl.fit.loop import Update

            loss = (model.f() ** 2).mean()
            loss.backward()
            return Update(loss.detach(), value=loss.detach())

    closure = _Closure(model, Counting())
    first = closure()
    grads = [p.grad.clone() for p in model.parameters()]
    again = closure()  # same parameters: no second evaluation, the same gradient
    assert first == again and len(calls) == 1 and closure.evaluations == 1
    assert all(torch.equal(g, p.grad) for g, p in zip(grads, model.parameters(), strict=True))
    with torch.no_grad():
        next(model.parameters()).add_(0.1)
    closure()
    assert len(calls) == 2


def test_kfac_factors_are_the_sampled_fisher_in_expectation():
    # A linear f on a 1-layer net: the factor product A (x) G, averaged over many samples
    # of RL's Gauss-Newton loss, is (2/S) J^T J exactly (rows independent for linear f).
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(3, 1))
    x = torch.randn(50, 3)
    opt = KFAC(net, decay=0.0)
    a_sum = torch.zeros(4, 4)
    g_sum = torch.zeros(1, 1)
    n = 500
    for _ in range(n):
        with opt.capture():
            z = torch.randn(50)
            torch.autograd.grad((z * net(x).squeeze(-1)).sum(), list(net.parameters()))
        st = opt.state[net[0].weight]
        a_sum += st["A"]
        g_sum += st["G"]
    xa = torch.cat([x, torch.ones(50, 1)], 1)
    # E[A] = mean_x xa xa^T exactly; E[G] = sum_x E[z_x^2] = 50.
    assert torch.allclose(a_sum / n, xa.T @ xa / 50, atol=1e-5)
    assert math.isclose(float(g_sum) / n, 50.0, rel_tol=0.1)


def test_optimizer_arguments_are_checked(problem):
    grid, s, a = problem
    model = VRModel(grid.mdp, hidden=(8,), device="cpu")
    assert OPTIMIZERS == ("adam", "sgd", "lbfgs", "kfac", "gn")
    with pytest.raises(ValueError, match="optimizer: expected one of"):
        fit_irl(model, s, a, optimizer="newton")
    with pytest.raises(ValueError, match="batch_size"):
        fit_irl(model, s, a, optimizer="lbfgs", batch_size=32)
    with pytest.raises(ValueError, match="lbfgs needs the least-squares gradient"):  # RL
        fit_rl(model, grid.reward, optimizer="lbfgs")
    with pytest.raises(ValueError, match="warmup"):
        fit_irl(model, s, a, warmup=-1)


def test_default_recipe_warms_up_only_with_its_own_rate(tmp_path, problem):
    """fit_irl's default Adam recipe: rate IRL_LR after a warm-up of IRL_WARMUP steps, at
    most a tenth of ``steps``; a rate given explicitly starts without one. Read back from
    the checkpoint's config, which records what the fit ran with."""
    from vrirl.fit.irl import IRL_LR, IRL_WARMUP

    grid, s, a = problem
    runs = {"default": {}, "given": {"lr": 0.01}, "both": {"lr": 0.01, "warmup": 3}}
    saved = {}
    for name, kwargs in runs.items():
        path = tmp_path / f"{name}.pt"
        model = VRModel(grid.mdp, device="cpu", seed=0)
        fit_irl(model, s, a, beta=3.0, steps=40, eval_every=20, checkpoint=path, **kwargs)
        saved[name] = torch.load(path, weights_only=False)["config"]
    assert saved["default"]["lr"] == IRL_LR["adam"]
    assert saved["default"]["warmup"] == min(IRL_WARMUP["adam"], 40 // 10) == 4
    assert "warmup" not in saved["given"] and saved["given"]["lr"] == 0.01
    assert saved["both"]["warmup"] == 3


def test_adam_betas_reach_the_optimiser(tmp_path, problem):
    """``betas`` are what Adam runs with (torch's by default), read back from the
    checkpoint's optimiser state; the checkpoint's config records them when not the
    default, so a resume with other betas is refused. Bad betas are refused by name."""
    from vrirl.checkpoint import CheckpointError
    from vrirl.fit.irl import ADAM_BETAS

    grid, s, a = problem
    ran = {}
    for name, kwargs in {"default": {}, "given": {"betas": (0.8, 0.95)}}.items():
        path = tmp_path / f"{name}.pt"
        model = VRModel(grid.mdp, device="cpu", seed=0)
        fit_irl(model, s, a, beta=3.0, steps=10, eval_every=5, checkpoint=path, **kwargs)
        saved = torch.load(path, weights_only=False)
        ran[name] = tuple(saved["optimizer"]["param_groups"][0]["betas"])
        assert saved["config"].get("betas", list(ADAM_BETAS)) == list(ran[name])
    assert ran == {"default": (0.9, 0.999), "given": (0.8, 0.95)} and ADAM_BETAS == (0.9, 0.999)
    model = VRModel(grid.mdp, device="cpu", seed=0)
    with pytest.raises(CheckpointError):
        fit_irl(model, s, a, beta=3.0, steps=10, eval_every=5, checkpoint=tmp_path / "given.pt",
                resume=True)  # fmt: skip
    for bad in ((0.9, 1.0), (0.9,), "x"):
        with pytest.raises(ValueError, match="betas"):
            fit_irl(model, s, a, steps=2, betas=bad)


def test_rl_step_without_residual_equals_the_full_backward(problem):
    """At residual 0 the backup is left out of autograd; the gradient is that of the full
    backward pass through eq. 6 and the backup at a weight that moves nothing (1e-12)."""
    from vrirl.fit.rl import rl_backward

    grid = problem[0]
    grads = []
    for residual in (0.0, 1e-12):
        model = VRModel(grid.mdp, device="cpu", seed=1)
        rl_backward(model, grid.reward.float(), 10.0, residual=residual)
        grads.append(torch.cat([p.grad.reshape(-1) for p in model.parameters()]))
    assert torch.allclose(grads[0], grads[1], rtol=1e-6, atol=1e-9)
    assert grads[0].abs().max() > 0


def test_grid_irl_fit_takes_the_configured_optimizer(tmp_path, problem):
    """``vrirl grid --optimizer`` reaches the IRL fit (``fit_grid_irl``), not only RL's."""
    from vrirl.experiments.grid import GridConfig, fit_grid_irl

    grid, s, a = problem
    cfg = GridConfig(beta=3.0, steps=10, eval_every=5, optimizer="sgd", device="cpu")
    path = tmp_path / "grid.pt"
    fit_grid_irl(VRModel(grid.mdp, device="cpu"), s, a, cfg, checkpoint=path)
    assert torch.load(path, weights_only=False)["config"]["optimizer"] == "sgd"


def _optimizers_script():
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "optimizers.py"
    spec = importlib.util.spec_from_file_location("optimizers_bench", path)
    assert spec is not None and spec.loader is not None
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    return script


def test_the_optimizers_benchmark_spec_reads_every_suffix_and_fits_the_activation(problem):
    script = _optimizers_script()
    kwargs = script.parse_optimizer("adam@0.03:40~1^0.95%relu")
    assert kwargs == {
        "optimizer": "adam",
        "lr": 0.03,
        "steps": 40,
        "out_scale": 1.0,
        "betas": (0.9, 0.95),
        "activation": "relu",
    }
    assert script.label(kwargs) == "adam@0.03:40~1^0.95%relu"
    grid, s, a = problem
    demos = (s, a)
    tanh = script.fit_one(grid, demos, "irl", script.parse_optimizer("adam:20"), 10)
    relu = script.fit_one(grid, demos, "irl", script.parse_optimizer("adam:20%relu"), 10)
    assert relu["optimizer"] == "adam:20%relu" and relu["steps"] == tanh["steps"] == 20
    # The same seed and recipe: only the activation can move the result.
    assert abs(relu["final"] - tanh["final"]) > 1e-4


def test_lbfgs_in_rl_evaluates_each_step_at_its_own_softmax_level():
    """RL's level follows its schedule, so the evaluation L-BFGS's previous step accepted
    is of another objective: carried over, each row's k was one step behind and the
    line search compared two functions."""
    from vrirl.fit.rl import k_schedule, level_at

    grid = ObjectGrid(dims=2, size=6, n_objects=3, gamma=0.9, seed=1)
    model = VRModel(grid.mdp, hidden=(8,), seed=3, device="cpu")
    steps, k = 12, (10.0, 1000.0)
    lsq = {"residual": 1.0, "precondition": 0}  # the least-squares gradient L-BFGS needs
    res = fit_rl(model, grid.reward, steps=steps, optimizer="lbfgs", eval_every=1, k=k, **lsq)
    want = [level_at(k_schedule(k), row["step"], steps) for row in res.history]
    assert [row["k"] for row in res.history] == pytest.approx(want, rel=1e-12)


def test_gauss_newton_counts_the_updates_it_took_when_its_test_stops_it():
    """The step whose Newton step passes the test moves nothing: 12 updates were
    reported as 13, and best_step named parameters the model never held."""
    from vrirl.fit.gauss_newton import GaussNewton

    grid = ObjectGrid(dims=2, size=6, n_objects=3, gamma=0.9, seed=1)
    model = VRModel(grid.mdp, hidden=(8,), seed=3, device="cpu")
    taken = []
    real = GaussNewton.step

    def counted(self, problem):
        taken.append(1)
        return real(self, problem)

    GaussNewton.step = counted
    try:
        res = fit_rl(model, grid.reward, optimizer="gn", steps=100, eval_every=1)
    finally:
        GaussNewton.step = real
    assert res.stopped_early and res.history[-1]["step"] == len(taken) + 1
    assert res.steps == res.best_step == len(taken)


def test_gauss_newton_stops_at_once_on_the_zero_rewards_solution():
    """f = 0 solves zero rewards exactly: the test divided 0 by mean |f| = 0, NaN never
    passed, and every step ran."""
    grid = ObjectGrid(dims=2, size=5, n_objects=3, gamma=0.9, seed=1)
    model = VRModel(grid.mdp, hidden=(8,), seed=3, device="cpu", out_scale=0.0)
    res = fit_rl(model, torch.zeros(grid.mdp.n_states), optimizer="gn", steps=30, eval_every=1)
    assert res.history[0]["newton_step"] == 0.0
    assert res.stopped_early and res.steps == 0


def test_kfac_fused_fisher_pass_is_the_separate_pass_exactly(problem, monkeypatch):
    """The factor refreshes run the sampled loss on the step's own forward pass
    (``TabularNLL.fuses_fisher``): the same draw and the same graph as a separate
    ``fisher()`` pass before the step, so the fit is bitwise the same; and the factors come
    from the sampled loss's output gradients, not the loss's (which would move the fit)."""
    from vrirl.fit import irl, kfac

    grid, s, a = problem
    kw = {**IRL, "steps": 12, "holdout": 0.0}

    def fitted() -> torch.Tensor:
        model = VRModel(grid.mdp, hidden=(8, 8), device="cpu", seed=2)
        fit_irl(model, s, a, optimizer="kfac", **kw)
        return params(model)

    fused = fitted()
    monkeypatch.setattr(irl.TabularNLL, "fuses_fisher", False)
    assert torch.equal(fitted(), fused)
    # Had the factors kept the last output gradient (the loss's), the steps would differ.
    monkeypatch.setattr(irl.TabularNLL, "fuses_fisher", True)
    first = kfac.KFAC._hook

    def last_wins(self, i):
        forward = first(self, i)

        def hooked(module, inputs, out):
            forward(module, inputs, out)
            out.register_hook(lambda g: self._grads.__setitem__(i, g.reshape(-1, g.shape[-1])))

        return hooked

    monkeypatch.setattr(kfac.KFAC, "_hook", last_wins)
    assert not torch.equal(fitted(), fused)


def test_kfac_refresh_interval_defaults_to_the_module_constant(monkeypatch):
    from vrirl.fit import kfac

    net = torch.nn.Sequential(torch.nn.Linear(2, 1))
    assert KFAC(net).every == kfac.FACTOR_EVERY
    monkeypatch.setattr(kfac, "FACTOR_EVERY", 7)
    assert KFAC(net).every == 7 and KFAC(net, every=3).every == 3


def test_kfac_leaves_no_hook_on_the_model(problem):
    """Each K-FAC fit hooked every layer for good: after three fits the first layer held
    three hooks, each keeping its optimiser's factors alive and running on every pass."""
    grid, s, a = problem
    model = VRModel(grid.mdp, hidden=(8,), device="cpu", seed=2)
    for _ in range(3):
        fit_irl(model, s, a, **{**IRL, "steps": 6}, optimizer="kfac")
    assert all(not layer._forward_hooks for layer in model.f_net.layers)


def test_small_held_out_gains_that_add_up_to_tol_count():
    """Each gain was compared with the previous loss, so gains of 0.6 tol never counted
    and the fit stopped after 1.8 tol of improvement; they count once they add up to more
    than tol since the last gain that counted (Keras's min_delta)."""
    from vrirl.fit.loop import EarlyStopping

    model = torch.nn.Linear(1, 1)
    stopper = EarlyStopping(model, tol=1e-2, patience=3)
    losses = [1.0 - 0.006 * i for i in range(12)]
    stops = [stopper.update(loss, i, model) for i, loss in enumerate(losses)]
    assert not any(stops)
    assert stopper.loss == losses[-1] and stopper.step == 11
    flat = EarlyStopping(model, tol=1e-2, patience=3)
    assert [flat.update(1.0 - 1e-4 * i, i, model) for i in range(4)] == [False] * 3 + [True]


def test_lbfgs_steps_search_the_line_and_keep_descending(problem):
    """torch sizes L-BFGS's line search by max_eval, 1 by default for one iteration a step:
    the search tried lr alone and took no step where that failed, and as its memory did not
    change the next step tried the same point (44 of the first 100 steps on a 10 x 10
    grid stood still, and on a tiny MDP early stopping read the stall as convergence)."""
    grid, s, a = problem
    model = VRModel(grid.mdp, hidden=(16,), device="cpu", seed=0)
    res = fit_irl(model, s, a, beta=3.0, steps=60, eval_every=1, optimizer="lbfgs", holdout=0.0)
    losses = [r["loss"] for r in res.history if r["step"] >= 1]  # after 0, 1, ... updates
    # A strong-Wolfe step decreases the loss whenever it moves; it stood still only at an
    # optimum, which 60 steps from a random start on 36 states do not reach.
    stalls = [i for i, (x, y) in enumerate(itertools.pairwise(losses)) if not y < x]
    assert not stalls, stalls
    assert res.history[-1]["evaluations"] > len(losses)  # some steps searched
