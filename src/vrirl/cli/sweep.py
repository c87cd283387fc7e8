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
        "metrics.json, table.md, arrays.npz and curves.png.",
    )
    p.add_argument(
        "--mode",
        choices=("rl", "irl"),
        default="irl",
        help="rl: Algorithm 1 (Figs. 2, 3); irl: Algorithm 2 (Figs. 4, 5) (default irl)",
    )
    p.add_argument(
        "--vary",
        choices=("depth", "width"),
        default="depth",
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
        default="adam",
        help="adam: the library's fits (fast); sgd: the paper's plain minibatch SGD (default adam)",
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
        help="a small grid (3 dims x 8 cells, 20000 demonstrations) and short fits: a few minutes",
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


def build_config(args: argparse.Namespace) -> Any:
    """The ``SweepConfig`` that the command line describes."""
    from vrirl.experiments.sweep import SweepConfig, quick_config

    fields: dict[str, Any] = dict(
        mode=args.mode,
        vary=args.vary,
        values=tuple(args.values),
        width=args.width,
        optimizer=args.optimizer,
        steps=args.steps,
        lr=args.lr,
        batch_size=args.batch_size,
        eval_every=args.eval_every,
        activation=args.activation,
        k=args.k,
        precondition=args.precondition,
        seeds=args.seeds,
        seed=args.seed,
        device=args.device,
    )
    for flag, name in _GRID_FLAGS.items():
        value = getattr(args, flag)
        if value is not None:
            fields[name] = value
    cfg = quick_config(**fields) if args.quick else SweepConfig(**fields)
    if cfg.size < 2:
        raise CliError(f"argument --size: expected at least 2 cells, got {cfg.size}")
    if args.vary == "depth" and any(v < 2 for v in cfg.values):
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
    return cfg


def run(args: argparse.Namespace) -> int:
    """Run the sweep and write its report."""
    from vrirl.experiments.sweep import configurations, markdown_table, run_sweep
    from vrirl.plots import curves_with_bands
    from vrirl.report import atomic_write_text

    t0 = time.perf_counter()
    cfg = build_config(args)
    set_threads(args)
    out = default_out(args)
    check_writable(out)
    n_configs = len(configurations(cfg))
    n_steps = cfg.resolved_steps()
    bar = Progress(
        n_configs * cfg.seeds * n_steps, f"sweep {cfg.mode} {cfg.vary}", quiet=args.quiet
    )
    metric = "pearson" if cfg.mode == "irl" else "q_error"

    def on_row(run_index: int, row: dict[str, Any]) -> None:
        bar.update_to(run_index * n_steps + int(row["step"]), **{metric: row.get(metric)})

    def on_stage(text: str) -> None:
        bar.bar.set_description_str(f"sweep {cfg.mode} {cfg.vary}: {text}")

    try:
        with bar:
            result = run_sweep(cfg, on_row=on_row, on_stage=on_stage)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    ylabel = "Pearson (recovered vs true reward)" if metric == "pearson" else "mean Q error vs VI"
    fig = curves_with_bands(
        result.steps,
        result.curves,
        "gradient iterations",
        ylabel,
        title=f"{cfg.mode.upper()}: varying {cfg.vary} ({cfg.optimizer}, "
        f"{len(result.seeds)} seeds, min-max band)",
        log_y=metric == "q_error",
    )
    metrics = result.metrics(cfg, time.perf_counter() - t0)
    arrays: dict[str, Any] = {"steps": result.steps}
    arrays.update({f"curve_{i}": c for i, c in enumerate(result.curves.values())})
    table = markdown_table(result, cfg)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "table.md", table)
    write_report(out, metrics, arrays, {"curves": fig})
    name = "pearson" if metric == "pearson" else "q error"
    rows: list[tuple[str, Any]] = [
        (
            f"{r['label']} {tuple(r['hidden'])}",
            f"final {name} {r['final_mean']:.4f} +- {r['final_std']:.4f}, "
            f"best {r['best_mean']:.4f}",
        )
        for r in result.rows
    ]
    rows += [("total seconds", metrics["total_seconds"]), ("report", str(out))]
    print_table(rows, args.quiet)
    return 0
