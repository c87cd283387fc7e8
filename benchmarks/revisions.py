"""The same command under two source trees, alternated: is a change a speed regression?

Runs each ``vrirl`` command ``--repeats`` times per tree, alternating trees so that the
machine's load falls on both alike, and reports per tree the median wall time and (where
the command reports it) ``fit_seconds``, with the ratio new / old. Each run is its own
process with ``PYTHONPATH`` set to the tree's ``src``.

    git worktree add /tmp/old <rev>
    python benchmarks/revisions.py --old /tmp/old/src --new src --repeats 3 \\
        --command "grid" --command "bench --quick"

Writes ``benchmarks/results/revisions.json`` and prints a markdown table.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shlex
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

RESULTS = Path(__file__).parent / "results"


def _run(src: str, command: str, threads: int) -> dict[str, Any]:
    """One ``vrirl <command>`` under ``src``: wall seconds and the report's timings."""
    with tempfile.TemporaryDirectory() as out:
        argv = [sys.executable, "-m", "vrirl.cli", *shlex.split(command)]
        argv += ["--quiet", "--device", "cpu", "--threads", str(threads), "--out", out]
        env = {**os.environ, "PYTHONPATH": str(Path(src).resolve())}
        env.update(OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads))
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        t0 = time.perf_counter()
        subprocess.run(argv, env=env, check=True, capture_output=True)
        wall = time.perf_counter() - t0
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        # CPU seconds are less sensitive than wall time to other jobs on the machine
        # (with one thread, no spin-waiting inflates them).
        cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
        metrics = json.loads((Path(out) / "metrics.json").read_text())
    row: dict[str, Any] = {"wall_seconds": wall, "cpu_seconds": cpu}
    for key in ("fit_seconds", "pearson", "steps"):
        if key in metrics:
            row[key] = metrics[key]
    return row


def _median(rows: list[dict[str, Any]], key: str) -> float | None:
    values = [r[key] for r in rows if key in r]
    return statistics.median(values) if values else None


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--old", required=True, help="the old tree's src folder")
    p.add_argument("--new", default="src", help="the new tree's src folder (default src)")
    p.add_argument("--command", action="append", required=True, help="a vrirl subcommand")
    p.add_argument("--repeats", type=int, default=3, help="runs per tree (default 3)")
    p.add_argument("--threads", type=int, default=1, help="OMP/MKL threads (default 1)")
    p.add_argument("--out", type=Path, default=RESULTS / "revisions.json")
    args = p.parse_args(argv)
    results: dict[str, Any] = {"old": args.old, "new": args.new, "commands": {}}
    lines = [
        "| command | tree | median wall s | median CPU s | median fit s | runs |",
        "|---|---|---|---|---|---|",
    ]
    for command in args.command:
        runs: dict[str, list[dict[str, Any]]] = {"old": [], "new": []}
        for _ in range(args.repeats):
            for tree in ("old", "new"):
                runs[tree].append(_run(getattr(args, tree), command, args.threads))
        entry: dict[str, Any] = {"runs": runs}
        for key in ("wall_seconds", "cpu_seconds", "fit_seconds"):
            old, new = _median(runs["old"], key), _median(runs["new"], key)
            entry[f"median_{key}"] = {"old": old, "new": new}
            entry[f"ratio_{key}"] = None if not old or new is None else new / old
        results["commands"][command] = entry
        for tree in ("old", "new"):
            wall, cpu = entry["median_wall_seconds"][tree], entry["median_cpu_seconds"][tree]
            fit = entry["median_fit_seconds"][tree]
            fit_text = "-" if fit is None else f"{fit:.2f}"
            lines.append(
                f"| `{command}` | {tree} | {wall:.2f} | {cpu:.2f} | {fit_text} | {args.repeats} |"
            )
        ratios = [entry[f"ratio_{k}"] for k in ("wall_seconds", "cpu_seconds", "fit_seconds")]
        text = " | ".join("-" if r is None else f"{r:.3f}" for r in ratios)
        lines.append(f"| `{command}` | new / old | {text} | |")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=1) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
