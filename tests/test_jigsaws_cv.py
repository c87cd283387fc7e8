"""The JIGSAWS skill classifier's cross-validation is leak-free and label-blind.

An audit that does not trust the experiment's own bookkeeping: ``SurgicalModel.build``,
``fit`` and ``score``, ``fit_action_space`` and ``classify_skill`` are wrapped so that the
test records which trials each scoring model (and its action vocabulary) was fit on, every
score each model gave each trial, and which rows the classifier of each outer fold was
trained on and tested on. The models behind a feature row are found from the numbers
alone: the one set of recorded scores of the row's trial whose mean is the row (a matched
user-out row averages one model per expert user). Then:

- no feature row of a fold's test group, nor of its classifier's training rows, comes from
  a model (or vocabulary) that saw the test group;
- a classifier training row of group h comes from models that did not see h (nested
  cross-validation), except where no expert outside both groups is left, where they
  exclude the row's own supertrial (the documented fallback);
- matched user-out: every row is scored by one model per expert user outside the excluded
  users, each fit on all of that user's trials (on that user's trials outside the row's
  supertrial in the fallback);
- a trial's feature rows do not change when only its label changes;
- with skill labels permuted among users, user-out accuracy falls to chance.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import html as html_text
import itertools
import math
import os
import pickle
from collections.abc import Sequence
from typing import Any

import numpy as np
import pytest

import vrirl.experiments.jigsaws as jig
import vrirl.experiments.jigsaws_fits as jigsaws_fits
import vrirl.experiments.jigsaws_metrics as jigsaws_metrics
from vrirl.datasets.jigsaws import JigsawsDataset, Trial
from vrirl.datasets.synthetic import make_synthetic_jigsaws
from vrirl.experiments.jigsaws_plan import fit_specs, plan_scheme, task_plans
from vrirl.surgical import SurgicalConfig, SurgicalModel

SCHEME_GROUP = {"SuperTrialOut": "supertrial", "UserOut": "subject"}
# The rows' group keys as ``Trial`` attributes.
TRIAL_ATTR = {"supertrial": "trial", "subject": "subject"}
# The scores by which a row is traced to its models, and the most models one row averages.
_MATCH = ("nll", "baseline_nll", "nll_gain", "rank_pct", "beta_hat")
_MAX_SCORERS = 3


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
        # trial -> (model, its features of the trial) for every score given
        self.given: dict[str, list[tuple[int, np.ndarray]]] = {}
        accelerations = jigsaws_fits.trial_accelerations
        fit_space = jigsaws_fits.fit_action_space
        build, fit, score = SurgicalModel.build, SurgicalModel.fit, SurgicalModel.score
        classify = jigsaws_metrics.classify_skill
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
            feats = [s.beta_hat if k == "beta_hat" else s.summary[k] for k in _MATCH]
            audit.given.setdefault(trial.name, []).append((id(self), np.array(feats)))
            return s

        def classify_skill(rows: Sequence[dict], group_key: str, *args: Any, **kw: Any) -> Any:
            train_rows = kw.get("train_rows", args[0] if args else None)
            audit.calls.append((list(rows), group_key, train_rows))
            return classify(rows, group_key, *args, **kw)

        monkeypatch.setattr(jigsaws_fits, "trial_accelerations", trial_accelerations)
        monkeypatch.setattr(jigsaws_fits, "fit_action_space", fit_action_space)
        monkeypatch.setattr(SurgicalModel, "build", classmethod(build_))
        monkeypatch.setattr(SurgicalModel, "fit", fit_)
        monkeypatch.setattr(SurgicalModel, "score", score_)
        monkeypatch.setattr(jigsaws_metrics, "classify_skill", classify_skill)

    def scorers(self, row: dict) -> list[int]:
        """The models whose scores ``row`` holds: the one set of this trial's recorded
        scores (at most ``_MAX_SCORERS``) whose mean equals the row's features."""
        given = self.given[row["trial"]]
        x = np.array([float(row[k]) for k in _MATCH])
        found = [
            [m for m, _ in subset]
            for n in range(1, _MAX_SCORERS + 1)
            for subset in itertools.combinations(given, n)
            if np.allclose(np.mean([f for _, f in subset], axis=0), x, rtol=1e-12, atol=1e-12)
        ]
        assert len(found) == 1, (row["trial"], row["fold"], len(found))
        return found[0]

    def seen(self, row: dict) -> set[str]:
        """Every trial the models that scored ``row`` saw: their vocabularies and fits."""
        return {n for m in self.scorers(row) for n in self.model_vocab[m] | self.model_train[m]}

    def trained(self, row: dict) -> list[set[str]]:
        """The training trials of each model that scored ``row``."""
        return [self.model_train[m] for m in self.scorers(row)]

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
                # Nested: a training row's models did not see the row's own group either,
                # unless no expert outside both groups is left; then they exclude the row's
                # supertrial (and so the row itself).
                h = r[key]
                own = {t.name for t in trials if group_of(t) == h}
                left = [t for t in trials if t.skill == "E" and group_of(t) not in (g, h)]
                if not left:
                    st = by_name[r["trial"]].trial
                    own = {t.name for t in trials if t.trial == st}
                for fit in audit.trained(r):
                    assert not fit & own, (scheme, g, r["trial"])
            # The vocabulary of every model in the fold was fit without the test group.
            vocab = [audit.model_vocab[m] for r in [*test, *train] for m in audit.scorers(r)]
            assert not any(v & group for v in vocab)


@pytest.mark.parametrize("scheme", ["SuperTrialOut", "UserOut"])
@pytest.mark.parametrize("matched", [True, False])
def test_a_train_vocabulary_is_clustered_without_the_rows_own_group(trials, scheme, matched):
    """``vocabulary="train"`` (the action vocabulary on the trials a row's models may see,
    labels unused): a test row's vocabulary leaves out its group, and a classifier training
    row's of group h (held-out g) leaves out g and h, as its models do (the row's
    supertrial in the fallback), so that both kinds of row are built alike."""
    key = SCHEME_GROUP[scheme]
    by_name = {t.name: t for t in trials}

    def group(name: str, key: str = key) -> Any:
        return getattr(by_name[name], TRIAL_ATTR[key])

    folds = plan_scheme(trials, key, nested=True, vocabulary="train", matched=matched)
    checked = 0
    for fold in folds:
        g_names = {n for n in by_name if group(n) == fold.group}
        for spec in fold.outer:
            assert set(spec.vocabulary) == set(by_name) - g_names
        for name, specs, fallback in fold.inner:
            h = group(name)
            if fallback:
                st = by_name[name].trial
                left_out = g_names | {n for n, t in by_name.items() if t.trial == st}
            else:
                left_out = g_names | {n for n in by_name if group(n) == h}
            for spec in specs:
                assert set(spec.vocabulary) == set(by_name) - left_out, (fold.group, name)
                assert set(spec.train) <= set(spec.vocabulary)
                checked += 1
    assert checked > len(trials)


def _expert_users(trials: Sequence[Trial], excluded: set[str]) -> dict[str, set[str]]:
    """Each expert user outside ``excluded`` and the names of its expert trials."""
    out: dict[str, set[str]] = {}
    for t in trials:
        if t.skill == "E" and t.subject not in excluded:
            out.setdefault(t.subject, set()).add(t.name)
    return out


def test_matched_user_out_scores_every_row_by_one_model_per_other_expert_user(trials, monkeypatch):
    """Which models scored which user-out row: for a test row of user g, one model per
    expert user outside g, each on all of that user's trials (so a held-out novice gets
    the mean of model(D) and model(E), and a held-out expert D model(E) alone); for a
    training row of user h, one per expert user outside g and h; where none is left (g and
    h the two experts), the model on the experts outside g less the row's supertrial, and
    the row is counted as a fallback row. Pooled, each row has one model instead."""
    audit = Audit(monkeypatch)
    run = jig.run_task("Suturing", trials, _cfg(schemes=("UserOut",)))
    by_name = {t.name: t for t in trials}
    per = audit.folds()["UserOut"]
    singles, doubles, fallbacks = 0, 0, 0
    for g, (test, train) in per.items():
        for role, rows in (("test", test), ("train", train)):
            for r in rows:
                t = by_name[r["trial"]]
                excluded = {g} if role == "test" else {g, t.subject}
                expect = list(_expert_users(trials, excluded).values())
                if not expect:  # the fallback: the row's supertrial left out instead
                    expect = [
                        {n for n in names if by_name[n].trial != t.trial}
                        for names in _expert_users(trials, {g}).values()
                    ]
                    fallbacks += 1
                got = audit.trained(r)
                assert sorted(map(sorted, got)) == sorted(map(sorted, expect)), (g, role, r)
                singles += len(got) == 1
                doubles += len(got) == 2
    c = run.metrics["classification"]["UserOut"]
    assert fallbacks == c["fallback_rows"] == 10  # D's rows with E out, and E's with D out
    assert singles and doubles  # experts' rows by one model, the others' by two
    assert "matched" in c["protocol"]
    assert c["fits"] == len(run.cv["UserOut"].fits()) == 12  # model(D), (E), 5 + 5 fallbacks

    with monkeypatch.context() as m:
        pooled = Audit(m)
        cfg = dataclasses.replace(_cfg(schemes=("UserOut",)), user_out="pooled")
        jig.run_task("Suturing", trials, cfg)
    for test, train in pooled.folds()["UserOut"].values():
        assert all(len(pooled.scorers(r)) == 1 for r in [*test, *train])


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
# where skill is goal-directedness alone (matched action frequencies), the small problem
# here (scale 0.1, 12 actions, 6 epochs of batches of 64 at lr 2e-2; the matched user-out
# protocol's models are of one operator each, so scale 0.05 at 4 epochs leaves them too
# weak for a control of 0.45, and so does lr 1e-2 at these batches: 0.40) gives the control
# 0.58 against a null of 0.12, 0.13, 0.17 and 0.18 (batches of 32 at lr 1e-2, in twice the
# time: 0.68 against 0.13-0.22); at the --synthetic preset the control is 0.80-0.93.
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
    trials = make_synthetic_jigsaws(scale=0.1, seed=0, tasks="Suturing")
    users = sorted({t.subject for t in trials})
    skills = [next(t.skill for t in trials if t.subject == u) for u in users]
    cfg = _cfg(epochs=6, schemes=("UserOut",))
    cfg = dataclasses.replace(
        cfg, surgical=dataclasses.replace(cfg.surgical, batch_size=64, lr=2e-2)
    )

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


def test_the_workers_start_from_a_file_not_from_megabytes_through_their_spawn_pipe(
    trials, monkeypatch
):
    """A spawned worker reads its start-up arguments only after importing torch, and its
    parent writes them to the pipe in full first: the pool's arguments are a file's path,
    well under a pipe's buffer, so the parent spawns both workers at once and an interrupt
    is answered at once (the trials alone pickle to megabytes). The workers fit from that
    file what this process would (``test_fits_in_worker_processes_equal_the_fits_in_this_one``
    compares the fits themselves)."""
    started: list[tuple[Any, ...]] = []
    loaded: list[int] = []

    class Started(Exception):
        pass

    class RecordingPool:
        """Starts one worker here from the arguments a real pool would pickle, fits nothing."""

        def __init__(self, workers, mp_context, initializer, initargs):
            started.append(initargs)
            _in_this_process(initializer, initargs)
            loaded.append(len(jigsaws_fits._WORKER["Suturing"].by_name))

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            return False

        def submit(self, fn, task, spec, names):
            raise Started  # enough: the start is what is checked

    monkeypatch.setattr(jigsaws_fits, "ProcessPoolExecutor", RecordingPool)
    monkeypatch.setattr(jigsaws_fits, "_WORKER", {})
    cfg = dataclasses.replace(_cfg(epochs=1), workers=2)
    with pytest.raises(Started):
        jig.run_task("Suturing", trials, cfg)
    assert len(started) == 1 and loaded == [len(trials)]
    assert len(pickle.dumps(started[0])) < 4096 < len(pickle.dumps(trials))
    assert not os.path.exists(started[0][0])  # the file is gone with the pool


def _in_this_process(initializer: Any, initargs: tuple[Any, ...]) -> None:
    """A worker's start run here: it ignores SIGINT (a worker leaves Ctrl-C to its parent),
    which this process, the test run's, must not keep doing after."""
    import signal

    handler = signal.getsignal(signal.SIGINT)
    try:
        initializer(*initargs)
    finally:
        signal.signal(signal.SIGINT, handler)


def _inline_pool() -> tuple[type, list[int], list[tuple[str, Any]]]:
    """A process pool class that runs each job here, at submission, and the lists it
    records into: each pool's worker count, and each job's (task, spec) in order."""
    started: list[int] = []
    submitted: list[tuple[str, Any]] = []

    class InlinePool:
        def __init__(self, workers, mp_context, initializer, initargs):
            started.append(workers)
            _in_this_process(initializer, initargs)

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            return False

        def submit(self, fn, task, spec, names):
            submitted.append((task, spec))
            done: concurrent.futures.Future = concurrent.futures.Future()
            done.set_result(fn(task, spec, names))
            return done

    return InlinePool, started, submitted


def test_fit_jobs_go_to_the_pool_longest_first(trials, monkeypatch):
    """The worker pool receives the fit jobs in decreasing order of their work: 3 passes
    per epoch over the training frames, one per evaluation over the learning curve's
    frames, one over the scored frames (counted here from the rows each model scored), so
    that no process is left with a long fit while the other idles; the plan's own order
    is not that one."""
    pool, _, jobs = _inline_pool()
    monkeypatch.setattr(jigsaws_fits, "ProcessPoolExecutor", pool)
    epochs = 1
    cfg = dataclasses.replace(_cfg(epochs=epochs), workers=2)
    run = jig.run_task("Suturing", trials, cfg)
    by_name = {t.name: t for t in trials}

    def frames(names) -> int:
        return sum(by_name[n].n_frames for n in set(names))

    curve: dict[jig.FitSpec, set[str]] = {}
    scored: dict[jig.FitSpec, set[str]] = {}
    for cv in run.cv.values():
        for n, r in cv.test.items():
            for spec in r.specs():
                curve.setdefault(spec, set()).add(n)
                scored.setdefault(spec, set()).add(n)
        for rows in cv.train.values():
            for r in rows:
                for spec in r.specs():
                    scored.setdefault(spec, set()).add(r.row["trial"])

    def cost(spec: jig.FitSpec) -> int:
        passes = 3 * epochs * frames(spec.train) + (epochs + 1) * frames(curve.get(spec, ()))
        return passes + frames(scored.get(spec, ()))

    submitted = [spec for _, spec in jobs]
    costs = [cost(s) for s in submitted]
    assert len(submitted) == run.metrics["fits"] > 2
    assert costs == sorted(costs, reverse=True) and len(set(costs)) > 2
    plan = [cost(s) for s in fit_specs(task_plans(trials, cfg, cfg.vocabulary))]
    assert plan != sorted(plan, reverse=True)


def test_experts_the_all_experts_model_was_fit_on_are_in_no_statistic():
    # The experts (D, E) have trials in supertrial 1 alone: no expert is left outside it,
    # so its trials are scored by the all-experts model, which was fit on D001 and E001.
    trials = [
        t
        for t in make_synthetic_jigsaws(scale=0.05, seed=0, tasks="Suturing", subjects="BCDEF")
        if t.skill != "E" or t.trial == 1
    ]
    run = jig.run_task("Suturing", trials, _cfg(epochs=1, schemes=("SuperTrialOut",)))
    rows = {r["trial"]: r for r in run.rows}
    own = {"Suturing_D001", "Suturing_E001"}
    assert {n for n, r in rows.items() if not r["held_out"]} == own
    assert all(rows[n]["fold"] == "all_experts" for n in own)
    # The other trials of supertrial 1 were never trained on: held out, and counted.
    assert rows["Suturing_B001"]["fold"] == "all_experts" and rows["Suturing_B001"]["held_out"]
    m = run.metrics
    assert sorted(m["not_held_out"]) == sorted(own)
    assert m["by_skill"]["E"]["trials"] == 0 and math.isnan(m["by_skill"]["E"]["nll"])
    assert math.isnan(m["held_out_expert_nll"])
    held = [r for r in run.rows if r["held_out"]]
    for skill in ("I", "N"):
        nll = [r["nll"] for r in held if r["skill"] == skill]
        assert m["by_skill"][skill]["trials"] == len(nll) > 0
        assert m["by_skill"][skill]["nll"] == pytest.approx(float(np.mean(nll)))


@pytest.mark.parametrize("vocabulary", ["train", "all"])
def test_a_fallback_row_whose_vocabulary_saw_it_is_held_out_only_under_all(vocabulary):
    # As above, supertrial 1's trials fall back to the all-experts model. Under "train"
    # (a vocabulary outside the test group) that model's k-means saw every trial, so no
    # fallback row is held out; "all" clusters every trial in every fold by design, so
    # there only its training experts are not.
    trials = [
        t
        for t in make_synthetic_jigsaws(scale=0.05, seed=0, tasks="Suturing", subjects="BCDEF")
        if t.skill != "E" or t.trial == 1
    ]
    cfg = dataclasses.replace(_cfg(epochs=1, schemes=("SuperTrialOut",)), vocabulary=vocabulary)
    run = jig.run_task("Suturing", trials, cfg)
    fallback = {r["trial"] for r in run.rows if r["fold"] == "all_experts"}
    assert {"Suturing_B001", "Suturing_D001", "Suturing_E001"} <= fallback
    assert set(run.model.meta["vocabulary_from"]) >= fallback
    not_held = {r["trial"] for r in run.rows if not r["held_out"]}
    own = {"Suturing_D001", "Suturing_E001"}
    assert not_held == (fallback if vocabulary == "train" else own)
    assert sorted(run.metrics["not_held_out"]) == sorted(not_held)
    counted = sum(v["trials"] for v in run.metrics["by_skill"].values())
    assert counted == len(run.rows) - len(not_held)


def test_a_scheme_that_cannot_run_says_why():
    # One expert user (D): user-out has no expert outside a held-out D.
    trials = make_synthetic_jigsaws(scale=0.05, seed=0, tasks="Suturing", subjects="BCD")
    m = jig.run_task("Suturing", trials, _cfg(epochs=1)).metrics
    assert set(m["classification"]) == {"SuperTrialOut"}
    assert set(m["schemes_not_run"]) == {"UserOut"}
    assert m["schemes_not_run"]["UserOut"].endswith("the experts here are in 1 user: D")


def test_a_task_without_an_expert_names_the_meta_file_its_skills_come_from():
    trials = make_synthetic_jigsaws(scale=0.05, seed=0, tasks="Suturing", subjects="BC")
    with pytest.raises(ValueError, match=r"no usable trial has skill E in meta_file_Suturing\.txt"):
        jig.run_task("Suturing", trials, _cfg(epochs=1))


def test_the_physics_residuals_held_out_supertrial_is_scored_by_a_model_that_never_saw_it(
    trials, monkeypatch
):
    # --physics-residual's held-out NLL quantises a held-out supertrial's accelerations with
    # an action vocabulary: its fold's, fit without that supertrial (the all-experts
    # model's had seen it, an optimistic held-out NLL).
    audit = Audit(monkeypatch)
    given: list[Any] = []
    residual = jig.physics_residual

    def spy(models: Any, trials_: Sequence[Trial], groups: Sequence[Any]) -> Any:
        given.append(models)
        return residual(models, trials_, groups)

    monkeypatch.setattr(jig, "physics_residual", spy)
    run = jig.run_task("Suturing", trials, dataclasses.replace(_cfg(1), physics_residual=True))
    (models,) = given
    supertrials = {t.trial for t in trials}
    assert set(models) == supertrials
    for g, model in models.items():
        group = {t.name for t in trials if t.trial == g}
        assert not (audit.model_vocab[id(model)] | audit.model_train[id(model)]) & group, g
    out = run.metrics["physics_residual"]
    assert {f["group"] for f in out["folds"]} == {str(g) for g in supertrials}
    assert out["groups_without_model"] == []
    assert out["frames"] == sum(t.n_frames - 1 for t in trials)


def test_a_fold_without_two_levels_to_learn_from_is_listed_as_a_constant_guess():
    def row(trial: str, skill: str, user: str, nll: float) -> dict[str, Any]:
        return {"trial": trial, "skill": skill, "user": user, "nll": nll}

    rows = [
        row("a1", "E", "A", 1.0),
        row("a2", "E", "A", 1.1),
        row("b1", "N", "B", 3.0),
        row("b2", "N", "B", 3.2),
        row("c1", "I", "C", 2.0),
    ]
    out = jigsaws_metrics.classify_skill(rows, "user", features=("nll",))
    assert out["constant_folds"] == {}  # every fold trains on two levels or more
    # Nested training rows: fold A's hold one level, fold B's none.
    train = {"A": [rows[2], rows[3]], "B": [], "C": rows[:4]}
    out = jigsaws_metrics.classify_skill(rows, "user", train, features=("nll",))
    assert out["constant_folds"] == {"A": "N", "B": "E"}
    assert [out["predictions"][t] for t in ("a1", "a2", "b1", "b2")] == ["N", "N", "E", "E"]


def test_a_missing_feature_is_the_training_rows_mean_not_zero():
    """A trial without a feature (b of a trial with no pair to fit it on) was scored as
    if it were 0, a value of its own (b = 0: no better than pi0), far from every training
    row: here it made a novice an expert."""

    def row(trial: str, skill: str, user: str, nll: float, beta: float) -> dict[str, Any]:
        return {"trial": trial, "skill": skill, "user": user, "nll": nll, "beta_hat": beta}

    rows = [row(f"e{i}", "E", f"E{i}", 1.0 + 0.1 * i, 10.0 + i) for i in range(4)]
    rows += [row(f"n{i}", "N", f"N{i}", 3.0 + 0.1 * i, 20.0 + i) for i in range(4)]
    rows[-1]["beta_hat"] = float("nan")  # a novice whose b is missing
    out = jigsaws_metrics.classify_skill(rows, "user", features=("nll", "beta_hat"))
    assert out["predictions"]["n3"] == "N"
    assert out["micro_accuracy"] == 1.0


def test_a_learning_curve_point_is_the_mean_over_the_held_out_trials_not_over_folds():
    # Fold a holds one intermediate (NLL 1), fold b three (NLL 2): the tables' mean over
    # trials is 1.75; a mean of per-fold means (1.5) weighs a's trial three times over.
    def trial(name: str, skill: str) -> Any:
        return dataclasses.make_dataclass("T", ["name", "skill"])(name, skill)

    a = [trial("a1", "I")]
    b = [trial(f"b{i}", "I") for i in range(3)]
    history_a = [{"epoch": 0.0, "nll:a1": 3.0}, {"epoch": 1.0, "nll:a1": 1.0}]
    history_b = [
        {"epoch": 0.0, **{f"nll:b{i}": 4.0 for i in range(3)}},
        {"epoch": 1.0, **{f"nll:b{i}": 2.0 for i in range(3)}},
    ]
    rows = [{"skill": "I", "baseline_nll": v, "nll": v - 0.5} for v in (1.0, 2.0, 2.0, 2.0)]
    out = jig._curves([(history_a, a), (history_b, b)], rows)
    assert out["epoch"] == [0.0, 1.0]
    assert out["nll_I"] == pytest.approx([3.75, 1.75])
    assert out["baseline_nll_I"] == pytest.approx(1.75)
    assert out["final_nll_I"] == pytest.approx(1.25)  # the rows' own (the tables') mean
    assert "nll_E" not in out and "nll_N" not in out


@pytest.fixture(scope="module")
def unequal(trials: list[Trial]) -> Any:
    """Both schemes with supertrial 1 short of an intermediate (C001): the folds hold
    unequal numbers of trials of a skill (the real JIGSAWS misses trials)."""
    kept = [t for t in trials if t.name != "Suturing_C001"]
    cfg = dataclasses.replace(_cfg(epochs=1), eval_every_epochs=1)
    return jig.run_task("Suturing", kept, cfg)


def test_the_learning_curves_end_at_the_tables_nll_with_unequal_folds(unequal):
    m, curves = unequal.metrics, unequal.curves
    for table, c in ((m["by_skill"], curves), (m["by_skill_user_out"], curves["UserOut"])):
        assert c["epoch"][-1] == 1.0
        for skill in ("N", "I", "E"):
            assert table[skill]["trials"] > 0
            # The last point is the final fold models' scores of the same trials.
            assert c[f"nll_{skill}"][-1] == pytest.approx(table[skill]["nll"], abs=1e-6), skill
            assert c[f"baseline_nll_{skill}"] == pytest.approx(table[skill]["baseline_nll"])
            assert c[f"final_nll_{skill}"] == pytest.approx(table[skill]["nll"], abs=1e-12)


def test_with_a_holdout_the_curves_final_marker_is_the_tables_nll(trials):
    """With a hold-out the fit re-fits b and restores the best epoch after its last
    evaluation, so the curve's last point is not the table's NLL (the README said it
    was); the table's value is recorded as final_nll_<skill>, drawn as a diamond."""
    cfg = _cfg(epochs=2, schemes=("SuperTrialOut",))
    cfg = dataclasses.replace(cfg, surgical=dataclasses.replace(cfg.surgical, holdout=0.3))
    run = jig.run_task("Suturing", trials, cfg)
    m, c = run.metrics, run.curves
    gaps = []
    for skill in ("N", "I", "E"):
        assert c[f"final_nll_{skill}"] == pytest.approx(m["by_skill"][skill]["nll"], abs=1e-12)
        gaps.append(abs(c[f"nll_{skill}"][-1] - c[f"final_nll_{skill}"]))
    assert max(gaps) > 1e-4


def test_the_report_and_summary_give_the_protocols_fallback_caveat(unequal):
    # User-out with two expert users: outer D, inner E leaves no expert outside both, so
    # E's rows are scored by models that saw E. The page must not claim otherwise.
    from vrirl.experiments.jigsaws_html import render_report
    from vrirl.experiments.jigsaws_summary import summary_markdown

    m = unequal.metrics
    c = m["classification"]["UserOut"]
    assert c["fallback_rows"] > 0
    caveat = "Where no expert is left outside both, a row's models exclude its supertrial"
    assert caveat in c["protocol"]
    count = f"fallback rows: {c['fallback_rows']} of {c['training_rows']} training rows"
    html = render_report({"tasks": {"Suturing": m}, "skipped": []}, {"Suturing": {}})
    section = html[html.index("<h3>Protocol</h3>") : html.index("<h3>Scores by skill")]
    assert html_text.escape(caveat) in section and count in section
    summary = summary_markdown(
        {"tasks": {"Suturing": m}, "published_skill_accuracy": [], "skipped": []}
    )
    line = next(x for x in summary.splitlines() if x.startswith("- protocol UserOut:"))
    assert caveat in line and count in line
    # Supertrial-out has no fallback row: its count says so.
    assert "fallback rows: 0 of" in section


def test_the_summary_says_why_top1_is_missing_with_one_action(unequal):
    """With one action no top-k rate is scored (k must be below the actions): the summary's
    table says n/a and why, not nan."""
    import copy

    from vrirl.experiments.jigsaws_summary import summary_markdown

    m = copy.deepcopy(unequal.metrics)
    for e in m["by_skill"].values():
        e.pop("top1", None)
    summary = summary_markdown(
        {"tasks": {"Suturing": m}, "published_skill_accuracy": [], "skipped": []}
    )
    rows = [x for x in summary.splitlines() if x.startswith(("| E |", "| I |", "| N |"))]
    assert rows and all(x.split("|")[6].strip() == "n/a" for x in rows)
    assert "nan" not in summary and "top-1 n/a: a top-k hit rate is scored only for k" in summary


def test_every_tasks_fits_go_to_one_pool_longest_first(monkeypatch, tmp_path):
    """``run_jigsaws`` with several tasks starts one worker pool for all of them (no
    process idles at one task's end, and the workers start once), sends it every task's
    jobs longest first across tasks, advances one progress count over them all, and
    evaluates to the rows the one-process run gives."""
    pool, pools, submitted = _inline_pool()
    costs: dict[Any, float] = {}
    cost = jigsaws_fits.ExpertFits._cost

    def recorded(self, spec, scored):
        costs[spec] = cost(self, spec, scored)
        return costs[spec]

    tasks = ("Suturing", "Knot_Tying")
    trials = make_synthetic_jigsaws(scale=0.05, seed=0, tasks=tasks, subjects="BCDEF")
    dataset = JigsawsDataset(tmp_path, trials)
    cfg = _cfg(epochs=1, schemes=("SuperTrialOut",))
    one = jig.run_jigsaws(dataset, tasks, cfg)
    monkeypatch.setattr(jigsaws_fits, "ProcessPoolExecutor", pool)
    monkeypatch.setattr(jigsaws_fits.ExpertFits, "_cost", recorded)
    seen: list[tuple[int, int]] = []
    two = jig.run_jigsaws(
        dataset,
        tasks,
        dataclasses.replace(cfg, workers=2),
        lambda done, total, *a, **k: seen.append((done, total)),
    )
    assert pools == [2]
    fits = sum(r.metrics["fits"] for r in one.tasks.values())
    assert len(submitted) == fits and {t for t, _ in submitted} == set(tasks)
    order = [costs[spec] for _, spec in submitted]
    assert order == sorted(order, reverse=True)
    assert [t for t, _ in submitted] != sorted((t for t, _ in submitted), key=tasks.index)
    done = [d for d, _ in seen]
    assert done == sorted(done) and done[-1] == seen[-1][1] == fits * cfg.surgical.epochs
    assert [r["trial"] for r in two.rows] == [r["trial"] for r in one.rows]
    for a, b in zip(one.rows, two.rows, strict=True):
        assert a.keys() == b.keys()
        for k, v in a.items():
            assert v == b[k] or (isinstance(v, float) and np.isnan(v) and np.isnan(b[k])), k


def test_folds_that_hold_trajectories_out_are_fingerprinted_by_their_pi0(trials):
    """Folds saved before a hold-out's pi0 was the fit's own were scored with every
    training trial's; a resume mixed them with new ones. Such runs' fingerprints now say
    which pi0 they score with, and runs without a hold-out keep theirs."""
    from vrirl.experiments.fold_cache import fingerprint

    plain = _cfg()
    held = dataclasses.replace(plain, surgical=dataclasses.replace(plain.surgical, holdout=0.2))
    assert "pi0" not in fingerprint(trials, ["Suturing"], plain)
    assert fingerprint(trials, ["Suturing"], held)["pi0"] == "the fit's own"
