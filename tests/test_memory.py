"""Memory plans: what they count, how ranks and chunks shrink them, how the CLI refuses."""

from __future__ import annotations

import json

import pytest
import torch

from vrirl.cli import main
from vrirl.memory import (
    GIB,
    MemoryPlan,
    available_memory,
    check_plan,
    plan_grid_experiment,
    plan_tabular_irl,
    suggest,
)

BIG = dict(n_states=216**3, n_actions=27, n_successors=1, n_features=8, hidden=(64, 64))


@pytest.fixture(autouse=True)
def _keep_threads():
    threads = torch.get_num_threads()
    yield
    torch.set_num_threads(threads)


def test_available_memory_is_a_positive_number_of_bytes():
    avail = available_memory()
    assert avail is None or (isinstance(avail, int) and avail > 0)


def test_a_full_batch_step_on_ten_million_states_needs_the_expected_gigabytes():
    plan = plan_tabular_irl(**BIG, n_pairs=10**7, available=64 * GIB)
    assert 15 * GIB < plan.total < 26 * GIB and plan.peak_phase == "step"
    assert plan.items["successors"] == 216**3 * 27 * 8  # int64, as TabularMDP stores them
    assert plan.fits and "network (forward+backward)" in plan.format()


def test_a_wide_network_counts_its_parameters_and_their_state():
    # d = 3 -> 1000 -> 1: (3 + 1) 1000 + (1000 + 1) parameters, each kept five times over in
    # float32 (itself, its gradient, Adam's two moments, early stopping's best copy).
    plan = plan_tabular_irl(25, 9, 1, 3, (1000,), available=64 * GIB)
    assert plan.items["parameters and optimiser state"] == (4 * 1000 + 1001) * 5 * 4
    # A network of 10^7 hidden units on 25 states: its parameters outweigh everything but
    # the activations (measured: 3.88 GiB peak RSS of `vrirl fit --hidden 10000000` on
    # such a problem, against this plan's 4.04 GiB and 3.11 GiB without the parameters).
    wide = plan_tabular_irl(25, 9, 1, 3, (10**7,), n_pairs=1500, available=64 * GIB)
    assert 3.9 * GIB < wide.total < 4.2 * GIB


def test_ranks_and_chunks_shrink_the_plan():
    one = plan_tabular_irl(**BIG, available=16 * GIB)
    chunked = plan_tabular_irl(**BIG, chunk_rows=1 << 16, available=16 * GIB)
    sharded = plan_tabular_irl(
        **BIG, world_size=2, chunk_rows=1 << 16, sharded_tables=True, available=16 * GIB
    )
    net = "network (forward+backward)"
    assert chunked.phases["step"][net] < one.phases["step"][net] / 100
    assert sharded.items["successors"] == one.items["successors"] / 2
    assert sharded.total < chunked.total < one.total
    assert not one.fits
    advice = suggest(lambda w, c: plan_tabular_irl(**BIG, world_size=w, chunk_rows=c), one)
    assert advice.startswith("--chunk-rows 65536 would need")
    with pytest.raises(
        MemoryError, match=r"needs .* GiB per process \(the largest part .*\) but 16\.00 GiB"
    ):
        check_plan(one, advice)


def test_plan_as_dict_is_json_ready():
    plan = plan_grid_experiment(2, 5, 3, 0.1, (8,), trajectories=10, length=3)
    assert isinstance(plan, MemoryPlan)
    data = json.loads(json.dumps(plan.as_dict()))
    assert data["total_bytes"] == plan.total and data["n_successors"] == 2


def test_cli_prints_stores_and_enforces_the_plan(tmp_path, capsys):
    opts = ["grid", "--dims=2", "--size=4", "--objects=2", "--trajectories=50", "--length=3"]
    opts += ["--steps=5", "--hidden=8"]
    assert main([*opts, f"--out={tmp_path / 'ok'}", "--max-memory=4"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("memory plan (1 process):") and "of 4 GiB" in out
    metrics = json.loads((tmp_path / "ok" / "metrics.json").read_text())
    assert metrics["memory_plan"]["available_bytes"] == 4 * GIB
    assert main([*opts, f"--out={tmp_path / 'no'}", "--max-memory=0.00001", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "memory plan: needs" in err and "--max-memory" in err
    assert not (tmp_path / "no" / "metrics.json").exists()


def test_a_learned_model_is_in_the_grids_plan():
    """--learn-model holds a second model's tables and, while estimating, every
    transition's triple and key sorts: 0.78 GiB measured at 1e6 trajectories of 10 on the
    paper's grid with slip, which the plan left out."""
    kw = dict(trajectories=1_000_000, length=10)
    known = plan_grid_experiment(4, 10, 8, 0.2, (64, 64), **kw)
    learned = plan_grid_experiment(4, 10, 8, 0.2, (64, 64), learn_model=True, **kw)
    assert learned.peak_phase == "estimate"
    assert 0.6 * GIB < learned.total - known.total < 0.9 * GIB
    tables = 10**4 * 81 * (2 * (8 + 4) + 16)
    assert learned.items["learned model (tables, TV, visits)"] == tables


def test_a_minibatch_larger_than_the_demonstrations_is_planned_per_draw():
    """--batch-size 1e8 on 10 000 pairs drew 1e8 indices a step (about 5 GB measured),
    which the plan, counting only the states a batch covers, let through."""
    small = plan_tabular_irl(100, 9, 1, 4, (8,), n_pairs=10_000, batch_size=1_000)
    huge = plan_tabular_irl(100, 9, 1, 4, (8,), n_pairs=10_000, batch_size=10**8)
    assert huge.phases["step"]["minibatch draw"] == 10**8 * 52
    assert huge.total - small.total > 4.8 * GIB
