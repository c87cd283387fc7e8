"""The seed paper's network sweeps: RL and IRL, varying depth and width (Figs. 2-5).

Each figure is one ``vrirl sweep --figure N`` (three variants on the same grids: SGD at
the paper's learning rate, SGD at the rate that moves, vrirl's default fits), written to
``benchmarks/results/sweep-fig<N>-<mode>-<vary>/`` (``metrics.json``, ``table.md``,
``curves.png``, ``arrays.npz``); ``--quick`` writes to ``runs/`` instead.

    python benchmarks/sweep_paper.py --figure 2           # one figure, paper's grid
    python benchmarks/sweep_paper.py --figure 2,3,4,5     # all four: under an hour
    python benchmarks/sweep_paper.py --figure 2,3,4,5 --quick   # all four: ~2 minutes
    python benchmarks/sweep_paper.py --time               # cost per fit, full-set estimate
    python benchmarks/sweep_paper.py --probe-lr           # picks MOVING_LR (~10 minutes)

Without ``--figure``, ``--time`` or ``--probe-lr`` it runs the four single sweeps of
``vrirl sweep`` as before, to ``benchmarks/results/sweep-<mode>-<vary>/``:

    python benchmarks/sweep_paper.py --quick          # a few minutes each
    python benchmarks/sweep_paper.py --only irl-depth --optimizer sgd

Other options are passed through to every ``vrirl sweep``. ``--threads`` defaults to 1
here: these networks are small, and two threads on two cores shared with anything else
ran a step up to 15 times slower than one (measured), so use the second core for a
second figure instead.
"""

from __future__ import annotations

import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import torch

from vrirl.cli import main
from vrirl.experiments.sweep import (
    DEPTHS,
    FIGURE_BUDGET,
    FIGURES,
    PROBE_LRS,
    QUICK_FIGURE_BUDGET,
    WIDTHS,
    figure_sweeps,
    lr_probe,
    run_sweep,
)
from vrirl.report import atomic_write_json, atomic_write_text

ROOT = Path(__file__).resolve().parent
RESULTS = ROOT / "results"
QUICK_RESULTS = ROOT.parent / "runs"
SWEEPS = ("rl-depth", "rl-width", "irl-depth", "irl-width")


def positive_int(text: str, name: str) -> int:
    """``text`` as a positive integer, else ``ValueError`` naming ``name``."""
    if not text.isdigit() or int(text) < 1:
        raise ValueError(f"{name} expects a positive integer, got {text!r}")
    return int(text)


def _take(argv: list[str], flag: str) -> tuple[str | None, list[str]]:
    """``flag VALUE`` out of ``argv``: (VALUE or None, the rest)."""
    if flag not in argv:
        return None, argv
    i = argv.index(flag)
    if i + 1 >= len(argv):
        raise ValueError(f"{flag} expects a value")
    return argv[i + 1], argv[:i] + argv[i + 2 :]


def figure_dir(figure: int, quick: bool) -> Path:
    """Where ``--figure`` writes Figure ``figure``'s report."""
    mode, vary = FIGURES[figure]
    if quick:
        return QUICK_RESULTS / f"sweep-fig{figure}-{mode}-{vary}-quick"
    return RESULTS / f"sweep-fig{figure}-{mode}-{vary}"


def estimate(quick: bool = False, iterations: int = 200) -> dict[str, Any]:
    """Time every figure's variants and extrapolate the full set.

    For each figure and variant: one seed, the smallest and the largest network of the
    sweep, ``iterations`` iterations each (curve evaluations at the variant's own density),
    on the figure's grid. A fit of the full set costs the mean seconds per iteration of the
    two times the variant's iterations (for vrirl's defaults, their cap: an early stop only
    shortens it); each seed's grid (and demonstrations) costs what it cost here.
    """
    out: dict[str, Any] = {"iterations": iterations, "figures": {}}
    for figure in FIGURES:
        t0 = time.perf_counter()
        rows: dict[str, Any] = {}
        fig_total, build = 0.0, 0.0
        for sweep in figure_sweeps(figure, quick=quick):
            cfg = sweep.cfg
            every = cfg.values or (DEPTHS if cfg.vary == "depth" else WIDTHS)
            probe = replace(
                cfg,
                values=(every[0], every[-1]),
                seeds=1,
                steps=min(iterations, cfg.steps or iterations),
            )
            t1 = time.perf_counter()
            res = run_sweep(probe)
            fits = sum(sum(s) for s in res.seconds.values())
            build = max(build, time.perf_counter() - t1 - fits)
            per_step = sum(r["seconds_per_step"] for r in res.rows) / len(res.rows)
            n_fits = len(every) * cfg.seeds
            seconds = per_step * cfg.resolved_steps() * n_fits
            rows[sweep.name] = {
                "ms_per_iteration": 1000 * per_step,
                "iterations": cfg.resolved_steps(),
                "fits": n_fits,
                "seconds": seconds,
            }
            fig_total += seconds
        fig_total += build * sweep.cfg.seeds
        out["figures"][figure] = {
            "variants": rows,
            "grid_seconds_per_seed": build,
            "estimate_seconds": fig_total,
            "probe_seconds": time.perf_counter() - t0,
        }
    out["estimate_seconds"] = sum(f["estimate_seconds"] for f in out["figures"].values())
    return out


def _estimate_table(est: dict[str, Any]) -> str:
    lines = [
        f"Timing probe: {est['iterations']} iterations per variant, smallest and largest network.",
        "",
        "| figure | variant | ms / iteration | iterations | fits | estimated s |",
        "|---|---|---:|---:|---:|---:|",
    ]
    for figure, f in est["figures"].items():
        for name, v in f["variants"].items():
            lines.append(
                f"| {figure} | {name} | {v['ms_per_iteration']:.2f} | {v['iterations']} "
                f"| {v['fits']} | {v['seconds']:.0f} |"
            )
        lines.append(
            f"| {figure} | grids, {f['grid_seconds_per_seed']:.1f} s a seed | | | "
            f"| figure total {f['estimate_seconds']:.0f} |"
        )
    lines.append(f"\nEstimated full set: {est['estimate_seconds'] / 60:.1f} minutes.")
    return "\n".join(lines) + "\n"


def _probe_table(probes: list[dict[str, Any]]) -> str:
    lines = []
    for p in probes:
        name = "Pearson" if p["mode"] == "irl" else "Q error"
        labels = list(next(iter(p["final"].values())))
        lines += [
            f"## {p['mode'].upper()}: final {name} after {p['steps']} SGD updates "
            f"(seed {p['config']['seed']})",
            "",
            "| lr | " + " | ".join(labels) + " | mean |",
            "|---|" + "---:|" * (len(labels) + 1),
        ]
        for lr, finals in p["final"].items():
            cells = " | ".join(f"{finals[label]:.4f}" for label in labels)
            lines.append(f"| {lr} | {cells} | {p['mean'][lr]:.4f} |")
        lines += ["", f"Chosen: lr {p['chosen']:g} ({p['rule']}).", ""]
    return "\n".join(lines)


def run(argv: list[str]) -> int:
    """Run what ``argv`` asks for; returns the first non-zero exit status, else 0."""
    if "-h" in argv or "--help" in argv:
        # This script's own flags (the docstring), then those it passes to vrirl sweep.
        print(__doc__.strip() + "\n\nThe options of every vrirl sweep it runs:\n")
        return main(["sweep", "--help"])
    try:
        figures, argv = _take(argv, "--figure")
        only, argv = _take(argv, "--only")
        threads, argv = _take(argv, "--threads")
        threads = str(positive_int(threads or "1", "--threads"))
    except ValueError as exc:
        print(f"sweep_paper: error: {exc}", file=sys.stderr)
        return 2
    quick = "--quick" in argv
    torch.set_num_threads(int(threads))
    argv = [*argv, "--threads", threads]
    if "--time" in argv:
        est = estimate(quick=quick)
        print(_estimate_table(est), end="")
        return 0
    if "--probe-lr" in argv:
        steps = (QUICK_FIGURE_BUDGET if quick else FIGURE_BUDGET).sgd_steps
        probes = [lr_probe(mode, PROBE_LRS, steps, quick=quick) for mode in ("rl", "irl")]
        out = (QUICK_RESULTS if quick else RESULTS) / "sweep-lr-probe"
        out.mkdir(parents=True, exist_ok=True)
        atomic_write_json(out / "metrics.json", {"probes": probes})
        atomic_write_text(out / "table.md", "# SGD learning-rate probe\n\n" + _probe_table(probes))
        print(_probe_table(probes), end="")
        return 0
    if figures is not None:
        try:
            chosen = [int(f) for f in figures.split(",")]
        except ValueError:
            chosen = [0]
        if any(f not in FIGURES for f in chosen):
            print(
                f"sweep_paper: error: --figure expects some of {sorted(FIGURES)}", file=sys.stderr
            )
            return 2
        for figure in chosen:
            out = [] if "--out" in argv else ["--out", str(figure_dir(figure, quick))]
            code = main(["sweep", "--figure", str(figure), *argv, *out])
            if code:
                return code
        return 0
    names = SWEEPS if only is None else tuple(only.split(","))
    if any(s not in SWEEPS for s in names):
        print(f"sweep_paper: error: --only expects some of {','.join(SWEEPS)}", file=sys.stderr)
        return 2
    for name in names:
        mode, vary = name.split("-")
        out = ["--out", str(RESULTS / f"sweep-{name}")] if "--out" not in argv else []
        code = main(["sweep", "--mode", mode, "--vary", vary, *argv, *out])
        if code:
            return code
    return 0


if __name__ == "__main__":
    sys.exit(run(sys.argv[1:]))
