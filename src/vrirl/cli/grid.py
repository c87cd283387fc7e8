"""``vrirl grid``: the seed paper's object-grid experiment (IRL by default, or RL)."""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

from vrirl.cli.common import (
    Progress,
    Session,
    TensorBoard,
    add_logging,
    add_output,
    add_scale_args,
    check_grid,
    checkpoint_options,
    default_out,
    memory_gate,
    print_table,
    refuse_other_mode,
    refuse_unused,
    set_threads,
    warn,
    warn_if_untrained,
)
from vrirl.cli.errors import CliError
from vrirl.cli.options import add_options, from_args
from vrirl.cli.report_dir import (
    write_report,
)
from vrirl.cli.resume import (
    restore_run_config,
    run_config,
)
from vrirl.experiments.grid import (
    MODE_ONLY,
    GridConfig,
    GridRun,
    is_mixture,
    plan_grid,
    run_grid,
)
from vrirl.fit import IRL_STEPS, RL_GN_STEPS, RL_STEPS
from vrirl.fit.irl import runs_sharded
from vrirl.fit.rl import rl_optimizer
from vrirl.parallel import current

LEARN_MODEL_ONLY = ("model_fallback", "model_alpha")
"""``GridConfig`` fields that only ``--learn-model`` reads."""
MIXTURE_ONLY = ("em_iterations", "em_restarts", "em_steps", "max_intentions", "intention_split")
"""``GridConfig`` fields that only a mixture of intentions reads (``is_mixture``)."""


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``grid`` subcommand: a flag per ``GridConfig`` field, and the run flags."""
    p = sub.add_parser(
        "grid",
        help="the paper's N-dimensional object-grid experiment",
        description="Fit a VR function on the seed paper's object grid: IRL from Boltzmann "
        "demonstrations (default) or RL from the true rewards (--mode rl), and write a report.",
    )
    add_options(p, GridConfig)
    add_scale_args(p)
    add_output(p, "grid")
    add_logging(p)
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    """Run the grid experiment and write its report (rank 0 only under torchrun)."""
    t0 = time.perf_counter()
    if args.resume is not None:
        restore_run_config(args)
    problem = from_args(GridConfig, args)
    check_grid(problem)
    refuse_other_mode(args, GridConfig, args.mode, MODE_ONLY)
    if not problem.learn_model:
        refuse_unused(args, GridConfig, LEARN_MODEL_ONLY, "only with --learn-model")
    if not is_mixture(problem):
        why = "only with several intentions (--intentions K > 1 or --fit-intentions)"
        refuse_unused(args, GridConfig, MIXTURE_ONLY, why)
    elif problem.fit_intentions != "auto":
        refuse_unused(args, GridConfig, ("max_intentions",), "only with --fit-intentions auto")
    set_threads(args)
    with Session(args) as session:
        out = default_out(args)
        session.check_writable(out, resuming=args.resume is not None)
        if args.mode == "rl" and args.optimizer is None and args.resume is None:
            # Saved with the run's options: a resume continues with the optimiser that
            # ran, so gn resumed on a shard is refused as such, not as a checkpoint "for
            # a different fit" whose settings the user never gave.
            sharded = runs_sharded(args.chunk_rows)
            args.optimizer = rl_optimizer(None, sharded=sharded, gamma=args.gamma)
            alone = rl_optimizer(None, sharded=False, gamma=args.gamma)
            if args.optimizer != alone and session.main:  # another fit, not the same one
                where = "under torchrun" if session.info.world_size > 1 else "with --chunk-rows"
                warn(
                    args,
                    f"--mode rl {where} fits with {args.optimizer}, not {alone} (which runs "
                    f"in one process without --chunk-rows): another optimiser, with its own "
                    "step count, so another fit than one process's",
                )
        cfg = from_args(
            GridConfig, args, device=session.device, extra=checkpoint_options(args, out)
        )
        if is_mixture(cfg):
            return _run_mixture(args, from_args(GridConfig, args, device=session.device), out, t0)
        plan = memory_gate(
            args,
            lambda w, c: plan_grid(cfg, w, c),
            session.info.world_size,
            session.main,
            session.device,
        )
        with run_config(out, args, save=session.main and args.resume is None):
            run_ = _fit(args, cfg)
        if session.main:
            _report(args, run_, out, plan, session.info.world_size, t0)
            warn_if_untrained(args, run_.metrics)
    return 0


def _fit(args: argparse.Namespace, cfg: GridConfig) -> GridRun:
    # fit_rl's own choice: gn in one process, adam on a shard (--chunk-rows, torchrun).
    sharded = runs_sharded(args.chunk_rows)
    chosen = rl_optimizer(cfg.optimizer, sharded=sharded, gamma=cfg.gamma)
    rl_steps = RL_GN_STEPS if chosen == "gn" else RL_STEPS
    default_steps = IRL_STEPS if cfg.mode == "irl" else rl_steps
    metric = "pearson" if cfg.mode == "irl" else "q_error"
    bar = Progress(cfg.steps or default_steps, f"grid {cfg.mode}", quiet=args.quiet)
    board = TensorBoard(args.tensorboard, current().is_main)

    def callback(row: dict[str, Any]) -> None:
        bar.update_to(row["step"], loss=row["loss"], **{metric: row.get(metric)})
        board.log(row)

    def on_stage(name: str) -> None:
        bar.bar.set_description_str(f"grid {cfg.mode}: {name}")

    try:
        with bar, board:
            return run_grid(cfg, callback=callback, on_stage=on_stage)
    except ValueError as exc:
        raise CliError(str(exc)) from None


def _report(
    args: argparse.Namespace,
    run_: GridRun,
    out: Path,
    plan: dict[str, Any],
    world_size: int,
    t0: float,
) -> None:
    from vrirl.plots import learning_curve, model_error_figure, reward_scatter

    mode = args.mode
    metric = "pearson" if mode == "irl" else "q_error"
    metrics = run_.metrics
    metrics["memory_plan"] = plan
    metrics["world_size"] = world_size
    metrics["resumed"] = args.resume is not None
    figures = {
        "reward_scatter": reward_scatter(run_.arrays["true_r"], run_.arrays["r"]),
        "learning_curve": learning_curve(
            run_.result.history, right=metric, title=f"grid {mode}", best_step=run_.result.best_step
        ),
    }
    learned = metrics.get("learned_model")
    if learned is not None:
        arrays = run_.arrays
        figures["model_error"] = model_error_figure(arrays["model_tv"], arrays["model_visits"])
    metrics["total_seconds"] = time.perf_counter() - t0
    # The model and the report, all new or all as they were.
    write_report(
        out, metrics, run_.arrays, figures, run_.result.history, models={"model": run_.model}
    )
    rows: list[tuple[str, Any]] = [
        ("states x actions", f"{metrics['n_states']} x {metrics['n_actions']}"),
        ("pearson", metrics["pearson"]),
        ("spearman", metrics["spearman"]),
        ("evd", metrics["evd"]),
    ]
    if mode == "irl":
        rows.append(("nll per step (every pair)", metrics["nll"]))
        rows.append(("nll of true Q* (every pair)", metrics["nll_true"]))
        if "nll_holdout" in metrics:
            rows.append(("nll per step (held-out)", metrics["nll_holdout"]))
            rows.append(("nll of true Q* (held-out)", metrics["nll_true_holdout"]))
    else:
        rows.append(("q_error (vs max VI)", metrics["q_error"]))
        rows.append(("q_error (vs soft VI)", metrics["q_error_soft"]))
    if learned is not None:
        rows.append(("pearson, known model", learned["pearson_known_model"]))
        rows.append(
            ("model TV (visits / all)", f"{learned['tv_weighted']:.4g} / {learned['tv_mean']:.4g}")
        )
    rows += [
        ("optimizer", metrics["optimizer"]),
        ("steps (best)", f"{metrics['steps']} ({metrics['best_step']})"),
        ("fit seconds", metrics["fit_seconds"]),
        ("total seconds", metrics["total_seconds"]),
        ("report", str(out)),
    ]
    print_table(rows, args.quiet)


# ------------------------------------------------------------------- several intentions
def _run_mixture(args: argparse.Namespace, cfg: GridConfig, out: Path, t0: float) -> int:
    """``--intentions K`` / ``--fit-intentions``: the mixture of VR functions by EM."""
    learn = True if args.learn_model else None
    # The flag that made this run a mixture, as typed: --intentions K, or --fit-intentions.
    given_k = "fit_intentions" in getattr(args, "given_options", ()) or args.intentions == 1
    why = (
        f"--fit-intentions {args.fit_intentions}" if given_k else f"--intentions {args.intentions}"
    )
    # Its M-steps are Adam's (at 1e-2 without warm-up) and it has no memory plan: another
    # optimiser or a memory bound would be ignored, so each is refused by name.
    other_optimizer = args.optimizer if args.optimizer not in (None, "adam") else None
    for given, name in (
        (args.chunk_rows, "--chunk-rows"),
        (learn, "--learn-model"),
        (getattr(args, "tensorboard", None), "--tensorboard"),
        (other_optimizer, f"--optimizer {other_optimizer}"),
        (getattr(args, "max_memory", None), "--max-memory"),
        (getattr(args, "max_memory_mb", None), "--max-memory-mb"),
    ):
        if given is not None:
            raise CliError(f"{name}: not supported with several intentions ({why})")
    if getattr(args, "checkpoint_every", None) is not None:
        raise CliError(
            f"--checkpoint-every: several intentions ({why}) save their EM state after "
            "every EM iteration"
        )
    if cfg.mode != "irl":
        raise CliError("--intentions: several intentions need --mode irl")
    if current().world_size > 1:
        raise CliError("--intentions: runs in one process (not under torchrun)")
    total = cfg.em_iterations * (cfg.max_intentions if cfg.fit_intentions == "auto" else 1)
    bar = Progress(total, "grid mixture", quiet=args.quiet)
    done = [0]

    def callback(row: dict[str, Any]) -> None:
        done[0] += 1
        ari = row.get("ari")
        low = min((p for p in row.get("pearson", []) if p is not None), default=None)
        bar.update_to(done[0], ll=row["log_likelihood"], min_pearson=low, ari=ari)

    def on_stage(name: str) -> None:
        bar.bar.set_description_str(f"grid mixture: {name}")

    from vrirl.experiments.mixture import run_grid_mixture

    # The report inside run_config's block: one that fails (a full disk) before the EM
    # saved its first iteration puts the folder's previous config.json back, as a refused
    # run does. The EM state is saved after every iteration (vrirl.fit.em_checkpoint).
    with run_config(out, args, save=args.resume is None):
        try:
            with bar:
                run_ = run_grid_mixture(
                    cfg,
                    callback=callback,
                    on_stage=on_stage,
                    checkpoint=out / "checkpoint.pt",
                    resume=args.resume is not None,
                )
        except ValueError as exc:
            raise CliError(str(exc)) from None
        rows = _report_mixture(args, run_, out, t0)
    print_table(rows, args.quiet)
    return 0


def _report_mixture(
    args: argparse.Namespace, run_: Any, out: Path, t0: float
) -> list[tuple[str, Any]]:
    """Write the report of ``run_`` (a ``vrirl.experiments.mixture.MixtureRun``); return
    the table's rows, printed once the report is kept."""
    from vrirl.plots import em_figure, intention_scatter, intention_selection_figure

    metrics = run_.metrics
    figures = {
        "intention_scatter": intention_scatter(
            run_.arrays["true_r"],
            run_.arrays["r"],
            metrics["intention_match"],
            metrics["intention_pearson"],
        ),
        "em": em_figure(run_.result.history, metrics["true_mixing_weights"]),
    }
    sel = metrics.get("intention_selection")
    if sel is not None:
        figures["intention_selection"] = intention_selection_figure(
            sel["k"], sel["heldout_ll"], sel["heldout_se"], sel["chosen"], distinct=sel["distinct"]
        )
    metrics["total_seconds"] = time.perf_counter() - t0
    models = {f"model_{i}": model for i, model in enumerate(run_.models)}
    write_report(out, metrics, run_.arrays, figures, run_.result.history, models=models)
    rows: list[tuple[str, Any]] = [
        ("states x actions", f"{metrics['n_states']} x {metrics['n_actions']}"),
        ("trajectories", metrics["n_trajectories"]),
        ("intentions (fitted)", f"{metrics['intentions']} ({metrics['fit_intentions']})"),
    ]
    for i, (p, j, w) in enumerate(
        zip(
            metrics["intention_pearson"],
            metrics["intention_match"],
            metrics["mixing_weights"],
            strict=True,
        )
    ):
        true_w = "-" if j is None else f"{metrics['true_mixing_weights'][j]:.3f}"
        shown = "-" if p is None else f"{p:.4f} (true {j})"
        rows.append((f"intention {i}: pearson", shown))
        rows.append((f"intention {i}: weight", f"{w:.3f} (true {true_w})"))
    rows += [
        ("assignment ARI", metrics["assignment_ari"]),
        ("EM iterations", f"{metrics['em_iterations']} (converged {metrics['em_converged']})"),
        ("fit seconds", metrics["fit_seconds"]),
        ("total seconds", metrics["total_seconds"]),
        ("report", str(out)),
    ]
    if sel is not None:
        rows.insert(3, ("K chosen (held-out ll)", f"{sel['chosen']} of {sel['k']}"))
    return rows
