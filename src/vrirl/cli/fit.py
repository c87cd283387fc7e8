"""``vrirl fit``: IRL on a user's own tabular MDP and demonstrations (``.npz`` files)."""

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
    checkpoint_options,
    default_out,
    memory_gate,
    print_table,
    set_threads,
    warn,
    warn_if_untrained,
    warn_of_constant_reward,
)
from vrirl.cli.errors import CliError
from vrirl.cli.options import add_options, flag, from_args
from vrirl.cli.report_dir import write_report
from vrirl.cli.resume import (
    BOOKKEEPING,
    restore_run_config,
    run_config,
)
from vrirl.experiments.fit import FitConfig, FitRun, InputError, load_problem, plan_fit, run_fit
from vrirl.fit import IRL_STEPS


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``fit`` subcommand: a flag per ``FitConfig`` field, and the run flags."""
    p = sub.add_parser(
        "fit",
        help="IRL on your own MDP and demonstrations",
        description="Fit a VR function by maximum likelihood (Algorithm 2) on a tabular MDP "
        "given as .npz (successors [S,A,K], probs [S,A,K], features [N,d], gamma; optional "
        "true_reward [S], terminal [S]) or as a gymnasium environment id (--gym "
        "FrozenLake-v1), and demonstrations as .npz (states, actions), imitation "
        "Trajectories (.pkl) or a Minari dataset directory.",
    )
    add_options(p, FitConfig)
    add_scale_args(p)
    add_output(p, "fit")
    add_logging(p)
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    """Load the files, fit, and write the report (rank 0 only under torchrun)."""
    t0 = time.perf_counter()
    if args.resume is not None:
        restore_run_config(args)
    # Required unless --resume supplies them from the saved run, hence checked here.
    missing = [flag(FitConfig, "demos")] if args.demos is None else []
    if args.mdp is None and args.gym is None:
        missing.insert(0, f"{flag(FitConfig, 'mdp')} (or {flag(FitConfig, 'gym')})")
    if missing:
        raise CliError(f"the following arguments are required: {', '.join(missing)}")
    set_threads(args)
    with Session(args) as session:
        cfg = from_args(FitConfig, args, device=session.device)
        try:
            problem = load_problem(cfg)
        except InputError as exc:
            raise CliError(f"{flag(FitConfig, exc.field)} {exc}") from None
        out = default_out(args)
        _refuse_inputs_inside(args, out)  # first: it says more than a full folder's refusal
        session.check_writable(out, resuming=args.resume is not None)
        cfg.extra = checkpoint_options(args, out)
        plan = memory_gate(
            args,
            lambda w, c: plan_fit(cfg, problem, w, c),
            session.info.world_size,
            session.main,
            session.device,
        )
        bar = Progress(cfg.steps or IRL_STEPS, "fit irl", quiet=args.quiet)
        board = TensorBoard(args.tensorboard, session.main)

        def callback(row: dict[str, Any]) -> None:
            bar.update_to(row["step"], loss=row["loss"])
            board.log(row)

        try:
            with run_config(out, args, save=session.main and args.resume is None), bar, board:
                run_ = run_fit(cfg, problem, callback)
        except InputError as exc:
            raise CliError(f"{flag(FitConfig, exc.field)} {exc}") from None
        except ValueError as exc:  # an option, the network, or an unusable checkpoint
            raise CliError(str(exc)) from None
        if session.main:
            _report(args, run_, out, plan, session.info.world_size, t0)
            _warn_of_moves(args, problem.moves)  # after the run: an error stays one line
            warn_if_untrained(args, run_.metrics)
            if problem.mdp.n_actions == 1:
                warn(
                    args,
                    f"{args.gym or args.mdp}: one action, which every policy takes: the "
                    "likelihood is constant, so the demonstrations say nothing of the reward "
                    "(the model saved is the initial network's)",
                )
            if problem.true_reward is not None:
                given = "mdp" if args.mdp else "gym"
                source = f"{flag(FitConfig, given)} {getattr(args, given)}"
                undefined = "pearson, spearman and epic"
                warn_of_constant_reward(args, source, problem.true_reward, undefined)
    return 0


def _warn_of_moves(args: argparse.Namespace, moves: dict[str, Any] | None) -> None:
    """One line on stderr where the demonstrations show moves the MDP cannot make, and one
    where they act in its terminal states: the fit goes on (it reads only the pairs), but
    such files are seldom of one system."""
    if not moves:
        return
    source = args.gym or args.mdp
    if moves["zero_probability"]:
        m = moves["first"]
        warn(
            args,
            f"{flag(FitConfig, 'demos')} {args.demos}: {moves['zero_probability']} of "
            f"{moves['checked']} moves have probability 0 under {source} (the first: "
            f"trajectory {m['trajectory']}, step {m['step']}: state {m['state']}, action "
            f"{m['action']} -> state {m['next_state']}); the fit reads only the (state, "
            "action) pairs",
        )
    if moves.get("in_terminal_state"):
        m = moves["first_in_terminal_state"]
        warn(
            args,
            f"{flag(FitConfig, 'demos')} {args.demos}: {moves['in_terminal_state']} pairs "
            f"act in a terminal state of {source}, where episodes end (the first: trajectory "
            f"{m['trajectory']}, state {m['state']}, action {m['action']}); the fit scores "
            "them with transitions no episode follows",
        )


def _refuse_inputs_inside(args: argparse.Namespace, out: Path) -> None:
    """Refuse an ``--mdp`` or ``--demos`` file inside ``--out``: the report replaces the
    folder's files (``arrays.npz``, ``model.pt``, the previous report's), and an input of
    the same name would be overwritten by the run that reads it."""
    folder = out.resolve()
    for name in ("mdp", "demos"):
        given = getattr(args, name, None)
        if given is not None and folder in Path(given).resolve().parents:
            raise CliError(
                f"{flag(FitConfig, name)} {given}: is inside --out {out}, whose files the "
                "report replaces; keep the inputs elsewhere or give another --out"
            )


def _report(
    args: argparse.Namespace,
    run_: FitRun,
    out: Path,
    plan: dict[str, Any],
    world_size: int,
    t0: float,
) -> None:
    from vrirl.plots import learning_curve, reward_scatter

    metrics = run_.metrics
    # vrirl fit's report records its whole command line, run flags included.
    metrics["config"] = {
        k: (str(v) if isinstance(v, Path) else v)
        for k, v in vars(args).items()
        if k not in BOOKKEEPING
    }
    metrics["memory_plan"] = plan
    metrics["world_size"] = world_size
    metrics["resumed"] = args.resume is not None
    true_r = run_.arrays.get("true_r")
    figures = {
        "learning_curve": learning_curve(
            run_.result.history,
            right="pearson" if true_r is not None else None,
            best_step=run_.result.best_step,
        )
    }
    if true_r is not None:
        terminal = run_.model.mdp.terminal
        figures["reward_scatter"] = reward_scatter(
            true_r, run_.arrays["r"], terminal=None if terminal is None else terminal.cpu()
        )
    metrics["total_seconds"] = time.perf_counter() - t0
    # The model and the report, all new or all as they were.
    write_report(
        out, metrics, run_.arrays, figures, run_.result.history, models={"model": run_.model}
    )
    print_table(
        [
            (k, metrics[k])
            for k in (
                "nll",
                "nll_holdout",
                "pearson",
                "pearson_nonterminal",
                "spearman",
                "evd",
                "evd_own_backup",
                "steps",
                "fit_seconds",
            )
            if k in metrics
        ]
        + [("report", str(out))],
        args.quiet,
    )
