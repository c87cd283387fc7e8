"""Data-parallel continuous fits: 2 gloo processes equal one process, also under torchrun.

Tolerance: parameters and losses after N steps agree with the single-process fit to 1e-5
relative (float32 sums taken in another order). The exception is f's output bias: eq. 9 is
shift invariant, so its gradient is round-off alone, which Adam scales up to steps of about
lr; it is compared loosely, and the likelihood cannot see it.
"""

from __future__ import annotations

import json
import shutil
import subprocess

import numpy as np
import pytest
import torch
import torch.multiprocessing as mp

from conftest import free_port, join_gloo
from vrirl import VRModel
from vrirl.cli import main
from vrirl.continuous import AffineModel, fit_irl_continuous
from vrirl.distributed import current
from vrirl.surgical import SurgicalModel

REL = 1e-5
D, M, A = 3, 2, 7  # state dim, action dim, actions


def _params(model: VRModel) -> torch.Tensor:
    """Every parameter but the output bias (see the module docstring), flattened."""
    out_bias = model.f_net.layers[-1].bias
    return torch.cat([p.detach().reshape(-1) for p in model.parameters() if p is not out_bias])


def _rel(x: torch.Tensor, ref: torch.Tensor) -> float:
    return float((x - ref).abs().max() / ref.abs().max())


def _problem() -> tuple[AffineModel, list[torch.Tensor], list[torch.Tensor]]:
    """A tiny affine model and 9 trajectories of uneven length (101 frames in all)."""
    gen = torch.Generator().manual_seed(0)
    w = torch.randn(D, D, generator=gen) * 0.3
    mdp = AffineModel(
        lambda x: x + torch.tanh(x @ w.T),
        torch.randn(D, M, generator=gen),
        torch.randn(A, M, generator=gen),
        0.9,
        torch.randn(D, generator=gen) * 0.1,
        torch.rand(D, generator=gen) + 0.5,
    )
    lengths = [7, 9, 11, 13, 10, 12, 14, 8, 17]
    states = [torch.randn(n, D, generator=gen) for n in lengths]
    actions = [torch.randint(A, (n,), generator=gen) for n in lengths]
    return mdp, states, actions


# Odd batch and chunk sizes so that the ranks' shards are uneven and span several chunks.
FITS = {
    "full": dict(steps=12, eval_every=4, holdout=0.0),
    "batch": dict(steps=15, eval_every=5, holdout=0.25, batch_size=25, chunk_frames=4),
}


def _fits() -> dict[str, object]:
    """The same fits on every rank (or on one process)."""
    mdp, states, actions = _problem()
    out: dict[str, object] = {}
    for name, kw in FITS.items():
        # A different seed per rank shows that the fit starts from rank 0's parameters.
        seed = 1 + 100 * current().rank
        model = VRModel(mdp, hidden=(16, 8), device="cpu", seed=seed)
        res = fit_irl_continuous(model, states, actions, beta=2.0, lr=3e-2, seed=3, **kw)
        out[f"h_{name}"] = res.history
        out[f"p_{name}"] = _params(model)
        out[f"b_{name}"] = model.f_net.layers[-1].bias.detach().clone()
        out[f"best_{name}"] = res.best_step
    return out


def _worker(rank: int, world: int, port: int, path: str) -> None:
    import torch.distributed as dist

    join_gloo(rank, world, port)
    try:
        assert current().world_size == world
        out = _fits()
        torch.save(out, f"{path}.{rank}")
    finally:
        dist.destroy_process_group()


def test_two_gloo_processes_equal_one_process(tmp_path):
    path = str(tmp_path / "rank")
    mp.spawn(_worker, args=(2, free_port(), path), nprocs=2, join=True)
    two = [torch.load(f"{path}.{r}", weights_only=False) for r in range(2)]
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        one = _fits()
    finally:
        torch.set_num_threads(threads)
    for name in FITS:
        # Every rank took the same steps: bit-identical parameters on both ranks.
        assert torch.equal(two[0][f"p_{name}"], two[1][f"p_{name}"]), name
        assert torch.equal(two[0][f"b_{name}"], two[1][f"b_{name}"]), name
        assert _rel(two[0][f"p_{name}"], one[f"p_{name}"]) < REL, name
        assert torch.allclose(two[0][f"b_{name}"], one[f"b_{name}"], atol=0.1), name
        assert two[0][f"best_{name}"] == two[1][f"best_{name}"] == one[f"best_{name}"]
        h2, h1 = two[0][f"h_{name}"], one[f"h_{name}"]
        assert [r["step"] for r in h2] == [r["step"] for r in h1]
        for r2, r1 in zip(h2, h1, strict=True):
            assert r2["loss"] == pytest.approx(r1["loss"], rel=REL)
            if "holdout_loss" in r1:
                assert r2["holdout_loss"] == pytest.approx(r1["holdout_loss"], rel=REL)
    assert "holdout_loss" in two[0]["h_batch"][-1]


@pytest.mark.slow  # the default tier keeps test_two_gloo_processes_equal_one_process
@pytest.mark.skipif(shutil.which("torchrun") is None, reason="torchrun is not on PATH")
def test_torchrun_jigsaws_evaluate_equals_one_process_and_only_rank0_writes(tmp_path):
    opts = "jigsaws evaluate --synthetic --task Suturing --scale 0.05 --n-actions 12 "
    opts += "--epochs 2 --hidden 8,8 --batch-size 32 --schemes SuperTrialOut --threads 1 --quiet"
    cmd = [shutil.which("torchrun"), "--nproc_per_node=2", f"--master_port={free_port()}"]
    cmd += ["-m", "vrirl.cli", *opts.split(), f"--out={tmp_path / 'two'}"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout == ""  # --quiet on rank 0, and every other rank is quiet
    threads = torch.get_num_threads()
    try:
        assert main([*opts.split(), f"--out={tmp_path / 'one'}"]) == 0
    finally:
        torch.set_num_threads(threads)
    two = SurgicalModel.load(tmp_path / "two" / "models" / "Suturing", device="cpu")
    one = SurgicalModel.load(tmp_path / "one" / "models" / "Suturing", device="cpu")
    assert np.array_equal(two.action_space.centroids, one.action_space.centroids)
    assert _rel(_params(two.vr), _params(one.vr)) < REL
    metrics = json.loads((tmp_path / "two" / "metrics.json").read_text())
    assert metrics["world_size"] == 2
    names = sorted(p.name for p in (tmp_path / "two").iterdir())
    assert not [n for n in names if n.endswith(".tmp")]
