"""The JIGSAWS skill classifier's cross-validation is leak-free and label-blind.

An audit that does not trust the experiment's own bookkeeping: ``SurgicalModel.build``,
``fit`` and ``score``, ``fit_action_space`` and ``classify_skill`` are wrapped so that the
test records which trials each scoring model (and its action vocabulary) was fit on, which
model scored each feature row, and which rows the classifier of each outer fold was trained
on and tested on. Then:

- no feature row of a fold's test group, nor of its classifier's training rows, comes from
  a model (or vocabulary) that saw the test group;
- a classifier training row of group h comes from a model that did not see h (nested
  cross-validation), except where no expert outside both groups is left, where it excludes
  the row's own supertrial (the documented fallback);
- a trial's feature rows do not change when only its label changes;
- with skill labels permuted among users, user-out accuracy falls to chance.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import numpy as np
import pytest

import vrirl.experiments.jigsaws as jig
from vrirl.datasets.jigsaws import Trial
from vrirl.datasets.synthetic import make_synthetic_jigsaws
from vrirl.surgical import SurgicalConfig, SurgicalModel

SCHEME_GROUP = {"SuperTrialOut": "supertrial", "UserOut": "subject"}
# The rows' group keys as ``Trial`` attributes.
TRIAL_ATTR = {"supertrial": "trial", "subject": "subject"}
_TAG = "_audit_model"


pytestmark = pytest.mark.usefixtures("one_thread")


def _cfg(epochs: int = 2, schemes: tuple[str, ...] = ("SuperTrialOut", "UserOut")) -> Any:
    surgical = SurgicalConfig(
        n_actions=12, hidden=(8, 8), epochs=epochs, batch_size=32, lr=1e-2, device="cpu"
    )
    return jig.JigsawsConfig(surgical=surgical, schemes=schemes, ks=(1, 5))


@pytest.fixture(scope="module")
def trials() -> list[Trial]:
    # Two expert users (D, E), two intermediates (C, F) and a novice (B): both schemes run,
    # and the user-out scheme meets the fold without any expert left (outer D, inner E).
    return make_synthetic_jigsaws(scale=0.05, seed=0, tasks="Suturing", subjects="BCDEF")


class Audit:
    """Records, through wrappers, what every scoring model saw and what each fold used."""

    def __init__(self, monkeypatch: pytest.MonkeyPatch) -> None:
        self.acc_owner: dict[int, str] = {}  # id(acceleration array) -> trial name
        self.keep: list[Any] = []  # keeps the recorded objects alive, so ids stay unique
        self.space_trials: dict[int, set[str]] = {}  # id(ActionSpace) -> trials clustered
        self.model_vocab: dict[int, set[str]] = {}  # id(model) -> its vocabulary's trials
        self.model_train: dict[int, set[str]] = {}  # id(model) -> trials it was fit on
        self.calls: list[tuple[list[dict], str, dict | None]] = []
        accelerations, fit_space = jig.trial_accelerations, jig.fit_action_space
        build, fit, score = SurgicalModel.build, SurgicalModel.fit, SurgicalModel.score
        classify = jig.classify_skill
        audit = self

        def trial_accelerations(trial: Trial, *args: Any, **kw: Any) -> np.ndarray:
            out = accelerations(trial, *args, **kw)
            audit.acc_owner[id(out)] = trial.name
            audit.keep.append(out)
            return out

        def fit_action_space(accs: Sequence[np.ndarray], *args: Any, **kw: Any) -> Any:
            space = fit_space(accs, *args, **kw)
            audit.space_trials[id(space)] = {audit.acc_owner[id(a)] for a in accs}
            audit.keep.append(space)
            return space

        def build_(cls: type, config: Any, train: Sequence[Trial], space: Any) -> Any:
            model = build(config, train, space)
            audit.model_vocab[id(model)] = audit.space_trials[id(space)]
            audit.keep.append(model)
            return model

        def fit_(self: SurgicalModel, train: Sequence[Trial], *args: Any, **kw: Any) -> Any:
            audit.model_train[id(self)] = {t.name for t in train}
            return fit(self, train, *args, **kw)

        def score_(self: SurgicalModel, trial: Trial, *args: Any, **kw: Any) -> Any:
            s = score(self, trial, *args, **kw)
            s.summary[_TAG] = id(self)  # rows copy the summary, so the tag reaches them
            return s

        def classify_skill(rows: Sequence[dict], group_key: str, *args: Any, **kw: Any) -> Any:
            train_rows = kw.get("train_rows", args[0] if args else None)
            audit.calls.append((list(rows), group_key, train_rows))
            return classify(rows, group_key, *args, **kw)

        monkeypatch.setattr(jig, "trial_accelerations", trial_accelerations)
        monkeypatch.setattr(jig, "fit_action_space", fit_action_space)
        monkeypatch.setattr(SurgicalModel, "build", classmethod(build_))
        monkeypatch.setattr(SurgicalModel, "fit", fit_)
        monkeypatch.setattr(SurgicalModel, "score", score_)
        monkeypatch.setattr(jig, "classify_skill", classify_skill)

    def seen(self, row: dict) -> set[str]:
        """Every trial the model that scored ``row`` saw: its vocabulary and its fit."""
        model = row[_TAG]
        return self.model_vocab[model] | self.model_train[model]

    def folds(self) -> dict[str, dict[Any, tuple[list[dict], list[dict]]]]:
        """Per scheme, per outer group: the classifier's (test rows, training rows)."""
        out: dict[str, dict[Any, tuple[list[dict], list[dict]]]] = {}
        for rows, key, train_rows in self.calls:
            scheme = {v: k for k, v in SCHEME_GROUP.items()}[key]
            per: dict[Any, tuple[list[dict], list[dict]]] = {}
            for g in sorted({r[key] for r in rows}):
                test = [r for r in rows if r[key] == g]
                train = (
                    list(train_rows[g])
                    if train_rows is not None
                    else [r for r in rows if r[key] != g]
                )
                per[g] = (test, train)
            out[scheme] = per
        return out


def _features(audit: Audit) -> dict[tuple[str, Any, str, str], tuple[float, ...]]:
    """Every classifier feature row by (scheme, outer group, role, trial)."""
    out = {}
    for scheme, per in audit.folds().items():
        for g, (test, train) in per.items():
            for role, rows in (("test", test), ("train", train)):
                for r in rows:
                    out[(scheme, g, role, r["trial"])] = tuple(
                        float(r[k]) for k in jig.CLASSIFIER_FEATURES
                    )
    return out


def test_no_feature_row_comes_from_a_model_that_saw_the_test_group(trials, monkeypatch):
    audit = Audit(monkeypatch)
    jig.run_task("Suturing", trials, _cfg())
    folds = audit.folds()
    assert set(folds) == {"SuperTrialOut", "UserOut"}
    by_name = {t.name: t for t in trials}
    for scheme, per in folds.items():
        key = SCHEME_GROUP[scheme]

        def group_of(t: Trial, key: str = key) -> Any:
            return getattr(t, TRIAL_ATTR[key])

        for g, (test, train) in per.items():
            group = {t.name for t in trials if group_of(t) == g}
            assert {r["trial"] for r in test} == group
            assert train, (scheme, g)
            for r in [*test, *train]:
                leaked = audit.seen(r) & group
                assert not leaked, f"{scheme} fold {g}: {r['trial']} scored by a model on {leaked}"
            for r in train:
                # Nested: a training row's model did not see the row's own group either,
                # unless no expert outside both groups is left; then it excludes the row's
                # supertrial (and so the row itself).
                h = r[key]
                own = {t.name for t in trials if group_of(t) == h}
                left = [t for t in trials if t.skill == "E" and group_of(t) not in (g, h)]
                if left:
                    assert not audit.model_train[r[_TAG]] & own, (scheme, g, r["trial"])
                else:
                    st = by_name[r["trial"]].trial
                    same = {t.name for t in trials if t.trial == st}
                    assert not audit.model_train[r[_TAG]] & same, (scheme, g, r["trial"])
            # The vocabulary of every model in the fold was fit without the test group.
            assert not any(audit.model_vocab[r[_TAG]] & group for r in [*test, *train])


def test_features_do_not_depend_on_the_trials_own_label(trials, monkeypatch):
    """Relabelling one novice trial as an expert leaves every feature row of that trial (as
    a test row and as a classifier training row, in every fold of both schemes) unchanged."""
    victim = "Suturing_B002"
    flipped = [dataclasses.replace(t, skill="E") if t.name == victim else t for t in trials]
    feats = []
    for data in (trials, flipped):
        with monkeypatch.context() as m:
            audit = Audit(m)
            jig.run_task("Suturing", data, _cfg())
            feats.append(_features(audit))
    mine = [k for k in feats[0] if k[3] == victim]
    assert {k[0] for k in mine} == {"SuperTrialOut", "UserOut"}
    assert {k[2] for k in mine} == {"test", "train"}
    for k in mine:
        assert k in feats[1], k
        np.testing.assert_allclose(feats[1][k], feats[0][k], rtol=1e-6, atol=1e-6, err_msg=str(k))


# Macro accuracy (mean recall over N, I, E) of a classifier whose predictions do not depend
# on the labels is 1/3 in expectation whatever the class sizes (the recalls sum to one);
# leave-one-user-out's known negative bias under the null (holding out a user thins its
# class in training) pulls it lower, and a leak would push it up. The band: every
# permutation at most NULL_MAX, their mean at most CHANCE; the true labels (the control) at
# least CONTROL, above every null value the band accepts, so that a pipeline that cannot
# classify fails the control instead of passing the null trivially. On the synthetic data,
# where skill is goal-directedness alone (matched action frequencies), the tiny problem
# here (scale 0.05, 12 actions, 4 epochs) gives the control 0.53 against a null of 0.12,
# 0.17, 0.20 and 0.22; at the --synthetic preset the control is 0.63-0.93.
CONTROL = 0.45
NULL_MAX = 0.40
CHANCE = 1.0 / 3.0
N_PERMUTATIONS = 4


def _permutations(users: list[str], skills: list[str], n: int, seed: int) -> list[list[str]]:
    """``n`` distinct permutations of ``skills`` over ``users``, none the true one."""
    rng = np.random.default_rng(seed)
    out: list[list[str]] = []
    while len(out) < n:
        p = [str(s) for s in rng.permutation(skills)]
        if p != skills and p not in out:
            out.append(p)
    return out


def test_user_out_accuracy_falls_to_chance_with_labels_permuted_among_users():
    trials = make_synthetic_jigsaws(scale=0.05, seed=0, tasks="Suturing")
    users = sorted({t.subject for t in trials})
    skills = [next(t.skill for t in trials if t.subject == u) for u in users]
    cfg = _cfg(epochs=4, schemes=("UserOut",))

    def macro(labels: list[str]) -> float:
        by_user = dict(zip(users, labels, strict=True))
        data = [dataclasses.replace(t, skill=by_user[t.subject]) for t in trials]
        c = jig.run_task("Suturing", data, cfg).metrics["classification"]["UserOut"]
        return float(c["macro_accuracy"])

    control = macro(skills)
    null = [macro(p) for p in _permutations(users, skills, N_PERMUTATIONS, seed=0)]
    assert control >= CONTROL, (control, null)
    assert max(null) <= NULL_MAX, null
    assert np.mean(null) <= CHANCE, null


def test_fits_in_worker_processes_equal_the_fits_in_this_one(trials):
    """``workers=2`` fits each distinct model in a separate process from its spec and seed
    alone, so every feature row, model and fit count equals the one-process run (whose
    models the audits above trace), to the bit."""
    cfg = _cfg(epochs=1, schemes=("SuperTrialOut",))
    one = jig.run_task("Suturing", trials, cfg)
    two = jig.run_task("Suturing", trials, dataclasses.replace(cfg, workers=2))
    assert two.metrics["fits"] == one.metrics["fits"] > 2
    assert [r["trial"] for r in two.rows] == [r["trial"] for r in one.rows]
    for a, b in zip(one.rows, two.rows, strict=True):
        assert a.keys() == b.keys()
        for k, v in a.items():
            assert v == b[k] or (isinstance(v, float) and np.isnan(v) and np.isnan(b[k])), k
    for scheme, cv in one.cv.items():
        other = two.cv[scheme]
        assert {n: r.fit for n, r in cv.test.items()} == {n: r.fit for n, r in other.test.items()}
        for g, rows in cv.train.items():
            assert [r.row for r in rows] == [r.row for r in other.train[g]]
