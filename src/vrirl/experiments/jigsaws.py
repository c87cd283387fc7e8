"""The seed paper's JIGSAWS evaluation (its Figures 7-9), and three analyses beyond it.

Per task: acceleration clusters from every trial (unlabelled), then an expert model
(``vrirl.surgical.SurgicalModel``) per leave-one-supertrial-out fold, trained on the expert
trials outside the fold. A fold's model scores its held-out expert trials and every other
operator's trial of the same supertrial, so each trial is scored by exactly one model that
never saw that supertrial; learning curves of NLL per frame by skill level are recorded
per epoch. A model on all experts is kept (saved by the CLI) and scores non-experts whose
supertrial has no expert fold.

Beyond the paper:

- skill classification (N / I / E) from each trial's out-of-fold scores, cross-validated
  leave-one-supertrial-out and leave-one-user-out (for the latter, expert trials are
  re-scored by models trained without their user);
- per-frame alarms where ``log P(a|x)`` falls below a low quantile of the expert training
  frames, as alarms per minute;
- Spearman correlations of the scores with GRS and with the skill level.
"""

from __future__ import annotations

import importlib
import itertools
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
from sklearn.linear_model import LogisticRegression
from sklearn.pipeline import make_pipeline
from sklearn.preprocessing import StandardScaler

from vrirl.config import option, positive_int
from vrirl.datasets.jigsaws import SKILLS, JigsawsDataset, SkippedFile, Trial
from vrirl.metrics import spearman
from vrirl.surgical import (
    ActionSpace,
    SurgicalConfig,
    SurgicalModel,
    TrialScore,
    fit_action_space,
    trial_accelerations,
)
from vrirl.surgical.config import name_tuple

__all__ = [
    "CLASSIFIER_FEATURES",
    "PUBLISHED_SKILL_ACCURACY",
    "JigsawsConfig",
    "JigsawsRun",
    "TaskRun",
    "classify_skill",
    "run_jigsaws",
    "run_task",
    "score_trials",
]

SKILL_LEVEL = {"N": 0, "I": 1, "E": 2}

# Per-trial scores the skill classifier reads.
CLASSIFIER_FEATURES = ("nll", "baseline_nll", "nll_gain", "rank_pct", "alarms_per_min")

# Published skill-classification accuracies from kinematics only, for comparison.
PUBLISHED_SKILL_ACCURACY = [
    {"method": "Fard et al. 2016", "accuracy": "70-85%", "note": "kinematic features"},
    {"method": "Wang & Fey 2018", "accuracy": "87-94%", "note": "deep CNN on kinematics"},
    {"method": "Fawaz et al. 2018", "accuracy": "up to 100%", "note": "FCN on kinematics"},
]

Progress = Callable[..., None]


@dataclass
class JigsawsConfig:
    """Settings of the evaluation; ``surgical`` holds the model's own (``vrirl jigsaws
    evaluate`` offers the fields of both that carry an ``option`` as flags)."""

    surgical: SurgicalConfig = field(default_factory=SurgicalConfig)
    """State, actions, network and optimiser (see ``SurgicalConfig``)."""
    schemes: tuple[str, ...] = field(
        default=("SuperTrialOut", "UserOut"),
        metadata=option(
            "classifier cross-validation: SuperTrialOut, UserOut or both "
            "(default both; UserOut adds one fit per expert)",
            parse=name_tuple,
        ),
    )
    eval_every_epochs: int = field(
        default=1, metadata=option("epochs between learning-curve points", parse=positive_int)
    )
    ks: tuple[int, ...] = (1, 10, 100)
    """Top-k hit rates to report (k below the number of actions)."""


@dataclass
class TaskRun:
    """One task's results: JSON-ready ``metrics``, per-trial ``rows``, curves and models."""

    task: str
    metrics: dict[str, Any]
    rows: list[dict[str, Any]]
    curves: dict[str, Any]
    alarm_trace: dict[str, Any] | None
    model: SurgicalModel
    skipped: list[dict[str, Any]]


@dataclass
class JigsawsRun:
    """All tasks: ``metrics`` (JSON-ready), per-trial ``rows`` and each task's ``TaskRun``."""

    metrics: dict[str, Any]
    rows: list[dict[str, Any]]
    tasks: dict[str, TaskRun]


def _mean(values: Sequence[float]) -> float:
    vals = [v for v in values if v is not None and math.isfinite(v)]
    return float(np.mean(vals)) if vals else float("nan")


def _eval_fn(trials: Sequence[Trial]) -> Callable[[SurgicalModel], dict[str, Any]]:
    """Mean NLL per frame of each skill group's trials (a trial weighs one)."""

    def fn(model: SurgicalModel) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for skill in SKILLS:
            group = [t for t in trials if t.skill == skill]
            if group:
                out[f"nll_{skill}"] = _mean([model.score(t).summary["nll"] for t in group])
        return out

    return fn


def _fits_per_task(trials: Sequence[Trial], cfg: JigsawsConfig) -> int:
    experts = [t for t in trials if t.skill == "E"]
    n = len({t.trial for t in experts}) + 1
    if "UserOut" in cfg.schemes and len({t.subject for t in experts}) > 1:
        n += len({t.subject for t in experts})
    return n


def _row(trial: Trial, fold: str, scores: TrialScore) -> dict[str, Any]:
    row: dict[str, Any] = {
        "task": trial.task,
        "trial": trial.name,
        "subject": trial.subject,
        "supertrial": trial.trial,
        "skill": trial.skill,
        "grs": trial.grs,
        "n_frames": trial.n_frames,
        "fold": fold,
    }
    row.update(scores.summary)
    return row


def run_task(
    task: str,
    trials: Sequence[Trial],
    cfg: JigsawsConfig,
    progress: Progress | None = None,
    done: int = 0,
    total: int = 0,
) -> TaskRun:
    """Evaluate one task (see the module docstring); ``progress(done, total, desc, **kw)``."""
    scfg = cfg.surgical
    skipped = [
        {"path": t.name, "reason": "fewer than 2 frames (no action)"}
        for t in trials
        if t.n_frames < 2
    ]
    trials = [t for t in trials if t.n_frames >= 2]
    experts = [t for t in trials if t.skill == "E"]
    if not experts:
        raise ValueError(f"{task}: no expert trials to learn from")
    epochs = scfg.epochs
    step = {"done": done}

    def report(desc: str, **kw: Any) -> None:
        if progress is not None:
            progress(step["done"], total, desc, **kw)

    report(f"{task}: clustering actions")
    t0 = time.perf_counter()
    space = fit_action_space(
        [trial_accelerations(t, scfg.spec) for t in trials],
        scfg.n_actions,
        seed=scfg.seed,
        batch_size=scfg.kmeans_batch,
    )
    kmeans_s = time.perf_counter() - t0

    def fit(
        train: Sequence[Trial], desc: str, evals: Sequence[Trial] = ()
    ) -> tuple[SurgicalModel, list[dict[str, Any]]]:
        model = SurgicalModel.build(scfg, train, space)
        base = step["done"]

        def callback(row: dict[str, Any]) -> None:
            step["done"] = base + min(round(row["epoch"]), epochs)
            report(desc, loss=row["loss"])

        result = model.fit(
            train,
            eval_fn=_eval_fn(evals) if evals else None,
            callback=callback,
            eval_every_epochs=cfg.eval_every_epochs,
        )
        step["done"] = base + epochs
        return model, result.history

    # Leave-one-supertrial-out expert models: the paper's evaluation and the learning curves.
    loso: dict[str, dict[str, Any]] = {}
    scores: dict[str, TrialScore] = {}
    histories: list[list[dict[str, Any]]] = []
    supertrials = sorted({t.trial for t in experts})
    for k in supertrials:
        train = [t for t in experts if t.trial != k]
        evals = [t for t in trials if t.trial == k]
        if not train:
            continue
        model, history = fit(train, f"{task}: supertrial {k} out", evals)
        histories.append(history)
        for t in evals:
            s = model.score(t, cfg.ks)
            scores[t.name] = s
            loso[t.name] = _row(t, f"{k}_Out", s)
    final, _ = fit(experts, f"{task}: all experts")
    for t in trials:
        if t.name not in loso:  # no expert fold for this supertrial (or a single supertrial)
            s = final.score(t, cfg.ks)
            scores[t.name] = s
            loso[t.name] = _row(t, "all_experts", s)

    # Leave-one-user-out scores: experts re-scored without their own user.
    louo: dict[str, dict[str, Any]] = {}
    expert_users = sorted({t.subject for t in experts})
    if "UserOut" in cfg.schemes and len(expert_users) > 1:
        for u in expert_users:
            model, _ = fit([t for t in experts if t.subject != u], f"{task}: user {u} out")
            for t in experts:
                if t.subject == u:
                    louo[t.name] = _row(t, f"user_{u}_out", model.score(t, cfg.ks))
        for t in trials:
            if t.name not in louo:
                louo[t.name] = (
                    loso[t.name]
                    if t.skill != "E"
                    else _row(t, "all_experts", final.score(t, cfg.ks))
                )

    rows = [loso[t.name] for t in trials]
    metrics = _task_metrics(task, trials, rows, louo, cfg, space)
    metrics["kmeans_seconds"] = kmeans_s
    metrics["alarm_threshold"] = final.alarm_threshold
    curves = _curves(histories, rows)
    metrics["curves"] = curves
    trace = _alarm_trace(trials, scores, rows)
    for row in rows:
        row["pred_loso"] = (
            metrics["classification"]
            .get("SuperTrialOut", {})
            .get("predictions", {})
            .get(row["trial"])
        )
        row["pred_louo"] = (
            metrics["classification"].get("UserOut", {}).get("predictions", {}).get(row["trial"])
        )
    return TaskRun(task, metrics, rows, curves, trace, final, skipped)


def _task_metrics(
    task: str,
    trials: Sequence[Trial],
    rows: list[dict[str, Any]],
    louo: dict[str, dict[str, Any]],
    cfg: JigsawsConfig,
    space: ActionSpace,
) -> dict[str, Any]:
    by_skill: dict[str, dict[str, Any]] = {}
    keys = (
        "nll",
        "baseline_nll",
        "nll_gain",
        "top1",
        "rank_pct",
        "accel_err_mode",
        "accel_err_mean",
        "accel_err_floor",
        "baseline_accel_err_mode",
        "alarms_per_min",
        "alarm_frac",
    )
    for skill in SKILLS:
        group = [r for r in rows if r["skill"] == skill]
        entry: dict[str, Any] = {
            "trials": len(group),
            "frames": int(sum(r["frames"] for r in group)),
        }
        for k in keys:
            entry[k] = _mean([r[k] for r in group if k in r])
        for k in cfg.ks:
            if f"top{k}" in (group[0] if group else {}):
                entry[f"top{k}"] = _mean([r[f"top{k}"] for r in group])
        by_skill[skill] = entry
    held_experts = [r for r in rows if r["skill"] == "E" and r["fold"] != "all_experts"]
    nll = {s: by_skill[s]["nll"] for s in SKILLS}
    present = [s for s in ("E", "I", "N") if by_skill[s]["trials"]]
    ordered = all(nll[a] < nll[b] for a, b in itertools.pairwise(present))
    gain = {s: by_skill[s]["nll_gain"] for s in SKILLS}
    classification: dict[str, Any] = {}
    for scheme in cfg.schemes:
        source = (
            rows
            if scheme == "SuperTrialOut"
            else [louo[r["trial"]] for r in rows if r["trial"] in louo]
        )
        if not source:
            continue
        group_key = "supertrial" if scheme == "SuperTrialOut" else "subject"
        classification[scheme] = classify_skill(source, group_key)
    grs = np.array([r["grs"] for r in rows], dtype=float)
    level = np.array([SKILL_LEVEL[r["skill"]] for r in rows], dtype=float)
    corr: dict[str, Any] = {}
    for name, sign, key in (
        ("neg_nll", -1, "nll"),
        ("nll_gain", 1, "nll_gain"),
        ("neg_alarms_per_min", -1, "alarms_per_min"),
        ("neg_baseline_nll", -1, "baseline_nll"),
    ):
        v = sign * np.array([r[key] for r in rows], dtype=float)
        corr[name] = {"grs": _safe_spearman(v, grs), "skill": _safe_spearman(v, level)}
    return {
        "task": task,
        "n_trials": len(trials),
        "n_frames": int(sum(t.n_frames for t in trials)),
        "n_actions": space.n_actions,
        "by_skill": by_skill,
        "held_out_expert_nll": _mean([r["nll"] for r in held_experts]),
        "ordering": {
            "nll": nll,
            "expert_lt_intermediate_lt_novice": bool(ordered),
            "nll_gain": gain,
        },
        "classification": classification,
        "spearman": corr,
    }


def _safe_spearman(x: np.ndarray, y: np.ndarray) -> float:
    ok = np.isfinite(x) & np.isfinite(y)
    if ok.sum() < 3 or np.std(x[ok]) == 0 or np.std(y[ok]) == 0:
        return float("nan")
    return spearman(x[ok], y[ok])


def classify_skill(rows: Sequence[dict[str, Any]], group_key: str) -> dict[str, Any]:
    """Cross-validated N / I / E classification from per-trial scores.

    A standardised multinomial logistic regression on ``CLASSIFIER_FEATURES`` is trained on
    every group (supertrial or subject, ``group_key``) but one and predicts the held-out
    group. Returns micro accuracy (fraction of trials right), macro accuracy (mean recall
    per class), the confusion matrix (rows true N, I, E; columns predicted) and the
    predictions by trial name.
    """

    x = np.array([[float(r.get(k, np.nan)) for k in CLASSIFIER_FEATURES] for r in rows])
    x = np.where(np.isfinite(x), x, 0.0)
    y = np.array([r["skill"] for r in rows])
    groups = np.array([r[group_key] for r in rows])
    pred = np.empty_like(y)
    for g in np.unique(groups):
        test = groups == g
        train_y = y[~test]
        if len(np.unique(train_y)) < 2:
            pred[test] = train_y[0] if train_y.size else "E"
            continue
        clf = make_pipeline(StandardScaler(), LogisticRegression(C=1.0, max_iter=5000))
        clf.fit(x[~test], train_y)
        pred[test] = clf.predict(x[test])
    labels = [s for s in ("N", "I", "E") if s in set(y)]
    confusion = [
        [int(np.sum((y == t) & (pred == p))) for p in ("N", "I", "E")] for t in ("N", "I", "E")
    ]
    recalls = [float(np.mean(pred[y == s] == s)) for s in labels]
    return {
        "micro_accuracy": float(np.mean(pred == y)),
        "macro_accuracy": float(np.mean(recalls)) if recalls else float("nan"),
        "confusion": confusion,
        "labels": ["N", "I", "E"],
        "features": list(CLASSIFIER_FEATURES),
        "predictions": {r["trial"]: str(p) for r, p in zip(rows, pred, strict=True)},
    }


def _curves(histories: list[list[dict[str, Any]]], rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Mean over folds of each skill's NLL per frame at each evaluated epoch."""
    out: dict[str, Any] = {"epoch": []}
    if not histories:
        return out
    n = min(len(h) for h in histories)
    out["epoch"] = [float(np.mean([h[i]["epoch"] for h in histories])) for i in range(n)]
    for skill in SKILLS:
        key = f"nll_{skill}"
        series = []
        for i in range(n):
            series.append(_mean([h[i][key] for h in histories if key in h[i]]))
        if any(math.isfinite(v) for v in series):
            out[key] = series
            out[f"baseline_nll_{skill}"] = _mean(
                [r["baseline_nll"] for r in rows if r["skill"] == skill]
            )
    return out


def _alarm_trace(
    trials: Sequence[Trial], scores: dict[str, TrialScore], rows: list[dict[str, Any]]
) -> dict[str, Any] | None:
    """The per-frame trace of one trial for the alarm plot: the least skilled operator's
    trial with the most alarms per minute."""
    if not rows:
        return None
    low = min(SKILL_LEVEL[r["skill"]] for r in rows)
    pick = max(
        (r for r in rows if SKILL_LEVEL[r["skill"]] == low),
        key=lambda r: (r.get("alarms_per_min", 0.0), r["trial"]),
    )
    s = scores[pick["trial"]]
    return {
        "trial": pick["trial"],
        "skill": pick["skill"],
        "logp": s.logp,
        "alarms": s.alarms,
        "baseline_logp": s.baseline_logp,
        "threshold": s.threshold,
    }


def score_trials(
    model: SurgicalModel, trials: Sequence[Trial], ks: Sequence[int] = (1, 10, 100)
) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Score trials with a saved model: per-trial rows and per-skill means (JSON-ready)."""
    rows = []
    for t in trials:
        if t.n_frames < 2:
            continue
        rows.append(_row(t, "scored", model.score(t, ks)))
    by_skill = {}
    for skill in SKILLS:
        group = [r for r in rows if r["skill"] == skill]
        if group:
            by_skill[skill] = {
                "trials": len(group),
                **{
                    k: _mean([r[k] for r in group])
                    for k in ("nll", "baseline_nll", "nll_gain", "alarms_per_min", "rank_pct")
                },
            }
    grs = np.array([r["grs"] for r in rows], dtype=float)
    nll = np.array([r["nll"] for r in rows], dtype=float)
    level = np.array([SKILL_LEVEL[r["skill"]] for r in rows], dtype=float)
    summary = {
        "n_trials": len(rows),
        "by_skill": by_skill,
        "spearman_neg_nll": {
            "grs": _safe_spearman(-nll, grs),
            "skill": _safe_spearman(-nll, level),
        },
    }
    return rows, summary


def run_jigsaws(
    dataset: JigsawsDataset,
    tasks: Sequence[str],
    cfg: JigsawsConfig,
    progress: Progress | None = None,
) -> JigsawsRun:
    """Evaluate each task of ``dataset`` (see the module docstring)."""
    t0 = time.perf_counter()
    per_task = {task: dataset.by_task(task) for task in tasks}
    for task, trials in per_task.items():
        if not trials:
            raise ValueError(f"{task}: no trials loaded")
    total = sum(_fits_per_task(t, cfg) for t in per_task.values()) * cfg.surgical.epochs
    done = 0
    runs: dict[str, TaskRun] = {}
    rows: list[dict[str, Any]] = []
    for task, trials in per_task.items():
        run = run_task(task, trials, cfg, progress, done, total)
        done += _fits_per_task(trials, cfg) * cfg.surgical.epochs
        runs[task] = run
        rows.extend(run.rows)
    skipped = [_skipped(s) for s in dataset.skipped]
    for run in runs.values():
        skipped.extend(run.skipped)
    summary = {
        task: {
            "ordering_ok": r.metrics["ordering"]["expert_lt_intermediate_lt_novice"],
            "nll": r.metrics["ordering"]["nll"],
            **{
                f"{scheme}_micro": c["micro_accuracy"]
                for scheme, c in r.metrics["classification"].items()
            },
            **{
                f"{scheme}_macro": c["macro_accuracy"]
                for scheme, c in r.metrics["classification"].items()
            },
        }
        for task, r in runs.items()
    }
    metrics = {
        "tasks": {task: _strip_predictions(r.metrics) for task, r in runs.items()},
        "summary": summary,
        "published_skill_accuracy": PUBLISHED_SKILL_ACCURACY,
        "skipped": skipped,
        "config": asdict(cfg),
        "seconds": time.perf_counter() - t0,
    }
    return JigsawsRun(metrics, rows, runs)


def _strip_predictions(m: dict[str, Any]) -> dict[str, Any]:
    out = dict(m)
    out["classification"] = {
        k: {kk: vv for kk, vv in v.items() if kk != "predictions"}
        for k, v in m["classification"].items()
    }
    return out


def _skipped(s: SkippedFile) -> dict[str, Any]:
    return {"path": str(s.path), "line": s.line, "reason": s.reason}


_MOVED_TO_PLOTS = ("SKILL_NAMES", "alarm_figure", "curves_figure", "grs_figure")


def __getattr__(name: str) -> Any:
    """The figures' old names here: they live in ``vrirl.plots``, loaded on first use so
    that an experiment (no figures) does not load matplotlib."""
    if name in _MOVED_TO_PLOTS:
        return getattr(importlib.import_module("vrirl.plots"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
