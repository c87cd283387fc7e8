"""``vrirl bench``: VR-IRL against MaxEnt and Deep MaxEnt IRL, its scaling and its roofline."""

from __future__ import annotations

import argparse
import time
from typing import Any

from vrirl.cli.common import (
    CliError,
    Progress,
    add_common,
    check_writable,
    default_out,
    positive_int,
    print_table,
    set_threads,
    write_report,
)

PARTS = ("compare", "scaling", "roofline")


def _parts(text: str) -> tuple[str, ...]:
    parts = tuple(p for p in text.replace(" ", "").split(",") if p)
    bad = [p for p in parts if p not in PARTS]
    if bad or not parts:
        raise argparse.ArgumentTypeError(
            f"expected a comma-separated subset of {','.join(PARTS)}, got {text!r}"
        )
    return parts


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``bench`` subcommand."""
    p = sub.add_parser(
        "bench",
        help="benchmark VR-IRL against MaxEnt and Deep MaxEnt; scaling; roofline",
        description="On the paper's grid and one set of demonstrations, time VR-IRL, MaxEnt "
        "and Deep MaxEnt IRL (tuned) to accuracy; time a VR step against the number of states "
        "and of actions; compare a VR step with its roofline on this machine. Writes "
        "metrics.json, bench.md and PNG plots.",
    )
    mode = p.add_mutually_exclusive_group()
    mode.add_argument(
        "--quick", action="store_true", help="fewer demonstrations, steps and points: ~2 minutes"
    )
    mode.add_argument(
        "--tiny", action="store_true", help="a 2-D toy grid and a few steps: seconds (smoke test)"
    )
    p.add_argument(
        "--parts",
        type=_parts,
        default=PARTS,
        help=f"which parts to run, comma-separated (default {','.join(PARTS)})",
    )
    p.add_argument(
        "--million",
        action="store_true",
        help="also fit a 10^6-state IRL (3-D grid of 100 cells) in its own process: ~5 min",
    )
    p.add_argument(
        "--trajectories",
        type=positive_int,
        default=None,
        help="demonstrated trajectories of the comparison (default 200000; --quick 50000)",
    )
    p.add_argument(
        "--deep-steps",
        type=positive_int,
        default=None,
        help="Deep MaxEnt updates per tuning configuration (default 400; --quick 60)",
    )
    p.add_argument(
        "--vr-steps", type=positive_int, default=None, help="VR-IRL updates (default 600)"
    )
    add_common(p, "bench")
    p.set_defaults(run=run)


def build_config(args: argparse.Namespace) -> Any:
    """The ``BenchConfig`` that the command line describes."""
    from vrirl.experiments.bench import BenchConfig, quick_config, tiny_config

    fields: dict[str, Any] = {"seed": args.seed, "device": args.device}
    for flag, name in (
        ("trajectories", "trajectories"),
        ("deep_steps", "deep_steps"),
        ("vr_steps", "vr_steps"),
    ):
        value = getattr(args, flag)
        if value is not None:
            fields[name] = value
    if args.device == "auto":
        import torch

        fields["device"] = "cuda" if torch.cuda.is_available() else "cpu"
    elif args.device == "cuda":
        import torch

        if not torch.cuda.is_available():
            raise CliError("argument --device: 'cuda' was requested but no CUDA device exists")
    if args.tiny:
        return tiny_config(**fields)
    if args.quick:
        return quick_config(**fields)
    return BenchConfig(**fields)


def run(args: argparse.Namespace) -> int:
    """Run the benchmark and write its report."""
    from vrirl.experiments.bench import markdown_report, million_in_subprocess, run_bench
    from vrirl.plots import bench_figures
    from vrirl.report import atomic_write_text

    t0 = time.perf_counter()
    cfg = build_config(args)
    set_threads(args)
    out = default_out(args)
    check_writable(out)
    bar = Progress(0, "bench", quiet=args.quiet)
    bar.bar.total = None  # an open-ended counter of history rows

    def on_stage(text: str) -> None:
        bar.bar.set_description_str(f"bench: {text}")
        bar.bar.refresh()

    def on_row(row: dict[str, Any]) -> None:
        bar.bar.update(1)
        if row.get("pearson") is not None:
            bar.bar.set_postfix({"pearson": f"{row['pearson']:.4f}"}, refresh=False)

    with bar:
        results = run_bench(cfg, args.parts, on_stage, on_row)
        if args.million:
            on_stage("10^6-state IRL (own process)")
            results["million"] = million_in_subprocess(threads=args.threads)
    results["total_seconds"] = time.perf_counter() - t0
    table = markdown_report(results)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "bench.md", table)
    write_report(out, results, figures=bench_figures(results))
    rows: list[tuple[str, Any]] = []
    cmp_ = results.get("compare")
    if cmp_:
        for row in cmp_["methods"].values():
            rows.append(
                (
                    row["method"],
                    f"{1000 * row['seconds_per_step']:.1f} ms/step, best Pearson "
                    f"{row['best_pearson']:.4f} at {row['seconds_to_best']:.2f} s",
                )
            )
        ratio = cmp_["speedup"]["ratio_to_deep_best"]
        rows.append(("time-to-Deep-MaxEnt-best ratio", "n/a" if ratio is None else ratio))
    sc = results.get("scaling")
    if sc:
        rows.append(("exponent in S*A*K (all points)", sc["exponent_all"]))
    rf = results.get("roofline")
    if rf and rf["points"]:
        best = min(rf["points"], key=lambda r: r["ratio"])
        rows.append(("best measured / roofline", f"{best['ratio']:.2f} (S={best['n_states']})"))
    rows += [("total seconds", results["total_seconds"]), ("report", str(out))]
    print_table(rows, args.quiet)
    return 0
