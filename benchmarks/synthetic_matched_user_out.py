"""Leave-one-user-out with every row scored by models of one expert user each.

An experiment beside ``vrirl jigsaws evaluate``'s protocol, on ``make_synthetic_jigsaws``
trials (scale 0.2, seed 0, the ``--synthetic`` preset). JIGSAWS has two expert users, D
and E. The protocol scores a held-out expert with the model on the other expert alone (5
trials), and a held-out intermediate or novice with the model on both (10 trials). That
model is sharper, so the rows the classifier compares come from models of unequal size.
Here every row is scored by one-expert-user models: an expert's trials by the other
expert's model, and a non-expert's by the mean of the features of model(D) and model(E).
The classifier's training rows, for held-out user g, come from the same models less any
that saw g. Where g is an expert, the other expert's rows fall back to the model on that
user's other trials, as the protocol's do. The classifier is ``classify_skill`` on
``CLASSIFIER_FEATURES``.

    python benchmarks/synthetic_matched_user_out.py Needle_Passing Suturing
"""

from __future__ import annotations

import sys

import numpy as np
import torch

from vrirl.datasets.synthetic import make_synthetic_jigsaws
from vrirl.experiments.jigsaws import CLASSIFIER_FEATURES, classify_skill
from vrirl.surgical import SurgicalConfig, SurgicalModel, fit_action_space, trial_accelerations

CFG = SurgicalConfig(n_actions=64, epochs=15, hidden=(32, 32), batch_size=64, lr=0.01)


def _task(task: str) -> dict:
    trials = make_synthetic_jigsaws(scale=0.2, seed=0, tasks=task)
    cache: dict[tuple[str, ...], SurgicalModel] = {}

    def model(names: list[str]) -> SurgicalModel:
        key = tuple(sorted(names))
        if key not in cache:
            train = [t for t in trials if t.name in key]
            acc = [trial_accelerations(t, CFG.spec) for t in train]
            m = SurgicalModel.build(CFG, train, fit_action_space(acc, CFG.n_actions, seed=0))
            m.fit(train)
            cache[key] = m
        return cache[key]

    experts = {u: [t.name for t in trials if t.subject == u] for u in "DE"}

    def row(t, models: list[SurgicalModel]) -> dict:
        scores = [m.score(t) for m in models]
        feats = {
            k: float(np.mean([s.beta_hat if k == "beta_hat" else s.summary[k] for s in scores]))
            for k in CLASSIFIER_FEATURES
        }
        return {"trial": t.name, "subject": t.subject, "skill": t.skill} | feats

    def without(*users: str) -> list[SurgicalModel]:
        return [model(experts[u]) for u in "DE" if u not in users]

    test, train = [], {}
    for g in sorted({t.subject for t in trials}):
        rows = []
        for t in trials:
            if t.subject == g:
                test.append(row(t, without(g)))
            elif t.skill == "E" and g in experts:
                rows.append(row(t, [model([n for n in experts[t.subject] if n != t.name])]))
            else:
                rows.append(row(t, without(g, t.subject)))
        train[g] = rows
    c = classify_skill(test, "subject", train)
    return {k: c[k] for k in ("micro_accuracy", "macro_accuracy", "confusion")}


def main() -> None:
    torch.set_num_threads(1)
    for task in sys.argv[1:] or ["Needle_Passing", "Suturing"]:
        c = _task(task)
        print(
            f"{task}: user-out micro {c['micro_accuracy']:.2f} macro {c['macro_accuracy']:.2f}"
            f" (rows true N, I, E; columns predicted: {c['confusion']})"
        )


if __name__ == "__main__":
    main()
