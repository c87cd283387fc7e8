"""The JIGSAWS evaluation's cross-validation plan: which model, fit on which trials, scores
which row (the protocol of ``vrirl.experiments.jigsaws``, whose module docstring states it).

A model is named by the trials it saw (``FitSpec``); ``plan_scheme`` lays out one scheme's
outer folds (scikit-learn's ``LeaveOneGroupOut``) and, nested, the classifier training rows
of each, with the models that score every row; ``task_plans`` does so for both schemes and
the all-experts model, and ``fit_specs`` / ``scored_by`` list the distinct models and the
trials each scores. Labels choose only whose trials a model trains on (the experts outside
the excluded groups); which models score a row depends on the groups the row and its fold
exclude, and so, under user-out, on the row's own label only through its own user being
excluded (a held-out expert leaves one expert model fewer; README). Pure functions of the
trials' names, groups and labels: no model is fit here.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from sklearn.model_selection import LeaveOneGroupOut

from vrirl.datasets.jigsaws import Trial
from vrirl.experiments.jigsaws_config import JigsawsConfig

__all__ = [
    "SCHEME_GROUPS",
    "CrossValidation",
    "FitSpec",
    "Fold",
    "ScoredRow",
    "fit_specs",
    "group_of",
    "leave_one_group_out",
    "plan_scheme",
    "scored_by",
    "task_plans",
]

# Cross-validation schemes and the row key (a trial's supertrial or operator) they group by.
SCHEME_GROUPS = {"SuperTrialOut": "supertrial", "UserOut": "subject"}


@dataclass(frozen=True)
class FitSpec:
    """What one scoring model was fit on, as sorted trial names: its identity.

    ``vocabulary``: the trials whose accelerations the action clusters and their
    standardisation were fit on (``train`` itself by default; see ``VOCABULARIES``);
    ``train``: the expert trials the state scaling, the state-free baseline and the VR
    function were fit on. Two uses with equal specs share one fit.
    """

    vocabulary: tuple[str, ...]
    train: tuple[str, ...]

    def saw(self) -> frozenset[str]:
        """Every trial this model's fit read (its vocabulary's and its training trials)."""
        return frozenset(self.vocabulary) | frozenset(self.train)


@dataclass
class ScoredRow:
    """One trial's feature row (the evaluation's per-trial keys) and the model that scored
    it.

    ``fallback``: scored by the supertrial fallback of a nested fold (module docstring).
    ``fits``: where the row is the mean of the rows of several models (the matched
    user-out scorers, one model per expert user), all of them, ``fit`` the first; empty
    where ``fit`` alone scored it.
    """

    row: dict[str, Any]
    fit: FitSpec
    fallback: bool = False
    fits: tuple[FitSpec, ...] = ()

    def specs(self) -> tuple[FitSpec, ...]:
        """Every model whose scores the row holds."""
        return self.fits or (self.fit,)


@dataclass
class CrossValidation:
    """One scheme's out-of-group features, per outer group (see the module docstring).

    ``test[trial]``: the trial's row scored by its outer fold's model(s), trained without
    the trial's group; ``train[g]``: the classifier's training rows for outer group ``g``
    (empty unless nested), each scored by models trained without ``g`` and without the
    row's own group (or, ``fallback``, its supertrial); ``dropped[g]``: outer-training
    trials that no model could score (no expert left); ``curves``: NLL per frame by skill
    per epoch of the outer models on their held-out groups (``vrirl.experiments.jigsaws``' curves).
    """

    scheme: str
    group_key: str
    test: dict[str, ScoredRow]
    train: dict[Any, list[ScoredRow]]
    dropped: dict[Any, list[str]]
    curves: dict[str, Any]

    def fits(self) -> set[FitSpec]:
        """The distinct models behind this scheme's rows."""
        rows = [*self.test.values(), *(r for rs in self.train.values() for r in rs)]
        return {spec for r in rows for spec in r.specs()}

    def fold_fits(self) -> dict[Any, set[FitSpec]]:
        """Per outer group g, the distinct models behind its fold's rows: g's test rows and
        its classifier's training rows, none of them trained on g."""
        out: dict[Any, set[FitSpec]] = {}
        for r in self.test.values():
            out.setdefault(r.row[self.group_key], set()).update(r.specs())
        for g, rows in self.train.items():
            out.setdefault(g, set()).update(spec for r in rows for spec in r.specs())
        return out


def group_of(trial: Trial, key: str) -> Any:
    """The trial's group under a scheme's ``key`` (``SCHEME_GROUPS``' values)."""
    return trial.trial if key == "supertrial" else trial.subject


def leave_one_group_out(groups: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """Leave-one-group-out ``(train, test)`` index pairs over ``groups [n]``; a single
    group is one test fold with nothing to train on."""
    if len(np.unique(groups)) < 2:
        return [(np.zeros(0, dtype=np.int64), np.arange(len(groups)))]
    dummy = np.zeros((len(groups), 1))
    return list(LeaveOneGroupOut().split(dummy, groups=groups))


def _experts(trials: Sequence[Trial], idx: Sequence[int]) -> tuple[str, ...]:
    return tuple(sorted(trials[i].name for i in idx if trials[i].skill == "E"))


@dataclass
class Fold:
    """One outer fold's plan: the held-out group, its trials and the models whose mean
    features score them (empty: no expert outside the group), and each classifier training
    row's (trial, models, fallback)."""

    group: Any
    test: list[str]
    outer: tuple[FitSpec, ...]
    inner: list[tuple[str, tuple[FitSpec, ...], bool]]


def plan_scheme(
    trials: Sequence[Trial], key: str, nested: bool, vocabulary: str, matched: bool = False
) -> list[Fold]:
    """The folds of one scheme (grouped by ``key``): which models score which row.

    Labels choose only whose trials a model trains on (the experts outside the excluded
    groups); which models score a trial depend on the trial's group, never its label.
    ``matched``: a row is scored by one model per expert user outside the excluded groups
    (its features the mean over them), not by one model on all of those users' trials, so
    that every row, test or training, is scored by models of one operator each.
    """
    groups = np.array([group_of(t, key) for t in trials])
    every = tuple(sorted(t.name for t in trials))
    folds = []

    def scorers(idx: Sequence[int]) -> tuple[FitSpec, ...]:
        """The models on the expert trials among ``idx`` (the trials a row's models may
        see): one, or one per operator. The vocabulary: those experts' own trials
        (``"experts"``), every trial among ``idx`` (``"train"``: so an inner row's, as a
        test row's, is clustered without the row's group) or every trial (``"all"``)."""
        seen = tuple(sorted(trials[i].name for i in idx))
        vocab = {"train": seen, "all": every}.get(vocabulary)

        def spec(train: tuple[str, ...]) -> FitSpec:
            return FitSpec(train if vocab is None else vocab, train)

        if not matched:
            train = _experts(trials, idx)
            return (spec(train),) if train else ()
        users = sorted({trials[i].subject for i in idx if trials[i].skill == "E"})
        return tuple(
            spec(_experts(trials, [i for i in idx if trials[i].subject == u])) for u in users
        )

    for tr, te in leave_one_group_out(groups):
        outer = scorers(tr)
        inner: list[tuple[str, tuple[FitSpec, ...], bool]] = []
        if nested and outer:
            for itr, ite in leave_one_group_out(groups[tr]):
                both_out = scorers(tr[itr])
                for i in tr[ite]:
                    if both_out:
                        inner.append((trials[i].name, both_out, False))
                        continue
                    # No expert outside g and h: leave out the row's supertrial instead.
                    same = trials[i].trial
                    rest = scorers([j for j in tr if trials[j].trial != same])
                    inner.append((trials[i].name, rest, True))
        folds.append(Fold(group_of(trials[te[0]], key), [trials[i].name for i in te], outer, inner))
    return folds


def task_plans(trials: Sequence[Trial], cfg: JigsawsConfig, vocabulary: str) -> dict[str, Any]:
    """Each scheme's folds and the all-experts model's spec, for trials with frames.

    Supertrial-out always runs (its rows are the paper's evaluation), nested when it is one
    of ``cfg.schemes``; user-out runs when asked for and there are two expert users.
    """
    experts = [t for t in trials if t.skill == "E"]
    plans: dict[str, Any] = {
        "SuperTrialOut": plan_scheme(
            trials, "supertrial", "SuperTrialOut" in cfg.schemes, vocabulary
        )
    }
    if "UserOut" in cfg.schemes and len({t.subject for t in experts}) > 1:
        matched = cfg.user_out == "matched"
        plans["UserOut"] = plan_scheme(trials, "subject", True, vocabulary, matched=matched)
    names = tuple(sorted(t.name for t in experts))
    vocab = names if vocabulary == "experts" else tuple(sorted(t.name for t in trials))
    final = FitSpec(vocab, names)
    return {"folds": plans, "final": final}


def fit_specs(plans: dict[str, Any]) -> list[FitSpec]:
    """Every distinct model the plans need, in the order they are first needed."""
    return list(dict.fromkeys([*scored_by(plans), plans["final"]]))


def scored_by(plans: dict[str, Any]) -> dict[FitSpec, list[str]]:
    """The trials each model of the plans scores (what the cross-validation asks of it):
    every outer model its fold's test trials, every inner model its training rows."""
    need: dict[FitSpec, list[str]] = {}
    for folds in plans["folds"].values():
        for f in folds:
            if not f.outer:
                continue
            for spec in f.outer:
                need.setdefault(spec, []).extend(f.test)
            for n, specs, _ in f.inner:
                for spec in specs:
                    need.setdefault(spec, []).append(n)
    return need
