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
    add_common,
    check_writable,
    default_out,
    positive_float,
    print_table,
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
    p.add_argument("--mdp", type=Path, required=True, help="MDP .npz file")
    p.add_argument("--demos", type=Path, required=True, help="demonstrations .npz file")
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
    """Load the files, fit, and write the report."""
    from vrirl.fit import fit_irl
    from vrirl.mdp import TabularMDP
    from vrirl.metrics import expected_value_difference, nll_per_step, pearson, spearman
    from vrirl.plots import learning_curve, reward_scatter
    from vrirl.vr import VRModel

    t0 = time.perf_counter()
    set_threads(args)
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
    check_writable(out)
    try:
        model = VRModel(
            mdp, hidden=args.hidden, activation=args.activation, device=args.device, seed=args.seed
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
                **kwargs,
            )
    except ValueError as exc:
        raise CliError(f"--demos {args.demos}: {exc}") from None
    import torch

    with torch.no_grad():
        q = model.q()
        r = model.reward()
        v = model.backup(q, dim=-1)
        logp = torch.log_softmax(args.beta * q, -1).cpu()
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
            if k not in ("run",)
        },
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
