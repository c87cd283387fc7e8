"""Synthetic JIGSAWS: layout, magnitudes, physical consistency, skill separation, round trip."""

from __future__ import annotations

import itertools
import re
from pathlib import Path

import numpy as np
import pytest

from vrirl.datasets.jigsaws import (
    MANIPULATORS,
    N_COLUMNS,
    SKILL_BY_SUBJECT,
    SUBJECTS,
    TASKS,
    Trial,
    columns,
    folds,
    folds_from_names,
)
from vrirl.datasets.synthetic import (
    DT,
    MOTION_SCALE,
    goal_directedness,
    goal_index,
    make_synthetic_jigsaws,
    synthetic_goals,
    synthetic_reward,
    write_synthetic_jigsaws,
)

SCALE = 0.05


@pytest.fixture(scope="module")
def trials() -> list[Trial]:
    return make_synthetic_jigsaws(scale=SCALE, seed=0)


def _arm(trial: Trial, m: str) -> dict[str, np.ndarray]:
    k = trial.kinematics[:, columns(m)]
    return {
        "pos": k[:, 0:3],
        "rot": k[:, 3:12].reshape(-1, 3, 3),
        "vel": k[:, 12:15],
        "ang_vel": k[:, 15:18],
        "gripper": k[:, 18],
    }


def _rodrigues(phi: np.ndarray) -> np.ndarray:
    """Independent check of ``exp([phi]x)`` for ``[N, 3]`` rotation vectors."""
    out = np.empty((len(phi), 3, 3))
    for i, w in enumerate(phi):
        theta = np.linalg.norm(w)
        k = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
        if theta < 1e-8:
            out[i] = np.eye(3) + k
        else:
            out[i] = np.eye(3) + np.sin(theta) / theta * k + (1 - np.cos(theta)) / theta**2 * k @ k
    return out


def test_layout_and_skill_mapping(trials: list[Trial]) -> None:
    assert len(trials) == 3 * 8 * 5
    expected = [f"{t}_{s}{k:03d}" for t in TASKS for s in SUBJECTS for k in range(1, 6)]
    assert [t.name for t in trials] == expected
    for t in trials:
        assert t.kinematics.shape == (t.n_frames, N_COLUMNS) and t.gestures.shape == (t.n_frames,)
        assert t.skill == SKILL_BY_SUBJECT[t.subject]
        assert np.isfinite(t.kinematics).all()
    assert {SKILL_BY_SUBJECT[s] for s in "DE"} == {"E"} and {SKILL_BY_SUBJECT[s] for s in "CF"} == {
        "I"
    }


def test_trial_lengths_scale_and_experts_are_faster(trials: list[Trial]) -> None:
    lengths = {s: [t.n_frames for t in trials if t.skill == s] for s in "EIN"}
    assert min(min(v) for v in lengths.values()) >= 30
    assert max(max(v) for v in lengths.values()) <= 400
    assert 40 <= np.median([t.n_frames for t in trials]) <= 200
    assert np.mean(lengths["E"]) < np.mean(lengths["I"]) < np.mean(lengths["N"])
    full = make_synthetic_jigsaws(scale=1.0, seed=0, tasks="Knot_Tying", subjects="DB", trials=(1,))
    expert, novice = full[0].n_frames, full[1].n_frames  # subjects in the order given: D, B
    assert full[0].subject == "D" and 600 <= expert < novice <= 6000


def test_magnitudes_are_realistic(trials: list[Trial]) -> None:
    for t in trials:
        psm_extent = []
        for m in ("PSML", "PSMR"):
            a = _arm(t, m)
            extent = np.ptp(a["pos"], axis=0).max()
            assert 0.01 <= extent <= 0.2, (t.name, m, extent)
            speed = np.median(np.linalg.norm(a["vel"], axis=1))
            assert 0.002 <= speed <= 0.05, (t.name, m, speed)
            assert -0.1 <= a["gripper"].min() and a["gripper"].max() <= 1.5
            psm_extent.append(np.ptp(a["pos"], axis=0))
        for m, psm in zip(("MTML", "MTMR"), psm_extent, strict=True):
            # Masters move several times the slave motion (3:1 scaling plus noise).
            ratio = np.ptp(_arm(t, m)["pos"], axis=0).max() / psm.max()
            assert 0.6 * MOTION_SCALE <= ratio <= 1.6 * MOTION_SCALE


def test_rotations_are_proper_and_follow_the_angular_velocity(trials: list[Trial]) -> None:
    for t in trials[::7]:
        for m in MANIPULATORS:
            a = _arm(t, m)
            r = a["rot"]
            np.testing.assert_allclose(
                np.swapaxes(r, 1, 2) @ r, np.broadcast_to(np.eye(3), r.shape), atol=1e-6
            )
            np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-6)
            # R' = exp([w]x dt) R, w in the base frame as in the real recordings.
            pred = _rodrigues(a["ang_vel"][:-1] * DT) @ r[:-1]
            np.testing.assert_allclose(pred, r[1:], atol=1e-9)


def _check_velocities(trial: Trial, max_rel: float) -> None:
    for m in MANIPULATORS:
        a = _arm(trial, m)
        p, v = a["pos"], a["vel"]
        # p' = p + v dt + a dt^2 / 2 with a = (v' - v) / dt, i.e. exactly the trapezoid rule.
        np.testing.assert_allclose((p[1:] - p[:-1]) / DT, (v[1:] + v[:-1]) / 2, atol=1e-10)
        # So the forward difference is v up to a dt / 2: small next to the speed.
        err = np.linalg.norm((p[1:] - p[:-1]) / DT - v[:-1], axis=1)
        assert np.median(err) < max_rel * np.median(np.linalg.norm(v, axis=1)), (trial.name, m)


def test_velocities_are_consistent_with_positions(trials: list[Trial]) -> None:
    for t in trials[::5]:
        # At small scale the motion is compressed in time, so accelerations are larger.
        _check_velocities(t, max_rel=0.5)
    for t in make_synthetic_jigsaws(
        scale=1.0, seed=0, tasks="Suturing", subjects="DCB", trials=(1,)
    ):
        _check_velocities(t, max_rel=0.2)


def test_deterministic_given_seed_and_independent_of_the_batch() -> None:
    kw = {"scale": SCALE, "tasks": "Suturing", "subjects": "DB", "trials": (1, 2)}
    a = make_synthetic_jigsaws(seed=5, **kw)
    b = make_synthetic_jigsaws(seed=5, **kw)
    c = make_synthetic_jigsaws(seed=6, **kw)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x.kinematics, y.kinematics)
        np.testing.assert_array_equal(x.gestures, y.gestures)
        assert (x.grs, x.grs_items) == (y.grs, y.grs_items)
    assert any(
        x.n_frames != z.n_frames or not np.array_equal(x.kinematics, z.kinematics)
        for x, z in zip(a, c, strict=True)
    )
    alone = make_synthetic_jigsaws(seed=5, scale=SCALE, tasks="Suturing", subjects="B", trials=(2,))
    np.testing.assert_array_equal(alone[0].kinematics, a[3].kinematics)
    assert alone[0].name == a[3].name == "Suturing_B002"


def test_grs_correlates_with_skill_and_items_sum(trials: list[Trial]) -> None:
    grs = {s: np.array([t.grs for t in trials if t.skill == s]) for s in "EIN"}
    assert grs["E"].mean() > grs["I"].mean() > grs["N"].mean()
    assert 20 <= grs["E"].mean() <= 30 and 10 <= grs["N"].mean() <= 20
    assert grs["N"].max() > grs["E"].min()  # overlap, as in the real data
    for t in trials:
        assert 6 <= t.grs <= 30 and sum(t.grs_items) == t.grs
        assert all(1 <= x <= 5 and float(x).is_integer() for x in t.grs_items)


def _smoothness(trials: list[Trial], skill: str) -> tuple[float, float]:
    """Mean |acceleration| (m/s^2) and mean per-segment path / straight-line ratio."""
    acc, ratio = [], []
    for t in trials:
        if t.skill != skill:
            continue
        for m in ("PSML", "PSMR"):
            a = _arm(t, m)
            acc.append(np.linalg.norm(np.diff(a["vel"], axis=0) / DT, axis=1).mean())
            for start, end, _ in t.segments():
                seg = a["pos"][start - 1 : end]
                path = np.linalg.norm(np.diff(seg, axis=0), axis=1).sum()
                ratio.append(path / max(np.linalg.norm(seg[-1] - seg[0]), 1e-3))
    return float(np.mean(acc)), float(np.mean(ratio))


def test_skills_share_the_acceleration_marginal_but_not_goal_directedness(
    trials: list[Trial],
) -> None:
    """Novices replay their own accelerations out of context: about the same accelerations
    as experts (mean magnitudes within 20%), but much longer paths to each goal."""
    (acc_e, ratio_e), (acc_i, ratio_i), (acc_n, ratio_n) = (_smoothness(trials, s) for s in "EIN")
    assert max(acc_e, acc_i, acc_n) < 1.2 * min(acc_e, acc_i, acc_n)
    assert ratio_e < ratio_i < ratio_n and ratio_n > 2 * ratio_e
    g = goal_directedness(np.array([0.85, 0.6, 0.3]))
    np.testing.assert_allclose(g, [0.97, 0.67, 0.31])


def test_gestures_one_segment_per_goal(trials: list[Trial]) -> None:
    for t in trials:
        goals = synthetic_goals(t.task, SCALE)
        segments = t.segments()
        assert len(segments) == goals.shape[0]
        assert t.gestures[0] == 0 and t.gestures[-1] == 0  # unlabelled lead-in and lead-out
        labels = [k for _, _, k in segments]
        assert all(1 <= k <= 15 for k in labels) and labels[-1] == 11
        # Contiguous segments, so the goal index is the segment ordinal.
        assert all(e + 1 == s for (_, e, _), (s, _, _) in itertools.pairwise(segments))
        idx = goal_index(t.gestures)
        for j, (s, e, _) in enumerate(segments):
            assert (idx[s - 1 : e] == j).all()
    assert synthetic_goals("Suturing", 1.0).shape == (16, 2, 3)


def test_reward_is_the_negative_distance_to_the_current_goal(trials: list[Trial]) -> None:
    gains = []
    for t in trials:
        r = synthetic_reward(t, scale=SCALE)
        assert r.shape == (t.n_frames,) and (r <= 0).all()
        goals = synthetic_goals(t.task, SCALE)
        k = goal_index(t.gestures)
        pos = np.stack([_arm(t, "PSML")["pos"], _arm(t, "PSMR")["pos"]], axis=1)
        np.testing.assert_allclose(r, -np.linalg.norm(pos - goals[k], axis=-1).sum(-1))
        gains += [(t.skill, r[e - 1] - r[s - 1]) for s, e, _ in t.segments()]
    # Each segment of experts and intermediates ends closer to its goal than it starts; a
    # novice, replaying actions out of context, gives up on some goals (the per-goal cap).
    for skill, least in (("E", 1.0), ("I", 0.95), ("N", 0.6)):
        ends_closer = [g > 0 for k, g in gains if k == skill]
        assert np.mean(ends_closer) >= least, skill
    with pytest.raises(ValueError, match="scale"):
        synthetic_reward(trials[0], scale=1.0)


def test_round_trip_through_the_file_layout(tmp_path: Path, trials: list[Trial]) -> None:
    data = write_synthetic_jigsaws(tmp_path, scale=SCALE, seed=0, tasks="Needle_Passing")
    assert data.skipped == []
    made = [t for t in trials if t.task == "Needle_Passing"]
    assert data.names == tuple(t.name for t in made)
    for a, b in zip(data, made, strict=True):
        np.testing.assert_allclose(a.kinematics, b.kinematics, rtol=1e-8, atol=1e-12)
        np.testing.assert_array_equal(a.gestures, b.gestures)
        assert (a.skill, a.grs, a.grs_items) == (b.skill, b.grs, b.grs_items)
        np.testing.assert_allclose(
            synthetic_reward(a, scale=SCALE), synthetic_reward(b, scale=SCALE), atol=1e-8
        )
    for scheme in ("SuperTrialOut", "UserOut"):
        assert folds(tmp_path, "Needle_Passing", scheme) == folds_from_names(data.names, scheme)


def test_invalid_arguments() -> None:
    with pytest.raises(ValueError, match="scale"):
        make_synthetic_jigsaws(scale=0.0)
    with pytest.raises(ValueError, match="task"):
        make_synthetic_jigsaws(scale=SCALE, tasks="Juggling")
    with pytest.raises(ValueError, match="seed"):
        make_synthetic_jigsaws(scale=SCALE, seed=-1)


# Only scales that fail at once without the bound: 1001 would simulate for hours.
@pytest.mark.parametrize("scale", [1e20, 1e300])
def test_a_scale_past_what_the_generator_can_hold_is_refused_by_name(tmp_path, scale) -> None:
    """1e20 failed in numpy ("Maximum allowed dimension exceeded"), naming no argument;
    1e300 overflowed. The bound is ``SCALE_MAX``, 1000."""
    want = (
        rf"^scale: expected a positive number of at most 1000 \(.*\), got {re.escape(repr(scale))}$"
    )
    with pytest.raises(ValueError, match=want):
        make_synthetic_jigsaws(scale=scale)
    with pytest.raises(ValueError, match=want):  # before it writes anything
        write_synthetic_jigsaws(tmp_path / "d", scale=scale, tasks="Knot_Tying")
    assert not (tmp_path / "d").exists()


def test_master_orientation_keeps_its_offset_to_the_slave_without_noise(monkeypatch) -> None:
    # r_m = O r_s at the start, and both turn in the base frame: the master at O w. With
    # the slave's w it drifted 0.4-0.7 rad from O r_s over a trial.
    import dataclasses

    import vrirl.datasets.synthetic as syn

    noisy = syn._controller

    def quiet(u, f):
        return dataclasses.replace(noisy(u, f), s_eta=0.0)

    monkeypatch.setattr(syn, "_controller", quiet)
    for t in syn.make_synthetic_jigsaws(scale=0.05, seed=0, tasks="Suturing", subjects="BD")[::3]:
        for arm, (mtm, psm) in enumerate((("MTML", "PSML"), ("MTMR", "PSMR"))):
            rs = t.kinematics[:, columns(psm, ("rot",))].reshape(-1, 3, 3)
            rm = t.kinematics[:, columns(mtm, ("rot",))].reshape(-1, 3, 3)
            rel = rm @ np.swapaxes(syn._MTM_ROT_OFFSET[arm][None] @ rs, 1, 2)
            assert np.linalg.norm(syn._logm_so3(rel), axis=-1).max() < 1e-6, (t.name, mtm)
