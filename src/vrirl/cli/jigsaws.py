"""``vrirl jigsaws``: synthetic data, the seed paper's evaluation, and scoring new trials.

- ``vrirl jigsaws synth --out DIR [--scale S] [--seed N]`` writes synthetic JIGSAWS data.
- ``vrirl jigsaws evaluate --root DIR --task NAME|all [--strict]`` runs the evaluation
  (``vrirl.experiments.jigsaws``) and writes ``metrics.json``, ``trials.csv``, PNG plots,
  ``summary.md`` and the expert models (``models/<task>``); ``--synthetic`` instead writes
  reduced synthetic data to a temporary folder and runs end to end in a few minutes.
  Each finished fold is saved under ``folds/``; ``--resume DIR`` continues a killed
  evaluation from them (``vrirl.experiments.fold_cache``).
- ``vrirl jigsaws score --model DIR --root DIR`` scores trials with a saved expert model;
  a model fit with ``--per-gesture`` (rewards per gesture) needs every scored trial's
  transcription, and names the file that is missing.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import io
import os
import tempfile
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from vrirl.cli.common import (
    Parser,
    Progress,
    Session,
    TensorBoard,
    add_common,
    add_logging,
    check_device,
    default_out,
    print_table,
    refuse_torchrun,
    set_threads,
)
from vrirl.cli.errors import CliError
from vrirl.cli.options import add_options, from_args, option_values, spelled
from vrirl.cli.report_dir import (
    check_writable,
    remove_previous_report,
    report_metrics,
    write_report,
)
from vrirl.cli.resume import (
    restore_run_config,
    run_config,
)
from vrirl.config import option, positive_float
from vrirl.config import path as path_arg
from vrirl.datasets.jigsaws import TASKS
from vrirl.experiments.jigsaws_config import JigsawsConfig
from vrirl.parallel import current
from vrirl.surgical.config import SAVED_BEFORE, SurgicalConfig

# The reduced problem of --synthetic: these SurgicalConfig fields, each used unless given
# (the full-size defaults are SurgicalConfig's), and the trial length multiplier.
_SYNTHETIC = {"n_actions": 64, "epochs": 8, "hidden": (32, 32), "batch_size": 64, "lr": 1e-2}
_SYNTHETIC_SCALE = 0.2
UNRATED_SHOWN = 10  # unrated trials given a line of the printed table each (all in scores.csv)


def _task(text: str) -> str:
    """A JIGSAWS task, or ``all``."""
    if text != "all" and text not in TASKS:
        raise ValueError(f"expected one of {', '.join(TASKS)} or 'all'")
    return text


@dataclass
class SynthCommand:
    """The flags of ``vrirl jigsaws synth`` besides the run flags."""

    scale: float = field(
        default=1.0,
        metadata=option("trial length multiplier: 1 gives ~1000-4000 frames", parse=positive_float),
    )


@dataclass
class EvaluateCommand:
    """The flags of ``vrirl jigsaws evaluate`` that choose its data, not its settings
    (``JigsawsConfig``, ``SurgicalConfig``)."""

    root: Path | None = field(
        default=None, metadata=option("JIGSAWS root (the folder holding the tasks)", parse=path_arg)
    )
    synthetic: bool = field(
        default=False,
        metadata=option(
            "generate reduced synthetic data in a temporary folder and use it (one torch "
            "thread unless --threads)"
        ),
    )
    task: str = field(
        default="all",
        metadata=option(
            f"one of {', '.join(TASKS)}, or all (every task whose folder --root holds)",
            parse=_task,
        ),
    )
    strict: bool = field(
        default=False,
        metadata=option("fail on the first irregular data file instead of skipping it"),
    )
    scale: float | None = field(
        default=None,
        metadata=option(
            f"--synthetic trial length multiplier (default {_SYNTHETIC_SCALE:g})",
            parse=positive_float,
        ),
    )
    resume: Path | None = field(
        default=None,
        metadata=option(
            "continue the evaluation whose --out was DIR from the folds it finished "
            "(DIR/folds), with its saved options (options given here must agree with them)",
            parse=path_arg,
            metavar="DIR",
        ),
    )


@dataclass
class ScoreCommand:
    """The flags of ``vrirl jigsaws score`` besides the run flags."""

    model: Path = field(metadata=option("saved model folder", parse=path_arg))
    root: Path = field(metadata=option("JIGSAWS root to score", parse=path_arg))
    task: str | None = field(
        default=None, metadata=option("task to score (default: the model's own)", parse=_task)
    )
    strict: bool = field(default=False, metadata=option("fail on irregular data files"))


_SOURCE = ("root", "synthetic")  # exactly one of them, in an exclusive group


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``jigsaws`` subcommand and its ``synth``, ``evaluate`` and ``score``."""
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
    add_options(s, SynthCommand)
    add_common(s, "jigsaws-synth")
    s.set_defaults(run=run_synth)

    e = jsub.add_parser(
        "evaluate",
        help="the evaluation by skill level",
        description="Leave-one-supertrial-out expert models, NLL by skill per "
        "epoch, skill classification, alarms, and correlations with GRS.",
    )
    # One of them is required, unless --resume brings the saved run's (run_evaluate).
    add_options(e.add_mutually_exclusive_group(), EvaluateCommand, only=_SOURCE)
    add_options(e, EvaluateCommand, skip=_SOURCE)
    model = e.add_argument_group(
        "model",
        f"The full-size problem's by default; --synthetic: {spelled(SurgicalConfig, _SYNTHETIC)}"
        " (a flag given wins over its preset).",
    )
    add_options(model, SurgicalConfig, unset=tuple(_SYNTHETIC))
    # --schemes keeps the default that scripts know, the word SuperTrialOut,UserOut.
    add_options(e, JigsawsConfig, as_typed=("schemes",))
    add_common(e, "jigsaws")
    add_logging(e)
    e.set_defaults(run=run_evaluate)

    c = jsub.add_parser(
        "score",
        help="score trials with a saved expert model",
        description="Score every trial under --root with a model written by "
        "'vrirl jigsaws evaluate' (its models/<task> folder, or models/).",
    )
    add_options(c, ScoreCommand)
    add_common(c, "jigsaws-score")
    c.set_defaults(run=run_score)


def _load(root: Path, tasks: Any, strict: bool, unrated: bool = False) -> Any:
    """Load JIGSAWS trials (``load_jigsaws``); user errors become ``CliError``; skip warnings
    are recorded."""
    from vrirl.datasets.jigsaws import JigsawsFormatError, JigsawsWarning, load_jigsaws

    if not root.is_dir():
        what = "not a directory" if root.exists() else "no such directory"
        raise CliError(f"--root {root}: {what}")
    try:
        with warnings.catch_warnings():
            # Skipped files are listed in the report; one warning per file would be noise.
            warnings.simplefilter("ignore", JigsawsWarning)
            return load_jigsaws(root, tasks=tasks, strict=strict, unrated=unrated)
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
        # Every digit (the shortest exact form): rounded scores tie, and a correlation
        # recomputed from the file then differs from the report's.
        return repr(float(v))
    return "" if v is None else v


def _progress(args: argparse.Namespace) -> tuple[Any, Any]:
    state: dict[str, Any] = {"bar": None}
    board = TensorBoard(getattr(args, "tensorboard", None), current().is_main)

    def progress(done: int, total: int, desc: str, **postfix: Any) -> None:
        if state["bar"] is None:
            state["bar"] = Progress(total, "jigsaws", quiet=args.quiet)
        bar = state["bar"]
        bar.bar.set_description_str(desc, refresh=False)
        bar.update_to(done, **postfix)
        board.log(postfix, prefix="jigsaws/", step=done)  # steps: epochs over all fits

    def close() -> None:
        if state["bar"] is not None:
            state["bar"].close()
        board.close()

    return progress, close


_WORKERS_PER_CPU = 4
"""The most ``--workers`` per CPU: more processes than that only wait for one another."""


def run_synth(args: argparse.Namespace) -> int:
    """Write synthetic JIGSAWS data under ``--out``."""
    from vrirl.datasets.synthetic import write_synthetic_jigsaws

    refuse_torchrun("jigsaws synth")
    out = default_out(args)
    check_writable(out)
    check_device(args)  # the generator is numpy's, but a device asked for must exist
    set_threads(args)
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


def _surgical_config(args: argparse.Namespace, device: str | None = None) -> SurgicalConfig:
    """The ``SurgicalConfig`` that the command line describes, on ``device`` (default
    ``--device``): its flags given, else ``--synthetic``'s reduced problem where it has a
    value, else the dataclass's defaults."""
    preset = _SYNTHETIC if args.synthetic else {}
    device = args.device if device is None else device
    try:
        return SurgicalConfig(
            **(preset | option_values(SurgicalConfig, args)), seed=args.seed, device=device
        )
    except ValueError as exc:
        raise CliError(str(exc)) from None


def run_evaluate(args: argparse.Namespace) -> int:
    """Run the JIGSAWS evaluation and write its report (rank 0 only under torchrun)."""
    t0 = time.perf_counter()
    if args.resume is not None:
        restore_run_config(args, state="folds", older=SAVED_BEFORE)
    if args.root is None and not args.synthetic:
        raise CliError("one of the arguments --root --synthetic is required")
    if args.synthetic and args.threads is None:
        # The reduced problem's tensors are too small to gain from intra-op threads, and on
        # a busy machine a thread pool waiting on a descheduled worker is many times slower.
        args.threads = 1
    set_threads(args)
    with Session(args) as session:
        # Every rank runs the whole evaluation (each fit is data-parallel over the ranks);
        # only rank 0 writes and prints, the others are quiet.
        return _run_evaluate(args, session, t0, session.fit_device(args))


def _run_evaluate(args: argparse.Namespace, session: Session, t0: float, device: str) -> int:
    from vrirl.experiments.jigsaws_summary import accuracy_text, gesture_folds_text, ordered_text

    main = session.main
    out = default_out(args)
    session.check_writable(out, resuming=args.resume is not None)
    _refuse_foreign_models(out)  # on every rank: they read the same folder
    cpus = os.cpu_count() or 1
    if args.workers > _WORKERS_PER_CPU * cpus:
        # Each is a process: tens of thousands would only queue (and spawn for minutes).
        raise CliError(
            f"argument --workers: expected at most {_WORKERS_PER_CPU * cpus} "
            f"({_WORKERS_PER_CPU} per CPU; this machine has {cpus}), got {args.workers}"
        )
    if args.scale is not None and not args.synthetic:
        raise CliError("--scale: only meaningful with --synthetic")
    try:
        cfg = from_args(JigsawsConfig, args, surgical=_surgical_config(args, device))
    except ValueError as exc:  # JigsawsConfig's own checks, named by the flag typed
        raise CliError(str(exc)) from None
    tasks = list(TASKS) if args.task == "all" else [args.task]
    missing: list[str] = []
    if args.task == "all" and not args.synthetic and args.root.is_dir():
        # The release comes as one archive per task: "all" is every task the root holds.
        missing = [t for t in tasks if not (args.root / t).is_dir()]
        tasks = [t for t in tasks if t not in missing]
        if not tasks:
            raise CliError(f"--root {args.root}: no task folder ({', '.join(TASKS)}) in it")
    if args.synthetic:
        from vrirl.datasets.synthetic import write_synthetic_jigsaws

        scale = args.scale if args.scale is not None else _SYNTHETIC_SCALE
        with tempfile.TemporaryDirectory(prefix="vrirl-jigsaws-") as tmp:
            try:
                dataset = write_synthetic_jigsaws(tmp, scale=scale, seed=args.seed, tasks=tasks)
            except ValueError as exc:  # the generator's own checks (scale), named by the flag
                raise CliError(str(exc)) from None
            source = {"synthetic": True, "scale": scale, "seed": args.seed}
            run = _evaluate(dataset, tasks, cfg, args, out, main)
    else:
        from vrirl.datasets.synthetic import synthetic_mark

        dataset = _load(args.root, tasks, args.strict)
        # A folder vrirl jigsaws synth wrote says so: its report must not read as real data.
        source = {"synthetic": False, "root": str(args.root)}
        source |= synthetic_mark(args.root) or {}
        run = _evaluate(dataset, tasks, cfg, args, out, main)
    run.metrics["source"] = source
    run.metrics["tasks_missing"] = missing
    run.metrics["total_seconds"] = time.perf_counter() - t0
    run.metrics["world_size"] = current().world_size
    if not main:
        return 0
    from vrirl.experiments.fold_cache import mark_finished

    _write_evaluation(out, run)
    mark_finished(out / "folds")  # a fresh run may replace them now (refuse_unfinished)
    rows: list[tuple[str, Any]] = []
    for task, s in run.metrics["summary"].items():
        # Supertrial-out: a held-out expert's own operator is in its model's training.
        nll = s["nll"]
        rows.append(
            (
                f"{task} NLL/frame E < I < N, supertrial-out (experts' operators seen)",
                ordered_text(nll, s["ordering_ok"]),
            )
        )
        if "nll_user_out" in s:
            rows.append(
                (
                    f"{task} NLL/frame E < I < N, user-out (no operator seen)",
                    ordered_text(s["nll_user_out"], s["ordering_ok_user_out"]),
                )
            )
        task_metrics = run.metrics["tasks"][task]
        for scheme in cfg.schemes:
            not_run = task_metrics.get("schemes_not_run", {}).get(scheme)
            if not_run:  # said here too, not in the report files alone
                rows.append((f"{task} skill accuracy {scheme}", f"n/a (not run: {not_run})"))
            if f"{scheme}_micro" in s:
                levels = task_metrics["classification"].get(scheme, {}).get("skill_levels")
                rows.append(
                    (
                        f"{task} skill accuracy {scheme} (micro/macro)",
                        accuracy_text(s[f"{scheme}_micro"], s[f"{scheme}_macro"], levels),
                    )
                )
            if f"{scheme}_gesture_micro" in s:
                why = s.get(f"{scheme}_gesture_not_run")
                rows.append(
                    (
                        f"{task} skill accuracy {scheme}, per-gesture features (micro/macro)",
                        f"n/a (not run: {why})"
                        if why
                        else accuracy_text(
                            s[f"{scheme}_gesture_micro"], s[f"{scheme}_gesture_macro"]
                        )
                        + gesture_folds_text(
                            s.get(f"{scheme}_gesture_folds_with_gesture_columns"),
                            s.get(f"{scheme}_gesture_folds"),
                        ),
                    )
                )
        experts = task_metrics.get("gestures", {}).get("by_skill", {}).get("E")
        if experts is not None:
            rows.append(
                (
                    f"{task} held-out experts' NLL/frame, per gesture vs single reward",
                    f"{experts['nll']:.3f} vs {experts['nll_single']:.3f}",
                )
            )
    if missing:
        rows.append(("tasks without a folder under --root (not run)", ", ".join(missing)))
    rows += [
        ("skipped files", len(run.metrics["skipped"])),
        ("kinematics files no meta file lists (not trials)", len(run.metrics["unlisted"])),
        ("transcription segments clipped to the last frame", len(run.metrics["clipped"])),
        ("seconds", run.metrics["total_seconds"]),
        ("report", str(out)),
    ]
    print_table(rows, args.quiet)
    return 0


def _evaluate(
    dataset: Any, tasks: list[str], cfg: Any, args: argparse.Namespace, out: Path, main: bool
) -> Any:
    from vrirl.experiments.fold_cache import FoldCache, FoldCacheError, fingerprint
    from vrirl.experiments.jigsaws import run_jigsaws

    loaded = {t.task for t in dataset.trials}
    missing = [t for t in tasks if t not in loaded]
    if missing:
        # The loader's reasons for the files it left out of those tasks (an empty meta
        # file, say), the first of them: without --strict they were warnings, hidden.
        why = [str(s) for s in dataset.skipped if any(t in Path(s.path).parts for t in missing)]
        because = f" (skipped: {why[0]}{', ...' if len(why) > 1 else ''})" if why else ""
        raise CliError(f"no usable trials for {', '.join(missing)} under {dataset.root}{because}")
    progress, close = _progress(args)
    folds = out / "folds"
    try:
        # Each finished fold is saved under --out/folds; --resume loads them (fold_cache).
        # The run's config.json is saved once the input is read and checked (run_config:
        # put back should the run fail before it starts its folds).
        fp = fingerprint([t for t in dataset.trials if t.task in tasks], tasks, cfg)
        saving = main and args.resume is None
        with run_config(out, args, save=saving, state="folds"):
            with FoldCache(folds, fp, resume=args.resume is not None).activate():
                return run_jigsaws(dataset, tasks, cfg, progress)
    except FoldCacheError as exc:
        given = f"--resume {args.resume}" if args.resume is not None else f"--out {out}"
        raise CliError(f"{given}: {exc}") from None
    except ValueError as exc:
        raise CliError(str(exc)) from None
    finally:
        close()


def _write_evaluation(out: Path, run: Any) -> None:
    from vrirl.datasets.jigsaws import FRAME_RATE
    from vrirl.experiments.jigsaws_html import FIGURES, render_report
    from vrirl.experiments.jigsaws_summary import summary_markdown
    from vrirl.plots import (
        alarm_figure,
        curves_figure,
        gestures_figure,
        grs_figure,
        rationality_figure,
    )
    from vrirl.report import (
        atomic_group,
        atomic_write,
        atomic_write_json,
        atomic_write_text,
        png_bytes,
    )

    images: dict[str, dict[str, bytes]] = {}
    written: set[str] = set()
    # One group: a write that fails (a full disk) leaves the whole previous report.
    with atomic_group():
        for task, r in run.tasks.items():
            r.model.meta = {**r.model.meta, "task": task}
            r.model.save(out / "models" / task)
            held = [row for row in r.rows if row.get("held_out", True)]  # as the metrics
            figures = {
                "curves": curves_figure(task, r.curves),
                "grs": grs_figure(task, held),
                "rationality": rationality_figure(task, held),
            }
            if r.alarm_trace is not None:
                figures["alarms"] = alarm_figure(task, r.alarm_trace, FRAME_RATE)
            if "gestures" in r.metrics:
                figures["gestures"] = gestures_figure(task, r.metrics["gestures"])
            pngs = {name: png_bytes(fig) for name, fig in figures.items()}
            for name, data in pngs.items():
                atomic_write(out / f"{name}_{task}.png", lambda fh, d=data: fh.write(d))
                written.add(f"{name}_{task}.png")
            # The page embeds the same PNGs: one file a reader can open anywhere.
            images[task] = {name: pngs[name] for name, _ in FIGURES if name in pngs}
        atomic_write_text(out / "trials.csv", _csv(run.rows))
        atomic_write_text(out / "summary.md", summary_markdown(run.metrics))
        atomic_write_text(out / "report.html", render_report(run.metrics, images))
        files = [*sorted(written), "trials.csv", "summary.md", "report.html"]
        # Last: its report is complete. An earlier report's files that this one did not
        # write (other tasks' figures; any subcommand's) go with the group.
        atomic_write_json(out / "metrics.json", report_metrics(run.metrics, files))
        remove_previous_report(out, files)
    _remove_stale_models(out, run.tasks)


def _model_file(path: Path) -> bool:
    """A file of a saved model's (``SurgicalModel.SAVED_FILES``: what ``save`` writes into
    an evaluation's ``models/<task>``), or the temporary of one (``vrirl.report``'s names)."""
    from vrirl.surgical import SurgicalModel

    name, ours = path.name, SurgicalModel.SAVED_FILES
    temporary = name.endswith(".tmp") and any(name.startswith(f".{f}.") for f in ours)
    return path.is_file() and (name in ours or temporary)


def _refuse_foreign_models(out: Path) -> None:
    """``CliError`` where ``out/models`` holds anything but an evaluation's saved models
    (``models/<task>/`` with a model's files): the run replaces a task's folder and removes
    those of the tasks it does not run, so a file of the user's there would be lost."""
    models = out / "models"
    if not models.exists():
        return
    foreign = None if models.is_dir() else models
    for entry in sorted(models.iterdir()) if foreign is None else ():
        if not (entry.is_dir() and entry.name in TASKS):
            foreign = entry
        else:
            foreign = next((p for p in sorted(entry.iterdir()) if not _model_file(p)), None)
        if foreign is not None:
            break
    if foreign is not None:
        from vrirl.surgical import SurgicalModel

        raise CliError(
            f"--out {out}: {foreign.relative_to(out)} is not a vrirl evaluation's saved model "
            f"(models/<task>/ holding {', '.join(SurgicalModel.SAVED_FILES)}), and this run "
            "replaces that folder; move it, or write to another folder"
        )


def _remove_stale_models(out: Path, tasks: Any) -> None:
    """Remove the saved models of the tasks an earlier evaluation in ``out`` ran and this
    one did not, once this report is complete: ``vrirl jigsaws score --model out`` then
    reads no other run's model. Only a model's own files go (``_refuse_foreign_models``
    refused any other before the run), and the folder once it is empty."""
    for task in TASKS:
        folder = out / "models" / task
        if task in tasks or not folder.is_dir():
            continue
        for path in folder.iterdir():
            if _model_file(path):
                path.unlink(missing_ok=True)
        with contextlib.suppress(OSError):  # not empty: a file that came since stays
            folder.rmdir()


def _model_dirs(path: Path) -> list[Path]:
    if (path / "pipeline.pt").is_file():
        return [path]
    for base in (path / "models", path):
        found = sorted(p.parent for p in base.glob("*/pipeline.pt"))
        if found:
            return found
    raise CliError(f"--model {path}: no saved surgical model (pipeline.pt) found")


def _require_transcriptions(root: Path, trials: Any) -> None:
    """A model with rewards per gesture scores a trial by its gestures: a trial without a
    usable transcription is an error naming the file."""
    for t in trials:
        if t.n_frames >= 2 and not t.transcribed:
            path = root / t.task / "transcriptions" / f"{t.name}.txt"
            raise CliError(
                f"{path}: missing or unreadable; the model rewards per gesture (--per-gesture) "
                "and needs each scored trial's transcription"
            )


def run_score(args: argparse.Namespace) -> int:
    """Score every trial under ``--root`` with saved expert models (rank 0 writes)."""
    t0 = time.perf_counter()
    set_threads(args)
    with Session(args) as session:
        # Scoring has no fit to share out: every rank scores (the same) trials, and only
        # rank 0 writes and prints, so the command behaves the same under torchrun.
        return _run_score(args, session, t0, session.fit_device(args))


def _run_score(args: argparse.Namespace, session: Session, t0: float, device: str) -> int:
    from vrirl.experiments.jigsaws import score_trials
    from vrirl.surgical import SurgicalModel

    if not args.model.exists():
        raise CliError(f"--model {args.model}: no such file or directory")
    main = session.main
    out = default_out(args)
    session.check_writable(out)
    models = []
    for d in _model_dirs(args.model):
        try:
            model = SurgicalModel.load(d, device=device)
        except ValueError as exc:
            raise CliError(str(exc)) from None
        task = model.meta.get("task")
        if task is not None and task not in TASKS:
            # Named by the file: the loader's "task: expected one of" reads like --task.
            raise CliError(
                f"{d / 'pipeline.pt'}: meta.task: expected one of {', '.join(TASKS)}, got {task!r}"
            )
        models.append(model)
    if args.task not in (None, "all"):
        models = [m for m in models if m.meta.get("task") in (args.task, None)]
        if not models:
            raise CliError(f"--task {args.task}: no saved model for this task in {args.model}")
    rows: list[dict[str, Any]] = []
    metrics: dict[str, Any] = {"tasks": {}, "model": str(args.model), "root": str(args.root)}
    skipped: list[dict[str, Any]] = []
    unlisted: list[str] = []
    clipped: list[dict[str, Any]] = []
    for model in models:
        task = args.task if args.task not in (None, "all") else model.meta.get("task")
        if task is None:
            raise CliError(f"--model {args.model}: the model does not name its task; pass --task")
        # New recordings have no rating: each is scored, without a part in the means.
        dataset = _load(args.root, task, args.strict, unrated=True)
        if model.config.per_gesture:
            _require_transcriptions(args.root, dataset.by_task(task))
        skipped += [s.as_dict() for s in dataset.skipped]
        unlisted += [str(path) for path in dataset.unlisted]
        clipped += [c.as_dict() for c in dataset.clipped]
        trial_rows, summary = score_trials(model, dataset.by_task(task))
        skipped += summary["skipped"]  # the trials with no action, beside the files
        rows += trial_rows
        metrics["tasks"][task] = summary
    metrics["skipped"] = skipped
    metrics["unlisted"] = unlisted
    metrics["clipped"] = clipped
    metrics["seconds"] = time.perf_counter() - t0
    if not main:
        return 0
    # One report like every subcommand's: scores.csv listed in report_files, and the
    # folder's previous report's other files removed with the group.
    write_report(out, metrics, texts={"scores.csv": _csv(rows)})
    table: list[tuple[str, Any]] = []
    for task, s in metrics["tasks"].items():
        for skill, e in s["by_skill"].items():
            table.append(
                (f"{task} {skill} NLL/frame (gain)", f"{e['nll']:.3f} ({e['nll_gain']:+.3f})")
            )
        # The scale these read on: the same model's scores of the evaluation's trials it
        # was not fit on (a model's NLL is in units of its own action vocabulary).
        for skill, e in (s.get("reference_by_skill") or {}).items():
            table.append(
                (
                    f"{task} {skill} NLL/frame (gain), the model's evaluation trials",
                    f"{e['nll']:.3f} ({e['nll_gain']:+.3f})",
                )
            )
    in_training = sum(len(s["in_training"]) for s in metrics["tasks"].values())
    unrated = [r for r in rows if r["skill"] is None]
    for r in unrated[:UNRATED_SHOWN]:
        table.append((f"{r['trial']} NLL/frame (gain)", f"{r['nll']:.3f} ({r['nll_gain']:+.3f})"))
    table += [("trials", len(rows))]
    short = sum(len(s["skipped"]) for s in metrics["tasks"].values())
    if short:
        table += [("not scored (fewer than 2 frames: no action)", short)]
    if unrated:
        table += [("of which unrated (no meta entry; not in the means)", len(unrated))]
    if in_training:
        table += [("of which the model's own (not in the means)", in_training)]
    files = len(metrics["skipped"]) - short  # the files left out, beside the short trials
    if files:
        table += [("skipped files (metrics.json names them)", files)]
    if clipped:
        table += [("transcription segments clipped to the last frame", len(clipped))]
    table += [("report", str(out))]
    print_table(table, args.quiet)
    return 0
