"""tanh for the networks' hidden layers, computed as ``2 sigmoid(2 x) - 1``.

The identity ``tanh(x) = 2 sigmoid(2 x) - 1`` is exact; the point is speed. PyTorch's CPU
tanh kernel costs about three times its sigmoid kernel on AVX2 machines (one core,
``[10^4, 64]`` float32: 2.1 ms against 0.63 ms), twice this whole expression (1.1 ms,
``benchmarks/tanh.py``), and
tanh is a fifth of an IRL step on the paper's grid and most of the elementwise work of the
factored continuous path. In float32 the result is within 1.8e-7 of ``torch.tanh``
(absolute; in float64 within 4e-16), the same size as the round-off of the product that
follows it, and the derivative is the same ``1 - tanh^2`` from the output, so autograd,
forward mode (``torch.func.jvp``, the Gauss-Newton fit) and the hand-written tile backward
of ``vrirl.factored`` all see the function they expect. The error is absolute: below
about 1e-7 the result is 0 (``torch.tanh(1e-8)`` is 1e-8), and ``-0.0`` comes out as
``+0.0``. Half precision and code under ``torch.compile`` run ``torch.tanh`` itself.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

__all__ = ["Tanh", "tanh", "tanh_"]


def _torch_own(x: torch.Tensor) -> bool:
    """Where ``torch.tanh`` itself runs: half precision (``2 sigmoid(2x) - 1`` would round
    tanh(1e-3) to 0 in bfloat16) and code being compiled (inductor writes a vectorised tanh
    of its own, and Dynamo cannot trace a custom function with a jvp)."""
    return x.dtype in (torch.float16, torch.bfloat16) or torch.compiler.is_compiling()


def tanh_(x: torch.Tensor) -> torch.Tensor:
    """``x <- tanh(x)`` in place, no autograd (the tile loops' buffers). Returns ``x``."""
    if _torch_own(x):
        return x.tanh_()
    return x.mul_(2.0).sigmoid_().mul_(2.0).sub_(1.0)


class _Tanh(torch.autograd.Function):
    """``tanh`` with torch's own derivative from the output, for both AD modes and vmap."""

    generate_vmap_rule = True

    @staticmethod
    def forward(x: torch.Tensor) -> torch.Tensor:
        return x.mul(2.0).sigmoid_().mul_(2.0).sub_(1.0)

    @staticmethod
    def setup_context(ctx: Any, inputs: tuple[Any, ...], output: torch.Tensor) -> None:
        ctx.save_for_backward(output)
        ctx.save_for_forward(output)

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> torch.Tensor:
        (y,) = ctx.saved_tensors
        return torch.ops.aten.tanh_backward(grad, y)

    @staticmethod
    def jvp(ctx: Any, tangent: torch.Tensor) -> torch.Tensor:
        (y,) = ctx.saved_tensors
        return torch.ops.aten.tanh_backward(tangent, y)


def tanh(x: torch.Tensor) -> torch.Tensor:
    """``tanh(x)`` for any shape, with autograd (module docstring: how, and how exact)."""
    if _torch_own(x):
        return torch.tanh(x)
    return _Tanh.apply(x)


class Tanh(nn.Tanh):
    """``nn.Tanh`` computed by ``tanh``: a drop-in module (``isinstance(m, nn.Tanh)`` holds,
    so code that recognises a tanh layer still does, and ``state_dict`` keys are alike)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return tanh(x)
