"""Data-parallel fits: 2 gloo processes equal one process; shards of the grid equal the grid.

Tolerance: parameters and losses after N steps agree with the single-process fit to 1e-5
relative (float32 sums taken in another order; measured about 1e-7).
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import pytest
import torch
import torch.multiprocessing as mp

from conftest import free_port, join_gloo
from vrirl import VRModel, fit_irl, fit_rl
from vrirl.cli import main
from vrirl.distributed import (
    TabularShard,
    current,
    object_grid_shard,
    shard_bounds,
    shard_model,
)
from vrirl.envs import ObjectGrid

REL = 1e-5
GRID = dict(dims=2, size=7, n_objects=3, slip=0.2, seed=0)


def _params(model: VRModel) -> torch.Tensor:
    return torch.cat([p.detach().reshape(-1) for p in model.parameters()])


def _rel(x: torch.Tensor, ref: torch.Tensor) -> float:
    return float((x - ref).abs().max() / ref.abs().max())


def _problem() -> tuple[ObjectGrid, torch.Tensor, torch.Tensor]:
    grid = ObjectGrid(**GRID)
    s, a = grid.sample_demos(300, 6, beta=3.0, seed=0)
    return grid, s, a


IRL = dict(beta=3.0, steps=30, eval_every=10, holdout=0.2)


def _fits(rank: int, world: int) -> dict[str, object]:
    """The same fits on every rank (or on one process): IRL three ways, and RL."""
    grid, s, a = _problem()
    out: dict[str, object] = {}
    m = VRModel(grid.mdp, hidden=(16, 16), device="cpu", seed=1)
    out["h_full"] = fit_irl(m, s, a, **IRL).history
    out["p_full"] = _params(m)
    m = VRModel(grid.mdp, hidden=(16, 16), device="cpu", seed=1)
    fit_irl(m, s, a, batch_size=64, chunk_rows=20, **IRL)
    out["p_batch"] = _params(m)
    if world > 1:  # each rank builds only its own part of the grid
        part = object_grid_shard(**GRID, rank=rank, world_size=world)
        m = shard_model(part.mdp, part.shard, hidden=(16, 16), device="cpu", seed=1)
        out["h_built"] = fit_irl(m, s, a, shard=part.shard, chunk_rows=10, **IRL).history
        out["p_built"] = _params(m)
    m = VRModel(grid.mdp, hidden=(16,), device="cpu", seed=1)
    out["h_rl"] = fit_rl(m, grid.reward, steps=20, eval_every=5, residual=0.3).history
    out["p_rl"] = _params(m)
    return out


def _worker(rank: int, world: int, port: int, path: str) -> None:
    import torch.distributed as dist

    join_gloo(rank, world, port)
    try:
        assert current().world_size == world
        out = _fits(rank, world)
        if rank == 0:
            torch.save(out, path)
        # Leave together: a rank that tears gloo down while its peer is still busy can
        # abort (SIGABRT from a gloo worker thread).
        dist.barrier()
    finally:
        dist.destroy_process_group()


def test_two_gloo_processes_equal_one_process(tmp_path):
    path = str(tmp_path / "rank0.pt")
    mp.spawn(_worker, args=(2, free_port(), path), nprocs=2, join=True)
    two = torch.load(path, weights_only=False)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        one = _fits(0, 1)
    finally:
        torch.set_num_threads(threads)
    for key in ("p_full", "p_batch", "p_rl"):
        assert _rel(two[key], one[key]) < REL, key
    assert _rel(two["p_built"], one["p_full"]) < REL
    for h2, h1 in ((two["h_full"], one["h_full"]), (two["h_built"], one["h_full"])):
        assert [r["step"] for r in h2] == [r["step"] for r in h1]
        for r2, r1 in zip(h2, h1, strict=True):
            assert r2["loss"] == pytest.approx(r1["loss"], rel=REL)
            assert r2["holdout_loss"] == pytest.approx(r1["holdout_loss"], rel=REL)
    for r2, r1 in zip(two["h_rl"], one["h_rl"], strict=True):
        assert r2["loss"] == pytest.approx(r1["loss"], rel=1e-4)


def _resume_worker(rank: int, world: int, port: int, folder: str) -> None:
    """Fit 10 steps with a checkpoint at a per-rank path (rank 0 alone writes its own),
    then resume: rank 0 finds step 10, rank 1 no file."""
    import torch.distributed as dist

    from vrirl.checkpoint import CheckpointError

    join_gloo(rank, world, port)
    try:
        grid, s, a = _problem()
        ck = f"{folder}/rank{rank}.pt"
        kw = dict(IRL, steps=10, chunk_rows=20, checkpoint=ck, checkpoint_every=5)
        fit_irl(VRModel(grid.mdp, hidden=(8,), device="cpu", seed=1), s, a, **kw)
        try:
            fit_irl(VRModel(grid.mdp, hidden=(8,), device="cpu", seed=1), s, a, **kw, resume=True)
            said = "resumed"
        except CheckpointError as exc:
            said = str(exc)
        with open(f"{folder}/said{rank}.txt", "w") as fh:
            fh.write(said)
        dist.barrier()
    finally:
        dist.destroy_process_group()


def test_ranks_that_would_resume_from_different_points_refuse_alike(tmp_path):
    # Only rank 0 writes a checkpoint: with a path no other rank sees, rank 1 started
    # afresh while rank 0 resumed, and the two waited for each other until gloo's timeout.
    mp.spawn(_resume_worker, args=(2, free_port(), str(tmp_path)), nprocs=2, join=True)
    said = [(tmp_path / f"said{r}.txt").read_text() for r in range(2)]
    assert not (tmp_path / "rank1.pt").exists()
    for text in said:
        assert text.startswith(f"checkpoint {tmp_path}/rank"), text
        assert "(one from no file, another from step 10)" in text
        assert "filesystem they share" in text


def _outcome(call) -> str:
    """``"ran"``, or the message of the ``ValueError`` the call raised."""
    try:
        call()
    except ValueError as exc:
        return str(exc)
    return "ran"


def _save_said(folder: str, rank: int, said: list[str]) -> None:
    """This rank's outcomes, for the test to read once every rank wrote its own."""
    import torch.distributed as dist

    with open(f"{folder}/said{rank}.txt", "w") as fh:
        fh.write(json.dumps(said))
    dist.barrier()


def _said_by_rank(worker, tmp_path) -> list[list[str]]:
    """Run ``worker`` on 2 gloo ranks; each rank's outcomes (``_save_said``)."""
    mp.spawn(worker, args=(2, free_port(), str(tmp_path)), nprocs=2)
    return [json.loads((tmp_path / f"said{rank}.txt").read_text()) for rank in range(2)]


def _one_rank_checkpoints_worker(rank: int, world: int, port: int, folder: str) -> None:
    """A checkpoint (or a resume) given to rank 0 alone: rank 0 entered the fingerprints'
    all-reduce, rank 1 the first step's, and both waited until gloo's timeout."""
    import torch.distributed as dist

    join_gloo(rank, world, port)
    try:
        grid, s, a = _problem()
        said = []
        for fit, data in ((fit_irl, (s, a)), (fit_rl, ())):
            kw = dict(IRL, steps=3) if fit is fit_irl else dict(rewards=grid.reward, steps=3)
            for given in (
                {"checkpoint": f"{folder}/ck.pt"} if rank == 0 else {},
                {"checkpoint": f"{folder}/ck.pt", "resume": rank == 1},
                {"resume": rank == 0},  # without a checkpoint: refused on rank 0 alone
            ):
                model = VRModel(grid.mdp, hidden=(8,), device="cpu", seed=1)
                said.append(_outcome(lambda: fit(model, *data, **kw, **given)))  # noqa: B023
        _save_said(folder, rank, said)
    finally:
        dist.destroy_process_group()


def test_a_checkpoint_given_to_some_ranks_only_is_refused_on_every_rank(tmp_path):
    for rank, said in enumerate(_said_by_rank(_one_rank_checkpoints_worker, tmp_path)):
        assert len(said) == 6
        for text, name in zip(said, ("checkpoint", "resume", "resume") * 2, strict=True):
            assert text.startswith(f"{name}: the ranks were given different values (rank {rank}:")
            assert "every rank must pass the same" in text


def test_resume_or_checkpoint_every_without_a_checkpoint_is_refused():
    grid, s, a = _problem()
    model = VRModel(grid.mdp, hidden=(8,), device="cpu", seed=1)
    for kw in (dict(resume=True), dict(checkpoint_every=5)):
        name = next(iter(kw))
        with pytest.raises(ValueError, match=f"{name}: needs a checkpoint file"):
            fit_irl(model, s, a, **dict(IRL, steps=2), **kw)
        with pytest.raises(ValueError, match=f"{name}: needs a checkpoint file"):
            fit_rl(model, rewards=grid.reward, steps=2, **kw)


@pytest.mark.skipif(shutil.which("torchrun") is None, reason="torchrun is not on PATH")
def test_torchrun_refusal_on_rank0_ends_every_rank_with_one_line(tmp_path):
    # Rank 0 alone checks --out: it exited 2, and rank 1, waiting in its first collective,
    # died of gloo's "Connection closed by peer" with a traceback.
    (tmp_path / "file").write_text("")
    cmd = [shutil.which("torchrun"), "--nproc_per_node=2", f"--master_port={free_port()}"]
    cmd += ["-m", "vrirl.cli", "grid", "--dims=2", "--size=4", "--steps=2", "--quiet"]
    proc = subprocess.run([*cmd, f"--out={tmp_path / 'file' / 'x'}"], capture_output=True,
                          text=True, timeout=120)  # fmt: skip
    lines = [line for line in proc.stderr.splitlines() if line.startswith("vrirl grid: error:")]
    assert len(lines) == 2, proc.stderr[-3000:]
    assert any("is a file, not a directory" in line for line in lines)
    assert any("refused on rank 0 (its message says why)" in line for line in lines)
    # No rank died in a collective; what remains is torchrun's own report of exit code 2.
    assert "Connection closed" not in proc.stderr and "vrirl/parallel" not in proc.stderr
    assert "exitcode  : 2" in proc.stderr


@pytest.mark.skipif(shutil.which("torchrun") is None, reason="torchrun is not on PATH")
def test_torchrun_grid_equals_one_process_and_only_rank0_writes(tmp_path):
    opts = [
        "grid",
        "--dims=2",
        "--size=6",
        "--objects=3",
        "--trajectories=200",
        "--length=5",
        "--steps=30",
        "--eval-every=10",
        "--hidden=16",
        "--threads=1",
        "--quiet",
    ]
    cmd = [shutil.which("torchrun"), "--nproc_per_node=2", f"--master_port={free_port()}"]
    cmd += ["-m", "vrirl.cli", *opts, f"--out={tmp_path / 'two'}"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "FutureWarning" not in proc.stderr
    assert proc.stdout == ""  # --quiet on rank 0, and every other rank is quiet
    threads = torch.get_num_threads()
    try:
        assert main([*opts, f"--out={tmp_path / 'one'}"]) == 0
    finally:
        torch.set_num_threads(threads)
    m2 = VRModel.load(tmp_path / "two" / "model.pt")
    m1 = VRModel.load(tmp_path / "one" / "model.pt")
    assert _rel(_params(m2), _params(m1)) < REL
    metrics = json.loads((tmp_path / "two" / "metrics.json").read_text())
    assert metrics["world_size"] == 2 and "memory_plan" in metrics
    names = sorted(p.name for p in (tmp_path / "two").iterdir())
    assert not [n for n in names if n.endswith(".tmp")]


def test_object_grid_shards_equal_the_whole_grid():
    grid = ObjectGrid(dims=2, size=5, n_objects=3, slip=0.3, decay=1.5, seed=4)
    seen = []
    for rank in range(3):
        part = object_grid_shard(2, 5, 3, 0.3, 1.5, 0.9, 4, rank=rank, world_size=3)
        (lo, hi), rows = part.shard.global_states, part.shard.local_rows
        seen.append((lo, hi))
        succ_global = rows[part.mdp.successors]
        assert torch.equal(succ_global, grid.mdp.successors[lo:hi])
        assert torch.equal(part.mdp.probs, grid.mdp.probs[lo:hi])
        assert torch.equal(part.mdp.features, grid.mdp.features[rows])
        assert torch.allclose(part.reward, grid.reward[lo:hi])
    assert seen == shard_bounds(25, 3)


def test_shard_bounds_and_split():
    assert shard_bounds(10, 3) == [(0, 4), (4, 7), (7, 10)]
    assert shard_bounds(2, 3) == [(0, 1), (1, 2), (2, 2)]
    grid = ObjectGrid(dims=2, size=4, n_objects=2, seed=0)
    shard = TabularShard.split(grid.mdp, rank=1, world_size=2)
    assert shard.states == (8, 16) and shard.row_counts == (8, 8) and shard.n_states == 16
    with pytest.raises(ValueError, match="2 ranks"):
        fit_irl(VRModel(grid.mdp, device="cpu"), [0, 1], [0, 1], steps=1, shard=shard)


def test_chunked_single_process_fit_equals_the_default_path():
    grid, s, a = _problem()
    outs = []
    for chunk in (None, 20):
        m = VRModel(grid.mdp, hidden=(16, 16), device="cpu", seed=1)
        res = fit_irl(m, s, a, chunk_rows=chunk, **IRL)
        outs.append((_params(m), res.column("holdout_loss")))
    assert _rel(outs[1][0], outs[0][0]) < REL
    assert outs[1][1] == pytest.approx(outs[0][1], rel=REL)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(pytest.main([__file__, "-q"]))


def _rank_settings_worker(rank: int, world: int, port: int, folder: str) -> None:
    """Each rank gives the fit its own seed (a common data-parallel idiom) or its own
    demonstrations: each drew its own hold-out, and the fit equalled no one-process fit."""
    import torch.distributed as dist

    from test_distributed_continuous import _problem as continuous_problem
    from vrirl.continuous import fit_irl_continuous

    join_gloo(rank, world, port)
    try:
        grid, s, a = _problem()
        said = []
        # A hold-out on one rank alone also changes the objective's collectives: checked
        # before them (it ended in gloo's abort).
        given = ({"seed": rank}, {"holdout": 0.2 + 0.1 * rank}, {"holdout": 0.2 * rank})
        for kw in (*given, {"batch_size": 64 + rank}):
            model = VRModel(grid.mdp, hidden=(8,), device="cpu", seed=1)
            said.append(_outcome(lambda: fit_irl(model, s, a, **{**IRL, "steps": 3, **kw})))  # noqa: B023
        mine = a.clone()
        mine[0, 0] = (mine[0, 0] + rank) % grid.mdp.n_actions
        model = VRModel(grid.mdp, hidden=(8,), device="cpu", seed=1)
        said.append(_outcome(lambda: fit_irl(model, s, mine, **dict(IRL, steps=3))))
        mdp, xs, acts = continuous_problem()
        model = VRModel(mdp, hidden=(8,), device="cpu", seed=1)
        for kw in ({"seed": rank}, {"weight_decay": 0.1 * rank}, {"patience": 1 + rank}):
            kw = dict(beta=2.0, steps=3, holdout=0.25, **kw)
            said.append(_outcome(lambda: fit_irl_continuous(model, xs, acts, **kw)))  # noqa: B023
        # The same frames, two trajectories made one on rank 1: another hold-out draw.
        merged = [torch.cat(xs[:2]), *xs[2:]] if rank else xs
        merged_a = [torch.cat(acts[:2]), *acts[2:]] if rank else acts
        kw = dict(beta=2.0, steps=3, holdout=0.25)
        said.append(_outcome(lambda: fit_irl_continuous(model, merged, merged_a, **kw)))
        _save_said(folder, rank, said)
    finally:
        dist.destroy_process_group()


def test_a_fit_given_other_settings_or_demonstrations_by_rank_is_refused_on_every_rank(tmp_path):
    for said in _said_by_rank(_rank_settings_worker, tmp_path):
        names = ("seed", "holdout", "holdout", "batch_size", "demos")
        names += ("seed", "weight_decay", "patience", "demos")
        assert len(said) == len(names)
        for text, name in zip(said, names, strict=True):
            assert text.startswith(f"{name}: the ranks were given different values"), text
            assert "every rank of a sharded fit must pass the same" in text
