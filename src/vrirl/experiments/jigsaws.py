"""The seed paper's JIGSAWS evaluation (its Figures 7-9), and three analyses beyond it.

Per task, an expert model (``vrirl.surgical.SurgicalModel``) per held-out group, scored on
every trial of that group, under two cross-validation schemes: leave-one-supertrial-out
(the paper's; groups are supertrials) and leave-one-user-out (groups are operators, so
that a held-out expert is never scored by a model that knows the surgeon). Learning curves
of NLL per frame by skill level are recorded per epoch for both. A model on all experts is
kept (saved by the CLI).

The protocol, leak-free and label-blind (``run_task``):

- a scoring model is fit on expert trials alone, all of it: its action vocabulary
  (k-means over the accelerations, and their standardisation), state scaling, state-free
  baseline and VR function. It is a function of its training trials (``FitSpec``), and
  uses with equal training trials share one fit;
- outer fold g (scikit-learn's ``LeaveOneGroupOut``): the model on the experts outside g
  scores every trial of g, whatever its label, so a trial's features never depend on its
  own label;
- nested: the skill classifier for g (a ``Pipeline`` of ``StandardScaler`` and
  ``LogisticRegression``, fit per outer fold) is trained on the trials outside g, each
  trial of group h scored by the model on the experts outside both g and h (an inner
  ``LeaveOneGroupOut`` over the outer fold's training trials). Neither the test rows nor
  the classifier's training rows come from a model that saw g, and the training rows are
  out-of-group as the test rows are. Where h holds no expert, that model is g's outer
  model itself;
- matched user-out (``JigsawsConfig.user_out``, the default): a user-out row is scored
  not by one model on all the experts outside the excluded users but by one model per
  expert user outside them, each fit on that user's trials alone, the row's features the
  mean over those models (``ScoredRow.fits``). With JIGSAWS' two expert users D and E, a
  held-out novice or intermediate is scored by the mean of model(D) and model(E), a
  held-out expert by the other expert's model; a training row of user h for held-out g by
  the models of the expert users outside g and h. Every row, test or training, of every
  skill, is then scored by models of one operator each that never saw the row's operator
  (the fallback rows below excepted),
  instead of experts by a model on five trials and the others by a sharper one on ten.
  Which models score a row depends on the users it and the fold exclude (the expert
  users are read from the other users' labels), never on the row's own label;
- fallback: where no expert is left outside g and h (user-out with two expert users: outer
  D, inner E), h's trials are scored by the model(s) on the experts outside g and outside
  the trial's own supertrial. It still never saw g, but it saw the row's operator, which
  no test row's model has (counted in ``fallback_rows``). With two expert users no model can
  score those rows that saw neither g nor the row's operator, and without them the
  classifier of an expert-held-out fold has no expert row to learn from. A row left with
  no expert at all is dropped from the classifier's training set (``dropped_rows``).

``run_task``'s ``vocabulary`` chooses the trials the action vocabulary is fit on:
``"experts"`` (the default, above), ``"train"`` (every trial the model's rows leave in,
every skill, labels unused: the paper's unlabelled clustering within the fold; outside the
outer fold's test group for its outer models, outside both groups for an inner model)
or ``"all"`` (every trial once, test trials included: the paper's choice and this
module's earlier protocol, kept to measure the difference). With ``"experts"``,
``n_actions`` must not exceed the frames of the smallest expert training set.

Beyond the paper:

- skill classification (N / I / E) from the out-of-group scores under both schemes;
- per-frame alarms where ``log P(a|x)`` falls below a low quantile of the expert training
  frames, as alarms per minute;
- Spearman correlations of the scores with GRS and with the skill level;
- with ``SurgicalConfig.per_gesture``, rewards per gesture of the transcriptions: every
  model also fits one VR function per gesture of its own training trials, each frame is
  scored under its gesture's, the held-out NLL is reported beside the single reward's, per
  gesture (``metrics["gestures"]``, ``vrirl.experiments.jigsaws_gestures``), and a second
  classifier reads per-gesture scores too (``classification[scheme]["gesture_features"]``).
  Trials without a usable transcription are then left out of the evaluation and listed
  in ``skipped``; the learning curves follow the shared f (the heads start from it).

Which model scores which row is planned in ``vrirl.experiments.jigsaws_plan``, each model
is fitted once in ``vrirl.experiments.jigsaws_fits``, and the statistics are read from the
rows in ``vrirl.experiments.jigsaws_metrics``; this module cross-validates and scores
(``run_task``) and runs the tasks (``run_jigsaws``).
"""

from __future__ import annotations

import importlib
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from vrirl.datasets.jigsaws import SKILLS, JigsawsDataset, Trial, meta_file
from vrirl.experiments.jigsaws_config import USER_OUT_SCORERS, VOCABULARIES, JigsawsConfig
from vrirl.experiments.jigsaws_fits import ExpertFits, check_vocabularies, prefit
from vrirl.experiments.jigsaws_gestures import gesture_columns, gesture_metrics
from vrirl.experiments.jigsaws_metrics import (
    CLASSIFIER_FEATURES,
    SKILL_LEVEL,
    STATE_FREE_FEATURES,
    classify_skill,
    mean_finite,
    safe_spearman,
    task_metrics,
)
from vrirl.experiments.jigsaws_plan import (
    SCHEME_GROUPS,
    CrossValidation,
    FitSpec,
    Fold,
    ScoredRow,
    fit_specs,
    group_of,
    scored_by,
    task_plans,
)
from vrirl.surgical import (
    SurgicalModel,
    TrialScore,
)
from vrirl.surgical.residual import physics_residual

__all__ = [
    "CLASSIFIER_FEATURES",
    "PUBLISHED_SKILL_ACCURACY",
    "SCHEME_GROUPS",
    "STATE_FREE_FEATURES",
    "USER_OUT_SCORERS",
    "VOCABULARIES",
    "CrossValidation",
    "FitSpec",
    "JigsawsConfig",
    "JigsawsRun",
    "ScoredRow",
    "TaskRun",
    "classify_skill",
    "run_jigsaws",
    "run_task",
    "score_trials",
]


# Published skill-classification accuracies from kinematics only, for comparison.
PUBLISHED_SKILL_ACCURACY = [
    {"method": "Fard et al. 2016", "accuracy": "70-85%", "note": "kinematic features"},
    {"method": "Wang & Fey 2018", "accuracy": "87-94%", "note": "deep CNN on kinematics"},
    {"method": "Fawaz et al. 2018", "accuracy": "up to 100%", "note": "FCN on kinematics"},
]

Progress = Callable[..., None]
Reporter = Callable[..., None]  # a fit's report(desc, **kw), reading the shared step count


@dataclass
class TaskRun:
    """One task's results: JSON-ready ``metrics``, per-trial ``rows``, curves and models.

    ``cv`` holds each scheme's ``CrossValidation``: which model (``FitSpec``: the trials it
    saw) scored which row.
    """

    task: str
    metrics: dict[str, Any]
    rows: list[dict[str, Any]]
    curves: dict[str, Any]
    alarm_trace: dict[str, Any] | None
    model: SurgicalModel
    skipped: list[dict[str, Any]]
    cv: dict[str, CrossValidation] = field(default_factory=dict)


@dataclass
class JigsawsRun:
    """All tasks: ``metrics`` (JSON-ready), per-trial ``rows`` and each task's ``TaskRun``."""

    metrics: dict[str, Any]
    rows: list[dict[str, Any]]
    tasks: dict[str, TaskRun]


def _fold_name(scheme: str, group: Any) -> str:
    return f"{group}_Out" if scheme == "SuperTrialOut" else f"user_{group}_out"


def _cross_validate(task: str, scheme: str, folds: list[Fold], fits: ExpertFits) -> CrossValidation:
    """Fit and score one scheme's plan (``plan_scheme``)."""
    key = SCHEME_GROUPS[scheme]
    what = "supertrial" if scheme == "SuperTrialOut" else "user"
    test: dict[str, ScoredRow] = {}
    train: dict[Any, list[ScoredRow]] = {}
    dropped: dict[Any, list[str]] = {}

    def scored(
        n: str, fold: str, specs: tuple[FitSpec, ...], desc: str, fallback: bool
    ) -> ScoredRow:
        trial = fits.by_name[n]
        row = _mean_row(trial, fold, [fits.score(spec, n, desc) for spec in specs])
        return ScoredRow(row, specs[0], fallback, specs if len(specs) > 1 else ())

    for f in folds:
        if not f.outer:
            continue
        desc = f"{task}: {what} {f.group} out"
        name = _fold_name(scheme, f.group)
        for n in f.test:
            test[n] = scored(n, name, f.outer, desc, False)
        rows = []
        for n, specs, fallback in f.inner:
            if not specs:
                dropped.setdefault(f.group, []).append(n)
                continue
            inner = _fold_name(scheme, group_of(fits.by_name[n], key))
            rows.append(scored(n, f"{name}/{inner}", specs, f"{desc}, inner", fallback))
        train[f.group] = rows
    curve_folds = [
        (
            _mean_history([fits.histories[spec] for spec in f.outer]),
            [fits.by_name[n] for n in f.test],
        )
        for f in folds
        if f.outer
    ]
    curves = _curves(curve_folds, [r.row for r in test.values()])
    return CrossValidation(scheme, key, test, train, dropped, curves)


def _mean_history(histories: Sequence[list[dict[str, Any]]]) -> list[dict[str, Any]]:
    """The learning curve of a row's scorers: per evaluated epoch, the mean over the models
    of the epoch and of each ``nll:<trial>`` (one model: its own history)."""
    if len(histories) == 1:
        return histories[0]
    n = min(len(h) for h in histories)
    out = []
    for i in range(n):
        keys = dict.fromkeys(
            k for h in histories for k in h[i] if k == "epoch" or k.startswith("nll:")
        )
        out.append({k: mean_finite([h[i][k] for h in histories if k in h[i]]) for k in keys})
    return out


def _mean_row(trial: Trial, fold: str, scores: Sequence[TrialScore]) -> dict[str, Any]:
    """The trial's row (``_row``) under several models: each score the mean over the
    models that give it (NaN where one model's is NaN); the trial's own keys as they are.
    The matched user-out rows' features (one model per expert user)."""
    rows = [_row(trial, fold, s) for s in scores]
    if len(rows) == 1:
        return rows[0]
    out: dict[str, Any] = {}
    for k in dict.fromkeys(k for r in rows for k in r):
        vals = [r[k] for r in rows if k in r]
        if all(isinstance(v, float) for v in vals):
            out[k] = float(np.mean(vals))
        elif all(v == vals[0] for v in vals):
            out[k] = vals[0]
    return out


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
    # The trial's rationality (larger: acts more consistently on the experts' Q; the
    # model's own beta is the experts' scale); NaN for a trial without pairs.
    row["beta_hat"] = float(scores.beta_hat)
    return row


def _with_actions(trials: Sequence[Trial]) -> tuple[list[Trial], list[dict[str, str]]]:
    """The trials with at least one action (two frames), and a ``skipped`` entry for each
    of the others: a one-frame recording has no (state, action) pair to score."""
    kept = [t for t in trials if t.n_frames >= 2]
    short = [t for t in trials if t.n_frames < 2]
    return kept, [{"path": t.name, "reason": "fewer than 2 frames (no action)"} for t in short]


def usable_trials(
    task: str, trials: Sequence[Trial], cfg: JigsawsConfig
) -> tuple[list[Trial], list[dict[str, str]]]:
    """The trials of ``task`` that ``run_task`` evaluates, and a ``skipped`` entry for each
    of the others (one frame; untranscribed, for per-gesture rewards). ``ValueError``
    where the task cannot be evaluated: an unrated trial, or no expert to learn from.
    ``run_jigsaws`` asks it of every task before it fits anything."""
    trials, skipped = _with_actions(trials)
    unrated = [t.name for t in trials if t.skill is None]
    if unrated:  # folds, classifier and ordering all read the skill
        more = f" and {len(unrated) - 3} more" if len(unrated) > 3 else ""
        raise ValueError(
            f"{task}: the evaluation needs every trial's skill; unrated: "
            f"{', '.join(unrated[:3])}{more} (score those with a saved model: jigsaws score)"
        )
    per_gesture = cfg.surgical.per_gesture
    if per_gesture:
        # A per-gesture model needs each trial's gestures: the untranscribed are listed.
        skipped += [
            {
                "path": t.name,
                "reason": "no usable transcription (rewards per gesture need the gestures)",
            }
            for t in trials
            if not t.transcribed
        ]
        trials = [t for t in trials if t.transcribed]
    if not any(t.skill == "E" for t in trials):
        why = "; per-gesture rewards use only transcribed trials" if per_gesture else ""
        raise ValueError(
            f"{task}: no expert trials to learn from (no usable trial has skill E in "
            f"{meta_file(task)}{why})"
        )
    return trials, skipped


def run_task(
    task: str,
    trials: Sequence[Trial],
    cfg: JigsawsConfig,
    progress: Progress | None = None,
    done: int = 0,
    total: int = 0,
    vocabulary: str | None = None,
) -> TaskRun:
    """Evaluate one task (see the module docstring); ``progress(done, total, desc, **kw)``.

    ``vocabulary`` (``VOCABULARIES``; None: ``cfg.vocabulary``): which trials each model's
    action vocabulary is fit on, ``"experts"`` (its own training trials), ``"train"`` (the
    trials outside the groups its rows leave out, every skill) or ``"all"`` (every trial;
    leaks the test trials' accelerations, unlabelled). ``rows`` (one per trial) are the
    supertrial-out scores, with the user-out fold, NLL and gain beside them when that
    scheme runs; ``cv`` says which model scored which row.
    """
    vocabulary = _vocabulary(cfg, vocabulary)
    prepared = _prepare_task(task, trials, cfg, vocabulary, _reporter(progress, total, done))
    prepared.fits.prefit(fit_specs(prepared.plans), cfg.workers, task, scored_by(prepared.plans))
    return _evaluate_task(prepared, cfg, vocabulary)


def _vocabulary(cfg: JigsawsConfig, vocabulary: str | None) -> str:
    """``vocabulary``, or ``cfg``'s for None; ``ValueError`` unless one of ``VOCABULARIES``."""
    vocabulary = cfg.vocabulary if vocabulary is None else vocabulary
    if vocabulary not in VOCABULARIES:
        raise ValueError(f"vocabulary: expected one of {VOCABULARIES}, got {vocabulary!r}")
    return vocabulary


def _reporter(progress: Progress | None, total: int, done: int) -> tuple[Reporter, dict[str, int]]:
    """A fit's progress callback ``report(desc, **kw)`` and the step count it reads, which
    every fit sharing it advances (in epochs, from ``done`` of ``step["total"]``)."""
    step = {"done": done, "total": total}

    def report(desc: str, **kw: Any) -> None:
        if progress is not None:
            progress(step["done"], step["total"], desc, **kw)

    return report, step


@dataclass
class _PreparedTask:
    """One task's usable trials, the ones skipped, its plans and its ``ExpertFits``."""

    task: str
    trials: list[Trial]
    skipped: list[dict[str, Any]]
    plans: dict[str, Any]
    fits: ExpertFits


def _prepare_task(
    task: str,
    trials: Sequence[Trial],
    cfg: JigsawsConfig,
    vocabulary: str,
    reporter: tuple[Reporter, dict[str, int]],
) -> _PreparedTask:
    """``task``'s usable trials, plans and (unfitted) ``ExpertFits`` reporting through
    ``reporter`` (``_reporter``)."""
    trials, skipped = usable_trials(task, trials, cfg)
    plans = task_plans(trials, cfg, vocabulary)
    evals: dict[FitSpec, list[str]] = {}
    for folds in plans["folds"].values():
        for f in folds:
            for spec in f.outer:
                evals.setdefault(spec, []).extend(f.test)
    fits = ExpertFits(trials, cfg, evals, *reporter)
    return _PreparedTask(task, list(trials), skipped, plans, fits)


def _evaluate_task(prepared: _PreparedTask, cfg: JigsawsConfig, vocabulary: str) -> TaskRun:
    """``run_task``'s evaluation of a prepared task, fitting what no pool fit before."""
    task, trials, skipped = prepared.task, prepared.trials, prepared.skipped
    plans, fits = prepared.plans, prepared.fits
    per_gesture = cfg.surgical.per_gesture
    cvs = {
        scheme: _cross_validate(task, scheme, folds, fits)
        for scheme, folds in plans["folds"].items()
    }
    final_spec = plans["final"]
    final = fits.model(final_spec, f"{task}: all experts")
    # Saved with the model: ``score_trials`` keeps the trials it was fit on out of its
    # statistics (as ``held_out`` does below), known by their recordings' digests, since
    # other data (synthetic, another release) reuses the names; the vocabulary's trials
    # are recorded apart, with the vocabulary setting that decides whether they count as
    # seen (``fit_on`` below).
    final.meta = {
        **final.meta,
        "trained_on": sorted(final_spec.train),
        "trained_on_recordings": {n: fits.by_name[n].recording for n in sorted(final_spec.train)},
        "vocabulary_from": sorted(final_spec.vocabulary),
        "vocabulary_recordings": {
            n: fits.by_name[n].recording for n in sorted(final_spec.vocabulary)
        },
        "vocabulary": vocabulary,
    }

    # The paper's rows: supertrial-out scores; a supertrial with no expert outside it can
    # only be scored by the all-experts model (fold "all_experts", not classified), which
    # was fit on that supertrial's experts: their rows are listed but not held out. Under
    # "train" (a vocabulary outside the test group) neither are the rows that model's
    # k-means clustered (every trial); "all" clusters every trial in every fold by design.
    sto = cvs["SuperTrialOut"]
    fit_on = final_spec.train if vocabulary == "all" else final_spec.saw()
    rows, scores = [], {}
    for t in trials:
        if t.name in sto.test:
            rows.append({**sto.test[t.name].row, "held_out": True})
            scores[t.name] = fits.scores[(sto.test[t.name].fit, t.name)]
        else:
            scores[t.name] = fits.score(final_spec, t.name, f"{task}: all experts")
            row = _row(t, "all_experts", scores[t.name])
            rows.append({**row, "held_out": t.name not in fit_on})
    # NLL per frame is in units of a model's own action vocabulary (its k-means clusters),
    # which differ from model to model: the saved model's scores of new trials compare with
    # its own scores of the trials it was not fit on (the intermediates and novices), not
    # with the folds' tables (on synthetic Suturing, its novices' 2.14 against the folds'
    # 2.33, and its intermediates' 1.96 below the folds' held-out experts' 2.00).
    unseen = [
        _row(t, "all_experts", fits.score(final_spec, t.name, f"{task}: all experts"))
        for t in trials
        if t.name not in fit_on
    ]
    final.meta["reference_by_skill"] = _skill_means(unseen)
    louo = cvs.get("UserOut")
    if louo is not None:
        for row in rows:
            r = louo.test.get(row["trial"])
            if r is not None:
                row["fold_louo"] = r.row["fold"]
                row["nll_louo"] = r.row["nll"]
                row["nll_gain_louo"] = r.row["nll_gain"]
    columns = None
    if per_gesture:
        # Per outer fold, from that fold's models alone: which gestures have a column is
        # then no choice made with a model that saw the fold's test group.
        columns = {
            s: {g: gesture_columns(fits.models[f] for f in specs) for g, specs in folds.items()}
            for s, folds in ((s, cv.fold_fits()) for s, cv in cvs.items())
        }
    metrics = task_metrics(
        task, trials, rows, cvs, cfg, final.action_space, vocabulary, gesture_features=columns
    )
    if per_gesture:
        # A held-out frame is scored by its fold's model(s), whose gestures come from their
        # own training trials: whether a gesture had its own reward is theirs to say, not
        # the all-experts model's (which scored no held-out row).
        fold_vocabularies: dict[str, tuple[int, ...]] = {}
        for r in sto.test.values():
            heads = [set(fits.models[spec].gesture_vocabulary) for spec in r.specs()]
            fold_vocabularies[r.row["fold"]] = tuple(sorted(set.intersection(*heads)))
        metrics["gestures"] = gesture_metrics(rows, final.gesture_vocabulary, fold_vocabularies)
    if cfg.physics_residual:
        # Each supertrial under its fold's model: a vocabulary that never saw it.
        held_out_by = {
            f.group: fits.model(f.outer[0], f"{task}: {_fold_name('SuperTrialOut', f.group)}")
            for f in plans["folds"]["SuperTrialOut"]
            if f.outer
        }
        groups = [t.trial for t in trials]
        metrics["physics_residual"] = physics_residual(held_out_by, trials, groups)
    metrics["kmeans_seconds"] = fits.kmeans_seconds
    metrics["alarm_threshold"] = final.alarm_threshold
    metrics["vocabulary"] = vocabulary
    metrics["fits"] = len(fits.models)
    metrics["action_vocabularies"] = len(fits.spaces)
    curves = dict(sto.curves)
    if louo is not None:
        curves["UserOut"] = louo.curves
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
    return TaskRun(task, metrics, rows, curves, trace, final, skipped, cvs)


def _curves(
    folds: Sequence[tuple[list[dict[str, Any]], Sequence[Trial]]], rows: list[dict[str, Any]]
) -> dict[str, Any]:
    """Each skill's NLL per frame at each evaluated epoch, over the held-out trials.

    ``folds``: per outer fold, its model's history (rows with ``nll:<trial>``) and its
    held-out trials. A skill's point is the mean over every held-out trial of the skill,
    of all folds together, of its NLL per frame under its own fold's model at that epoch:
    the tables' average (``by_skill``: the mean over trials), so that the curve's last
    point, the final models', is the table's value also when the folds hold unequal
    numbers of trials (a mean of per-fold means would weigh a small fold's trials more).
    ``baseline_nll_<skill>``: the mean over ``rows`` of the skill (the state-free
    baseline, one number, the same trial mean). ``final_nll_<skill>``: the rows' own NLL,
    the table's, which is the last point's except where the fit changed the model after
    its last evaluation (a hold-out: b re-fit, the best epoch restored; per-gesture heads).
    """
    out: dict[str, Any] = {"epoch": []}
    folds = [(h, ts) for h, ts in folds if h]
    if not folds:
        return out
    n = min(len(h) for h, _ in folds)
    out["epoch"] = [float(np.mean([h[i]["epoch"] for h, _ in folds])) for i in range(n)]
    for skill in SKILLS:
        series = [
            mean_finite(
                [
                    h[i].get(f"nll:{t.name}", math.nan)
                    for h, ts in folds
                    for t in ts
                    if t.skill == skill
                ]
            )
            for i in range(n)
        ]
        if any(math.isfinite(v) for v in series):
            out[f"nll_{skill}"] = series
            out[f"baseline_nll_{skill}"] = mean_finite(
                [r["baseline_nll"] for r in rows if r["skill"] == skill]
            )
            out[f"final_nll_{skill}"] = mean_finite([r["nll"] for r in rows if r["skill"] == skill])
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


def _skill_means(rows: Sequence[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Per skill level, the trial count and the mean (of the finite values) of each score
    of ``rows`` (``_row``'s)."""
    by_skill = {}
    # A per-gesture model's rows also carry the shared f's NLL on the same pairs.
    single = ("nll_single", "nll_gain_single") if any("nll_single" in r for r in rows) else ()
    keys = ("nll", "baseline_nll", "nll_gain", "alarms_per_min", "rank_pct", "beta_hat")
    for skill in SKILLS:
        group = [r for r in rows if r["skill"] == skill]
        if group:
            by_skill[skill] = {
                "trials": len(group),
                **{k: mean_finite([r[k] for r in group]) for k in (*keys, *single)},
            }
    return by_skill


def score_trials(
    model: SurgicalModel, trials: Sequence[Trial], ks: Sequence[int] = (1, 10, 100)
) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Score trials with a saved model: per-trial rows and per-skill means (JSON-ready).

    A model saved by ``vrirl jigsaws evaluate`` records the trials it was fit on
    (``meta["trained_on"]``, with each recording's digest ``Trial.recording`` in
    ``meta["trained_on_recordings"]``; its action vocabulary's, which ``--vocabulary
    train|all`` widens to other trials, unlabelled, are ``meta["vocabulary_from"]``): a
    trial whose kinematics are one of those recordings, whatever its name, says
    ``in_training: true`` and stays out of the per-skill means and the correlations, as the
    evaluation's ``held_out`` rows do; ``summary["in_training"]`` lists them. As there, the
    vocabulary's trials count as seen under ``--vocabulary train`` (``meta["vocabulary"]``)
    and not under ``all``, which clusters every trial by design. A trial that
    only shares a training trial's name (another data set's, e.g. a synthetic model
    scoring the real files) counts, and is listed in
    ``summary["same_name_other_recording"]``. A model that records names alone is matched by name
    (``summary["in_training_by"]``: ``"recording"`` or ``"name"``); one without either
    record (``training_trials_known: false``) counts every row. An unrated trial (``skill``
    None: a new recording without a meta entry) gets its row, is listed in
    ``summary["unrated"]`` and is in no per-skill mean or correlation. A trial of fewer
    than two frames has no action to score: it has no row, and ``summary["skipped"]``
    names it, as the evaluation's ``skipped`` does.
    """
    known = "trained_on" in model.meta
    recordings = model.meta.get("trained_on_recordings")
    if recordings is not None and model.meta.get("vocabulary") == "train":
        recordings = {**model.meta.get("vocabulary_recordings", {}), **recordings}
    if recordings is not None:
        own = set(recordings.values())

        def trained(t: Trial) -> bool:
            return t.recording in own
    else:
        names = set(model.meta.get("trained_on") or ())
        if model.meta.get("vocabulary") == "train":
            names |= set(model.meta.get("vocabulary_from") or ())

        def trained(t: Trial) -> bool:
            return t.name in names

    trials, skipped = _with_actions(trials)
    every = [{**_row(t, "scored", model.score(t, ks)), "in_training": trained(t)} for t in trials]
    rows = [r for r in every if not r["in_training"]]
    by_skill = _skill_means(rows)
    grs = np.array([r["grs"] for r in rows], dtype=float)
    nll = np.array([r["nll"] for r in rows], dtype=float)
    # An unrated trial (skill None, GRS NaN: a new recording) has its row and no part in
    # the means or correlations, which need its rating.
    level = np.array([SKILL_LEVEL.get(r["skill"], np.nan) for r in rows], dtype=float)
    beta_hat = np.array([r.get("beta_hat", np.nan) for r in rows], dtype=float)
    summary = {
        "n_trials": len(every),
        "skipped": skipped,
        "unrated": [r["trial"] for r in every if r["skill"] is None],
        "in_training": [r["trial"] for r in every if r["in_training"]],
        "training_trials_known": known,
        "in_training_by": None if not known else "name" if recordings is None else "recording",
        # Trials named as a training trial but another recording (another data set's, or
        # an edited copy): counted, and listed so that a user can tell.
        "same_name_other_recording": [
            r["trial"]
            for r in every
            if recordings is not None and r["trial"] in recordings and not r["in_training"]
        ],
        "by_skill": by_skill,
        # The same model's scores of the evaluation's trials it was not fit on: the scale
        # these rows read on (each model's NLL is in units of its own action vocabulary,
        # so the evaluation's fold tables, other models', are not).
        "reference_by_skill": model.meta.get("reference_by_skill"),
        "spearman_neg_nll": {
            "grs": safe_spearman(-nll, grs),
            "skill": safe_spearman(-nll, level),
        },
        "spearman_beta_hat": {
            "grs": safe_spearman(beta_hat, grs),
            "skill": safe_spearman(beta_hat, level),
        },
    }
    return every, summary


def run_jigsaws(
    dataset: JigsawsDataset,
    tasks: Sequence[str],
    cfg: JigsawsConfig,
    progress: Progress | None = None,
    vocabulary: str | None = None,
) -> JigsawsRun:
    """Evaluate each task of ``dataset`` (see the module docstring; ``vocabulary`` as in
    ``run_task``)."""
    t0 = time.perf_counter()
    vocabulary = _vocabulary(cfg, vocabulary)
    per_task = {task: dataset.by_task(task) for task in tasks}
    for task, trials in per_task.items():
        if not trials:
            raise ValueError(f"{task}: no trials loaded")
    # Every task is prepared (its trials checked, its fits planned) before the first fit:
    # a task that cannot be evaluated would otherwise end the run after the others' fits.
    # One progress count for every task's fits, and one worker pool for them all.
    reporter = _reporter(progress, 0, 0)
    prepared = {
        task: _prepare_task(task, trials, cfg, vocabulary, reporter)
        for task, trials in per_task.items()
    }
    specs = {task: fit_specs(p.plans) for task, p in prepared.items()}
    for task, planned in specs.items():
        check_vocabularies(task, planned, prepared[task].trials, cfg.surgical.n_actions)
    reporter[1]["total"] = sum(len(planned) for planned in specs.values()) * cfg.surgical.epochs
    prefit(
        {task: p.fits for task, p in prepared.items()},
        specs,
        cfg.workers,
        {task: scored_by(p.plans) for task, p in prepared.items()},
    )
    runs: dict[str, TaskRun] = {}
    rows: list[dict[str, Any]] = []
    for task, p in prepared.items():
        run = _evaluate_task(p, cfg, vocabulary)
        runs[task] = run
        rows.extend(run.rows)
    skipped = [s.as_dict() for s in dataset.skipped]
    for run in runs.values():
        skipped.extend(run.skipped)
    summary = {
        task: {
            "ordering_ok": r.metrics["ordering"]["expert_lt_intermediate_lt_novice"],
            "nll": r.metrics["ordering"]["nll"],
            # Supertrial-out scores a held-out expert with its own operator's other trials
            # in training, and no novice or intermediate so: user-out sees no operator.
            **(
                {
                    "ordering_ok_user_out": r.metrics["ordering"][
                        "expert_lt_intermediate_lt_novice_user_out"
                    ],
                    "nll_user_out": r.metrics["ordering"]["nll_user_out"],
                }
                if "nll_user_out" in r.metrics["ordering"]
                else {}
            ),
            **{
                f"{scheme}_micro": c["micro_accuracy"]
                for scheme, c in r.metrics["classification"].items()
            },
            **{
                f"{scheme}_macro": c["macro_accuracy"]
                for scheme, c in r.metrics["classification"].items()
            },
            **{
                f"{scheme}_gesture_{kind}": c["gesture_features"][f"{kind}_accuracy"]
                for scheme, c in r.metrics["classification"].items()
                if "gesture_features" in c
                for kind in ("micro", "macro")
            },
            # Why those are None where no fold's classifier had a per-gesture column (it
            # would have been the usual classifier again), and how many folds had one.
            **{
                f"{scheme}_gesture_{key}": c["gesture_features"].get(key)
                for scheme, c in r.metrics["classification"].items()
                if "gesture_features" in c
                for key in ("not_run", "folds", "folds_with_gesture_columns")
            },
        }
        for task, r in runs.items()
    }
    metrics = {
        "tasks": {task: _strip_predictions(r.metrics) for task, r in runs.items()},
        "summary": summary,
        "published_skill_accuracy": PUBLISHED_SKILL_ACCURACY,
        "skipped": skipped,
        # Kinematics files no meta file lists: the dataset's dropped recordings, not trials.
        "unlisted": [str(path) for path in dataset.unlisted],
        # Transcription segments that ran past their recording's last frame, clipped to it.
        "clipped": [c.as_dict() for c in dataset.clipped],
        "config": asdict(cfg),
        "vocabulary": vocabulary,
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


_MOVED_TO_PLOTS = ("SKILL_NAMES", "alarm_figure", "curves_figure", "grs_figure")


def __getattr__(name: str) -> Any:
    """The figures' old names here: they live in ``vrirl.plots``, loaded on first use so
    that an experiment (no figures) does not load matplotlib."""
    if name in _MOVED_TO_PLOTS:
        return getattr(importlib.import_module("vrirl.plots"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
