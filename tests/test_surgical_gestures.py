"""Rewards per gesture (``SurgicalConfig.per_gesture``): exact scores, recovery, persistence.

- On tiny trials with gestures (an unlabelled lead-in, two frequent gestures and a rare
  one), every frame's log-likelihood equals a brute-force loop over the actions' successors
  under the VR function of the frame's gesture (the shared one for unlabelled frames and the
  rare gesture), and the per-gesture summary equals its per-frame means.
- On trials whose reward changes with the gesture (gesture 1 rewards moving in +x, gesture 2
  in -x, and the state does not say which gesture is on), the per-gesture model's held-out
  NLL is at least ``RECOVERY_MARGIN`` nats per frame below a single-reward model given
  twice the epochs (so at least the per-gesture model's updates).
- Save and load keep every head; a trial without a transcription is an error naming it,
  and ``vrirl jigsaws score`` names the missing file with exit status 2.
- The evaluation reports the per-gesture section from its held-out rows and leaves
  untranscribed trials out, listed as skipped.
"""

from __future__ import annotations

import dataclasses
import html as html_text

import numpy as np
import pytest
import torch

import vrirl.experiments.jigsaws as jig
from vrirl.cli import main
from vrirl.datasets.jigsaws import Trial, columns, write_jigsaws
from vrirl.datasets.synthetic import make_synthetic_jigsaws
from vrirl.equations import rationality_mle
from vrirl.experiments.fold_cache import fingerprint
from vrirl.experiments.jigsaws_html import render_report
from vrirl.plots import gestures_figure
from vrirl.surgical import SurgicalConfig, SurgicalModel, fit_action_space, trial_accelerations

pytestmark = pytest.mark.usefixtures("one_thread")

RECOVERY_MARGIN = 0.2  # nats per frame; measured 0.45-0.68 over seeds 0-2
DT = 1.0 / 30.0
FIELDS = ("pos", "vel", "ang_vel")


def gesture_trials(n: int, seed: int, frames: int = 250, segment: int = 40) -> list[Trial]:
    """Expert trials of both slave arms whose reward changes with the gesture.

    After 10 unlabelled frames, gestures 1 and 2 alternate every ``segment`` frames. Under
    gesture 1 each arm accelerates toward +x (0.1 m/s^2), under gesture 2 toward -x, with
    N(0, 0.05^2) noise per axis: gesture g's reward is ``+-v_x``. Positions and velocities
    follow the physics exactly; the angular velocity stays 0.
    """
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        kin = np.zeros((frames, 76))
        gestures = np.zeros(frames, dtype=np.int64)
        first = int(rng.integers(1, 3))
        seg = (np.arange(frames) - 10) // segment
        gestures[10:] = np.where(seg[10:] % 2 == 0, first, 3 - first)
        p, v = rng.normal(0.0, 0.002, (2, 3)), np.zeros((2, 3))
        for t in range(frames):
            for arm, m in enumerate(("PSML", "PSMR")):
                kin[t, columns(m, ("pos",))] = p[arm]
                kin[t, columns(m, ("vel",))] = v[arm]
            sign = {1: 1.0, 2: -1.0}.get(int(gestures[t]), 0.0)
            a = sign * np.array([0.1, 0.0, 0.0]) + rng.normal(0.0, 0.05, (2, 3))
            p, v = p + v * DT + 0.5 * a * DT**2, v + a * DT
        out.append(
            Trial(
                name=f"Suturing_D{i + 1:03d}",
                task="Suturing",
                subject="D",
                trial=i + 1,
                skill="E",
                grs=25.0,
                grs_items=(4, 4, 4, 4, 4, 5),
                kinematics=kin,
                gestures=gestures,
            )
        )
    return out


def _fit(trials, per_gesture: bool, epochs: int, n_actions: int = 16, **kw) -> SurgicalModel:
    cfg = SurgicalConfig(
        fields=FIELDS,
        n_actions=n_actions,
        epochs=epochs,
        batch_size=64,
        lr=1e-2,
        device="cpu",
        per_gesture=per_gesture,
        **kw,
    )
    space = fit_action_space([trial_accelerations(t, cfg.spec) for t in trials], n_actions)
    model = SurgicalModel.build(cfg, trials, space)
    model.fit(trials)
    return model


@pytest.fixture(scope="module")
def tiny() -> tuple[SurgicalModel, list[Trial]]:
    """Two frequent gestures with their own reward, a rare one (3) and unlabelled frames."""
    trials = gesture_trials(3, seed=5, frames=90, segment=30)
    relabelled = []
    for t in trials:
        g = t.gestures.copy()
        g[50:54] = 3  # four pairs per trial: under gesture_min_frames
        relabelled.append(dataclasses.replace(t, gestures=g))
    model = _fit(
        relabelled,
        True,
        epochs=2,
        n_actions=6,
        hidden=(4,),
        gesture_min_frames=30,
        gesture_holdout=0.0,
    )
    return model, relabelled


def _brute_logp(model: SurgicalModel, trial: Trial) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per pair: log P(a_t | x_t) under its gesture's f (loop over frames and actions),
    the same under the shared f, and the Q rows used, from the successors themselves."""
    x, a = model.pairs(trial)
    g = trial.gestures[:-1]
    log_pi0 = torch.as_tensor(model.baseline_logp, dtype=torch.float64)
    offsets = model.physics.offsets()
    own, shared, qs = [], [], []
    with torch.no_grad():
        for t in range(len(a)):
            succ = model.physics.drift(x[t : t + 1]) + offsets  # [A, d], eq. 6's x'
            k = int(g[t])
            vr, beta = (
                (model.gesture_vr[k], model.gesture_beta[k])
                if k in model.gesture_vr
                else (model.vr, model.beta)
            )
            for target, net, b in ((own, vr, beta), (shared, model.vr, model.beta)):
                q = net.f(succ).double()  # deterministic physics: Q(x, a) = f(x'_a)
                logits = log_pi0 + b * q
                target.append(float(logits[a[t]] - torch.logsumexp(logits, 0)))
                if target is own:
                    qs.append(q)
    return np.array(own), np.array(shared), torch.stack(qs).numpy()


def test_per_gesture_nll_equals_brute_force(tiny):
    model, trials = tiny
    assert model.gesture_vocabulary == (1, 2)  # 3 is rare: the shared f scores it
    trial = trials[0]
    s = model.score(trial, ks=(1, 3))
    own, shared, q = _brute_logp(model, trial)
    np.testing.assert_allclose(s.logp, own, atol=2e-5)
    g = trial.gestures[:-1]
    # The heads moved away from the shared f: on gesture frames the two differ.
    assert np.abs(own[g == 1] - shared[g == 1]).max() > 1e-3
    x, a = model.pairs(trial)
    np.testing.assert_allclose(model.log_prob(x, a, g).numpy(), own, atol=2e-5)
    np.testing.assert_allclose(model.trial_log_prob(trial).numpy(), own, atol=2e-5)
    base = model.baseline_logp[a.numpy()]
    assert s.summary["nll"] == pytest.approx(-own.mean(), abs=2e-5)
    assert s.summary["nll_single"] == pytest.approx(-shared.mean(), abs=2e-5)
    log_pi0 = torch.as_tensor(model.baseline_logp, dtype=torch.float32)
    for k in (1, 2, 3):
        sel = g == k
        assert s.summary[f"frames_G{k}"] == sel.sum()
        assert s.summary[f"nll_G{k}"] == pytest.approx(-own[sel].mean(), abs=2e-5)
        assert s.summary[f"nll_single_G{k}"] == pytest.approx(-shared[sel].mean(), abs=2e-5)
        assert s.summary[f"baseline_nll_G{k}"] == pytest.approx(-base[sel].mean(), abs=1e-6)
        gain = s.summary[f"baseline_nll_G{k}"] - s.summary[f"nll_G{k}"]
        assert s.summary[f"nll_gain_G{k}"] == pytest.approx(gain)
        b_hat = rationality_mle(torch.as_tensor(q[sel]), a[sel], log_pi0=log_pi0)
        assert s.summary[f"beta_hat_G{k}"] == pytest.approx(b_hat, rel=1e-4, abs=1e-6)
    assert "frames_G0" not in s.summary  # unlabelled frames have no gesture entry
    assert s.beta_hat == pytest.approx(
        rationality_mle(torch.as_tensor(q), a, log_pi0=log_pi0), rel=1e-4
    )


def test_rewards_per_gesture_beat_a_single_reward_held_out():
    trials = gesture_trials(10, seed=1)
    train, test = trials[:8], trials[8:]
    per = _fit(train, True, epochs=8, hidden=(16, 16), gesture_min_frames=50)
    single = _fit(train, False, epochs=16, hidden=(16, 16))
    nll_per = -torch.cat([per.trial_log_prob(t) for t in test]).mean().item()
    nll_single = -torch.cat([single.trial_log_prob(t) for t in test]).mean().item()
    assert per.gesture_vocabulary == (1, 2)
    assert nll_per < nll_single - RECOVERY_MARGIN, (nll_per, nll_single)


def test_save_load_round_trip_and_transcription_required(tiny, tmp_path):
    model, trials = tiny
    model.save(tmp_path / "m")
    loaded = SurgicalModel.load(tmp_path / "m", device="cpu")
    assert loaded.config.per_gesture and loaded.gesture_vocabulary == model.gesture_vocabulary
    assert loaded.gesture_beta == pytest.approx(model.gesture_beta)
    a, b = model.score(trials[1], ks=(1, 3)), loaded.score(trials[1], ks=(1, 3))
    np.testing.assert_array_equal(a.logp, b.logp)
    assert a.summary == pytest.approx(b.summary, nan_ok=True)
    untranscribed = dataclasses.replace(
        trials[1], gestures=np.zeros_like(trials[1].gestures), transcribed=False
    )
    with pytest.raises(ValueError, match="Suturing_D002: no usable transcription"):
        loaded.score(untranscribed)
    (tmp_path / "m" / "gestures.pt").unlink()
    with pytest.raises(ValueError, match=r"gestures\.pt: missing"):
        SurgicalModel.load(tmp_path / "m")


def test_score_command_names_the_missing_transcription(tiny, tmp_path, capsys):
    model, trials = tiny
    model.meta = {"task": "Suturing"}
    model.save(tmp_path / "m")
    root = tmp_path / "data"
    write_jigsaws(root, trials, experimental_setup=False)
    args = ["jigsaws", "score", "--model", str(tmp_path / "m"), "--root", str(root), "--quiet"]
    assert main([*args, "--out", str(tmp_path / "ok")]) == 0
    missing = root / "Suturing" / "transcriptions" / "Suturing_D002.txt"
    missing.unlink()
    capsys.readouterr()
    assert main([*args, "--out", str(tmp_path / "bad")]) == 2
    err = capsys.readouterr().err
    assert str(missing) in err and "Traceback" not in err


def _gesture_config(gesture_min_frames: int) -> jig.JigsawsConfig:
    """Supertrial-out with per-gesture rewards on a tiny network, one epoch."""
    surgical = SurgicalConfig(
        n_actions=8,
        hidden=(4,),
        epochs=1,
        batch_size=32,
        device="cpu",
        per_gesture=True,
        gesture_min_frames=gesture_min_frames,
    )
    return jig.JigsawsConfig(surgical=surgical, schemes=("SuperTrialOut",), ks=(1, 3))


def test_evaluation_reports_gestures_from_held_out_rows():
    trials = make_synthetic_jigsaws(scale=0.05, seed=0, tasks="Suturing", subjects="BDE")
    gone = trials[3].name
    trials[3] = dataclasses.replace(
        trials[3], gestures=np.zeros_like(trials[3].gestures), transcribed=False
    )
    cfg = _gesture_config(gesture_min_frames=20)
    run = jig.run_task("Suturing", trials, cfg)
    assert gone in [s["path"] for s in run.skipped]
    assert gone not in [r["trial"] for r in run.rows]
    g = run.metrics["gestures"]
    held = [r for r in run.rows if r["fold"] != "all_experts"]
    frames = sum(r["frames"] for r in held)
    assert g["held_out"]["nll"] == pytest.approx(sum(r["nll"] * r["frames"] for r in held) / frames)
    single = sum(r["nll_single"] * r["frames"] for r in held) / frames
    assert g["held_out"]["nll_single"] == pytest.approx(single)
    assert g["vocabulary"] == [f"G{k}" for k in run.model.gesture_vocabulary]
    for name, e in g["by_gesture"].items():
        n = sum(r.get(f"frames_{name}", 0) for r in held)
        assert e["frames"] == n > 0
    c = run.metrics["classification"]["SuperTrialOut"]["gesture_features"]
    # The per-gesture columns of each outer fold come from that fold's models alone, none
    # of which saw the fold's supertrial.
    folds = run.cv["SuperTrialOut"].fold_fits()
    assert c["not_run"] is None and c["folds_with_gesture_columns"] == c["folds"] == len(folds)
    assert set(c["features"]) == {str(group) for group in folds} and len(folds) == 5
    for group, specs in folds.items():
        held = {t.name for t in trials if t.trial == group}
        assert specs and not any(held & spec.saw() for spec in specs), group
        names = c["features"][str(group)]
        assert names[: len(jig.CLASSIFIER_FEATURES)] == list(jig.CLASSIFIER_FEATURES)
        extra = names[len(jig.CLASSIFIER_FEATURES) :]
        assert extra and all(f.split("_")[-1] in g["vocabulary"] for f in extra)
    html = render_report(
        {"tasks": {"Suturing": run.metrics}, "skipped": []},
        {"Suturing": {}},
    )
    assert "Rewards per gesture (held out)" in html
    gestures_figure("Suturing", g)  # renders from the metrics alone
    # The fold cache's fingerprint sees the gestures when the option is on, only then.
    relabelled = [dataclasses.replace(t, gestures=t.gestures[::-1].copy()) for t in trials]
    assert fingerprint(trials, ["Suturing"], cfg) != fingerprint(relabelled, ["Suturing"], cfg)
    plain = jig.JigsawsConfig()
    assert fingerprint(trials, ["Suturing"], plain) == fingerprint(relabelled, ["Suturing"], plain)


def _sparse_gesture_run() -> tuple[jig.TaskRun, list[Trial], SurgicalConfig]:
    """Supertrial-out on subjects B, D, E with ``gesture_min_frames`` 200: the all-experts
    model has heads for G1 (252 expert pairs) and G11 (249), but a fold model, fit on the
    experts of four supertrials (194-207 pairs of each), has G11's in two folds and G1's
    in four; an inner model (three supertrials) has none."""
    trials = make_synthetic_jigsaws(scale=0.05, seed=0, tasks="Suturing", subjects="BDE")
    cfg = _gesture_config(gesture_min_frames=200)
    return jig.run_task("Suturing", trials, cfg), trials, cfg.surgical


@pytest.fixture(scope="module")
def sparse_gestures() -> tuple[jig.TaskRun, list[Trial], SurgicalConfig]:
    return _sparse_gesture_run()


def test_own_reward_is_the_fold_models_not_the_all_experts_model(sparse_gestures):
    # The held-out frames are scored by each fold's model; where that model has no head
    # for a gesture the shared f scores its frames, whatever the all-experts model has.
    from vrirl.experiments.jigsaws_summary import summary_markdown
    from vrirl.surgical.gestures import gesture_vocabulary, pair_gestures

    run, trials, surgical = sparse_gestures
    by_name = {t.name: t for t in trials}
    g = run.metrics["gestures"]
    assert g["vocabulary"] == ["G1", "G11"]  # the all-experts model's
    # No fold model but two has G11's head: its held-out frames were not all its own.
    assert g["by_gesture"]["G11"]["own_reward"] is False
    cv = run.cv["SuperTrialOut"]
    # Recomputed from each fold model's training trials, apart from the code under test.
    fold_heads = {
        r.row["fold"]: gesture_vocabulary(
            [pair_gestures(by_name[n]) for n in r.fit.train], surgical.gesture_min_frames
        )
        for r in cv.test.values()
    }
    partial = []
    for name, e in g["by_gesture"].items():
        k = int(name[1:])
        folds = {r["fold"] for r in run.rows if r["held_out"] and r.get(f"frames_{name}", 0) > 0}
        folds.discard("all_experts")
        own = [f for f in folds if k in fold_heads[f]]
        assert e["own_reward_all_experts"] == (k in run.model.gesture_vocabulary)
        assert e["scored_folds"] == len(folds) == 5
        assert e["own_reward_folds"] == len(own)
        assert e["own_reward"] == (len(own) == len(folds))
        if e["own_reward_all_experts"] and 0 < len(own) < len(folds):
            partial.append(name)
    assert partial  # the case the all-experts model called "yes"
    e = g["by_gesture"]["G11"]
    assert (e["own_reward"], e["own_reward_folds"], e["own_reward_all_experts"]) == (False, 2, True)
    text = "partly (2 of 5 folds)"
    html = render_report({"tasks": {"Suturing": run.metrics}, "skipped": []}, {"Suturing": {}})
    assert text in html
    summary = summary_markdown(
        {"tasks": {"Suturing": run.metrics}, "published_skill_accuracy": [], "skipped": []}
    )
    assert f"| G11 | {text} |" in summary
    # Every skill's gain, as report.html gives them (summary.md left out the intermediates').
    assert "| gain E | gain I | gain N |" in summary


def test_the_gesture_classifier_is_not_run_where_no_fold_has_a_gesture_column(sparse_gestures):
    # No inner model has a head, so no fold's classifier reads a per-gesture column: what
    # it would report is the usual classifier again, not one with per-gesture scores.
    from vrirl.experiments.jigsaws_summary import summary_markdown

    run, _, _ = sparse_gestures
    c = run.metrics["classification"]["SuperTrialOut"]
    gf = c["gesture_features"]
    assert all(f == list(jig.CLASSIFIER_FEATURES) for f in gf["features"].values())
    assert gf["micro_accuracy"] is None and gf["macro_accuracy"] is None
    assert gf["not_run"] and gf["folds_with_gesture_columns"] == 0 and gf["folds"] == 5
    html = render_report({"tasks": {"Suturing": run.metrics}, "skipped": []}, {"Suturing": {}})
    assert html_text.escape(f"not run: {gf['not_run']}") in html
    summary = summary_markdown(
        {"tasks": {"Suturing": run.metrics}, "published_skill_accuracy": [], "skipped": []}
    )
    assert (
        "skill classification SuperTrialOut with per-gesture scores: n/a (not run: "
        f"{gf['not_run']})" in summary
    )


def test_the_evaluate_command_prints_a_gesture_classifier_not_run_as_such(
    tmp_path, capsys, monkeypatch
):
    # A fold whose models share no gesture head: its columns are none (as with the inner
    # models of few trials); with every fold so, the printed table says not run.
    import vrirl.experiments.jigsaws as jigsaws_module

    monkeypatch.setattr(jigsaws_module, "gesture_columns", lambda models: ())
    trials = make_synthetic_jigsaws(scale=0.05, seed=0, tasks="Suturing", subjects="BDE")
    root = tmp_path / "data"
    write_jigsaws(root, trials, experimental_setup=False)
    out = tmp_path / "ev"
    args = (
        f"jigsaws evaluate --root {root} --task Suturing --per-gesture --schemes SuperTrialOut "
        f"--n-actions 8 --epochs 1 --hidden 4 --batch-size 32 --threads 1 --out {out}"
    )
    assert main(args.split()) == 0
    printed = capsys.readouterr().out
    line = next(x for x in printed.splitlines() if "per-gesture features" in x)
    assert "n/a (not run: no fold has a per-gesture column" in line
    assert "with per-gesture scores: n/a (not run" in (out / "summary.md").read_text()
    assert "not run: no fold has a per-gesture column" in (out / "report.html").read_text()
