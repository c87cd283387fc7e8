"""Argument checks of the surgical API: ``fit_action_space`` and ``SurgicalModel.build``
refuse what would build a wrong model or fail inside numpy, naming the argument."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from vrirl.datasets.synthetic import make_synthetic_jigsaws
from vrirl.surgical import (
    StateSpec,
    SurgicalConfig,
    SurgicalModel,
    fit_action_space,
    trial_accelerations,
)

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def trials():
    return make_synthetic_jigsaws(
        scale=0.02, seed=0, tasks="Suturing", subjects=["B"], trials=[1, 2]
    )


@pytest.fixture(scope="module")
def acc2(trials):
    """Two-arm accelerations, ``[T_i - 1, 12]`` per trial."""
    return [trial_accelerations(t, StateSpec()) for t in trials]


def test_fit_action_space_takes_integer_kinds_and_refuses_fractions(acc2):
    assert fit_action_space(acc2, n_actions=np.int64(3)).centroids.shape == (3, 12)
    for n in (2.5, 2.0, 0, -1, True, "2"):
        with pytest.raises(ValueError, match=r"^n_actions: expected a positive integer, got"):
            fit_action_space(acc2, n_actions=n)


def test_fit_action_space_refuses_no_accelerations():
    with pytest.raises(ValueError, match=r"^accelerations: expected at least one trial"):
        fit_action_space([], n_actions=2)
    with pytest.raises(ValueError, match=r"^accelerations: "):
        fit_action_space(iter(()), n_actions=2)


def test_build_refuses_an_action_space_of_another_arm_count(trials, acc2):
    one_arm = SurgicalConfig(
        n_actions=3, hidden=(8,), device="cpu", manipulators=("PSML",), fields=("vel", "ang_vel")
    )
    two_arm_space = fit_action_space(acc2, n_actions=3)  # [3, 12]; one arm needs [3, 6]
    with pytest.raises(ValueError, match=r"^action_space: .*12.* give 6"):
        SurgicalModel.build(one_arm, trials, two_arm_space)
    acc1 = [trial_accelerations(t, one_arm.spec) for t in trials]
    model = SurgicalModel.build(one_arm, trials, fit_action_space(acc1, n_actions=3))
    assert model.action_space.centroids.shape == (3, 6)


def test_build_refuses_training_trials_without_a_pair(trials, acc2):
    # A trial of T frames gives T - 1 (state, action) pairs: one frame (or none) gives none.
    one = replace(trials[0], kinematics=trials[0].kinematics[:1], gestures=trials[0].gestures[:1])
    empty = replace(trials[1], kinematics=trials[1].kinematics[:0], gestures=trials[1].gestures[:0])
    cfg = SurgicalConfig(n_actions=2, hidden=(8,), device="cpu")
    space = fit_action_space(acc2, n_actions=2)
    with pytest.raises(ValueError, match=r"^train_trials: no trial has two frames.*Suturing_B001"):
        SurgicalModel.build(cfg, [one], space)
    with pytest.raises(ValueError, match=r"^train_trials: no trial has two frames"):
        SurgicalModel.build(cfg, [one, empty], space)
    # Two frames give one pair: enough to build from.
    two = replace(trials[0], kinematics=trials[0].kinematics[:2], gestures=trials[0].gestures[:2])
    model = SurgicalModel.build(cfg, [one, two], space)
    assert model.baseline_counts.sum() == 1


def test_one_acceleration_cluster_is_refused_by_the_config_and_the_flag(capsys):
    # With one cluster every frame's action is certain: the evaluation ran to the end with
    # loss 0, equal NLLs for every skill and accuracies printed as results.
    from vrirl.cli import main
    from vrirl.surgical.config import SurgicalConfig

    with pytest.raises(ValueError, match=r"^n_actions: expected at least 2 .*, got 1$"):
        SurgicalConfig(n_actions=1)
    assert SurgicalConfig(n_actions=2).n_actions == 2
    with pytest.raises(SystemExit) as exc:
        main(["jigsaws", "evaluate", "--synthetic", "--n-actions", "1", "--quiet"])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].endswith("nothing to learn), got '1'")
    assert "argument --n-actions: expected at least 2" in err[0]
