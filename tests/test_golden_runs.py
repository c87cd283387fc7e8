"""Golden test: tiny seeded runs of every subcommand keep their report keys and numbers.

Each run writes ``metrics.json``; the test pins (1) the set of key paths in it and (2) every
number in it that is not a timing, a memory reading or a host fact, to 1e-6. The pinned
file is ``tests/golden/runs.json``; a change that adds a key or moves a number on purpose
updates it with ``VRIRL_UPDATE_GOLDEN=1 python -m pytest tests/test_golden_runs.py``.
A run whose arithmetic is unchanged reproduces the numbers bit for bit on one machine; the
tolerance is for a reordered sum (another CPU's vector width, another thread count), and
``LOOSER`` widens it for the few numbers that amplify such round-off by their nature.
"""

from __future__ import annotations

import json
import math
import os
import re
from pathlib import Path

import pytest
import torch

from conftest import write_grid_files
from vrirl.cli import main

GOLDEN = Path(__file__).parent / "golden" / "runs.json"

GRID = "--dims 2 --size 5 --objects 3 --trajectories 200 --length 5 --eval-every 10"
GRID_RL = "--dims 2 --size 5 --objects 3 --eval-every 10"  # RL takes no demonstrations
JIGSAWS = "--n-actions 12 --epochs 2 --hidden 8,8 --batch-size 32 --threads 1"
SUBCOMMANDS: dict[str, str] = {
    "grid irl": f"grid {GRID} --steps 30 --seed 3",
    "grid rl": f"grid --mode rl {GRID_RL} --steps 30 --seed 2",
    "grid learned model": f"grid {GRID} --slip 0.2 --learn-model --steps 30 --seed 3",
    "fit": "fit --mdp {mdp} --demos {demos} --beta 3 --steps 25 --seed 4",
    "sweep": f"sweep --mode rl --vary depth {GRID_RL} --steps 20 --seeds 1 --values 2,3",
    "sweep sgd": f"sweep --mode irl --vary width --optimizer sgd {GRID} --steps 20 "
    "--seeds 1 --values 4,8",
    "bench": "bench --tiny",
    "jigsaws evaluate": f"jigsaws evaluate --root {{root}} --task Suturing {JIGSAWS}",
    "jigsaws score": "jigsaws score --model {evaluate} --root {root}",
}

# Key paths whose numbers depend on the machine, not on the arithmetic (the dominance
# readings compare two methods at each other's clock readings).
UNPINNED = re.compile(
    r"second|time|_ms|rss|mib|bytes|flop|per_s|throughput|threads|cores|cpu|memory|host|"
    r"version|loadavg|machine|speedup|ratio|exponent|roofline|fraction_of_bound|out$|root$|path|"
    r"dominance"
)


def _flatten(value: object, path: str, keys: set[str], numbers: dict[str, float]) -> None:
    if isinstance(value, dict):
        for k, v in value.items():
            _flatten(v, f"{path}.{k}" if path else str(k), keys, numbers)
        return
    keys.add(path)
    if isinstance(value, list):
        for i, v in enumerate(value):
            _flatten(v, f"{path}[{i}]", set(), numbers)
    elif isinstance(value, int | float) and not isinstance(value, bool):
        if not UNPINNED.search(path.lower()):
            numbers[path] = float(value)


def _summary(metrics: dict) -> dict:
    keys: set[str] = set()
    numbers: dict[str, float] = {}
    _flatten(metrics, "", keys, numbers)
    return {"keys": sorted(keys), "numbers": numbers}


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[str, dict]:
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    base = tmp_path_factory.mktemp("golden")
    root = base / "jigsaws_data"
    assert main(["jigsaws", "synth", "--out", str(root), "--scale", "0.05", "--seed", "1"]) == 0
    mdp, demos = base / "mdp.npz", base / "demos.npz"
    write_grid_files(mdp, demos, 4, 2, 1, 200)
    paths = {"root": root, "mdp": mdp, "demos": demos, "evaluate": base / "jigsaws_evaluate"}
    out = {}
    try:
        for name, args in SUBCOMMANDS.items():
            folder = base / name.replace(" ", "_")
            argv = [*args.format(**paths).split(), "--quiet", "--out", str(folder)]
            if name != "jigsaws evaluate":
                argv += ["--device", "cpu"]
            assert main(argv) == 0, name
            out[name] = _summary(json.loads((folder / "metrics.json").read_text()))
    finally:
        torch.set_num_threads(threads)
    return out


# Numbers whose round-off from a reordered sum is amplified, measured between two CPUs
# (AVX-512 and AVX2) on the same code: run name -> key pattern -> relative tolerance.
LOOSER: dict[str, dict[str, float]] = {
    # gn stops at its convergence test (RL_TOL: a Newton step under 1% of mean |f|), and
    # where the last step lands within it moves with the round-off: q_error 0.00775 on
    # one CPU, 0.00793 on the other, in 9 steps on both. Its Spearman over 25 states then
    # moves by one swapped pair (12 / (n (n^2 - 1)) = 7.7e-4).
    "grid rl": {r"pearson|q_error|q_error_soft": 5e-2, r"spearman": 5e-3},
    # The trials' maximum-likelihood b is flat at its optimum: 3e-5 apart where every
    # likelihood agreed to 1e-6; ``score`` re-fits the same b on its own trials.
    "jigsaws evaluate": {r".*\.beta_hat": 1e-4},
    "jigsaws score": {r".*\.beta_hat": 1e-4},
}


def _same(now: float, pinned: float, rel: float = 1e-6) -> bool:
    if math.isnan(pinned):
        return math.isnan(now)
    return math.isclose(now, pinned, rel_tol=rel, abs_tol=1e-6)


def _tolerance(name: str, path: str) -> float:
    """The relative tolerance of number ``path`` of run ``name`` (``LOOSER``, else 1e-6)."""
    looser = LOOSER.get(name, {})
    return max([1e-6, *(tol for key, tol in looser.items() if re.fullmatch(key, path))])


def test_every_subcommand_keeps_its_report_keys_and_numbers(runs):
    if os.environ.get("VRIRL_UPDATE_GOLDEN"):
        GOLDEN.write_text(json.dumps(runs, indent=1, sort_keys=True) + "\n")
    pinned = json.loads(GOLDEN.read_text())
    assert set(runs) == set(pinned)
    for name, want in pinned.items():
        got = runs[name]
        missing = set(want["keys"]) - set(got["keys"])
        assert not missing, f"vrirl {name}: metrics.json lost keys {sorted(missing)}"
        added = set(got["keys"]) - set(want["keys"])
        assert not added, f"vrirl {name}: metrics.json has new keys {sorted(added)}; update"
        moved = {
            path: (value, got["numbers"].get(path))
            for path, value in want["numbers"].items()
            if path not in got["numbers"]
            or not _same(got["numbers"][path], value, _tolerance(name, path))
        }
        assert not moved, f"vrirl {name}: numbers moved (pinned, now): {moved}"
