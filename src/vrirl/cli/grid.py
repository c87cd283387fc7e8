"""``vrirl grid``: the seed paper's object-grid experiment (IRL by default, or RL)."""

from __future__ import annotations

import argparse
import time
from typing import Any

from vrirl.cli.common import (
    Progress,
    add_common,
    add_scale_args,
    check_writable,
    default_out,
    fraction,
    int_tuple,
    positive_float,
    positive_int,
    print_table,
    set_threads,
    write_report,
)


def _k(text: str) -> Any:
    if text == "anneal":
        return text
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected a positive number or 'anneal', got {text!r}"
        ) from None
    if not value > 0:
        raise argparse.ArgumentTypeError(f"expected a positive number or 'anneal', got {text!r}")
    return value


def add_model_args(p: argparse.ArgumentParser) -> None:
    """Options of the VR function and its optimiser, shared with ``vrirl fit``."""
    p.add_argument(
        "--hidden",
        type=int_tuple,
        default=(64, 64),
        help="hidden widths of f, comma-separated, or 'linear' (default 64,64)",
    )
    p.add_argument(
        "--activation",
        choices=("tanh", "relu", "elu", "gelu", "silu"),
        default="tanh",
        help="hidden nonlinearity (default tanh)",
    )
    p.add_argument(
        "--steps",
        type=positive_int,
        default=None,
        help="maximum optimiser updates (default: 3000 for irl, 8000 for rl)",
    )
    p.add_argument(
        "--lr",
        type=positive_float,
        default=None,
        help="Adam learning rate (default 1e-2 for irl, 3e-3 for rl)",
    )
    p.add_argument(
        "--batch-size",
        type=positive_int,
        default=None,
        help="pairs per IRL update (default: full batch over counts)",
    )
    p.add_argument(
        "--holdout",
        type=fraction,
        default=0.1,
        help="fraction of trajectories held out for early stopping (default 0.1)",
    )
    p.add_argument(
        "--eval-every",
        type=positive_int,
        default=50,
        help="steps between history rows (default 50)",
    )


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``grid`` subcommand."""
    p = sub.add_parser(
        "grid",
        help="the paper's N-dimensional object-grid experiment",
        description="Fit a VR function on the seed paper's object grid: IRL from Boltzmann "
        "demonstrations (default) or RL from the true rewards (--mode rl), and write a report.",
    )
    p.add_argument(
        "--mode",
        choices=("irl", "rl"),
        default="irl",
        help="irl: Algorithm 2 from demonstrations; rl: Algorithm 1 (default irl)",
    )
    p.add_argument("--dims", type=positive_int, default=4, help="grid dimensions (default 4)")
    p.add_argument("--size", type=positive_int, default=10, help="cells per dimension (default 10)")
    p.add_argument("--objects", type=positive_int, default=8, help="objects (default 8)")
    p.add_argument(
        "--slip",
        type=fraction,
        default=0.0,
        help="probability of staying put instead of moving (default 0)",
    )
    p.add_argument(
        "--decay",
        type=positive_float,
        default=2.0,
        help="emission length scale in cells (default 2)",
    )
    p.add_argument("--gamma", type=fraction, default=0.9, help="discount (default 0.9)")
    p.add_argument(
        "--trajectories",
        type=positive_int,
        default=200_000,
        help="demonstrated trajectories (default 200000)",
    )
    p.add_argument(
        "--length", type=positive_int, default=10, help="steps per trajectory (default 10)"
    )
    p.add_argument(
        "--beta",
        type=positive_float,
        default=5.0,
        help="demonstrator's inverse temperature b (default 5)",
    )
    p.add_argument(
        "--k",
        type=_k,
        default="anneal",
        help="RL generalized-softmax level: a number or 'anneal' (default anneal)",
    )
    add_model_args(p)
    add_scale_args(p)
    add_common(p, "grid")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    """Run the grid experiment and write its report (rank 0 only under torchrun)."""
    from vrirl.cli.common import (
        CliError,
        Session,
        memory_gate,
        restore_run_config,
        save_run_config,
    )
    from vrirl.experiments.grid import GridConfig, run_grid

    t0 = time.perf_counter()
    if args.resume is not None:
        restore_run_config(args)
    if args.size < 2:
        raise CliError(f"argument --size: expected at least 2 cells, got {args.size}")
    set_threads(args)
    with Session(args) as session:
        out = default_out(args)
        if session.main:
            check_writable(out)
        n_states = args.size**args.dims
        if n_states * 3**args.dims > 5e8:
            raise CliError(
                f"--dims {args.dims} --size {args.size}: {n_states} states x "
                f"{3**args.dims} actions is too large for one process"
            )
        plan = memory_gate(args, _planner(args), session.info.world_size, session.main)
        if session.main and args.resume is None:
            save_run_config(out, args)
        extra: dict[str, Any] = {
            "checkpoint": out / "checkpoint.pt",
            "checkpoint_every": args.checkpoint_every,
            "resume": args.resume is not None,
        }
        if args.chunk_rows is not None:
            extra["chunk_rows"] = args.chunk_rows
        cfg = GridConfig(
            mode=args.mode,
            dims=args.dims,
            size=args.size,
            n_objects=args.objects,
            slip=args.slip,
            decay=args.decay,
            gamma=args.gamma,
            trajectories=args.trajectories,
            length=args.length,
            beta=args.beta,
            hidden=args.hidden,
            activation=args.activation,
            steps=args.steps,
            lr=args.lr,
            batch_size=args.batch_size,
            holdout=args.holdout,
            k=args.k,
            eval_every=args.eval_every,
            seed=args.seed,
            device=session.device,
            extra=extra,
        )
        run_ = _fit(args, cfg, run_grid)
        if session.main:
            _report(args, run_, out, plan, session.info.world_size, t0)
    return 0


def _planner(args: argparse.Namespace) -> Any:
    from vrirl.memory import plan_grid_experiment

    def plan_for(world_size: int, chunk_rows: int | None) -> Any:
        return plan_grid_experiment(
            args.dims,
            args.size,
            args.objects,
            args.slip,
            args.hidden,
            trajectories=args.trajectories,
            length=args.length,
            mode=args.mode,
            world_size=world_size,
            chunk_rows=chunk_rows,
            batch_size=args.batch_size,
        )

    return plan_for


def _fit(args: argparse.Namespace, cfg: Any, run_grid: Any) -> Any:
    from vrirl.cli.common import CliError
    from vrirl.fit import RL_STEPS

    default_steps = 3000 if args.mode == "irl" else RL_STEPS
    metric = "pearson" if args.mode == "irl" else "q_error"
    bar = Progress(args.steps or default_steps, f"grid {args.mode}", quiet=args.quiet)

    def callback(row: dict[str, Any]) -> None:
        bar.update_to(row["step"], loss=row["loss"], **{metric: row.get(metric)})

    def on_stage(name: str) -> None:
        bar.bar.set_description_str(f"grid {args.mode}: {name}")

    try:
        with bar:
            return run_grid(cfg, callback=callback, on_stage=on_stage)
    except ValueError as exc:
        raise CliError(str(exc)) from None


def _report(
    args: argparse.Namespace,
    run_: Any,
    out: Any,
    plan: dict[str, Any],
    world_size: int,
    t0: float,
) -> None:
    from vrirl.plots import learning_curve, reward_scatter

    metric = "pearson" if args.mode == "irl" else "q_error"
    metrics = run_.metrics
    metrics["memory_plan"] = plan
    metrics["world_size"] = world_size
    metrics["resumed"] = args.resume is not None
    run_.model.save(out / "model.pt")
    figures = {
        "reward_scatter": reward_scatter(run_.arrays["true_r"], run_.arrays["r"]),
        "learning_curve": learning_curve(
            run_.result.history, right=metric, title=f"grid {args.mode}"
        ),
    }
    metrics["total_seconds"] = time.perf_counter() - t0
    write_report(out, metrics, run_.arrays, figures, run_.result.history)
    rows: list[tuple[str, Any]] = [
        ("states x actions", f"{metrics['n_states']} x {metrics['n_actions']}"),
        ("pearson", metrics["pearson"]),
        ("spearman", metrics["spearman"]),
        ("evd", metrics["evd"]),
    ]
    if args.mode == "irl":
        rows.append(("nll per step", metrics["nll"]))
        rows.append(("nll of true Q*", metrics["nll_true"]))
    else:
        rows.append(("q_error (vs max VI)", metrics["q_error"]))
        rows.append(("q_error (vs soft VI)", metrics["q_error_soft"]))
    rows += [
        ("steps (best)", f"{metrics['steps']} ({metrics['best_step']})"),
        ("fit seconds", metrics["fit_seconds"]),
        ("total seconds", metrics["total_seconds"]),
        ("report", str(out)),
    ]
    print_table(rows, args.quiet)
