"""``vrirl jigsaws``: synthetic data, the seed paper's evaluation, and scoring new trials.

- ``vrirl jigsaws synth --out DIR [--scale S] [--seed N]`` writes synthetic JIGSAWS data.
- ``vrirl jigsaws evaluate --root DIR --task NAME|all [--strict]`` runs the evaluation
  (``vrirl.experiments.jigsaws``) and writes ``metrics.json``, ``trials.csv``, PNG plots,
  ``summary.md`` and the expert models (``models/<task>``); ``--synthetic`` instead writes
  reduced synthetic data to a temporary folder and runs end to end in a few minutes.
- ``vrirl jigsaws score --model DIR --root DIR`` scores trials with a saved expert model.
"""

from __future__ import annotations

import argparse
import csv
import io
import tempfile
import time
import warnings
from pathlib import Path
from typing import Any

from vrirl.cli.common import (
    CliError,
    Progress,
    Session,
    add_common,
    check_writable,
    default_out,
    fraction,
    int_tuple,
    positive_float,
    positive_int,
    print_table,
    set_threads,
)
from vrirl.datasets.jigsaws import TASKS

# The full-size defaults, and the reduced ones of --synthetic (each used unless given).
_DEFAULTS = {"n_actions": 256, "epochs": 20, "hidden": (64, 64), "batch_size": 128, "lr": 3e-3}
_SYNTHETIC = {
    "n_actions": 64,
    "epochs": 15,
    "hidden": (32, 32),
    "batch_size": 64,
    "lr": 1e-2,
    "scale": 0.2,
}


def _task_choice(text: str) -> str:
    if text != "all" and text not in TASKS:
        raise argparse.ArgumentTypeError(
            f"expected one of {', '.join(TASKS)} or 'all', got {text!r}"
        )
    return text


def _fields(text: str) -> tuple[str, ...]:
    return tuple(t for t in text.replace(" ", "").split(",") if t)


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``jigsaws`` subcommand and its ``synth``, ``evaluate`` and ``score``."""
    from vrirl.cli.common import Parser

    p = sub.add_parser(
        "jigsaws",
        help="surgical skill from JIGSAWS kinematics (the paper's Figures 7-9 and beyond)",
        description="Model-based IRL on JIGSAWS kinematics: synthetic data, the evaluation "
        "by skill level, and scoring new trials with a saved expert model.",
    )
    jsub = p.add_subparsers(dest="jigsaws_command", metavar="SUBCOMMAND", parser_class=Parser)
    jsub.required = True

    s = jsub.add_parser(
        "synth",
        help="write synthetic JIGSAWS data",
        description="Write synthetic trials (known reward) in the JIGSAWS layout.",
    )
    s.add_argument(
        "--scale",
        type=positive_float,
        default=1.0,
        help="trial length multiplier: 1 gives ~1000-4000 frames (default 1)",
    )
    add_common(s, "jigsaws-synth")
    s.set_defaults(run=run_synth)

    e = jsub.add_parser(
        "evaluate",
        help="the evaluation by skill level",
        description="Leave-one-supertrial-out expert models, NLL by skill per "
        "epoch, skill classification, alarms, and correlations with GRS.",
    )
    src = e.add_mutually_exclusive_group(required=True)
    src.add_argument("--root", type=Path, help="JIGSAWS root (the folder holding the tasks)")
    src.add_argument(
        "--synthetic",
        action="store_true",
        help="generate reduced synthetic data in a temporary folder and use it (one torch "
        "thread unless --threads)",
    )
    e.add_argument(
        "--task",
        type=_task_choice,
        default="all",
        help=f"one of {', '.join(TASKS)}, or all (default all)",
    )
    e.add_argument(
        "--strict",
        action="store_true",
        help="fail on the first irregular data file instead of skipping it",
    )
    e.add_argument(
        "--scale",
        type=positive_float,
        default=None,
        help=f"--synthetic trial length multiplier (default {_SYNTHETIC['scale']})",
    )
    _add_model_args(e)
    e.add_argument(
        "--schemes",
        default="SuperTrialOut,UserOut",
        help="classifier cross-validation: SuperTrialOut, UserOut or both "
        "(default both; UserOut adds one fit per expert)",
    )
    e.add_argument(
        "--eval-every-epochs",
        type=positive_int,
        default=1,
        help="epochs between learning-curve points (default 1)",
    )
    add_common(e, "jigsaws")
    e.set_defaults(run=run_evaluate)

    c = jsub.add_parser(
        "score",
        help="score trials with a saved expert model",
        description="Score every trial under --root with a model written by "
        "'vrirl jigsaws evaluate' (its models/<task> folder, or models/).",
    )
    c.add_argument("--model", type=Path, required=True, help="saved model folder")
    c.add_argument("--root", type=Path, required=True, help="JIGSAWS root to score")
    c.add_argument(
        "--task", type=_task_choice, default=None, help="task to score (default: the model's own)"
    )
    c.add_argument("--strict", action="store_true", help="fail on irregular data files")
    add_common(c, "jigsaws-score")
    c.set_defaults(run=run_score)


def _add_model_args(p: argparse.ArgumentParser) -> None:
    d = _DEFAULTS
    p.add_argument(
        "--n-actions",
        type=positive_int,
        default=None,
        help=f"acceleration clusters (the paper: 10000; default {d['n_actions']}, "
        f"{_SYNTHETIC['n_actions']} with --synthetic)",
    )
    p.add_argument(
        "--epochs",
        type=positive_int,
        default=None,
        help=f"training epochs (default {d['epochs']}, {_SYNTHETIC['epochs']} with --synthetic)",
    )
    p.add_argument(
        "--hidden",
        type=int_tuple,
        default=None,
        help="hidden widths of f, comma-separated (default 64,64; 32,32 with --synthetic)",
    )
    p.add_argument(
        "--activation",
        choices=("tanh", "relu", "elu", "gelu", "silu"),
        default="tanh",
        help="hidden nonlinearity (default tanh)",
    )
    p.add_argument(
        "--batch-size",
        type=positive_int,
        default=None,
        help=f"frames per update (default {d['batch_size']}, "
        f"{_SYNTHETIC['batch_size']} with --synthetic)",
    )
    p.add_argument(
        "--lr",
        type=positive_float,
        default=None,
        help=f"Adam learning rate (default {d['lr']:g}, {_SYNTHETIC['lr']:g} with --synthetic)",
    )
    p.add_argument(
        "--beta",
        type=positive_float,
        default=1.0,
        help="inverse temperature b of the Boltzmann model (default 1)",
    )
    p.add_argument("--gamma", type=fraction, default=0.9, help="discount (default 0.9)")
    p.add_argument(
        "--holdout",
        type=fraction,
        default=0.0,
        help="fraction of training trials for early stopping (default 0)",
    )
    p.add_argument(
        "--fields",
        type=_fields,
        default=("pos", "rot", "vel", "ang_vel", "gripper"),
        help="state fields per slave arm (default pos,rot,vel,ang_vel,gripper: 38 numbers)",
    )
    p.add_argument(
        "--max-memory-mb",
        type=positive_float,
        default=1024.0,
        help="memory bound of one update in MiB (default 1024)",
    )
    p.add_argument(
        "--alarm-quantile",
        type=fraction,
        default=0.01,
        help="alarm below this quantile of the experts' log-likelihood (default 0.01)",
    )


def _load(root: Path, tasks: Any, strict: bool) -> Any:
    """Load JIGSAWS trials; user errors become ``CliError``; skip warnings are recorded."""
    from vrirl.datasets.jigsaws import JigsawsFormatError, JigsawsWarning, load_jigsaws

    if not root.is_dir():
        raise CliError(f"--root {root}: no such directory")
    try:
        with warnings.catch_warnings():
            # Skipped files are listed in the report; one warning per file would be noise.
            warnings.simplefilter("ignore", JigsawsWarning)
            return load_jigsaws(root, tasks=tasks, strict=strict)
    except (FileNotFoundError, JigsawsFormatError, ValueError) as exc:
        raise CliError(str(exc)) from None


def _csv(rows: list[dict[str, Any]]) -> str:
    keys: list[str] = []
    for r in rows:
        keys.extend(k for k in r if k not in keys)
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=keys, lineterminator="\n")
    writer.writeheader()
    for r in rows:
        writer.writerow({k: _fmt(r.get(k)) for k in keys})
    return buf.getvalue()


def _fmt(v: Any) -> Any:
    if isinstance(v, float):
        return f"{v:.6g}"
    return "" if v is None else v


def _progress(args: argparse.Namespace) -> tuple[Any, Any]:
    state: dict[str, Any] = {"bar": None}

    def progress(done: int, total: int, desc: str, **postfix: Any) -> None:
        if state["bar"] is None:
            state["bar"] = Progress(total, "jigsaws", quiet=args.quiet)
        bar = state["bar"]
        bar.bar.set_description_str(desc, refresh=False)
        bar.update_to(done, **postfix)

    def close() -> None:
        if state["bar"] is not None:
            state["bar"].close()

    return progress, close


def run_synth(args: argparse.Namespace) -> int:
    """Write synthetic JIGSAWS data under ``--out``."""
    from vrirl.datasets.synthetic import write_synthetic_jigsaws

    out = default_out(args)
    check_writable(out)
    t0 = time.perf_counter()
    try:
        ds = write_synthetic_jigsaws(out, scale=args.scale, seed=args.seed)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    print_table(
        [
            ("trials", len(ds)),
            ("frames", sum(t.n_frames for t in ds)),
            ("seconds", time.perf_counter() - t0),
            ("root", str(out)),
        ],
        args.quiet,
    )
    return 0


def _surgical_config(args: argparse.Namespace) -> Any:
    from vrirl.surgical import SurgicalConfig

    preset = _SYNTHETIC if args.synthetic else _DEFAULTS

    def pick(name: str) -> Any:
        value = getattr(args, name)
        return preset[name] if value is None else value

    try:
        return SurgicalConfig(
            fields=args.fields,
            n_actions=pick("n_actions"),
            gamma=args.gamma,
            beta=args.beta,
            hidden=pick("hidden"),
            activation=args.activation,
            epochs=pick("epochs"),
            batch_size=pick("batch_size"),
            lr=pick("lr"),
            holdout=args.holdout,
            max_memory_mb=args.max_memory_mb,
            alarm_quantile=args.alarm_quantile,
            seed=args.seed,
            device=args.device,
        )
    except ValueError as exc:
        raise CliError(str(exc)) from None


def run_evaluate(args: argparse.Namespace) -> int:
    """Run the JIGSAWS evaluation and write its report (rank 0 only under torchrun)."""
    t0 = time.perf_counter()
    if args.synthetic and args.threads is None:
        # The reduced problem's tensors are too small to gain from intra-op threads, and on
        # a busy machine a thread pool waiting on a descheduled worker is many times slower.
        args.threads = 1
    set_threads(args)
    with Session(args) as session:
        # Every rank runs the whole evaluation (each fit is data-parallel over the ranks);
        # only rank 0 writes and prints, the others are quiet.
        if session.info.active:  # each rank on its own GPU ("auto" stays as given on one)
            args.device = session.device
        return _run_evaluate(args, session.main, t0)


def _run_evaluate(args: argparse.Namespace, main: bool, t0: float) -> int:
    from vrirl.distributed import current
    from vrirl.experiments.jigsaws import JigsawsConfig

    out = default_out(args)
    if main:
        check_writable(out)
    schemes = tuple(s for s in args.schemes.replace(" ", "").split(",") if s)
    for s in schemes:
        if s not in ("SuperTrialOut", "UserOut"):
            raise CliError(f"--schemes: expected SuperTrialOut and/or UserOut, got {s!r}")
    if args.scale is not None and not args.synthetic:
        raise CliError("--scale: only meaningful with --synthetic")
    cfg = JigsawsConfig(
        surgical=_surgical_config(args), schemes=schemes, eval_every_epochs=args.eval_every_epochs
    )
    tasks = list(TASKS) if args.task == "all" else [args.task]
    if args.synthetic:
        from vrirl.datasets.synthetic import write_synthetic_jigsaws

        scale = args.scale if args.scale is not None else _SYNTHETIC["scale"]
        with tempfile.TemporaryDirectory(prefix="vrirl-jigsaws-") as tmp:
            dataset = write_synthetic_jigsaws(tmp, scale=scale, seed=args.seed, tasks=tasks)
            source = {"synthetic": True, "scale": scale, "seed": args.seed}
            run = _evaluate(dataset, tasks, cfg, args)
    else:
        dataset = _load(args.root, tasks, args.strict)
        source = {"synthetic": False, "root": str(args.root)}
        run = _evaluate(dataset, tasks, cfg, args)
    run.metrics["source"] = source
    run.metrics["total_seconds"] = time.perf_counter() - t0
    run.metrics["world_size"] = current().world_size
    if not main:
        return 0
    _write_evaluation(out, run)
    rows: list[tuple[str, Any]] = []
    for task, s in run.metrics["summary"].items():
        nll = s["nll"]
        rows.append(
            (
                f"{task} NLL/frame E < I < N",
                f"{nll['E']:.3f} < {nll['I']:.3f} < {nll['N']:.3f}: {s['ordering_ok']}",
            )
        )
        for scheme in cfg.schemes:
            if f"{scheme}_micro" in s:
                rows.append(
                    (
                        f"{task} skill accuracy {scheme} (micro/macro)",
                        f"{s[f'{scheme}_micro']:.3f} / {s[f'{scheme}_macro']:.3f}",
                    )
                )
    rows += [
        ("skipped files", len(run.metrics["skipped"])),
        ("seconds", run.metrics["total_seconds"]),
        ("report", str(out)),
    ]
    print_table(rows, args.quiet)
    return 0


def _evaluate(dataset: Any, tasks: list[str], cfg: Any, args: argparse.Namespace) -> Any:
    from vrirl.experiments.jigsaws import run_jigsaws

    loaded = {t.task for t in dataset.trials}
    missing = [t for t in tasks if t not in loaded]
    if missing:
        raise CliError(f"no usable trials for {', '.join(missing)} under {dataset.root}")
    progress, close = _progress(args)
    try:
        return run_jigsaws(dataset, tasks, cfg, progress)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    finally:
        close()


def _write_evaluation(out: Path, run: Any) -> None:
    from vrirl.datasets.jigsaws import FRAME_RATE
    from vrirl.plots import alarm_figure, curves_figure, grs_figure
    from vrirl.report import atomic_savefig, atomic_write_json, atomic_write_text

    for task, r in run.tasks.items():
        r.model.meta = {"task": task}
        r.model.save(out / "models" / task)
        atomic_savefig(out / f"curves_{task}.png", curves_figure(task, r.curves))
        atomic_savefig(out / f"grs_{task}.png", grs_figure(task, r.rows))
        if r.alarm_trace is not None:
            fig = alarm_figure(task, r.alarm_trace, FRAME_RATE)
            atomic_savefig(out / f"alarms_{task}.png", fig)
    atomic_write_text(out / "trials.csv", _csv(run.rows))
    atomic_write_text(out / "summary.md", _summary_md(run.metrics))
    atomic_write_json(out / "metrics.json", run.metrics)  # last: a report with it is complete


def _summary_md(m: dict[str, Any]) -> str:
    lines = ["# JIGSAWS evaluation", ""]
    for task, tm in m["tasks"].items():
        lines += [
            f"## {task}",
            "",
            "| skill | trials | NLL/frame | baseline NLL | gain | top-1 | alarms/min |",
            "|---|---|---|---|---|---|---|",
        ]
        for skill, e in tm["by_skill"].items():
            lines.append(
                f"| {skill} | {e['trials']} | {e['nll']:.3f} | {e['baseline_nll']:.3f} "
                f"| {e['nll_gain']:.3f} | {e.get('top1', float('nan')):.3f} | "
                f"{e['alarms_per_min']:.1f} |"
            )
        lines += [
            "",
            f"Ordering E < I < N: {tm['ordering']['expert_lt_intermediate_lt_novice']}",
            "",
        ]
        for scheme, c in tm["classification"].items():
            lines.append(
                f"- skill classification {scheme}: micro {c['micro_accuracy']:.3f}, "
                f"macro {c['macro_accuracy']:.3f}"
            )
        for name, c in tm["spearman"].items():
            lines.append(f"- Spearman {name}: GRS {_num(c['grs'])}, skill {_num(c['skill'])}")
        lines.append("")
    lines += ["## Published kinematics-only skill classification", ""]
    for p in m["published_skill_accuracy"]:
        lines.append(f"- {p['method']}: {p['accuracy']} ({p['note']})")
    if m["skipped"]:
        lines += ["", "## Skipped data files", ""]
        lines += [
            f"- {s['path']}{'' if s.get('line') is None else ' line ' + str(s['line'])}: "
            f"{s['reason']}"
            for s in m["skipped"]
        ]
    return "\n".join(lines) + "\n"


def _num(v: Any) -> str:
    return "n/a" if v is None or v != v else f"{v:.3f}"


def _model_dirs(path: Path) -> list[Path]:
    if (path / "pipeline.pt").is_file():
        return [path]
    for base in (path / "models", path):
        found = sorted(p.parent for p in base.glob("*/pipeline.pt"))
        if found:
            return found
    raise CliError(f"--model {path}: no saved surgical model (pipeline.pt) found")


def run_score(args: argparse.Namespace) -> int:
    """Score every trial under ``--root`` with saved expert models (rank 0 writes)."""
    t0 = time.perf_counter()
    set_threads(args)
    with Session(args) as session:
        # Scoring has no fit to share out: every rank scores (the same) trials, and only
        # rank 0 writes and prints, so the command behaves the same under torchrun.
        if session.info.active:
            args.device = session.device
        return _run_score(args, session.main, t0)


def _run_score(args: argparse.Namespace, main: bool, t0: float) -> int:
    from vrirl.experiments.jigsaws import score_trials
    from vrirl.report import atomic_write_json, atomic_write_text
    from vrirl.surgical import SurgicalModel

    if not args.model.exists():
        raise CliError(f"--model {args.model}: no such file or directory")
    out = default_out(args)
    if main:
        check_writable(out)
    models = []
    for d in _model_dirs(args.model):
        try:
            models.append(SurgicalModel.load(d, device=args.device))
        except ValueError as exc:
            raise CliError(str(exc)) from None
    if args.task not in (None, "all"):
        models = [m for m in models if m.meta.get("task") in (args.task, None)]
        if not models:
            raise CliError(f"--task {args.task}: no saved model for this task in {args.model}")
    rows: list[dict[str, Any]] = []
    metrics: dict[str, Any] = {"tasks": {}, "model": str(args.model), "root": str(args.root)}
    skipped: list[dict[str, Any]] = []
    for model in models:
        task = args.task if args.task not in (None, "all") else model.meta.get("task")
        if task is None:
            raise CliError(f"--model {args.model}: the model does not name its task; pass --task")
        dataset = _load(args.root, task, args.strict)
        skipped += [
            {"path": str(s.path), "line": s.line, "reason": s.reason} for s in dataset.skipped
        ]
        trial_rows, summary = score_trials(model, dataset.by_task(task))
        rows += trial_rows
        metrics["tasks"][task] = summary
    metrics["skipped"] = skipped
    metrics["seconds"] = time.perf_counter() - t0
    if not main:
        return 0
    atomic_write_text(out / "scores.csv", _csv(rows))
    atomic_write_json(out / "metrics.json", metrics)
    table: list[tuple[str, Any]] = []
    for task, s in metrics["tasks"].items():
        for skill, e in s["by_skill"].items():
            table.append(
                (f"{task} {skill} NLL/frame (gain)", f"{e['nll']:.3f} ({e['nll_gain']:+.3f})")
            )
    table += [("trials", len(rows)), ("report", str(out))]
    print_table(table, args.quiet)
    return 0
