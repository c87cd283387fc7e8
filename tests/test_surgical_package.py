"""The ``vrirl.surgical`` package: its names, its modules' one-way imports, and the small
functions ``SurgicalModel`` delegates to."""

from __future__ import annotations

import ast
import math
from pathlib import Path

import numpy as np
import pytest
import torch

import vrirl.surgical as surgical
from vrirl.datasets.jigsaws import Trial
from vrirl.surgical import actions, config, model, persistence, physics, scoring, state

# Each module may import only the ones before it.
LAYERS = (
    "state",
    "actions",
    "physics",
    "config",
    "scoring",
    "persistence",
    "gestures",
    "model",
    "residual",
)
PUBLIC = {
    "DT": state,
    "StateSpec": state,
    "trial_states": state,
    "trial_accelerations": state,
    "trial_pairs": state,
    "ActionSpace": actions,
    "fit_action_space": actions,
    "expm_so3": physics,
    "SurgicalPhysics": physics,
    "SurgicalConfig": config,
    "TrialScore": scoring,
    "SurgicalModel": model,
}
# The single-module vrirl.surgical's private names, and where they live now.
PRIVATE = {
    "_ACTION_FIELDS": (state, "_ACTION_FIELDS"),
    "_skew": (physics, "_skew"),
    "_config_dict": (config, "config_dict"),
    "_FORMAT": (persistence, "FORMAT"),
}
SAVED = Path(__file__).parent / "data" / "surgical_model_v1"


pytestmark = pytest.mark.usefixtures("one_thread")


def test_package_exports_the_single_modules_names():
    assert sorted(surgical.__all__) == sorted(PUBLIC)
    for name, module in PUBLIC.items():
        assert getattr(surgical, name) is getattr(module, name), name
        assert name in module.__all__, name
    for name, (module, there) in PRIVATE.items():
        assert getattr(surgical, name) is getattr(module, there), name
    assert surgical._FORMAT == "vrirl.SurgicalModel/1"


def test_modules_import_one_way():
    root = Path(surgical.__file__).parent
    assert sorted(p.stem for p in root.glob("*.py")) == sorted((*LAYERS, "__init__"))
    for i, name in enumerate(LAYERS):
        tree = ast.parse((root / f"{name}.py").read_text())
        assert ast.get_docstring(tree), name
        used = {
            n.module.split(".")[2]
            for n in ast.walk(tree)
            if isinstance(n, ast.ImportFrom) and (n.module or "").startswith("vrirl.surgical.")
        }
        assert used <= set(LAYERS[:i]), (name, used - set(LAYERS[:i]))
        # No import hides inside a function.
        for fn in ast.walk(tree):
            if isinstance(fn, ast.FunctionDef | ast.AsyncFunctionDef):
                inner = [n for n in ast.walk(fn) if isinstance(n, ast.Import | ast.ImportFrom)]
                assert not inner, (name, fn.name)


@pytest.mark.parametrize(
    ("n_train", "batch_size", "want"),
    [(100, 32, (32, 3)), (10, 32, (10, 1)), (80, 32, (32, 2)), (0, 8, (1, 1))],
)
def test_epoch_schedule(n_train, batch_size, want):
    assert model.epoch_schedule(n_train, batch_size) == want


def test_baseline_log_prob_is_add_one_smoothed():
    lp = scoring.baseline_log_prob(np.array([3.0, 0.0, 1.0]))
    np.testing.assert_allclose(np.exp(lp), [4 / 7, 1 / 7, 2 / 7])


def test_alarm_runs_and_rank_keys():
    alarms = np.array([True, True, False, True, False, False, True])
    out = scoring._alarm_summary(alarms, minutes=0.5)
    assert out == {"alarms_per_min": 6.0, "alarm_frac": pytest.approx(4 / 7)}
    rank = np.array([0, 1, 2, 3])
    assert scoring._rank_summary(rank, (1, 2, 4, 9), 4) == {
        "top1": 0.25,
        "top2": 0.5,
        "rank_pct": pytest.approx(1.5 / 4),
    }


def test_a_trial_without_pairs_scores_to_nans():
    m = surgical.SurgicalModel.load(SAVED, device="cpu")
    kin = np.load(SAVED / "kinematics.npy", allow_pickle=False)[:1]
    t = Trial(
        name="Suturing_B001",
        task="Suturing",
        subject="B",
        trial=1,
        skill="N",
        grs=9.0,
        grs_items=(1.0,) * 6,
        kinematics=kin,
        gestures=np.zeros(1, dtype=np.int64),
        transcribed=False,
    )
    s = m.score(t)
    assert s.logp.shape == s.rank.shape == s.alarms.shape == (0,)
    assert list(s.summary) == ["frames", "minutes", "nll", "baseline_nll", "nll_gain"]
    assert s.summary["frames"] == 0.0 and all(math.isnan(s.summary[k]) for k in ("nll", "nll_gain"))
    assert m.log_prob(torch.zeros(0, 38), torch.zeros(0, dtype=torch.int64)).shape == (0,)
