"""A surgical model saved by an earlier vrirl still loads and scores as it did then.

``tests/data/surgical_model_v1`` is a ``SurgicalModel.save`` folder in the
``vrirl.SurgicalModel/1`` format, written when ``vrirl.surgical`` was a single module:
8 actions clustered over the synthetic Suturing trials of subjects B-D (scale 0.05, seed 0),
``hidden=(4,)``, one epoch on the expert trials, ``meta={"task": "Suturing"}``.
``kinematics.npy`` holds the first 24 frames of trial ``Suturing_B001`` and
``expected.json`` that code's ``score(trial, ks=(1, 3))`` of them, so the data stays fixed
whatever becomes of the synthetic generator. Copies of it damaged as another version's
writer might save them (fields of other kinds, arrays that do not fit) are one error line
naming the file, exit status 2.
"""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from vrirl.checkpoint import load_plain
from vrirl.cli import main
from vrirl.datasets.jigsaws import Trial
from vrirl.datasets.synthetic import write_synthetic_jigsaws
from vrirl.surgical import SurgicalConfig, SurgicalModel
from vrirl.surgical.persistence import write_payload

SAVED = Path(__file__).parent / "data" / "surgical_model_v1"


pytestmark = pytest.mark.usefixtures("one_thread")


def _trial() -> Trial:
    kin = np.load(SAVED / "kinematics.npy", allow_pickle=False)
    return Trial(
        name="Suturing_B001",
        task="Suturing",
        subject="B",
        trial=1,
        skill="N",
        grs=9.0,
        grs_items=(1.0, 1.0, 1.0, 4.0, 1.0, 1.0),
        kinematics=kin,
        gestures=np.zeros(len(kin), dtype=np.int64),
        transcribed=False,
    )


def test_v1_model_loads_with_its_settings():
    model = SurgicalModel.load(SAVED, device="cpu")
    # Saved before the motion settings existed: eq. 9 at the fixed b it was fit with.
    want = SurgicalConfig(
        n_actions=8,
        hidden=(4,),
        epochs=1,
        batch_size=64,
        device="cpu",
        motion="boltzmann",
        fixed_beta=True,
        rotation_frame="body",
    )
    assert model.config == want
    assert model.meta == {"task": "Suturing"}
    info = json.loads((SAVED / "pipeline.json").read_text())
    assert model.alarm_threshold == info["alarm_threshold"]
    assert model.action_space.centroids.shape == (8, 12)
    assert model.feature_mean.shape == model.feature_std.shape == (38,)
    assert model.baseline_counts.shape == (8,)


def test_v1_model_scores_as_when_saved():
    want = json.loads((SAVED / "expected.json").read_text())
    s = SurgicalModel.load(SAVED, device="cpu").score(_trial(), ks=(1, 3))
    np.testing.assert_allclose(s.logp, want["logp"], rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(s.rank, want["rank"])
    assert list(s.summary) == list(want["summary"])  # same keys, same order
    for key, value in want["summary"].items():
        assert s.summary[key] == pytest.approx(value, rel=1e-6, abs=1e-6), key


def test_v1_model_saves_back_in_the_same_format(tmp_path):
    model = SurgicalModel.load(SAVED, device="cpu")
    model.save(tmp_path / "again")
    old = torch.load(SAVED / "pipeline.pt", map_location="cpu", weights_only=True)
    new = torch.load(tmp_path / "again" / "pipeline.pt", map_location="cpu", weights_only=True)
    # The same keys, plus the digest of the contents that files now carry.
    assert list(new) == [*old, "digest"]
    # The config now also names the motion settings the file was fit with (read as eq. 9
    # at a fixed b) and its physics' rotation frame (body); nothing else changes.
    implied = {"motion": "boltzmann", "fixed_beta": True, "rotation_frame": "body"}
    for key, value in old.items():
        if isinstance(value, torch.Tensor):
            torch.testing.assert_close(new[key], value, rtol=0, atol=0)
        elif key == "config":
            assert new[key] == value | implied
        else:
            assert new[key] == value, key
    old_f = torch.load(SAVED / "model.pt", map_location="cpu", weights_only=True)
    new_f = torch.load(tmp_path / "again" / "model.pt", map_location="cpu", weights_only=True)
    assert new_f["format"] == old_f["format"] and new_f["config"] == old_f["config"]
    for key, value in old_f["state_dict"].items():
        torch.testing.assert_close(new_f["state_dict"][key], value, rtol=0, atol=0)
    old_json = json.loads((SAVED / "pipeline.json").read_text())
    old_json["config"] |= implied
    assert json.loads((tmp_path / "again" / "pipeline.json").read_text()) == old_json


def _edited(tmp: Path, edit: Any) -> Path:
    """A copy of the v1 model whose ``pipeline.pt`` is changed by ``edit(payload)``, its
    digest recomputed (as another version's writer would save it)."""
    d = tmp / "model"
    shutil.copytree(SAVED, d)
    payload = load_plain(d / "pipeline.pt")
    payload.pop("digest", None)
    edit(payload)
    write_payload(payload, d / "pipeline.pt")
    return d


def _set(key: str, value: Any) -> Any:
    return lambda p: p.__setitem__(key, value)


def _set_in(outer: str, key: str, value: Any) -> Any:
    return lambda p: p[outer].__setitem__(key, value)


_DAMAGED = {
    "trained_on not a list": (
        _set("meta", {"task": "Suturing", "trained_on": 5}),
        "meta.trained_on",
    ),
    "trained_on_recordings a list": (
        _set("meta", {"task": "Suturing", "trained_on_recordings": ["a", "b"]}),
        "meta.trained_on_recordings",
    ),
    "centroids shorter than the baseline": (
        lambda p: p.__setitem__("centroids", p["centroids"][:4]),
        "baseline_counts",
    ),
    "a config value out of range": (_set_in("config", "n_actions", -4), "config: n_actions"),
    "a config value of the wrong kind": (_set_in("config", "hidden", "x"), "config:"),
    "a threshold that is no number": (_set("alarm_threshold", "low"), "alarm_threshold"),
    "a task that is no task": (_set("meta", {"task": "Knot-Tying"}), "meta.task"),
}


@pytest.fixture(scope="module")
def suturing_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("jigsaws")
    write_synthetic_jigsaws(root, scale=0.05, seed=0, tasks=["Suturing"])
    return root


@pytest.mark.parametrize("case", list(_DAMAGED))
def test_a_damaged_saved_model_is_one_error_line_naming_its_file(
    case, tmp_path, suturing_root, capsys
):
    # Before: tracebacks at scoring time (exit 1), or messages that read like the user's
    # own flags ("n_actions: expected a positive integer"), naming no file.
    edit, what = _DAMAGED[case]
    d = _edited(tmp_path, edit)
    args = ["jigsaws", "score", "--model", str(d), "--root", str(suturing_root), "--quiet"]
    assert main([*args, "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err and len(err.splitlines()) == 1, err
    assert f"{d / 'pipeline.pt'}: " in err and what in err, err
    if case != "a task that is no task":  # the loader's own check; the task is the CLI's
        with pytest.raises(ValueError, match=re.escape(f"{d / 'pipeline.pt'}: ")):
            SurgicalModel.load(d, device="cpu")
