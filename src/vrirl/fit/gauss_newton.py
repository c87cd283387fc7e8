"""Gauss-Newton with Levenberg-Marquardt damping, matrix-free, for a least-squares surrogate.

An objective hands the optimiser a ``LeastSquares`` problem: a function ``outputs(theta)``
of the parameters to ``M`` rows (for RL, f on the modelled states, eq. 5) and the step
``delta [M]`` those rows should take. The surrogate is

    L(theta') = mean_m (outputs(theta')_m - (outputs(theta)_m - lr delta_m))^2,

whose gradient at ``theta`` is ``g = (2/M) J^T (lr delta)`` and whose Gauss-Newton matrix
is ``G = (2/M) J^T J`` (``J = d outputs / d theta``, ``M x P``). The step solves
``(G + lambda I) step = g`` by conjugate gradients, each product one ``torch.func.jvp``
and one ``vjp`` through the network (``J`` is never formed), and is accepted when the
surrogate falls; ``lambda`` follows the ratio ``rho`` of the surrogate's actual to its
predicted decrease (Levenberg-Marquardt: down by 3 above 0.75, up by 2 under 0.25, up
by 2 and retried when the step is rejected).

Directions the rows cannot see (where ``J v = 0``, as a constant in f is for RL's rows
when the output bias is there to absorb it) get no curvature: only ``lambda`` acts there,
so they are left nearly alone rather than blown up by an inverse.
"""

from __future__ import annotations

import functools
import importlib
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
from torch import nn
from torch.func import functional_call, jvp, vjp


@functools.cache
def _load_jvp_decompositions() -> None:
    """Forward-mode AD loads torch's jvp decompositions on its first use, through the
    deprecated ``torch.jit.script``: load them once, without that warning, when the first
    ``GaussNewton`` is built (not on import: they take a few tenths of a second to load,
    which a fit that never steps Gauss-Newton should not pay)."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", "`torch.jit.script` is deprecated", DeprecationWarning)
        importlib.import_module("torch._decomp.decompositions_for_jvp")


__all__ = ["GaussNewton", "LeastSquares", "conjugate_gradient", "module_outputs"]

Tensors = list[torch.Tensor]


@dataclass
class LeastSquares:
    """One Gauss-Newton step's problem (see the module docstring).

    Attributes:
        outputs: ``outputs(params) -> [M]`` for a tuple of parameter tensors in the order
            of the optimiser's parameters (``module_outputs`` builds one).
        delta: ``[M]`` the decrease the rows should take (the loop's objective computes
            it; no gradient).
    """

    outputs: Callable[..., torch.Tensor]
    delta: torch.Tensor


def module_outputs(module: nn.Module, x: torch.Tensor) -> Callable[..., torch.Tensor]:
    """``module(x)`` as a function of ``module``'s parameters (in ``parameters()`` order)."""
    names = [name for name, _ in module.named_parameters()]

    def outputs(*params: torch.Tensor) -> torch.Tensor:
        return functional_call(module, dict(zip(names, params, strict=True)), (x,))

    return outputs


def _dot(a: Sequence[torch.Tensor], b: Sequence[torch.Tensor]) -> torch.Tensor:
    return torch.stack([(u * w).sum() for u, w in zip(a, b, strict=True)]).sum()


def conjugate_gradient(
    apply: Callable[[Tensors], Tensors], b: Tensors, iters: int, rtol: float
) -> tuple[Tensors, int]:
    """Solve ``A x = b`` for a symmetric positive definite ``A`` given as ``apply``.

    ``b`` and ``x`` are lists of tensors (one per parameter). Starts from 0; stops after
    ``iters`` products or when ``|r| <= rtol |b|``. Returns ``x`` and the products used.
    """
    x = [torch.zeros_like(t) for t in b]
    r = [t.clone() for t in b]
    p = [t.clone() for t in b]
    rr = _dot(r, r)
    stop = rtol * rtol * float(rr)
    used = 0
    while used < iters and float(rr) > stop:
        ap = apply(p)
        used += 1
        alpha = rr / _dot(p, ap)
        x = [u + alpha * w for u, w in zip(x, p, strict=True)]
        r = [u - alpha * w for u, w in zip(r, ap, strict=True)]
        rr_new = _dot(r, r)
        p = [u + (rr_new / rr) * w for u, w in zip(r, p, strict=True)]
        rr = rr_new
    return x, used


class GaussNewton(torch.optim.Optimizer):
    """Levenberg-Marquardt steps on a ``LeastSquares`` surrogate (module docstring).

    Args:
        params: the parameters ``outputs`` takes, in its order.
        lr: the fraction of ``delta`` the rows are asked to take (1: the full step).
        damping: the initial ``lambda`` (adapted, and saved with the optimiser's state).
        cg_iters: the most conjugate-gradient products per solve.
        rtol: the solve's relative residual.
        min_damping: the floor of ``lambda``.
        tries: solves per step before it gives up and leaves the parameters as they are.

    ``step(problem)`` updates the parameters in place; ``products`` and ``trials`` count
    the last step's Jacobian products and trial evaluations of ``outputs``.
    """

    def __init__(
        self,
        params: Sequence[torch.Tensor],
        lr: float = 1.0,
        damping: float = 1e-2,
        cg_iters: int = 30,
        rtol: float = 1e-3,
        min_damping: float = 1e-8,
        tries: int = 10,
    ) -> None:
        defaults = dict(lr=lr, damping=damping, cg_iters=cg_iters, rtol=rtol,
                        min_damping=min_damping, tries=tries)  # fmt: skip
        super().__init__(list(params), defaults)
        self.products, self.trials = 0, 0
        _load_jvp_decompositions()

    @torch.no_grad()
    def step(self, problem: LeastSquares) -> None:  # type: ignore[override]
        """One accepted Levenberg-Marquardt step of ``problem`` (or none after ``tries``)."""
        group = self.param_groups[0]
        params: list[torch.Tensor] = group["params"]
        theta = tuple(p.detach() for p in params)
        with torch.enable_grad():
            out, pullback = vjp(problem.outputs, *theta)
        lr_delta = group["lr"] * problem.delta
        m = out.numel()
        g = list(pullback(lr_delta * (2.0 / m)))  # the surrogate's gradient at theta
        before = float(lr_delta.square().mean())  # the surrogate at theta
        target = out - lr_delta
        self.products, self.trials = 0, 0
        for _ in range(int(group["tries"])):
            lam = float(group["damping"])

            def apply(v: Tensors, lam: float = lam) -> Tensors:
                jv = jvp(problem.outputs, theta, tuple(v))[1]
                return [u * (2.0 / m) + lam * w for u, w in zip(pullback(jv), v, strict=True)]

            move, used = conjugate_gradient(apply, g, int(group["cg_iters"]), group["rtol"])
            jd = jvp(problem.outputs, theta, tuple(move))[1]
            self.products += used + 1
            predicted = before - float((lr_delta - jd).square().mean())
            trial = tuple(t - d for t, d in zip(theta, move, strict=True))
            actual = before - float((problem.outputs(*trial) - target).square().mean())
            self.trials += 1
            rho = actual / predicted if predicted > 0 else -1.0
            if rho > 0.75:
                group["damping"] = max(lam / 3.0, group["min_damping"])
            elif rho < 0.25:
                group["damping"] = lam * 2.0
            if actual > 0:
                for p, t in zip(params, trial, strict=True):
                    p.copy_(t)
                return
