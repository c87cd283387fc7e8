"""K-FAC: the Kronecker-factored natural gradient of the VR function's MLP.

The IRL likelihood (eq. 11) of a Boltzmann policy (eq. 9) has, per state, the closed-form
Fisher ``n_s beta^2 (diag pi_s - pi_s pi_s^T)`` in Q-space; through eq. 6 and f's network
the parameters' Fisher is ``F = (1/n) sum_s n_s beta^2 J_s^T (diag pi_s - pi_s pi_s^T) J_s``
(``J_s = dQ(s, .)/dtheta``). For RL's least squares the same role is played by the
Gauss-Newton matrix ``(2/S) J_f^T J_f``, which turns the f-space Newton direction of
``fit_rl`` into its least-squares projection on the parameters. Neither is ever formed:
the objective backpropagates a *sampled* loss whose gradient ``g`` has ``E[g g^T] = F``
(``Objective.fisher``), and for each linear layer K-FAC keeps the Kronecker factors

    A = mean_x [a_x; 1][a_x; 1]^T      (the layer's inputs over f's rows x)
    G = sum_x g_x g_x^T                (the sampled loss's gradient at the layer's output)

so that ``F_layer ~ A (x) G`` and the preconditioned gradient of ``[W b]`` is
``(G + d_G I)^-1 grad (A + d_A I)^-1``, with the damping ``lambda`` split between the
factors by their mean eigenvalues (Martens and Grosse 2015, section 6.3). The step is
then scaled so that its quadratic model of the KL divergence, ``lr^2 sum <step, grad>``,
stays under ``kl_clip`` (Ba, Grosse and Martens 2017): large steps early, the full
natural step near the optimum.

Directions the data cannot identify have no Fisher: a constant in f moves no policy, so
the exact Fisher along the output bias is zero. The Kronecker factors do not see that
(the bias's entry of ``A`` is 1, so that direction gets the output layer's ``G`` as its
curvature, and the rows' correlations that Q = P f creates are dropped), but the
likelihood's gradient along it is zero as well: only the fit's ``center`` term, whose
gradient is in ``grad``, moves it, preconditioned by ``G``. The factors are refreshed
every ``every`` steps from one sampled backward pass, an exponential average with
``decay`` smoothing the sampling noise.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import Any

import torch
from torch import nn

__all__ = ["KFAC"]


FACTOR_EVERY = 5
"""Steps between K-FAC's factor refreshes by default (each one sampled backward pass more)."""

KL_CLIP = 3e-3
"""K-FAC's default bound on one step's quadratic KL model, ``lr^2 <step, grad>``: measured
on the 13 grids of ``benchmarks/optimizers.py`` (``kfac=0.003``), fewer steps to Pearson
0.95 than 1e-2 on 11 of 12 grids for tanh and for ReLU (median 1.16x and 1.24x less CPU
time), final Pearson within -0.02..+0.02 (``benchmarks/results/optimizers_kfac_clip.md``)."""


class KFAC(torch.optim.Optimizer):
    """K-FAC on the linear layers of a ``VRFunction`` (``f_net``).

    Args:
        net: the module whose ``nn.Linear`` layers are preconditioned (all its parameters
            must belong to them).
        lr: the step's scale (1 is the damped natural step).
        damping: Tikhonov damping ``lambda`` of the Fisher (split between the factors).
        kl_clip: the most ``lr^2 <step, grad>`` one step may take (None: ``KL_CLIP`` as
            it is when the optimiser is built).
        decay: the exponential average of the factors.
        every: steps between factor refreshes (each costs one sampled backward pass; None:
            ``FACTOR_EVERY`` as it is when the optimiser is built).
        weight_decay: L2 weight decay, added to the gradient before preconditioning.

    The loop calls ``wants_factors()`` before each step and, when True, runs the
    objective's ``fisher()`` inside ``capture()`` (or its fused ``backward(step,
    fisher=True)``, whose first backward pass is the sampled loss's: the factors take the
    first output gradient each layer sees); ``step()`` then preconditions ``.grad``.
    """

    def __init__(
        self,
        net: nn.Module,
        lr: float = 1.0,
        damping: float = 1e-3,
        kl_clip: float | None = None,
        decay: float = 0.9,
        every: int | None = None,
        weight_decay: float = 0.0,
    ) -> None:
        self.layers = [m for m in net.modules() if isinstance(m, nn.Linear)]
        params = [p for m in self.layers for p in (m.weight, m.bias)]
        if len(params) != len(list(net.parameters())):
            raise ValueError("KFAC: every parameter must belong to an nn.Linear with a bias")
        kl_clip = KL_CLIP if kl_clip is None else float(kl_clip)
        defaults = dict(lr=lr, damping=damping, kl_clip=kl_clip, weight_decay=weight_decay)
        super().__init__(params, defaults)
        self.decay = decay
        self.every = FACTOR_EVERY if every is None else int(every)
        self._inputs: dict[int, torch.Tensor] = {}
        self._grads: dict[int, torch.Tensor] = {}

    def _hook(self, i: int) -> Any:
        def forward(
            _module: nn.Module, inputs: tuple[torch.Tensor, ...], out: torch.Tensor
        ) -> None:
            self._inputs[i] = inputs[0].detach().reshape(-1, inputs[0].shape[-1])

            def backward(grad: torch.Tensor) -> None:
                # The first backward pass through the capture's forward is the sampled
                # loss's; a fused objective's own loss follows it on the same graph.
                self._grads.setdefault(i, grad.detach().reshape(-1, grad.shape[-1]))

            out.register_hook(backward)

        return forward

    def _state(self) -> dict[str, Any]:
        return self.state[self.layers[0].weight]

    def wants_factors(self) -> bool:
        """True when this step refreshes the factors (every ``every`` steps, from the first)."""
        return int(self._state().get("steps", 0)) % self.every == 0

    @contextlib.contextmanager
    def capture(self) -> Iterator[None]:
        """Record the layers' inputs and output gradients of the sampled loss run inside,
        and fold them into the factors."""
        self._inputs.clear()
        self._grads.clear()
        # Hooked only while capturing: no other forward pass pays for them, and none
        # outlives the optimiser on the model.
        handles = [
            layer.register_forward_hook(self._hook(i)) for i, layer in enumerate(self.layers)
        ]
        try:
            yield
        finally:
            for handle in handles:
                handle.remove()
        if len(self._grads) != len(self.layers):
            raise RuntimeError("KFAC: the sampled loss did not reach every layer")
        with torch.no_grad():
            for i, layer in enumerate(self.layers):
                a = self._inputs[i]
                a = torch.cat([a, torch.ones_like(a[:, :1])], dim=1)
                g = self._grads[i]
                st = self.state[layer.weight]
                if "A" in st:  # the exponential average, one product each
                    keep, rate = self.decay, 1.0 - self.decay
                    st["A"].addmm_(a.T, a, beta=keep, alpha=rate / a.shape[0])
                    st["G"].addmm_(g.T, g, beta=keep, alpha=rate)
                else:
                    st["A"], st["G"] = a.T @ a / a.shape[0], g.T @ g
                self._invert(st, self.param_groups[0]["damping"])
        self._inputs.clear()
        self._grads.clear()

    @staticmethod
    def _invert(st: dict[str, Any], damping: float) -> None:
        a, g = st["A"], st["G"]
        # pi balances the damping between the factors by their mean eigenvalues.
        pi = torch.sqrt(a.diagonal().mean() / g.diagonal().mean().clamp_min(1e-30))
        pi = pi.clamp(1e-6, 1e6)
        root = damping**0.5
        st["A_inv"] = torch.linalg.inv(_plus_diagonal(a, pi * root))
        st["G_inv"] = torch.linalg.inv(_plus_diagonal(g, root / pi))

    @torch.no_grad()
    def step(self, closure: Any = None) -> None:  # type: ignore[override]
        """Take the preconditioned, KL-clipped step from the parameters' ``.grad``."""
        group = self.param_groups[0]
        lr, wd = group["lr"], group["weight_decay"]
        steps: list[tuple[nn.Linear, torch.Tensor, torch.Tensor]] = []
        quad = 0.0
        for layer in self.layers:
            w, b = layer.weight, layer.bias
            if w.grad is None or b.grad is None:
                continue
            grad = torch.cat([w.grad, b.grad[:, None]], dim=1)  # [out, in + 1]
            if wd:
                grad = grad + wd * torch.cat([w, b[:, None]], dim=1)
            st = self.state[w]
            if "A_inv" in st:
                nat = st["G_inv"] @ grad @ st["A_inv"]
            else:  # no factors yet: a plain gradient step
                nat = grad
            quad += float((nat * grad).sum())
            steps.append((layer, nat, grad))
        scale = 1.0
        if quad > 0:
            scale = min(1.0, (group["kl_clip"] / (lr * lr * quad)) ** 0.5)
        for layer, nat, _ in steps:
            layer.weight.sub_(nat[:, :-1], alpha=lr * scale)
            layer.bias.sub_(nat[:, -1], alpha=lr * scale)
        st = self._state()
        st["steps"] = int(st.get("steps", 0)) + 1


def _plus_diagonal(m: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
    """``m + d I`` for a square ``m`` (``d`` a 0-dim tensor), without building ``I``."""
    out = m.clone()
    out.diagonal().add_(d)
    return out
