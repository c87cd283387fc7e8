"""The README's main job, ``vrirl grid`` at its defaults, end to end in fresh processes.

Each run is a new ``python -m vrirl grid --out DIR --quiet`` process: the wall time is the
whole process (interpreter start, imports, grid, demonstrations, fit, report), measured
around it here, beside the fit's own seconds and the accuracy from its ``metrics.json``.
``--against SRC`` alternates run by run with another source tree (``SRC/src`` first on
``PYTHONPATH``), so a change is measured side by side. Writes JSON and prints a table:

    python benchmarks/grid_main_job.py --runs 3 --out benchmarks/results/grid_main_job.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]


def _cpu() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _revision(src: Path) -> str:
    """The tree's commit (``-dirty`` with uncommitted changes), recorded in place of its
    path: a result file names no machine's folders."""
    out = subprocess.run(
        ["git", "-C", str(src), "describe", "--always", "--dirty"], capture_output=True, text=True
    )
    return out.stdout.strip() or "unknown"


def one_run(src: Path, extra: list[str]) -> dict[str, Any]:
    """One ``vrirl grid`` process on the tree ``src``; its wall seconds and metrics."""
    env = {**os.environ, "PYTHONPATH": str(src / "src")}
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "run"
        t0 = time.perf_counter()
        cmd = [sys.executable, "-m", "vrirl", "grid", "--out", str(out), "--quiet", *extra]
        subprocess.run(cmd, env=env, check=True, stdout=subprocess.DEVNULL)
        wall = time.perf_counter() - t0
        m = json.loads((out / "metrics.json").read_text())
    return {
        "wall_seconds": wall,
        "fit_seconds": m["fit_seconds"],
        "total_seconds": m.get("total_seconds"),
        "pearson": m["pearson"],
        "spearman": m.get("spearman"),
        "evd": m.get("evd"),
        "steps": m["steps"],
        "load_average": os.getloadavg()[0],
    }


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=3, help="runs per tree (default 3)")
    p.add_argument("--against", type=Path, default=None, help="another tree, alternated")
    p.add_argument("--out", type=Path, default=Path("runs/grid_main_job.json"))
    p.add_argument("extra", nargs="*", help="further vrirl grid flags (after --)")
    args = p.parse_args(argv)
    trees = {"this": ROOT, **({"against": args.against.resolve()} if args.against else {})}
    record: dict[str, Any] = {
        "runs_per_tree": args.runs,
        "extra_flags": args.extra,
        "trees": {name: _revision(src) for name, src in trees.items()},
        "cpu": _cpu(),
        "cpu_count": os.cpu_count(),
        "load_average_start": os.getloadavg()[0],
        "runs": {name: [] for name in trees},
    }
    for _ in range(args.runs):
        for name, src in trees.items():
            record["runs"][name].append(one_run(src, args.extra))
    record["load_average_end"] = os.getloadavg()[0]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(record, indent=1) + "\n")
    print(f"{record['cpu']}, load average {record['load_average_start']:.1f} at the start, "
          f"{record['load_average_end']:.1f} at the end")  # fmt: skip
    print("| tree | run | wall s (process) | fit s | Pearson | Spearman | EVD |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for name, runs in record["runs"].items():
        for i, r in enumerate(runs):
            print(
                f"| {name} | {i + 1} | {r['wall_seconds']:.2f} | {r['fit_seconds']:.2f} "
                f"| {r['pearson']:.4f} | {r['spearman']:.4f} | {r['evd']:.4f} |"
            )
        walls = [r["wall_seconds"] for r in runs]
        print(f"| {name} | median | {statistics.median(walls):.2f} | | | | |")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
