"""``vrirl fit``: IRL on a user's own tabular MDP and demonstrations (``.npz`` files)."""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

import numpy as np

from vrirl.cli.common import (
    CliError,
    Progress,
    Session,
    add_common,
    add_scale_args,
    check_writable,
    default_out,
    memory_gate,
    positive_float,
    print_table,
    restore_run_config,
    save_run_config,
    set_threads,
    write_report,
)
from vrirl.cli.grid import add_model_args


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``fit`` subcommand."""
    p = sub.add_parser(
        "fit",
        help="IRL on your own MDP and demonstrations",
        description="Fit a VR function by maximum likelihood (Algorithm 2) on a tabular MDP "
        "given as .npz (successors [S,A,K], probs [S,A,K], features [N,d], gamma; optional "
        "true_reward [S]) and demonstrations as .npz (states, actions).",
    )
    # Required unless --resume supplies them from the saved run (checked in run()).
    p.add_argument("--mdp", type=Path, default=None, help="MDP .npz file (required)")
    p.add_argument("--demos", type=Path, default=None, help="demonstrations .npz file (required)")
    p.add_argument(
        "--beta",
        type=positive_float,
        default=1.0,
        help="demonstrator's inverse temperature b (default 1)",
    )
    p.add_argument(
        "--motion",
        choices=("boltzmann", "maxent"),
        default="boltzmann",
        help="motion model (default boltzmann)",
    )
    add_model_args(p)
    add_scale_args(p)
    add_common(p, "fit")
    p.set_defaults(run=run)


def _load_npz(path: Path, keys: tuple[str, ...], flag: str) -> dict[str, Any]:
    if not path.is_file():
        raise CliError(f"{flag} {path}: no such file")
    try:
        with np.load(path, allow_pickle=False) as data:
            found = {k: data[k] for k in data.files}
    except Exception as exc:
        raise CliError(f"{flag} {path}: not a readable .npz file ({exc})") from None
    missing = [k for k in keys if k not in found]
    if missing:
        raise CliError(f"{flag} {path}: missing array(s) {', '.join(missing)}")
    return found


def run(args: argparse.Namespace) -> int:
    """Load the files, fit, and write the report (rank 0 only under torchrun)."""
    t0 = time.perf_counter()
    if args.resume is not None:
        restore_run_config(args)
    missing = [flag for flag in ("--mdp", "--demos") if getattr(args, flag[2:]) is None]
    if missing:
        raise CliError(f"the following arguments are required: {', '.join(missing)}")
    set_threads(args)
    with Session(args) as session:
        return _run(args, session, t0)


def _run(args: argparse.Namespace, session: Session, t0: float) -> int:
    from vrirl.checkpoint import CheckpointError
    from vrirl.equations import boltzmann_log_prob
    from vrirl.fit import fit_irl
    from vrirl.mdp import TabularMDP
    from vrirl.memory import plan_tabular_irl
    from vrirl.metrics import expected_value_difference, nll_per_step, pearson, spearman
    from vrirl.plots import learning_curve, reward_scatter
    from vrirl.vr import VRModel

    raw = _load_npz(args.mdp, ("successors", "probs", "features", "gamma"), "--mdp")
    try:
        mdp = TabularMDP(raw["successors"], raw["probs"], raw["features"], float(raw["gamma"]))
    except (ValueError, TypeError) as exc:
        raise CliError(f"--mdp {args.mdp}: {exc}") from None
    demos = _load_npz(args.demos, ("states", "actions"), "--demos")
    true_r = raw.get("true_reward")
    if true_r is not None and true_r.reshape(-1).shape[0] != mdp.n_states:
        raise CliError(f"--mdp {args.mdp}: true_reward has {true_r.size} values, S={mdp.n_states}")
    out = default_out(args)
    if session.main:
        check_writable(out)

    def plan_for(world_size: int, chunk_rows: int | None) -> Any:
        return plan_tabular_irl(
            mdp.n_states,
            mdp.n_actions,
            mdp.n_successors,
            mdp.n_features,
            args.hidden,
            n_rows=mdp.n_rows,
            n_pairs=int(np.asarray(demos["actions"]).size),
            world_size=world_size,
            chunk_rows=chunk_rows,
            batch_size=args.batch_size,
        )

    plan = memory_gate(args, plan_for, session.info.world_size, session.main)
    if session.main and args.resume is None:
        save_run_config(out, args)
    try:
        model = VRModel(
            mdp,
            hidden=args.hidden,
            activation=args.activation,
            device=session.device,
            seed=args.seed,
        )
    except ValueError as exc:
        raise CliError(str(exc)) from None
    kwargs: dict[str, Any] = {}
    if args.steps:
        kwargs["steps"] = args.steps
    if args.lr:
        kwargs["lr"] = args.lr
    eval_fn = None
    if true_r is not None:
        r_dev = __import__("torch").as_tensor(true_r, dtype=__import__("torch").float64)

        def eval_fn(m: VRModel) -> dict[str, Any]:
            return {"pearson": pearson(m.reward(), r_dev)}

    bar = Progress(args.steps or 3000, "fit irl", quiet=args.quiet)
    try:
        with bar:
            result = fit_irl(
                model,
                demos["states"],
                demos["actions"],
                beta=args.beta,
                motion=args.motion,
                batch_size=args.batch_size,
                holdout=args.holdout,
                eval_fn=eval_fn,
                eval_every=args.eval_every,
                seed=args.seed,
                callback=lambda row: bar.update_to(row["step"], loss=row["loss"]),
                checkpoint=out / "checkpoint.pt",
                checkpoint_every=args.checkpoint_every,
                resume=args.resume is not None,
                chunk_rows=args.chunk_rows,
                **kwargs,
            )
    except CheckpointError as exc:
        raise CliError(str(exc)) from None
    except ValueError as exc:
        raise CliError(f"--demos {args.demos}: {exc}") from None
    if not session.main:
        return 0
    import torch

    with torch.no_grad():
        q = model.q()
        r = model.reward()
        v = model.backup(q, dim=-1)
        logp = boltzmann_log_prob(q, args.beta).cpu()
    metrics: dict[str, Any] = {
        "nll": nll_per_step(logp, demos["states"], demos["actions"]),
        "steps": result.steps,
        "best_step": result.best_step,
        "fit_seconds": result.seconds,
        "seed": args.seed,
        "n_states": mdp.n_states,
        "n_actions": mdp.n_actions,
        "config": {
            k: (str(v) if isinstance(v, Path) else v)
            for k, v in vars(args).items()
            if k not in ("run", "given_options")
        },
        "memory_plan": plan,
        "world_size": session.info.world_size,
        "resumed": args.resume is not None,
    }
    figures = {
        "learning_curve": learning_curve(result.history, right="pearson" if eval_fn else None)
    }
    arrays: dict[str, Any] = {"r": r, "v": v, "q": q, "policy": logp.exp()}
    if true_r is not None:
        metrics["pearson"] = pearson(r, true_r)
        metrics["spearman"] = spearman(r, true_r)
        if mdp.is_full:
            metrics["evd"] = expected_value_difference(mdp, true_r, r.double().cpu())
        figures["reward_scatter"] = reward_scatter(true_r, r)
        arrays["true_r"] = true_r
    model.save(out / "model.pt")
    metrics["total_seconds"] = time.perf_counter() - t0
    write_report(out, metrics, arrays, figures, result.history)
    print_table(
        [
            (k, metrics[k])
            for k in ("nll", "pearson", "spearman", "evd", "steps", "fit_seconds")
            if k in metrics
        ]
        + [("report", str(out))],
        args.quiet,
    )
    return 0
