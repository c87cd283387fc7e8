"""VRModel: hand-derived Q/V/r, Bellman by construction, sparse == dense, gradients."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from conftest import random_mdp
from vrirl import LogSumExp, VRModel, value_iteration
from vrirl.equations import counts_nll, gather, taken_log_prob
from vrirl.fit.gauss_newton import _load_jvp_decompositions
from vrirl.transitions import TabularTransitions, Transitions


def _set_linear(model: VRModel, w: list[float], b: float) -> None:
    lin = model.f_net.layers[0]
    with torch.no_grad():
        lin.weight.copy_(torch.tensor([w]))
        lin.bias.fill_(b)


def test_two_state_q_v_r_by_hand(two_state_mdp):
    # Standardised one-hot features are [[1, -1], [-1, 1]]; w = [1, 0], b = 2 gives f = [3, 1].
    model = VRModel(two_state_mdp, hidden=(), device="cpu")
    _set_linear(model, [1.0, 0.0], 2.0)
    assert model.f().tolist() == pytest.approx([3.0, 1.0])
    # eq. 6: action 0 stays, action 1 switches.
    np.testing.assert_allclose(model.q().detach(), [[3.0, 1.0], [1.0, 3.0]], rtol=1e-6)
    assert model.value().tolist() == pytest.approx([3.0, 3.0])  # eq. 7
    assert model.reward().tolist() == pytest.approx([3 - 2.7, 1 - 2.7])  # eq. 8
    pi = model.policy(beta=2.0)
    p_hi = 1 / (1 + np.exp(-4.0))
    np.testing.assert_allclose(pi.detach(), [[p_hi, 1 - p_hi], [1 - p_hi, p_hi]], rtol=1e-6)
    np.testing.assert_allclose(model.q(states=[1]).detach(), [[1.0, 3.0]], rtol=1e-6)


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("hidden", [(), (16, 16)])
def test_bellman_by_construction(seed, hidden):
    """Value iteration on model.reward() reproduces model.value() and model.q()."""
    mdp = random_mdp(n_states=40, n_actions=5, k=3, seed=seed)
    model = VRModel(mdp, hidden=hidden, device="cpu", seed=seed)
    with torch.no_grad():  # arbitrary parameters, not just the initial ones
        for p in model.parameters():
            p.add_(torch.randn_like(p))
        r, v, q = model.reward(), model.value(), model.q()
    v_vi, q_vi = value_iteration(mdp, r.double(), tol=1e-12)
    assert torch.allclose(v_vi.float(), v, rtol=1e-5, atol=1e-5 * float(v.abs().mean()))
    rel = float((q_vi - q.double()).abs().max() / q.double().abs().mean())
    assert rel < 1e-5


def test_bellman_by_construction_soft_backup():
    mdp = random_mdp(seed=7)
    model = VRModel(mdp, hidden=(8,), backup="logsumexp", device="cpu")
    with torch.no_grad():
        r, v = model.reward(), model.value()
    v_vi, _ = value_iteration(mdp, r.double(), backup=LogSumExp(), tol=1e-12)
    assert torch.allclose(v_vi.float(), v, rtol=1e-5, atol=1e-5)


def test_sparse_gather_equals_dense_reference():
    mdp = random_mdp(n_states=25, n_actions=3, k=4, seed=2, n_extra_rows=6)
    model = VRModel(mdp, hidden=(8,), device="cpu")
    with torch.no_grad():
        f = model.f().double()
        q_dense = torch.einsum("san,n->sa", mdp.to_dense(), f)
        assert torch.allclose(model.q().double(), q_dense, atol=1e-6)
        # a subset of states, small enough to take the unique-rows path
        idx = torch.tensor([3, 0, 3])
        assert torch.allclose(model.q(idx).double(), q_dense[idx], atol=1e-6)


def test_irl_gradient_matches_eq_12_13():
    """d/df of the log-likelihood: b sum_pairs [P(s'|s,a) - sum_a' pi(a'|s) P(s'|s,a')]."""
    mdp = random_mdp(n_states=6, n_actions=3, k=2, seed=9)
    model = VRModel(mdp, hidden=(), device="cpu")
    f_leaf = torch.randn(mdp.n_rows, requires_grad=True)
    model.f = lambda rows=None: f_leaf if rows is None else f_leaf[torch.as_tensor(rows)]
    states, actions, beta = torch.tensor([0, 1, 1, 5]), torch.tensor([2, 0, 1, 1]), 1.7
    logp = model.log_policy(beta)[states, actions].sum()
    (grad,) = torch.autograd.grad(logp, f_leaf)
    dense = mdp.to_dense()
    pi = torch.softmax(beta * (dense @ f_leaf.detach().double()), -1)
    expected = torch.zeros(mdp.n_rows, dtype=torch.float64)
    for s, a in zip(states.tolist(), actions.tolist(), strict=True):
        expected += beta * (dense[s, a] - pi[s] @ dense[s])
    assert torch.allclose(grad.double(), expected, atol=1e-5)


def test_autograd_matches_central_finite_differences():
    """The gradient of a loss through r = f - gamma max_a Q (eqs. 6-8) in float64."""
    mdp = random_mdp(n_states=8, n_actions=3, k=2, seed=11)
    model = VRModel(mdp, hidden=(4,), device="cpu")
    model.f_net.double()
    object.__setattr__(model.mdp, "features", mdp.features.double())
    target = torch.randn(mdp.n_states, dtype=torch.float64)

    def loss() -> torch.Tensor:
        return (model.reward() - target).square().sum() + model.policy(1.3)[:, 0].sum()

    params = list(model.parameters())
    grads = torch.autograd.grad(loss(), params)
    rng = np.random.default_rng(0)
    eps = 1e-6
    for p, g in zip(params, grads, strict=True):
        for _ in range(3):
            i = int(rng.integers(p.numel()))
            with torch.no_grad():
                p.view(-1)[i] += eps
                up = float(loss())
                p.view(-1)[i] -= 2 * eps
                down = float(loss())
                p.view(-1)[i] += eps
            assert float(g.view(-1)[i]) == pytest.approx((up - down) / (2 * eps), abs=1e-5)


def test_outputs_carry_autograd_and_float32(two_state_mdp):
    model = VRModel(two_state_mdp, device="cpu")
    for out in (model.q(), model.value(), model.reward(), model.policy(1.0)):
        assert out.dtype == torch.float32 and out.requires_grad
    with torch.no_grad():
        assert not model.q().requires_grad


def test_policy_rows_sum_to_one():
    model = VRModel(random_mdp(seed=3), device="cpu")
    pi = model.policy(beta=3.0)
    assert torch.allclose(pi.sum(-1), torch.ones(pi.shape[0]), atol=1e-6)


def test_save_and_load_round_trip(tmp_path):
    mdp = random_mdp(seed=1)
    model = VRModel(mdp, hidden=(8, 4), activation="relu", backup="logsumexp", device="cpu")
    model.save(tmp_path / "m.pt")
    loaded = VRModel.load(tmp_path / "m.pt")
    with torch.no_grad():
        assert torch.equal(loaded.q(), model.q())
        assert torch.equal(loaded.reward(), model.reward())
    (tmp_path / "bad.pt").write_bytes(b"not a model")
    with pytest.raises(ValueError, match=r"bad\.pt: not a readable vrirl model"):
        VRModel.load(tmp_path / "bad.pt")


def test_same_seed_same_initialisation_and_global_rng_untouched():
    mdp = random_mdp(seed=1)
    state = torch.random.get_rng_state()
    a, b = VRModel(mdp, seed=5, device="cpu"), VRModel(mdp, seed=5, device="cpu")
    assert torch.equal(torch.random.get_rng_state(), state)
    with torch.no_grad():
        assert torch.equal(a.f(), b.f())
        assert not torch.equal(a.f(), VRModel(mdp, seed=6, device="cpu").f())


def test_out_scale_scales_only_the_output_layer_and_survives_save_and_load(tmp_path):
    mdp = random_mdp(seed=1)
    one = VRModel(mdp, hidden=(8, 4), seed=5, device="cpu")
    small = VRModel(mdp, hidden=(8, 4), seed=5, device="cpu", out_scale=0.1)
    flat = VRModel(mdp, hidden=(8, 4), seed=5, device="cpu", out_scale=0.0)
    a, b = dict(one.named_parameters()), dict(small.named_parameters())
    last = {"f_net.layers.4.weight", "f_net.layers.4.bias"}
    for name in a:  # the hidden layers are the default model's, the output layer a tenth
        want = 0.1 * a[name] if name in last else a[name]
        assert torch.allclose(b[name], want, rtol=1e-6, atol=0), name
    with torch.no_grad():
        # f is affine in the output layer: a tenth of f, and exactly 0 at scale 0.
        assert torch.allclose(small.f(), 0.1 * one.f(), rtol=1e-5, atol=1e-7)
        assert torch.equal(flat.f(), torch.zeros(mdp.n_states))
        uniform = torch.full((mdp.n_states, mdp.n_actions), 1 / mdp.n_actions)
        assert torch.allclose(flat.policy(), uniform)
    assert "out_scale" not in one.config() and small.config()["out_scale"] == 0.1
    small.save(tmp_path / "m.pt")
    assert VRModel.load(tmp_path / "m.pt").out_scale == 0.1
    with pytest.raises(ValueError, match="out_scale: expected a finite number >= 0"):
        VRModel(mdp, device="cpu", out_scale=-1.0)


def test_bad_states_and_options_are_refused():
    model = VRModel(random_mdp(), device="cpu")
    with pytest.raises(ValueError, match=r"states: indices must lie in \[0, S=30\)"):
        model.q([0, 30])
    with pytest.raises(ValueError, match="activation"):
        VRModel(random_mdp(), activation="sigmoidal")
    with pytest.raises(ValueError, match="hidden"):
        VRModel(random_mdp(), hidden=(0,))


class _Wrapped:
    """A user's transition model: not a TabularMDP, only the ``Transitions`` members."""

    is_tabular = True

    def __init__(self, mdp):
        self.inner = TabularTransitions(mdp)
        self.mdp, self.gamma, self.asked = mdp, mdp.gamma, 0

    def inputs(self):
        return self.inner.inputs()

    def states(self, states):
        return self.inner.states(states)

    def f(self, net, inputs=None):
        return self.inner.f(net, inputs)

    def f_at(self, net, states):
        return self.inner.f_at(net, states)

    def q(self, model, states):
        self.asked += 1
        return self.inner.q(model, states)

    def to(self, device):
        return self

    def payload(self):
        return self.inner.payload()


def test_a_users_transitions_plug_in_and_are_asked_for_q():
    mdp = random_mdp(n_states=7, n_actions=3, k=2, seed=4)
    plugged = _Wrapped(mdp)
    assert isinstance(plugged, Transitions)
    a, b = VRModel(mdp, hidden=(5,), device="cpu"), VRModel(plugged, hidden=(5,), device="cpu")
    assert b.transitions is plugged
    for name in ("q", "value", "reward"):
        assert torch.equal(getattr(a, name)(), getattr(b, name)()), name
    assert torch.equal(a.q([1, 6]), b.q([1, 6]))
    assert plugged.asked == 4  # q, value, reward and q([1, 6]) each asked it once
    with pytest.raises(TypeError, match="mdp: expected a TabularMDP"):
        VRModel(object(), device="cpu")


def test_a_users_backup_works_wherever_a_name_does():
    class Mean:
        def __call__(self, q, dim=-1):
            return q.mean(dim)

    mdp = random_mdp(n_states=5, n_actions=4, k=1, seed=2)
    model = VRModel(mdp, hidden=(), backup=Mean(), device="cpu")
    q = model.q()
    assert torch.allclose(model.value(), q.mean(-1))
    assert torch.allclose(model.reward(), model.f()[:5] - mdp.gamma * q.mean(-1))


def test_eq_11_helpers_by_hand():
    logp = torch.log(torch.tensor([[0.5, 0.25, 0.25], [0.1, 0.2, 0.7]]))
    assert torch.allclose(
        taken_log_prob(logp, torch.tensor([0, 2])), torch.log(torch.tensor([0.5, 0.7]))
    )
    counts = torch.tensor([[2.0, 0.0, 1.0], [0.0, 0.0, 1.0]])  # 4 pairs
    expected = -(2 * math.log(0.5) + math.log(0.25) + math.log(0.7)) / 4
    assert counts_nll(logp, counts, 4).item() == pytest.approx(expected, rel=1e-6)


def test_gather_gradients_equal_index_selects_bit_for_bit():
    # The custom backward (one scatter_add) against index_select's own (index_add_), with
    # repeated indices; and forward-mode AD (torch.func.jvp) through it.
    gen = torch.Generator().manual_seed(0)
    values = torch.randn(50, generator=gen, requires_grad=True)
    successors = torch.randint(0, 50, (30, 7, 2), generator=gen)
    weights = torch.randn(30, 7, 2, generator=gen)
    (got,) = torch.autograd.grad((gather(values, successors) * weights).sum(), values)
    ref = values.index_select(0, successors.reshape(-1)).view(successors.shape)
    (want,) = torch.autograd.grad((ref * weights).sum(), values)
    assert torch.equal(got, want)
    tangent = torch.randn(50, generator=gen)
    _load_jvp_decompositions()  # torch's first forward-mode use warns of torch.jit.script
    _, jv = torch.func.jvp(lambda v: gather(v, successors), (values.detach(),), (tangent,))
    assert torch.equal(jv, tangent[successors])
    with torch.autograd.forward_ad.dual_level():
        dual = torch.autograd.forward_ad.make_dual(values, tangent)
        jv = torch.autograd.forward_ad.unpack_dual(gather(dual, successors)).tangent
    assert torch.equal(jv, tangent[successors])


def test_fs_tanh_is_tanh_in_value_derivative_and_both_ad_modes():
    # vrirl.activations computes tanh as 2 sigmoid(2x) - 1 (faster on CPUs); it must be the
    # same function, with torch's derivative, through autograd, torch.func and in place.
    from vrirl.activations import Tanh, tanh, tanh_

    x32 = torch.cat([torch.linspace(-30, 30, 200_001), torch.tensor([-1e-30, 0.0, 1e-30])])
    assert (tanh(x32) - torch.tanh(x32)).abs().max() <= 2e-7
    assert torch.equal(tanh_(x32.clone()), tanh(x32))  # the tile loops' in-place copy
    special = torch.tensor([float("inf"), -float("inf"), float("nan")])
    assert torch.equal(tanh(special)[:2], torch.tensor([1.0, -1.0]))
    assert tanh(special)[2].isnan()
    x = torch.linspace(-8, 8, 1001, dtype=torch.float64, requires_grad=True)
    assert (tanh(x) - torch.tanh(x)).abs().max() <= 1e-15
    (g,) = torch.autograd.grad(tanh(x).sum(), x, create_graph=True)
    (g_ref,) = torch.autograd.grad(torch.tanh(x).sum(), x, create_graph=True)
    assert (g - g_ref).abs().max() <= 1e-15
    (gg,) = torch.autograd.grad(g.sum(), x)  # second order: 2 tanh^3 - 2 tanh
    (gg_ref,) = torch.autograd.grad(g_ref.sum(), x)
    assert (gg - gg_ref).abs().max() <= 1e-14
    v = torch.randn(1001, dtype=torch.float64)
    _load_jvp_decompositions()
    jv = torch.func.jvp(tanh, (x.detach(),), (v,))[1]
    assert (jv - (1 - torch.tanh(x.detach()) ** 2) * v).abs().max() <= 1e-14
    assert torch.equal(torch.func.vmap(tanh)(x.detach()[None]), tanh(x.detach())[None])
    # Every tanh network of the library runs it: VRModel's f and Deep MaxEnt's reward.
    from vrirl.baselines.maxent import _ACTIVATIONS as DEEP

    net = VRModel(random_mdp(n_states=6, n_actions=2), hidden=(4, 4), device="cpu").f_net
    tanhs = [m for m in net.layers if isinstance(m, torch.nn.Tanh)]
    assert len(tanhs) == 2 and all(type(m) is Tanh for m in tanhs)
    assert DEEP["tanh"] is Tanh
    # Half precision and compiled code run torch's own tanh (2 sigmoid(2x) - 1 rounds a
    # small bfloat16 tanh to 0; Dynamo cannot trace a custom function with a jvp).
    small = torch.tensor([1e-3, 3e-3, -1e-3], dtype=torch.bfloat16)
    assert torch.equal(tanh(small), torch.tanh(small))
    assert torch.equal(tanh_(small.clone()), torch.tanh(small))
    layer = torch.nn.Sequential(torch.nn.Linear(4, 8), Tanh(), torch.nn.Linear(8, 1))
    inputs = torch.randn(5, 4)
    compiled = torch.compile(layer, backend="eager", fullgraph=True)
    assert torch.allclose(compiled(inputs), layer(inputs), atol=1e-6)
