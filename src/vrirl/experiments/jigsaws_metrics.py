"""The JIGSAWS evaluation's statistics from its out-of-group rows: the skill classifier
(nested, per outer fold), per-skill means, the E < I < N ordering, Spearman correlations
with GRS and skill, and each scheme's protocol sentence (``vrirl.experiments.jigsaws``).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from sklearn.impute import SimpleImputer
from sklearn.linear_model import LogisticRegression
from sklearn.pipeline import Pipeline
from sklearn.preprocessing import StandardScaler
from threadpoolctl import threadpool_limits

from vrirl.checks import is_finite_number
from vrirl.datasets.jigsaws import SKILLS, Trial
from vrirl.experiments.jigsaws_config import JigsawsConfig
from vrirl.experiments.jigsaws_plan import (
    SCHEME_GROUPS,
    CrossValidation,
    group_of,
    leave_one_group_out,
)
from vrirl.metrics import spearman
from vrirl.surgical import (
    ActionSpace,
)

__all__ = [
    "CLASSIFIER_FEATURES",
    "SKILL_LEVEL",
    "STATE_FREE_FEATURES",
    "classify_skill",
    "correlations",
    "mean_finite",
    "protocol_text",
    "safe_spearman",
    "scheme_not_run",
    "task_metrics",
]

SKILL_LEVEL = {"N": 0, "I": 1, "E": 2}


# Per-trial scores the skill classifier reads.
# beta_hat (the trial's rationality under the experts' Q) sits beside the NLL: it says how
# sharply the trial follows Q's ranking, which a per-frame likelihood averages away.
CLASSIFIER_FEATURES = (
    "nll",
    "baseline_nll",
    "nll_gain",
    "rank_pct",
    "alarms_per_min",
    "beta_hat",
)


# The state-free control: the expert action frequencies' NLL alone, which cannot see how
# actions depend on the state (reported beside the full classifier).
STATE_FREE_FEATURES = ("baseline_nll",)


def mean_finite(values: Sequence[float]) -> float:
    vals = [v for v in values if v is not None and math.isfinite(v)]
    return float(np.mean(vals)) if vals else float("nan")


def protocol_text(cv: CrossValidation, vocabulary: str, matched: bool = False) -> str:
    """Two sentences on how the scheme's features and classifier were fit (``matched``:
    the user-out rows' one model per expert user)."""
    group = "supertrial" if cv.scheme == "SuperTrialOut" else "user"
    vocab = {
        "experts": "action vocabulary included",
        "train": "action vocabulary on every trial outside it, labels unused",
        "all": "action vocabulary on every trial, test trials included",
    }[vocabulary]
    if matched and cv.scheme == "UserOut":
        text = (
            f"Leave-one-user-out, matched: each trial is scored by one expert model per expert "
            f"user outside its user, each fit on that user's trials alone ({vocab}), its "
            f"features the mean over them, whatever the trial's label. Nested: the classifier "
            f"for a held-out user is trained on the other trials, each scored in the same way "
            f"by the models of the expert users outside both its own user and the held-out one."
        )
    else:
        text = (
            f"Leave-one-{group}-out: each trial is scored by an expert model fit on the experts "
            f"outside its {group} ({vocab}), whatever the trial's label. Nested: "
            f"the classifier for a held-out {group} is trained on the other trials, each "
            f"scored by a model trained on the experts outside both its own {group} and the "
            f"held-out one."
        )
    if any(r.fallback for rows in cv.train.values() for r in rows):
        text += (
            f" Where no expert is left outside both, a row's models exclude its supertrial "
            f"instead (its {group} seen, which no test row's model has)."
        )
    return text


def task_metrics(
    task: str,
    trials: Sequence[Trial],
    rows: list[dict[str, Any]],
    cvs: dict[str, CrossValidation],
    cfg: JigsawsConfig,
    space: ActionSpace,
    vocabulary: str,
    gesture_features: dict[str, dict[Any, tuple[str, ...]]] | None = None,
) -> dict[str, Any]:
    """The task's metrics from its rows; ``gesture_features[scheme][g]`` (rewards per
    gesture): per-gesture columns of a second classifier for held-out group g, read beside
    the usual ones.

    Every statistic of the rows (``by_skill``, ``ordering``, ``spearman``) reads the rows
    that are held out (``row["held_out"]``: scored by a model not fit on the trial); the
    others, experts of a supertrial with no expert outside it (and, under the "train"
    vocabulary, that supertrial's other trials, which the all-experts model's vocabulary
    clustered), are named in ``not_held_out``.
    """
    not_held = [r["trial"] for r in rows if not r.get("held_out", True)]
    rows = [r for r in rows if r.get("held_out", True)]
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
        "beta_hat",
    )
    for skill in SKILLS:
        group = [r for r in rows if r["skill"] == skill]
        entry: dict[str, Any] = {
            "trials": len(group),
            "frames": int(sum(r["frames"] for r in group)),
        }
        for k in keys:
            entry[k] = mean_finite([r[k] for r in group if k in r])
        for k in cfg.ks:
            if f"top{k}" in (group[0] if group else {}):
                entry[f"top{k}"] = mean_finite([r[f"top{k}"] for r in group])
        by_skill[skill] = entry
    held_experts = [r for r in rows if r["skill"] == "E"]
    nll = {s: by_skill[s]["nll"] for s in SKILLS}
    gain = {s: by_skill[s]["nll_gain"] for s in SKILLS}
    ordering: dict[str, Any] = {
        "nll": nll,
        "expert_lt_intermediate_lt_novice": skill_ordering(nll),
        "nll_gain": gain,
    }
    classification: dict[str, Any] = {}
    not_run: dict[str, str] = {}
    for scheme in cfg.schemes:
        cv = cvs.get(scheme)
        if cv is None or not cv.test:
            not_run[scheme] = scheme_not_run(scheme, trials)
            continue
        test = [cv.test[t.name].row for t in trials if t.name in cv.test]
        train_rows = {g: [r.row for r in rs] for g, rs in cv.train.items()}
        c = classify_skill(test, cv.group_key, train_rows=train_rows)
        free = classify_skill(
            test, cv.group_key, train_rows=train_rows, features=STATE_FREE_FEATURES
        )
        c["state_free"] = {k: free[k] for k in ("micro_accuracy", "macro_accuracy", "features")}
        if gesture_features is not None:
            c["gesture_features"] = _gesture_classifier(
                test, cv.group_key, train_rows, gesture_features.get(scheme, {})
            )
        c["protocol"] = protocol_text(cv, vocabulary, matched=cfg.user_out == "matched")
        c["fits"] = len(cv.fits())
        c["training_rows"] = sum(len(rs) for rs in cv.train.values())
        c["fallback_rows"] = sum(r.fallback for rs in cv.train.values() for r in rs)
        c["dropped_rows"] = sum(len(d) for d in cv.dropped.values())
        c["test_rows"] = len(test)
        classification[scheme] = c
    out = {
        "task": task,
        "n_trials": len(trials),
        "n_frames": int(sum(t.n_frames for t in trials)),
        "n_actions": space.n_actions,
        "by_skill": by_skill,
        "held_out_expert_nll": mean_finite([r["nll"] for r in held_experts]),
        "not_held_out": not_held,
        "ordering": ordering,
        "classification": classification,
        "schemes_not_run": not_run,
        "spearman": correlations(rows),
    }
    louo = cvs.get("UserOut")
    if louo is not None:
        # The same by operator: held-out experts scored without their own surgeon.
        urows = [r.row for r in louo.test.values()]
        out["by_skill_user_out"] = {
            s: {
                "trials": sum(r["skill"] == s for r in urows),
                **{
                    k: mean_finite([r[k] for r in urows if r["skill"] == s])
                    for k in ("nll", "baseline_nll", "nll_gain", "alarms_per_min", "beta_hat")
                },
            }
            for s in SKILLS
        }
        unll = {s: out["by_skill_user_out"][s]["nll"] for s in SKILLS}
        ordering["nll_user_out"] = unll
        ordering["expert_lt_intermediate_lt_novice_user_out"] = skill_ordering(unll)
        out["spearman_user_out"] = correlations(urows)
    return out


GESTURE_CLASSIFIER_NOT_RUN = (
    "no fold has a per-gesture column: no gesture has its own reward in every model "
    "behind any fold's rows, so the classifier would read the usual features alone"
)


def _gesture_classifier(
    test: Sequence[dict[str, Any]],
    group_key: str,
    train_rows: dict[Any, Sequence[dict[str, Any]]],
    columns: Mapping[Any, Sequence[str]],
) -> dict[str, Any]:
    """The second classifier, reading ``columns[g]`` (per-gesture columns of held-out
    group g) beside ``CLASSIFIER_FEATURES``: ``classify_skill``'s accuracies, confusion
    and features, ``folds`` and ``folds_with_gesture_columns``, and ``not_run`` (None, or
    why no classifier with per-gesture scores was run: where no fold has a column, it
    would be the usual classifier again, so its accuracies are None, not that one's)."""
    both = {group: (*CLASSIFIER_FEATURES, *cols) for group, cols in columns.items()}
    with_columns = sum(bool(cols) for cols in columns.values())
    out: dict[str, Any] = {"folds": len(columns), "folds_with_gesture_columns": with_columns}
    if not with_columns:
        return {
            "micro_accuracy": None,
            "macro_accuracy": None,
            "confusion": None,
            "features": {str(g): list(f) for g, f in both.items()},
            **out,
            "not_run": GESTURE_CLASSIFIER_NOT_RUN,
        }
    g = classify_skill(test, group_key, train_rows=train_rows, features=both)
    keep = ("micro_accuracy", "macro_accuracy", "confusion", "features")
    return {**{k: g[k] for k in keep}, **out, "not_run": None}


def skill_ordering(nll: Mapping[str, float | None]) -> bool | None:
    """Whether the NLL per frame rises E < I < N over the skill levels scored (a level
    of no trial has a NaN or None NLL and is left out); None where fewer than two levels
    were scored: nothing was compared, so the ordering is neither found nor refuted."""
    scored = [float(v) for v in (nll.get(s) for s in ("E", "I", "N")) if is_finite_number(v)]
    if len(scored) < 2:
        return None
    return all(a < b for a, b in itertools.pairwise(scored))


def scheme_not_run(scheme: str, trials: Sequence[Trial]) -> str:
    """Why ``scheme`` classified no trial: what its folds lack in ``trials``."""
    key = SCHEME_GROUPS[scheme]
    groups = sorted({str(group_of(t, key)) for t in trials if t.skill == "E"})
    what = "users" if scheme == "UserOut" else "supertrials"
    return (
        f"{scheme} needs experts in at least two {what} (a held-out group's model learns "
        f"from the experts outside it); the experts here are in {len(groups)} "
        f"{what if len(groups) != 1 else what[:-1]}: "
        f"{', '.join(groups) or 'none'}"
    )


def correlations(rows: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Spearman correlations of the per-trial scores with GRS and the skill level."""
    grs = np.array([r["grs"] for r in rows], dtype=float)
    level = np.array([SKILL_LEVEL[r["skill"]] for r in rows], dtype=float)
    corr: dict[str, Any] = {}
    for name, sign, key in (
        ("neg_nll", -1, "nll"),
        ("nll_gain", 1, "nll_gain"),
        ("neg_alarms_per_min", -1, "alarms_per_min"),
        ("neg_baseline_nll", -1, "baseline_nll"),
        ("beta_hat", 1, "beta_hat"),
    ):
        v = sign * np.array([r.get(key, np.nan) for r in rows], dtype=float)
        corr[name] = {"grs": safe_spearman(v, grs), "skill": safe_spearman(v, level)}
    return corr


def safe_spearman(x: np.ndarray, y: np.ndarray) -> float:
    """``spearman`` over the entries finite in both ``[n]`` arrays; nan for fewer than 3
    (``spearman`` itself gives nan where either is constant)."""
    ok = np.isfinite(x) & np.isfinite(y)
    return spearman(x[ok], y[ok]) if ok.sum() >= 3 else float("nan")


def classify_skill(
    rows: Sequence[dict[str, Any]],
    group_key: str,
    train_rows: dict[Any, Sequence[dict[str, Any]]] | None = None,
    features: Sequence[str] | Mapping[Any, Sequence[str]] = CLASSIFIER_FEATURES,
) -> dict[str, Any]:
    """Cross-validated N / I / E classification from per-trial scores.

    A ``Pipeline`` of ``SimpleImputer`` (a missing feature: the training rows' mean),
    ``StandardScaler`` and multinomial ``LogisticRegression`` on
    ``features`` (default ``CLASSIFIER_FEATURES``; ``STATE_FREE_FEATURES`` for the
    state-free control; a mapping: held-out group g's own, ``features[g]``) is fit per
    held-out group (supertrial or subject, ``group_key``; ``LeaveOneGroupOut`` over
    ``rows``) and predicts that group's rows.
    It is trained on ``train_rows[g]`` for held-out group ``g`` where given (nested
    cross-validation: rows scored without ``g``, see ``vrirl.experiments.jigsaws.
    run_task``), else on the rows of the other groups. Returns micro accuracy (fraction of
    trials right) and macro accuracy (mean recall per class), both None where the rows
    hold fewer than two skill levels (``skill_levels``: those they hold, nothing to tell
    apart), the confusion matrix (rows true
    N, I, E; columns predicted), the features (per group, for a mapping), the
    predictions by trial name, and ``constant_folds``: held-out group -> the level all its
    rows were given where the training rows held fewer than two levels (the one they hold,
    or ``"E"`` with none), so that no classifier could be fit; those rows count in the
    accuracies.
    """
    per_group = isinstance(features, Mapping)

    def names(g: Any) -> tuple[str, ...]:
        if isinstance(features, Mapping):
            return tuple(features[g])
        return tuple(features)

    def table(rs: Sequence[dict[str, Any]], keys: tuple[str, ...]) -> np.ndarray:
        x = np.array([[float(r.get(k, np.nan)) for k in keys] for r in rs])
        # A missing feature stays missing (NaN) for the pipeline's imputer: a 0 would be a
        # value of its own (b = 0 is "no better than pi0").
        return np.where(np.isfinite(x), x, np.nan).reshape(len(rs), len(keys))

    y = np.array([r["skill"] for r in rows])
    groups = np.array([r[group_key] for r in rows])
    pred = np.empty_like(y)
    constant: dict[str, str] = {}
    for tr, te in leave_one_group_out(groups):
        g = rows[te[0]][group_key]
        keys = names(g)
        x = table(rows, keys)
        if train_rows is None:
            train_x, train_y = x[tr], y[tr]
        else:
            fold = train_rows.get(g, [])
            train_x, train_y = table(fold, keys), np.array([r["skill"] for r in fold])
        if len(np.unique(train_y)) < 2:
            # No classifier to fit: the one level its training rows hold, or with none the
            # expert level; listed, since these rows count in the accuracies.
            pred[te] = train_y[0] if train_y.size else "E"
            constant[str(g)] = str(pred[te[0]])
            continue
        clf = Pipeline(
            [
                # The training rows' mean stands in for a missing feature (a column with
                # none: 0, standardised away), so a test row's gap reads the training data.
                ("impute", SimpleImputer(strategy="mean", keep_empty_features=True)),
                ("scale", StandardScaler()),
                ("logreg", LogisticRegression(C=1.0, max_iter=5000)),
            ]
        )
        # One thread: a six-feature regression gains nothing from BLAS threads, and on
        # busy cores their hand-offs cost more than the fit.
        with threadpool_limits(limits=1):
            clf.fit(train_x, train_y)
            pred[te] = clf.predict(x[te])
    labels = [s for s in ("N", "I", "E") if s in set(y)]
    confusion = [
        [int(np.sum((y == t) & (pred == p))) for p in ("N", "I", "E")] for t in ("N", "I", "E")
    ]
    recalls = [float(np.mean(pred[y == s] == s)) for s in labels]
    # With one level among the rows scored, every prediction of it is "right" whatever
    # the model: no skill was told apart, so no accuracy is reported.
    told_apart = len(labels) >= 2
    return {
        "micro_accuracy": float(np.mean(pred == y)) if told_apart else None,
        "macro_accuracy": float(np.mean(recalls)) if told_apart else None,
        "skill_levels": labels,
        "confusion": confusion,
        "labels": ["N", "I", "E"],
        "features": (
            {str(g): list(names(g)) for g in dict.fromkeys(groups.tolist())}
            if per_group
            else list(names(None))
        ),
        "predictions": {r["trial"]: str(p) for r, p in zip(rows, pred, strict=True)},
        "constant_folds": constant,
    }
