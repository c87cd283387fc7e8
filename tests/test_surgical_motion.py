"""The surgical pipeline under the reference-measure motion model.

``pi0`` (the training experts' action frequencies) must come from each scoring model's own
training trials: an audit records, for every fit of a cross-validated evaluation, the
reference measure handed to the fit and the trials it was fit on, and checks the measure
against the frequencies of exactly those trials (one computed with the fold's test trials
would fail). The learned b survives saving and loading.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import pytest
import torch

import vrirl.experiments.jigsaws as jig
import vrirl.surgical.model as surgical_model
from vrirl.datasets.synthetic import make_synthetic_jigsaws
from vrirl.demos import holdout_mask
from vrirl.equations import frequency_log_prob
from vrirl.experiments.jigsaws_fits import trial_nll_fn
from vrirl.surgical import SurgicalConfig, SurgicalModel, fit_action_space, trial_accelerations

pytestmark = pytest.mark.usefixtures("one_thread")


def _config(**kw: Any) -> SurgicalConfig:
    base = dict(n_actions=12, hidden=(8, 8), epochs=1, batch_size=32, lr=1e-2, device="cpu")
    return SurgicalConfig(**(base | {"motion": "reference"} | kw))


@pytest.fixture(scope="module")
def trials():
    return make_synthetic_jigsaws(scale=0.05, seed=0, tasks="Suturing", subjects="BCDEF")


def _counts(model: SurgicalModel, trials: list) -> torch.Tensor:
    acts = np.concatenate([model.pairs(t)[1].numpy() for t in trials])
    return torch.as_tensor(np.bincount(acts, minlength=model.action_space.n_actions))


def test_every_fold_reads_pi0_from_its_own_training_trials(trials, monkeypatch):
    fits: list[tuple[SurgicalModel, list, torch.Tensor]] = []
    fit_continuous = surgical_model.fit_irl_continuous
    fit = SurgicalModel.fit

    def fit_(self: SurgicalModel, train: list, *args: Any, **kw: Any) -> Any:
        self._audit_train = list(train)
        return fit(self, train, *args, **kw)

    def fit_irl_continuous(vr: Any, *args: Any, motion: Any, **kw: Any) -> Any:
        owner = next(m for m in audit_models if m.vr is vr)
        fits.append((owner, owner._audit_train, motion.log_pi0.detach().clone()))
        return fit_continuous(vr, *args, motion=motion, **kw)

    audit_models: list[SurgicalModel] = []
    build = SurgicalModel.build

    def build_(cls: type, config: Any, train: Any, space: Any) -> Any:
        model = build(config, train, space)
        audit_models.append(model)
        return model

    monkeypatch.setattr(SurgicalModel, "build", classmethod(build_))
    monkeypatch.setattr(SurgicalModel, "fit", fit_)
    monkeypatch.setattr(surgical_model, "fit_irl_continuous", fit_irl_continuous)
    cfg = jig.JigsawsConfig(surgical=_config(), schemes=("UserOut",), ks=(1,))
    run = jig.run_task("Suturing", trials, cfg)
    assert len(fits) == run.metrics["fits"] >= 3
    for model, train, log_pi0 in fits:
        names = {t.name for t in train}
        assert all(t.skill == "E" for t in train)
        want = frequency_log_prob(_counts(model, train)).float()
        torch.testing.assert_close(log_pi0, want)
        # A measure that also counted the trials this model scores would differ.
        scored = [t for t in trials if t.name not in names]
        with_test = frequency_log_prob(_counts(model, [*train, *scored])).float()
        assert not torch.allclose(log_pi0, with_test)


def test_learned_beta_is_saved_and_scores_are_reproduced(trials, tmp_path):
    experts = [t for t in trials if t.skill == "E"]
    space = fit_action_space([trial_accelerations(t, _config().spec) for t in experts], 12, seed=0)
    model = SurgicalModel.build(_config(epochs=2), experts, space)
    model.fit(experts)
    assert model.beta != pytest.approx(1.0)  # fitted, not the starting value
    novice = next(t for t in trials if t.skill == "N")
    before = model.score(novice, ks=(1,))
    loaded = SurgicalModel.load(model.save(tmp_path / "m"), device="cpu")
    assert loaded.beta == pytest.approx(model.beta)
    after = loaded.score(novice, ks=(1,))
    np.testing.assert_allclose(after.logp, before.logp, rtol=1e-5, atol=1e-5)
    assert after.beta_hat == pytest.approx(before.beta_hat, rel=1e-4)


def _experts_model(trials: list, **kw: Any) -> tuple[SurgicalModel, list]:
    experts = [t for t in trials if t.skill == "E"]
    space = fit_action_space([trial_accelerations(t, _config().spec) for t in experts], 12, seed=0)
    return SurgicalModel.build(_config(**kw), experts, space), experts


def test_learning_curve_points_are_scored_at_the_b_being_fit(trials):
    # The curves' last point and the fitted model's own NLL are the same parameters and b;
    # scored at the starting b = 1 instead (the defect this pins) they differ (by 3 nats per
    # frame for novices at the --synthetic preset).
    model, experts = _experts_model(trials, epochs=2)
    novice = next(t for t in trials if t.skill == "N")
    result = model.fit(experts, eval_fn=trial_nll_fn([novice]))
    assert model.beta != pytest.approx(1.0, rel=0.05)
    last = result.history[-1][f"nll:{novice.name}"]
    assert last == pytest.approx(float(-model.log_prob(*model.pairs(novice)).mean()), rel=1e-5)


def test_with_a_holdout_b_is_the_held_out_trials_maximum_likelihood(trials):
    model, experts = _experts_model(trials, epochs=2, holdout=0.5)
    model.fit(experts)
    mask = holdout_mask(torch.arange(len(experts)), 0.5, 0).tolist()
    held = [t for t, h in zip(experts, mask, strict=True) if h]
    assert 0 < len(held) < len(experts)
    pairs = [model.pairs(t) for t in held]

    def nll(beta: float) -> float:
        model.beta = beta
        return float(torch.cat([-model.log_prob(x, a) for x, a in pairs]).mean())

    b = model.beta
    assert b > 0
    # A 1-D convex optimum: moving b either way raises the held-out trials' NLL.
    assert nll(b) < nll(0.8 * b) and nll(b) < nll(1.25 * b)


def test_with_a_holdout_the_model_is_scored_with_the_pi0_it_was_fitted_against(trials, tmp_path):
    """A fit that holds trajectories out reads pi0 from the kept ones and calibrates b on
    the held-out ones against it; scoring, the alarm threshold and a saved model read pi0
    from every training trial, so the model scored was not the one fitted (on 4 experts
    with half held out: b 1.399 fitted, where the scored pi0's own optimum was 1.004)."""
    from vrirl.equations import rationality_mle

    model, experts = _experts_model(trials, epochs=2, holdout=0.5)
    model.fit(experts)
    mask = holdout_mask(torch.arange(len(experts)), 0.5, 0).tolist()
    kept = [t for t, h in zip(experts, mask, strict=True) if not h]
    held = [t for t, h in zip(experts, mask, strict=True) if h]
    fitted = frequency_log_prob(_counts(model, kept)).float()
    torch.testing.assert_close(model.motion().log_pi0.cpu(), fitted)
    assert not torch.allclose(fitted, frequency_log_prob(_counts(model, experts)).float())
    # b is the held-out trials' maximum likelihood under the very pi0 the model scores with.
    pairs = [model.pairs(t) for t in held]
    with torch.no_grad():
        q = torch.cat([model.vr.q(x) for x, _ in pairs])
    actions = torch.cat([a for _, a in pairs])
    assert model.beta == pytest.approx(rationality_mle(q, actions, log_pi0=fitted), rel=1e-4)
    novice = next(t for t in trials if t.skill == "N")
    loaded = SurgicalModel.load(model.save(tmp_path / "m"), device="cpu")
    torch.testing.assert_close(loaded.motion().log_pi0.cpu(), fitted)
    np.testing.assert_array_equal(
        loaded.score(novice, ks=(1,)).logp, model.score(novice, ks=(1,)).logp
    )


def test_every_gesture_head_is_scored_with_the_pi0_its_fit_used(trials, monkeypatch, tmp_path):
    """Each gesture's head holds out a quarter of its trials by default and fits against
    the pi0 of the rest; it was scored against every training trial's."""
    seen: dict[int, torch.Tensor] = {}
    fit_continuous = surgical_model.fit_irl_continuous

    def fit_irl_continuous(vr: Any, *args: Any, motion: Any, **kw: Any) -> Any:
        seen[id(vr)] = motion.log_pi0.detach().cpu().clone()
        return fit_continuous(vr, *args, motion=motion, **kw)

    monkeypatch.setattr(surgical_model, "fit_irl_continuous", fit_irl_continuous)
    model, experts = _experts_model(
        trials, epochs=1, per_gesture=True, gesture_min_frames=20, holdout=0.3
    )
    # Gesture 11 in the first expert trial alone: its head holds nothing out, and must
    # read every training trial's counts, not the shared head's kept ones.
    first = experts[0]
    experts = [first] + [
        dataclasses.replace(t, gestures=np.where(t.gestures == 11, 1, t.gestures))
        for t in experts[1:]
    ]
    assert (first.gestures == 11).any()
    model.fit(experts)
    heads = model.heads()
    assert 11 in heads
    torch.testing.assert_close(seen[id(heads[11].vr)], frequency_log_prob(
        _counts(model, experts)).float())  # fmt: skip
    assert len(heads) > 2
    differs = 0
    for head in heads.values():
        torch.testing.assert_close(head.motion.log_pi0.cpu(), seen[id(head.vr)])
        differs += not torch.allclose(head.motion.log_pi0.cpu(), seen[id(model.vr)])
    assert differs > 0  # the heads' hold-outs kept other trials' actions out
    loaded = SurgicalModel.load(model.save(tmp_path / "m"), device="cpu")
    for key, head in loaded.heads().items():
        torch.testing.assert_close(head.motion.log_pi0.cpu(), heads[key].motion.log_pi0.cpu())


def test_the_learning_curve_scores_with_the_pi0_the_fit_uses(trials):
    """With a hold-out the fit's pi0 was set only after it: every curve point was scored
    with every training trial's counts, the table with the kept ones (a novice's last
    point 2.7931 against the final model's 2.8044 with nothing restored)."""
    model, experts = _experts_model(trials, epochs=2, holdout=0.5, fixed_beta=True)
    mask = holdout_mask(torch.arange(len(experts)), 0.5, 0).tolist()
    kept = [t for t, h in zip(experts, mask, strict=True) if not h]
    fitted = frequency_log_prob(_counts(model, kept)).float()
    result = model.fit(
        experts,
        eval_fn=lambda m: {"pi0_gap": float((m.motion().log_pi0.cpu() - fitted).abs().max())},
    )
    assert result.history and all(row["pi0_gap"] < 1e-6 for row in result.history)


def test_a_gestures_beta_hat_reads_its_own_heads_pi0(trials):
    """beta_hat_G<k> was measured against the shared head's pi0 while the pairs were
    scored under their own head's (the heads hold other trials out)."""
    from vrirl.equations import rationality_mle
    from vrirl.surgical.gestures import gesture_name

    model, experts = _experts_model(trials, epochs=1, per_gesture=True, gesture_min_frames=20)
    model.fit(experts)
    novice = next(t for t in trials if t.skill == "N")
    summary = model.score(novice, ks=(1,)).summary
    x, a = model.pairs(novice)
    g = model.trial_gestures(novice)
    heads, checked = model.heads(), 0
    for k in model.gesture_vocabulary:
        sel = torch.as_tensor(g == k)
        if not bool(sel.any()):
            continue
        with torch.no_grad():
            q = heads[k].vr.q(x[sel])
        want = rationality_mle(q, a[sel], log_pi0=heads[k].motion.log_pi0.cpu())
        assert summary[f"beta_hat_{gesture_name(k)}"] == pytest.approx(want, rel=1e-6)
        checked += 1
    assert checked >= 2
