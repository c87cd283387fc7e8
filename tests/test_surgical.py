"""The surgical pipeline: state columns, acceleration actions, exact physics on synthetic
trials, the factored fast path on it, scoring, and save/load."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import torch

from vrirl.continuous import continuous_q
from vrirl.datasets.jigsaws import columns
from vrirl.datasets.synthetic import make_synthetic_jigsaws
from vrirl.surgical import (
    DT,
    StateSpec,
    SurgicalConfig,
    SurgicalModel,
    SurgicalPhysics,
    expm_so3,
    fit_action_space,
    trial_accelerations,
    trial_pairs,
    trial_states,
)

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def trials():
    return make_synthetic_jigsaws(scale=0.05, seed=0, tasks="Suturing", subjects="BCD")


def test_state_spec_defaults_and_validation():
    spec = StateSpec()
    assert spec.dim == 38 and spec.action_dim == 12
    np.testing.assert_array_equal(spec.columns, np.arange(38, 76))
    # Fields come out in canonical order whatever order they are given in.
    spec2 = StateSpec(fields=("gripper", "vel", "ang_vel"))
    assert spec2.fields == ("vel", "ang_vel", "gripper") and spec2.dim == 14
    assert spec2.offsets(1, "ang_vel") == slice(10, 13)
    with pytest.raises(ValueError, match="vel"):
        StateSpec(fields=("pos", "ang_vel"))
    with pytest.raises(ValueError, match="manipulators"):
        StateSpec(manipulators=("PSM1",))


def test_accelerations_are_velocity_differences(trials):
    t = trials[0]
    acc = trial_accelerations(t, StateSpec())
    v = t.kinematics[:, columns("PSMR", "vel")]
    np.testing.assert_allclose(acc[:, 6:9], np.diff(v, axis=0) / DT)
    assert acc.shape == (t.n_frames - 1, 12)


def test_expm_so3_is_the_matrix_exponential():
    phi = torch.tensor([[0.3, -0.2, 0.5], [1e-6, 0.0, 2e-6], [0.0, 0.0, 0.0]], dtype=torch.float64)
    k = torch.zeros(3, 3, 3, dtype=torch.float64)
    k[:, 0, 1], k[:, 0, 2], k[:, 1, 2] = -phi[:, 2], phi[:, 1], -phi[:, 0]
    k = k - k.transpose(1, 2)
    torch.testing.assert_close(expm_so3(phi), torch.linalg.matrix_exp(k))


def test_physics_reproduces_synthetic_trials(trials):
    """The synthetic generator integrates this physics, so the true accelerations reproduce
    every next state except the gripper, which the model carries unchanged."""
    spec = StateSpec()
    for t in trials[:3]:
        x, acc = trial_pairs(t, spec)
        phys = SurgicalPhysics(spec, acc)  # one action per frame: its own acceleration
        xt = torch.as_tensor(x)
        pred = phys.drift(xt) + torch.as_tensor(acc) @ phys.G.double().T
        nxt = trial_states(t, spec)[1:]
        grip = [spec.offsets(i, "gripper").start for i in range(2)]
        keep = np.setdiff1d(np.arange(spec.dim), grip)
        np.testing.assert_allclose(pred.numpy()[:, keep], nxt[:, keep], atol=1e-7)


def test_rotation_frames_compose_w_on_the_side_they_name():
    # A quarter turn about z, then w of a quarter turn per frame about x: in the base frame
    # (the JIGSAWS recordings') R' = Rx Rz, in the body frame R' = Rz Rx.
    rz = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    rx = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]], dtype=torch.float64)
    spec = StateSpec(("PSML",), ("rot", "vel", "ang_vel"))
    x = torch.zeros(1, spec.dim, dtype=torch.float64)
    x[0, spec.offsets(0, "rot")] = rz.reshape(9)
    x[0, spec.offsets(0, "ang_vel")] = torch.tensor([math.pi / 2 / DT, 0.0, 0.0])
    acc = np.zeros((1, spec.action_dim))
    for frame, want in (("base", rx @ rz), ("body", rz @ rx)):
        got = SurgicalPhysics(spec, acc, rotation_frame=frame).drift(x)
        torch.testing.assert_close(got[0, spec.offsets(0, "rot")].reshape(3, 3), want)
    assert not torch.allclose(rx @ rz, rz @ rx)
    with pytest.raises(ValueError, match="rotation_frame: expected one of base, body"):
        SurgicalPhysics(spec, acc, rotation_frame="world")


def test_factored_path_on_surgical_physics(trials):
    spec = StateSpec()
    space = fit_action_space([trial_accelerations(t, spec) for t in trials], 12, seed=0)
    cfg = SurgicalConfig(n_actions=12, hidden=(8, 8), device="cpu")
    model = SurgicalModel.build(cfg, trials[:2], space)
    x, _ = model.pairs(trials[0])
    with torch.no_grad():
        fast = continuous_q(model.vr, x, tile_rows=50)
        mat = continuous_q(model.vr, x, materialise=True)
    torch.testing.assert_close(fast, mat, atol=1e-5, rtol=1e-5)


def test_action_space_assigns_nearest_centroid(trials):
    spec = StateSpec()
    accs = [trial_accelerations(t, spec) for t in trials]
    space = fit_action_space(accs, 16, seed=0)
    assert space.centroids.shape == (16, 12)
    acc = np.concatenate(accs)
    idx = space.assign(acc)
    z = space.standardise(acc)
    d = ((z[:, None, :] - space.centroids[None]) ** 2).sum(-1)
    np.testing.assert_array_equal(idx, d.argmin(1))
    np.testing.assert_allclose(space.accelerations, space.centroids * space.std + space.mean)
    with pytest.raises(ValueError, match="n_actions"):
        fit_action_space(accs, acc.shape[0] + 1)


def test_fit_score_and_round_trip(trials, tmp_path):
    spec = StateSpec()
    space = fit_action_space([trial_accelerations(t, spec) for t in trials], 16, seed=0)
    cfg = SurgicalConfig(
        n_actions=16, hidden=(8, 8), epochs=3, batch_size=32, lr=1e-2, device="cpu"
    )
    experts = [t for t in trials if t.skill == "E"]
    model = SurgicalModel.build(cfg, experts, space)
    rows = []
    result = model.fit(experts, eval_fn=lambda m: {"probe": 1.0}, callback=rows.append)
    # Three epochs end at epoch 3 exactly: an epoch is the updates of one permutation of
    # the training frames (it was frames seen over frames, 2.8 with the remainders left).
    assert [r["epoch"] for r in rows][-1] == 3.0 and rows[0]["epoch"] == 0
    assert all("probe" in r for r in rows) and result.steps > 0
    assert np.isfinite(model.alarm_threshold)
    s = model.score(trials[0], ks=(1, 5, 100))
    n = trials[0].n_frames - 1
    assert s.logp.shape == (n,) and s.rank.shape == (n,)
    summ = s.summary
    for key in (
        "nll",
        "baseline_nll",
        "nll_gain",
        "top1",
        "top5",
        "rank_pct",
        "accel_err_mode",
        "accel_err_mean",
        "accel_err_floor",
        "alarms_per_min",
    ):
        assert np.isfinite(summ[key]), key
    assert "top100" not in summ  # k >= A is meaningless
    assert summ["nll"] == pytest.approx(float(-s.logp.mean()))
    assert summ["top1"] == pytest.approx(float((s.rank == 0).mean()))
    assert summ["accel_err_floor"] <= summ["accel_err_mode"] + 1e-6
    base = model.baseline_logp
    assert np.exp(base).sum() == pytest.approx(1.0)
    model.meta = {"task": "Suturing"}
    model.save(tmp_path / "m")
    back = SurgicalModel.load(tmp_path / "m", device="cpu")
    assert back.meta == {"task": "Suturing"}
    assert back.alarm_threshold == pytest.approx(model.alarm_threshold)
    np.testing.assert_allclose(back.score(trials[0]).logp, s.logp, rtol=1e-6, atol=1e-6)
    with pytest.raises(ValueError, match="saved surgical model"):
        SurgicalModel.load(tmp_path)
    # A changed number in either file (here the alarm threshold, then a weight), saved
    # without a new digest, is refused by name rather than loaded as a different model.
    for name, key in (("pipeline.pt", "alarm_threshold"), ("model.pt", "state_dict")):
        path = tmp_path / "m" / name
        intact = path.read_bytes()
        payload = torch.load(path, weights_only=True)
        if key == "state_dict":
            first = next(iter(payload[key]))
            payload[key][first] = payload[key][first] + 1e-3
        else:
            payload[key] += 1.0
        torch.save(payload, path)
        with pytest.raises(ValueError, match=f"{name}: truncated or corrupt"):
            SurgicalModel.load(tmp_path / "m", device="cpu")
        path.write_bytes(intact)
    SurgicalModel.load(tmp_path / "m", device="cpu")


def test_a_hold_out_keeps_its_trials_actions_out_of_the_fits_pi0(trials, monkeypatch):
    # With --holdout the held-out trials judge the fit (early stopping) and re-fit b: the
    # reference measure pi0 that fit and calibration use counts the kept trials alone,
    # and the model is scored with the pi0 it was fitted against (scoring once read pi0
    # from every training trial: another model than the one fitted). The same for a
    # gesture head; the state-free baseline keeps every training trial's frequencies.
    from vrirl.demos import holdout_mask
    from vrirl.surgical import model as surgical_model
    from vrirl.surgical.scoring import baseline_log_prob

    spec = StateSpec()
    space = fit_action_space([trial_accelerations(t, spec) for t in trials], 16, seed=0)
    cfg = SurgicalConfig(n_actions=16, hidden=(8,), epochs=1, batch_size=64, lr=1e-2)
    cfg = replace(cfg, device="cpu", holdout=0.3, per_gesture=True, gesture_min_frames=1)
    experts = [t for t in trials if t.skill == "E"]
    # Gesture 11 left out of the first two trials, so a head's trials are not all of them.
    first = [replace(t, gestures=np.where(t.gestures == 11, 1, t.gestures)) for t in experts[:2]]
    experts = first + experts[2:]
    model = SurgicalModel.build(cfg, experts, space)
    seen: dict[str, list[torch.Tensor]] = {"fit": [], "calibrate": []}
    fit, pooled = surgical_model.fit_irl_continuous, surgical_model.pooled_rationality

    def spy_fit(*args, **kwargs):
        seen["fit"].append((kwargs["motion"].log_pi0.clone(), kwargs["holdout"], args[2]))
        return fit(*args, **kwargs)

    def spy_pooled(*args):
        seen["calibrate"].append(args[4].clone())
        return pooled(*args)

    monkeypatch.setattr(surgical_model, "fit_irl_continuous", spy_fit)
    monkeypatch.setattr(surgical_model, "pooled_rationality", spy_pooled)
    model.fit(experts)
    actions = [model.pairs(t)[1] for t in experts]
    held = holdout_mask(torch.arange(len(actions)), 0.3, cfg.seed)
    assert held is not None and 0 < int(held.sum()) < len(actions)
    kept = torch.cat([a for a, h in zip(actions, held.tolist(), strict=True) if not h])
    own = baseline_log_prob(np.bincount(kept.numpy(), minlength=16).astype(np.float64))
    shared_pi0, holdout, fitted = seen["fit"][0]
    assert holdout == 0.3 and len(fitted) == len(actions)
    np.testing.assert_allclose(shared_pi0.numpy(), own, rtol=1e-6)
    assert not np.allclose(own, model.baseline_logp)  # the held-out actions did count before
    np.testing.assert_allclose(seen["calibrate"][0].numpy(), own, rtol=1e-6)
    np.testing.assert_allclose(model.motion().log_pi0.numpy(), own, rtol=1e-6)
    # Each gesture head (in the vocabulary's order): pi0 over every training trial but the
    # head's own held-out ones, drawn among the trials that have the gesture.
    heads = seen["fit"][1:]
    gestures = model._training_gestures(experts)
    assert len(heads) == len(model.gesture_vocabulary) > 0
    held_any = False
    for k, (head_pi0, head_holdout, _) in zip(model.gesture_vocabulary, heads, strict=True):
        with_k = [i for i, g in enumerate(gestures) if bool((g == k).any())]
        draw = holdout_mask(torch.arange(len(with_k)), head_holdout, cfg.seed)
        out = set() if draw is None else {with_k[j] for j in np.flatnonzero(draw.numpy())}
        held_any |= bool(out)
        rest = torch.cat([a for i, a in enumerate(actions) if i not in out])
        want = baseline_log_prob(np.bincount(rest.numpy(), minlength=16).astype(np.float64))
        np.testing.assert_allclose(head_pi0.numpy(), want, rtol=1e-6, err_msg=str(k))
        scored = model.heads()[k].motion.log_pi0.numpy()
        np.testing.assert_allclose(scored, want, rtol=1e-6, err_msg=str(k))
    assert held_any, "some head holds a trial out"
    assert [i for i, g in enumerate(gestures) if bool((g == 11).any())] == [2, 3, 4]


def test_the_learning_curves_cadence_changes_no_fitted_number(trials):
    # Without a hold-out nothing reads the curve's evaluations: a fit evaluated every epoch
    # and one evaluated every second epoch end with the same parameters and b, bit for bit.
    spec = StateSpec()
    space = fit_action_space([trial_accelerations(t, spec) for t in trials], 16, seed=0)
    cfg = SurgicalConfig(n_actions=16, hidden=(8, 8), epochs=4, batch_size=32, device="cpu")
    experts = [t for t in trials if t.skill == "E"]
    novice = next(t for t in trials if t.skill == "N")
    fitted, points = [], []
    for every in (1, 2):
        model = SurgicalModel.build(cfg, experts, space)
        result = model.fit(
            experts,
            eval_fn=lambda m: {"nll": float(-m.log_prob(*m.pairs(novice)).mean())},
            eval_every_epochs=every,
        )
        fitted.append(model)
        points.append([r for r in result.history if "nll" in r])
    for key, value in fitted[0].vr.state_dict().items():
        assert torch.equal(value, fitted[1].vr.state_dict()[key]), key
    assert fitted[0].beta == fitted[1].beta and cfg.learn_beta
    assert len(points[0]) == 5 and len(points[1]) == 3  # epochs 0..4, and 0, 2, 4
    assert points[0][-1]["nll"] == points[1][-1]["nll"]


def test_a_hold_out_fit_runs_its_epochs_over_the_frames_it_keeps(trials, monkeypatch):
    # The hold-out holds out whole trials, not a fraction of the frames: an epoch is a
    # pass over the kept trials' frames, however long the held-out ones are.
    from vrirl.demos import holdout_mask
    from vrirl.surgical import model as surgical_model

    spec = StateSpec()
    experts = [t for t in trials if t.skill == "E"][:2]
    # One long trial and one of 40 frames: which one is held out decides the kept frames.
    short = replace(
        experts[1], kinematics=experts[1].kinematics[:40], gestures=experts[1].gestures[:40]
    )
    space = fit_action_space([trial_accelerations(t, spec) for t in trials], 12, seed=0)
    seen: list[tuple[int, int, int]] = []
    fit = surgical_model.fit_irl_continuous

    def spy_fit(*args, **kwargs):
        seen.append((kwargs["steps"], kwargs["batch_size"], kwargs["eval_every"]))
        return fit(*args, **kwargs)

    monkeypatch.setattr(surgical_model, "fit_irl_continuous", spy_fit)
    for train in ([experts[0], short], [short, experts[0]]):
        cfg = SurgicalConfig(n_actions=12, hidden=(8,), epochs=4, batch_size=8, lr=1e-2)
        cfg = replace(cfg, device="cpu", holdout=0.5)
        model = SurgicalModel.build(cfg, train, space)
        seen.clear()
        model.fit(train, eval_fn=lambda _m: {}, eval_every_epochs=1)
        lengths = [len(model.pairs(t)[1]) for t in train]
        held = holdout_mask(torch.arange(2), 0.5, cfg.seed)
        assert held is not None and int(held.sum()) == 1
        kept = sum(n for n, h in zip(lengths, held.tolist(), strict=True) if not h)
        batch = min(8, kept)
        assert seen == [(4 * (kept // batch), batch, kept // batch)], (lengths, held)
