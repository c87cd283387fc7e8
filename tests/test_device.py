"""Devices: a missing CUDA device is a clear error; CPU and CUDA results agree.

Tolerances (CUDA tests, skipped without a GPU): Q and r of the same parameters agree to
1e-5 relative to their scale; a 30-step full-batch fit's losses to 1e-4 relative and its
parameters to 1e-3 (float32 round-off that Adam carries from step to step).
"""

from __future__ import annotations

import pytest
import torch

from vrirl import VRModel, fit_irl
from vrirl.cli import main
from vrirl.envs import ObjectGrid

cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
no_cuda = pytest.mark.skipif(torch.cuda.is_available(), reason="a CUDA device is present")


def _problem():
    grid = ObjectGrid(dims=2, size=6, n_objects=3, slip=0.2, seed=0)
    s, a = grid.sample_demos(300, 5, beta=3.0, seed=0)
    return grid, s, a


@no_cuda
def test_cuda_without_a_device_is_a_clear_value_error():
    grid, _, _ = _problem()
    with pytest.raises(ValueError, match="'cuda' was requested but no CUDA device"):
        VRModel(grid.mdp, device="cuda")
    assert VRModel(grid.mdp, device="auto").device.type == "cpu"


@no_cuda
def test_cli_device_cuda_without_a_device_exits_2_with_one_line(tmp_path, capsys):
    code = main(["grid", "--dims=2", "--size=4", "--device=cuda", f"--out={tmp_path}"])
    assert code == 2
    err = capsys.readouterr().err
    assert err == "vrirl grid: error: --device cuda: no CUDA device is available\n"


def _scale(x: torch.Tensor) -> float:
    return float(x.abs().max())


@cuda
def test_q_and_reward_agree_on_cpu_and_cuda():
    grid, _, _ = _problem()
    cpu = VRModel(grid.mdp, hidden=(32, 32), device="cpu", seed=3)
    gpu = VRModel(grid.mdp, hidden=(32, 32), device="cuda", seed=3)
    assert gpu.mdp.successors.is_cuda and gpu.f_net.mean.is_cuda
    with torch.no_grad():
        for name in ("q", "reward", "value"):
            a, b = getattr(cpu, name)(), getattr(gpu, name)().cpu()
            assert float((a - b).abs().max()) <= 1e-5 * _scale(a), name


@cuda
@pytest.mark.parametrize("batch_size", [None, 64])
def test_a_short_fit_agrees_on_cpu_and_cuda(batch_size):
    grid, s, a = _problem()
    kwargs = dict(beta=3.0, steps=30, eval_every=10, holdout=0.2, batch_size=batch_size)
    models, results = [], []
    for device in ("cpu", "cuda"):
        m = VRModel(grid.mdp, hidden=(16, 16), device=device, seed=1)
        results.append(fit_irl(m, s, a, **kwargs))
        models.append(torch.cat([p.detach().cpu().reshape(-1) for p in m.parameters()]))
    for r_cpu, r_gpu in zip(results[0].history, results[1].history, strict=True):
        assert r_gpu["loss"] == pytest.approx(r_cpu["loss"], rel=1e-4)
    assert float((models[0] - models[1]).abs().max()) <= 1e-3 * _scale(models[0])
