"""``vrirl sweep``: the seed paper's depth and width sweeps (Figs. 2-5) on the object grid."""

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
    fraction,
    int_tuple,
    nonnegative_int,
    positive_float,
    positive_int,
    print_table,
    set_threads,
    write_report,
)


def _k(text: str) -> Any:
    from vrirl.cli.grid import _k as grid_k

    return grid_k(text)


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``sweep`` subcommand."""
    p = sub.add_parser(
        "sweep",
        help="the paper's network depth and width sweeps (RL and IRL)",
        description="Fit VR functions of several depths (3 to 8 layers counting input and "
        "output) or widths (10 to 50 nodes in the varied layer) on the object grid, over "
        "several seeds: RL reports the Q error against value iteration, IRL the Pearson "
        "correlation of the recovered reward, both against gradient iterations. Writes "
        "metrics.json, table.md, arrays.npz and curves.png. --figure N runs the paper's "
        "Figure N (2-5) in three variants on the same grids, one panel each: SGD at the "
        "paper's learning rate, SGD at one that moves, and vrirl's default fits.",
    )
    p.add_argument(
        "--figure",
        type=int,
        choices=(2, 3, 4, 5),
        default=None,
        help="the paper's Figure 2 (RL, depth), 3 (RL, width), 4 (IRL, depth) or 5 (IRL, "
        "width) with its three variants; it sets --mode, --vary, --optimizer, --lr, --steps, "
        "--eval-every, --precondition and --fit-defaults itself (default: one sweep as the "
        "other flags say)",
    )
    p.add_argument(
        "--mode",
        choices=("rl", "irl"),
        default=None,
        help="rl: Algorithm 1 (Figs. 2, 3); irl: Algorithm 2 (Figs. 4, 5) (default irl)",
    )
    p.add_argument(
        "--vary",
        choices=("depth", "width"),
        default=None,
        help="depth: 3..8 layers of --width nodes; width: input, a common hidden "
        "layer of --width nodes, the varied layer, output (default depth)",
    )
    p.add_argument(
        "--values",
        type=int_tuple,
        default=(),
        help="depths or widths, comma-separated (default 3..8 or 10,20,..,50)",
    )
    p.add_argument(
        "--width",
        type=positive_int,
        default=10,
        help="hidden width of the depth sweep / the common layer of the width sweep (default 10)",
    )
    p.add_argument(
        "--optimizer",
        choices=("adam", "sgd"),
        default=None,
        help="adam: the library's fits (fast); sgd: the paper's plain minibatch SGD (default adam)",
    )
    p.add_argument(
        "--fit-defaults",
        action="store_true",
        help="with adam: call fit_irl/fit_rl with all their own defaults (iterations, "
        "learning rate, eval-every, hold-out early stopping) except the flags given; "
        "--steps then caps the fit's default iterations",
    )
    p.add_argument(
        "--batch-size",
        type=positive_int,
        default=50,
        help="pairs (IRL) or states (RL) per SGD update (default 50)",
    )
    p.add_argument(
        "--steps",
        type=positive_int,
        default=None,
        help="gradient iterations per fit (default: 1500 IRL / 2000 RL with adam, "
        "20000 with sgd; --quick: 300 / 400 / 2000)",
    )
    p.add_argument(
        "--lr",
        type=positive_float,
        default=None,
        help="learning rate (default: the fit's own for adam, 0.1 for sgd)",
    )
    p.add_argument(
        "--eval-every",
        type=positive_int,
        default=None,
        help="iterations between curve points (default steps/60)",
    )
    p.add_argument(
        "--activation",
        choices=("tanh", "relu", "elu", "gelu", "silu"),
        default="tanh",
        help="hidden nonlinearity (default tanh)",
    )
    p.add_argument(
        "--k",
        type=_k,
        default="anneal",
        help="RL generalized-softmax level: a number or 'anneal' (default anneal)",
    )
    p.add_argument(
        "--precondition",
        type=nonnegative_int,
        default=None,
        help="RL with adam: Neumann terms of fit_rl's preconditioner (default: fit_rl's own)",
    )
    p.add_argument(
        "--seeds",
        type=positive_int,
        default=3,
        help="seeds (grid, demonstrations, initialisation): --seed, --seed+1, ... (default 3)",
    )
    p.add_argument(
        "--quick",
        action="store_true",
        help="a small grid (3 dims x 8 cells, 20000 demonstrations) and short fits: a few "
        "minutes (with --figure, under a minute)",
    )
    g = p.add_argument_group("grid (defaults: the paper's 4 dims x 10 cells, 8 objects)")
    g.add_argument("--dims", type=positive_int, default=None, help="grid dimensions")
    g.add_argument("--size", type=positive_int, default=None, help="cells per dimension")
    g.add_argument("--objects", type=positive_int, default=None, help="objects")
    g.add_argument("--decay", type=positive_float, default=None, help="emission length scale")
    g.add_argument("--gamma", type=fraction, default=None, help="discount")
    g.add_argument(
        "--trajectories", type=positive_int, default=None, help="demonstrated trajectories (IRL)"
    )
    g.add_argument("--length", type=positive_int, default=None, help="steps per trajectory")
    g.add_argument(
        "--beta", type=positive_float, default=None, help="demonstrator's inverse temperature b"
    )
    add_common(p, "sweep")
    p.set_defaults(run=run)


_GRID_FLAGS = {
    "dims": "dims",
    "size": "size",
    "objects": "n_objects",
    "decay": "decay",
    "gamma": "gamma",
    "trajectories": "trajectories",
    "length": "length",
    "beta": "beta",
}


# Flags that a figure sets for each of its variants.
_FIGURE_OWN = {
    "mode": "--mode",
    "vary": "--vary",
    "optimizer": "--optimizer",
    "steps": "--steps",
    "lr": "--lr",
    "eval_every": "--eval-every",
    "precondition": "--precondition",
    "fit_defaults": "--fit-defaults",
}


def _shared_fields(args: argparse.Namespace) -> dict[str, Any]:
    """The ``SweepConfig`` fields that a single sweep and a figure's variants share."""
    fields: dict[str, Any] = dict(
        values=tuple(args.values),
        width=args.width,
        batch_size=args.batch_size,
        activation=args.activation,
        k=args.k,
        seeds=args.seeds,
        seed=args.seed,
        device=args.device,
    )
    for flag, name in _GRID_FLAGS.items():
        value = getattr(args, flag)
        if value is not None:
            fields[name] = value
    return fields


def _check(cfg: Any) -> None:
    """Command-line errors of one sweep, as one-line ``CliError``s."""
    if cfg.size < 2:
        raise CliError(f"argument --size: expected at least 2 cells, got {cfg.size}")
    if cfg.vary == "depth" and any(v < 2 for v in cfg.values):
        raise CliError(f"argument --values: depths count input and output, so >= 2: {cfg.values}")
    n_states = cfg.size**cfg.dims
    if n_states * 3**cfg.dims > 5e8:
        raise CliError(
            f"--dims {cfg.dims} --size {cfg.size}: {n_states} states x {3**cfg.dims} actions "
            "is too large for one process"
        )
    try:
        cfg.validate()
    except ValueError as exc:
        raise CliError(str(exc)) from None


def build_config(args: argparse.Namespace) -> Any:
    """The ``SweepConfig`` that the command line describes."""
    from vrirl.experiments.sweep import SweepConfig, quick_config

    fields: dict[str, Any] = dict(
        mode=args.mode or "irl",
        vary=args.vary or "depth",
        optimizer=args.optimizer or "adam",
        steps=args.steps,
        lr=args.lr,
        eval_every=args.eval_every,
        precondition=args.precondition,
        fit_defaults=args.fit_defaults,
        **_shared_fields(args),
    )
    cfg = quick_config(**fields) if args.quick else SweepConfig(**fields)
    _check(cfg)
    return cfg


def build_figure(args: argparse.Namespace) -> list[Any]:
    """The ``FigureSweep`` variants of ``--figure``."""
    from vrirl.experiments.sweep import figure_sweeps

    given = [flag for name, flag in _FIGURE_OWN.items() if getattr(args, name) not in (None, False)]
    if given:
        raise CliError(f"argument {given[0]}: --figure sets it for each of its variants")
    sweeps = figure_sweeps(args.figure, quick=args.quick, **_shared_fields(args))
    for sweep in sweeps:
        _check(sweep.cfg)
    return sweeps


def run(args: argparse.Namespace) -> int:
    """Run the sweep (or the figure's variants) and write its report."""
    from vrirl.experiments.sweep import configurations, run_sweeps

    t0 = time.perf_counter()
    sweeps = build_figure(args) if args.figure is not None else None
    cfgs = [s.cfg for s in sweeps] if sweeps is not None else [build_config(args)]
    set_threads(args)
    out = default_out(args)
    check_writable(out)
    cfg = cfgs[0]
    # Runs in run_sweeps' order (seed, sweep, configuration) and where each one starts.
    lengths = [
        c.resolved_steps() for _ in range(cfg.seeds) for c in cfgs for _ in configurations(c)
    ]
    starts = [sum(lengths[:i]) for i in range(len(lengths))]
    desc = f"figure {args.figure}" if sweeps else f"sweep {cfg.mode} {cfg.vary}"
    bar = Progress(sum(lengths), desc, quiet=args.quiet)
    metric = "pearson" if cfg.mode == "irl" else "q_error"

    def on_row(run_index: int, row: dict[str, Any]) -> None:
        step = min(int(row["step"]), lengths[run_index])
        bar.update_to(starts[run_index] + step, **{metric: row.get(metric)})

    def on_stage(text: str) -> None:
        bar.bar.set_description_str(f"{desc}: {text}")

    try:
        with bar:
            results = run_sweeps(cfgs, on_row=on_row, on_stage=on_stage)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    if sweeps is None:
        _write_sweep(out, cfg, results[0], time.perf_counter() - t0, args.quiet)
    else:
        _write_figure(out, args.figure, sweeps, results, time.perf_counter() - t0, args.quiet)
    return 0


def _ylabel(metric: str) -> str:
    return "Pearson (recovered vs true reward)" if metric == "pearson" else "mean Q error vs VI"


def _summary_rows(result: Any, prefix: str = "") -> list[tuple[str, Any]]:
    name = "pearson" if result.metric == "pearson" else "q error"
    return [
        (
            f"{prefix}{r['label']} {tuple(r['hidden'])}",
            f"final {name} {r['final_mean']:.4f} +- {r['final_std']:.4f}, "
            f"best {r['best_mean']:.4f}",
        )
        for r in result.rows
    ]


def _write_sweep(out: Any, cfg: Any, result: Any, seconds: float, quiet: bool) -> None:
    from vrirl.experiments.sweep import markdown_table
    from vrirl.plots import curves_with_bands
    from vrirl.report import atomic_write_text

    fig = curves_with_bands(
        result.steps,
        result.curves,
        "gradient iterations",
        _ylabel(result.metric),
        title=f"{cfg.mode.upper()}: varying {cfg.vary} ({cfg.optimizer}, "
        f"{len(result.seeds)} seeds, min-max band)",
        log_y=result.metric == "q_error",
    )
    metrics = result.metrics(cfg, seconds)
    arrays: dict[str, Any] = {"steps": result.steps}
    arrays.update({f"curve_{i}": c for i, c in enumerate(result.curves.values())})
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "table.md", markdown_table(result, cfg))
    write_report(out, metrics, arrays, {"curves": fig})
    rows = _summary_rows(result)
    rows += [("total seconds", metrics["total_seconds"]), ("report", str(out))]
    print_table(rows, quiet)


def _write_figure(
    out: Any, figure: int, sweeps: list[Any], results: list[Any], seconds: float, quiet: bool
) -> None:
    from vrirl.experiments.sweep import figure_metrics, figure_table, figure_title
    from vrirl.plots import curve_panels
    from vrirl.report import atomic_write_text

    metric = results[0].metric
    fig = curve_panels(
        [r.steps for r in results],
        [r.curves for r in results],
        [s.title for s in sweeps],
        xlabel="gradient iterations",
        ylabel=_ylabel(metric),
        title=figure_title(figure, sweeps[0].cfg, len(results[0].seeds)),
        log_y=metric == "q_error",
    )
    metrics = figure_metrics(figure, sweeps, results, seconds)
    arrays: dict[str, Any] = {}
    for sweep, result in zip(sweeps, results, strict=True):
        key = sweep.name.replace("-", "_")
        arrays[f"steps_{key}"] = result.steps
        arrays.update({f"curve_{key}_{i}": c for i, c in enumerate(result.curves.values())})
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "table.md", figure_table(figure, sweeps, results))
    write_report(out, metrics, arrays, {"curves": fig})
    rows = [
        row for s, r in zip(sweeps, results, strict=True) for row in _summary_rows(r, f"{s.name}: ")
    ]
    rows += [("total seconds", seconds), ("report", str(out))]
    print_table(rows, quiet)
