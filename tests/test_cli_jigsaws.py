"""Smoke tests of ``vrirl jigsaws synth | evaluate | score`` on tiny synthetic data."""

from __future__ import annotations

import base64
import csv
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from html.parser import HTMLParser
from pathlib import Path

import pytest
import torch

from vrirl.cli import main

TINY = "--n-actions 12 --epochs 2 --hidden 8,8 --batch-size 32 --threads 1 --quiet"


def run(args: str, *paths: object) -> int:
    """``vrirl jigsaws <args>`` with ``{}`` in ``args`` replaced by ``paths``."""
    return main(["jigsaws", *args.format(*paths).split()])


@pytest.fixture(autouse=True)
def _restore_threads():
    """--threads sets torch's global thread count; give the rest of the session its own."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)  # the module-scoped fixtures below run before --threads applies
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    out = tmp_path_factory.mktemp("jigsaws") / "data"
    assert run("synth --out {} --scale 0.05 --seed 1 --quiet", out) == 0
    return out


@pytest.fixture(scope="module")
def evaluated(root, tmp_path_factory):
    out = tmp_path_factory.mktemp("eval")
    assert run("evaluate --root {} --task Suturing --out {} " + TINY, root, out) == 0
    return out


def _rows(path) -> list[dict[str, str]]:
    with open(path) as fh:
        return list(csv.DictReader(fh))


def test_synth_writes_the_layout(root):
    for task in ("Knot_Tying", "Needle_Passing", "Suturing"):
        assert (root / task / f"meta_file_{task}.txt").is_file()
        assert len(list((root / task / "kinematics" / "AllGestures").glob("*.txt"))) == 40


def test_evaluate_writes_the_report(evaluated):
    metrics = json.loads((evaluated / "metrics.json").read_text())
    keys = {"tasks", "summary", "published_skill_accuracy", "skipped", "config", "source"}
    assert keys <= set(metrics)
    # The root is vrirl jigsaws synth's: the report says so (it read as real data).
    source = metrics["source"]
    assert source["synthetic"] is True and (source["scale"], source["seed"]) == (0.05, 1)
    assert source["root"].endswith("data")
    assert "Synthetic data from" in (evaluated / "report.html").read_text()
    task = metrics["tasks"]["Suturing"]
    assert set(task["by_skill"]) == {"N", "I", "E"}
    for key in ("nll", "baseline_nll", "nll_gain", "top1", "rank_pct", "accel_err_mode"):
        assert key in task["by_skill"]["E"]
    assert "alarms_per_min" in task["by_skill"]["N"]
    # The per-trial rationality: a mean per skill level and its rank correlations.
    for skill in ("N", "I", "E"):
        assert task["by_skill"][skill]["beta_hat"] >= 0.0
    assert set(task["spearman"]["beta_hat"]) == {"grs", "skill"}
    assert "beta_hat" in task["classification"]["UserOut"]["features"]
    assert set(task["classification"]) == {"SuperTrialOut", "UserOut"}
    for c in task["classification"].values():
        assert 0.0 <= c["micro_accuracy"] <= 1.0 and 0.0 <= c["macro_accuracy"] <= 1.0
        assert sum(map(sum, c["confusion"])) == 40
    assert set(task["spearman"]["neg_nll"]) == {"grs", "skill"}
    # A point every second epoch (--eval-every-epochs 2) of the 2: at the start and the end.
    assert task["curves"]["epoch"] == pytest.approx([0.0, 2.0], abs=0.1)
    assert "nll_E" in task["curves"]
    # The same curves for the user-out models, each operator held out.
    user_out = task["curves"]["UserOut"]
    assert len(user_out["epoch"]) == 2
    assert {"nll_N", "nll_I", "nll_E", "baseline_nll_E"} <= set(user_out)
    for scheme, c in task["classification"].items():
        assert c["protocol"].startswith("Leave-one-") and "Nested" in c["protocol"], scheme
        assert c["test_rows"] == 40 and c["training_rows"] > 0 and c["dropped_rows"] == 0
    # Two expert users: with one held out, the other's rows use the supertrial fallback.
    assert task["classification"]["UserOut"]["fallback_rows"] == 10
    assert task["classification"]["SuperTrialOut"]["fallback_rows"] == 0
    assert task["ordering"]["nll_user_out"].keys() == {"N", "I", "E"}
    assert "expert_lt_intermediate_lt_novice" in task["ordering"]
    # The headline gives both orderings: supertrial-out scores a held-out expert with its
    # own operator's other trials in training, user-out with no operator seen.
    summary = metrics["summary"]["Suturing"]
    assert summary["nll_user_out"] == task["ordering"]["nll_user_out"]
    assert (
        summary["ordering_ok_user_out"]
        == (task["ordering"]["expert_lt_intermediate_lt_novice_user_out"])
    )
    text = (evaluated / "summary.md").read_text()
    assert "Ordering E < I < N, supertrial-out (a held-out expert's own operator" in text
    assert "Ordering E < I < N, user-out (no operator seen in training)" in text
    rows = _rows(evaluated / "trials.csv")
    assert len(rows) == 40
    assert {"trial", "skill", "grs", "nll", "fold", "pred_loso"} <= set(rows[0])
    assert {"pred_louo", "fold_louo", "nll_louo", "nll_gain_louo"} <= set(rows[0])
    assert all(float(r["beta_hat"]) >= 0.0 for r in rows)
    names = ("curves_Suturing.png", "alarms_Suturing.png", "grs_Suturing.png")
    for name in (*names, "rationality_Suturing.png", "summary.md"):
        assert (evaluated / name).stat().st_size > 0
    assert (evaluated / "models" / "Suturing" / "pipeline.pt").is_file()


class _Page(HTMLParser):
    """Images, tables (their cells) and links of an HTML page."""

    def __init__(self) -> None:
        super().__init__()
        self.images: list[dict[str, str]] = []
        self.tables: list[list[str]] = []
        self.links: list[str] = []
        self._cell: list[str] | None = None

    def handle_starttag(self, tag: str, attrs: list) -> None:
        a = dict(attrs)
        if tag == "img":
            self.images.append(a)
        elif tag == "table":
            self.tables.append([])
        elif tag == "td":
            self._cell = []
        elif tag in ("link", "script", "a") or "href" in a:
            self.links.append(tag)

    def handle_data(self, data: str) -> None:
        if self._cell is not None:
            self._cell.append(data)

    def handle_endtag(self, tag: str) -> None:
        if tag == "td" and self._cell is not None:
            self.tables[-1].append("".join(self._cell).strip())
            self._cell = None


def test_report_html_is_self_contained(evaluated):
    page = _Page()
    page.feed((evaluated / "report.html").read_text(encoding="utf-8"))
    assert not page.links  # no script, stylesheet or link: nothing to fetch
    # Per task: curves, alarms, GRS and rationality figures, each a decodable PNG.
    assert len(page.images) == 4
    for img in page.images:
        head, data = img["src"].split(",", 1)
        assert head == "data:image/png;base64"
        png = base64.b64decode(data, validate=True)
        assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 1000
        assert img["alt"]
    # Protocol-free tables: skill (both schemes), classification, Spearman, the task's
    # skipped files, published figures, all skipped files; each has filled cells.
    assert len(page.tables) >= 6
    for cells in page.tables:
        assert cells and cells[0], cells
    text = (evaluated / "report.html").read_text(encoding="utf-8")
    assert "Leave-one-user-out" in text and "Suturing" in text


def test_score_with_the_saved_model(evaluated, root, tmp_path):
    out = tmp_path / "scores"
    assert (
        run("score --model {} --root {} --out {} --device cpu --quiet", evaluated, root, out) == 0
    )
    metrics = json.loads((out / "metrics.json").read_text())
    task = metrics["tasks"]["Suturing"]
    assert task["n_trials"] == 40 and task["training_trials_known"] is True
    scores = _rows(out / "scores.csv")
    assert len(scores) == 40 and all(float(r["beta_hat"]) >= 0.0 for r in scores)
    # The saved model was fit on every expert trial of these files: scored again they are
    # in-sample, flagged and left out of the means (no expert row is out-of-sample here).
    experts = {r["trial"] for r in scores if r["skill"] == "E"}
    assert experts and set(task["in_training"]) == experts
    assert {r["trial"] for r in scores if r["in_training"] == "True"} == experts
    assert set(task["by_skill"]) == {"N", "I"}
    assert task["by_skill"]["N"]["trials"] + task["by_skill"]["I"]["trials"] == 40 - len(experts)
    assert "beta_hat" in task["by_skill"]["I"]
    # The scale the rows read on: the saved model's own scores of the evaluation's trials
    # it was not fit on (each model's NLL is in units of its own action vocabulary, so the
    # evaluation's fold tables, read as this one, put novices near experts). Scoring the
    # evaluation's own files again gives exactly those.
    reference = task["reference_by_skill"]
    assert set(reference) == {"N", "I"}
    for skill in ("N", "I"):
        for key in ("trials", "nll", "baseline_nll", "nll_gain"):
            assert task["by_skill"][skill][key] == pytest.approx(reference[skill][key], rel=1e-6)
    # A task's model folder works as well as the report folder.
    model = evaluated / "models" / "Suturing"
    assert run("score --model {} --root {} --out {} --quiet", model, root, tmp_path / "s2") == 0


def test_score_replaces_the_previous_report_in_its_folder(evaluated, root, tmp_path):
    """jigsaws score wrote scores.csv and metrics.json alone: another subcommand's report
    in the folder kept its figures and arrays beside them."""
    out = tmp_path / "reused"
    grid = "grid --dims 2 --size 3 --objects 1 --trajectories 10 --length 3 --steps 3"
    assert main([*grid.split(), "--quiet", "--out", str(out)]) == 0
    before = json.loads((out / "metrics.json").read_text())["report_files"]
    assert any(name.endswith(".png") for name in before)
    assert run("score --model {} --root {} --out {} --quiet", evaluated, root, out) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["report_files"] == ["scores.csv"]
    assert sorted(p.name for p in out.iterdir() if p.name in before) == []


def test_score_knows_its_own_trials_by_recording(evaluated, root):
    """A trial is the model's own by its recording, not its name: another data set's trial
    with a training trial's name counts, and a training recording under another name is
    the model's own."""
    import dataclasses

    from vrirl.datasets.jigsaws import load_jigsaws
    from vrirl.experiments.jigsaws import score_trials
    from vrirl.surgical import SurgicalModel

    model = SurgicalModel.load(evaluated / "models" / "Suturing", device="cpu")
    trials = load_jigsaws(root, "Suturing").by_task("Suturing")
    expert = next(t for t in trials if t.skill == "E")
    assert expert.name in model.meta["trained_on"]
    other = dataclasses.replace(expert, kinematics=expert.kinematics + 1e-3)
    name = f"Suturing_{expert.subject}009"  # no such trial in the files
    renamed = dataclasses.replace(expert, name=name, trial=9)
    rows, summary = score_trials(model, [other, renamed])
    assert summary["in_training_by"] == "recording"
    assert [r["in_training"] for r in rows] == [False, True]
    assert summary["in_training"] == [name]
    assert summary["same_name_other_recording"] == [expert.name]
    assert summary["by_skill"]["E"]["trials"] == 1
    # A model that records names alone (saved before the digests) is matched by name.
    model.meta = {k: v for k, v in model.meta.items() if k != "trained_on_recordings"}
    rows, summary = score_trials(model, [other, renamed])
    assert summary["in_training_by"] == "name"
    assert [r["in_training"] for r in rows] == [True, False]


def test_score_counts_the_vocabularys_trials_as_seen_where_evaluate_does(evaluated, root):
    """Under ``--vocabulary train`` the model's k-means read every trial of its
    vocabulary, and evaluate's rows of those trials are not held out: score keeps them out
    of its means too. Under ``all`` (every trial clustered by design) they count."""
    from vrirl.datasets.jigsaws import load_jigsaws
    from vrirl.experiments.jigsaws import score_trials
    from vrirl.surgical import SurgicalModel

    model = SurgicalModel.load(evaluated / "models" / "Suturing", device="cpu")
    trials = load_jigsaws(root, "Suturing").by_task("Suturing")
    # What evaluate saved: its vocabulary setting and the vocabulary's recordings.
    by_name = {t.name: t for t in trials}
    assert model.meta["vocabulary"] == "experts"
    assert model.meta["vocabulary_recordings"] == {
        n: by_name[n].recording for n in model.meta["vocabulary_from"]
    }
    novice = next(t for t in trials if t.skill == "N")
    assert novice.name not in model.meta["trained_on"]
    base = {**model.meta, "vocabulary_from": [novice.name]}
    base["vocabulary_recordings"] = {novice.name: novice.recording}
    for vocabulary, seen in (("train", True), ("all", False), ("experts", False)):
        model.meta = {**base, "vocabulary": vocabulary}
        rows, summary = score_trials(model, [novice])
        assert [r["in_training"] for r in rows] == [seen], vocabulary
        assert ("N" in summary["by_skill"]) is not seen
        # A model that records names alone is matched by name here too.
        model.meta.pop("trained_on_recordings")
        rows, _ = score_trials(model, [novice])
        assert [r["in_training"] for r in rows] == [seen], vocabulary


def test_score_scores_new_recordings_without_a_rating(evaluated, root, tmp_path):
    """New trials have no meta entry: each is scored (its row, unrated), and stays out of
    the per-skill means; with no meta file at all as well as beside rated trials."""
    kin = root / "Suturing" / "kinematics" / "AllGestures"
    new = tmp_path / "new" / "Suturing" / "kinematics" / "AllGestures"
    new.mkdir(parents=True)
    shutil.copy(kin / "Suturing_B002.txt", new / "Suturing_Z001.txt")
    shutil.copy(kin / "Suturing_C003.txt", new / "Suturing_Z002.txt")
    model = evaluated / "models" / "Suturing"
    score = "score --model {} --root {} --out {} --quiet"
    assert run(score, model, tmp_path / "new", tmp_path / "s1") == 0
    metrics = json.loads((tmp_path / "s1" / "metrics.json").read_text())
    summary = metrics["tasks"]["Suturing"]
    assert summary["unrated"] == ["Suturing_Z001", "Suturing_Z002"]
    assert summary["by_skill"] == {} and metrics["unlisted"] == []
    rows = _rows(tmp_path / "s1" / "scores.csv")
    assert [(r["trial"], r["skill"]) for r in rows] == [(f"Suturing_Z00{i}", "") for i in (1, 2)]
    # Beside a meta file that rates some trials: those count, the new one is unrated.
    shutil.copy(root / "Suturing" / "meta_file_Suturing.txt", new.parent.parent)
    shutil.copy(kin / "Suturing_B002.txt", new / "Suturing_B002.txt")
    assert run(score, model, tmp_path / "new", tmp_path / "s2") == 0
    summary = json.loads((tmp_path / "s2" / "metrics.json").read_text())["tasks"]["Suturing"]
    assert summary["unrated"] == ["Suturing_Z001", "Suturing_Z002"]
    assert summary["by_skill"]["N"]["trials"] == 1 and set(summary["by_skill"]) == {"N"}
    # The recording scores the same rated (B002) as unrated (its copy Z001).
    rated = {r["trial"]: r for r in _rows(tmp_path / "s2" / "scores.csv")}
    assert rated["Suturing_B002"]["skill"] == "N"
    assert rated["Suturing_B002"]["nll"] == rows[0]["nll"] and rows[0]["nll"] != "nan"


def test_score_names_a_recording_too_short_to_score(evaluated, root, tmp_path, capsys):
    """A one-frame recording has no action: it gets no row, and the report says so under
    ``skipped`` (where it was dropped without a word), as evaluate's does."""
    kin = root / "Suturing" / "kinematics" / "AllGestures"
    new = tmp_path / "new" / "Suturing" / "kinematics" / "AllGestures"
    new.mkdir(parents=True)
    shutil.copy(kin / "Suturing_B002.txt", new / "Suturing_Z001.txt")
    first = (kin / "Suturing_C003.txt").read_text().splitlines()[0]
    (new / "Suturing_Z002.txt").write_text(first + "\n")
    score = "score --model {} --root {} --out {}"
    capsys.readouterr()
    assert run(score, evaluated / "models" / "Suturing", tmp_path / "new", tmp_path / "s") == 0
    line = next(ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("not"))
    assert line.split() == "not scored (fewer than 2 frames: no action) 1".split()
    metrics = json.loads((tmp_path / "s" / "metrics.json").read_text())
    short = {"path": "Suturing_Z002", "reason": "fewer than 2 frames (no action)"}
    assert metrics["tasks"]["Suturing"]["skipped"] == [short]
    assert short in metrics["skipped"]
    assert [r["trial"] for r in _rows(tmp_path / "s" / "scores.csv")] == ["Suturing_Z001"]


def test_evaluate_all_runs_the_tasks_the_root_holds(root, tmp_path, capsys):
    # The release comes as one archive per task: a root with Suturing alone runs it and
    # names the others, where it stopped at the first missing folder.
    only = tmp_path / "only"
    shutil.copytree(root / "Suturing", only / "Suturing")
    args = "evaluate --root {} --schemes SuperTrialOut --out {} " + TINY
    assert run(args, only, tmp_path / "out") == 0
    metrics = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert list(metrics["tasks"]) == ["Suturing"]
    assert metrics["tasks_missing"] == ["Knot_Tying", "Needle_Passing"]
    capsys.readouterr()
    (tmp_path / "none").mkdir()
    assert run(args, tmp_path / "none", tmp_path / "out2") == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no task folder (Knot_Tying, Needle_Passing, Suturing)" in err


def test_an_evaluation_saved_before_the_rotation_frame_resumes_in_the_body_frame(root, tmp_path):
    """A folder from before ``rotation_frame`` existed lacks it in its options and its
    folds' fingerprint; its folds were fit with w in the body frame. It resumes so."""
    out = tmp_path / "old"
    args = "evaluate --root {} --task Suturing --schemes SuperTrialOut --rotation-frame body "
    assert run(args + "--out {} " + TINY, root, out) == 0
    config = json.loads((out / "config.json").read_text())
    assert config["options"].pop("rotation_frame") == "body"
    (out / "config.json").write_text(json.dumps(config))
    manifest = json.loads((out / "folds" / "manifest.json").read_text())
    assert manifest["fingerprint"]["settings"]["surgical"].pop("rotation_frame") == "body"
    (out / "folds" / "manifest.json").write_text(json.dumps(manifest))
    before = (out / "metrics.json").read_bytes()
    assert run("evaluate --resume {} --quiet", out) == 0
    saved = json.loads((out / "models" / "Suturing" / "pipeline.json").read_text())
    assert saved["config"]["rotation_frame"] == "body"
    # The resumed report's scores are the finished folds', unchanged.
    scores = [
        json.loads(b)["tasks"]["Suturing"]["by_skill"]
        for b in (before, (out / "metrics.json").read_bytes())
    ]
    assert scores[0] == scores[1]


def test_evaluate_synthetic_end_to_end(tmp_path):
    args = "evaluate --synthetic --scale 0.05 --task Knot_Tying --schemes SuperTrialOut --out {} "
    assert run(args + TINY, tmp_path / "syn") == 0
    metrics = json.loads((tmp_path / "syn" / "metrics.json").read_text())
    assert metrics["source"]["synthetic"] is True
    assert set(metrics["tasks"]["Knot_Tying"]["classification"]) == {"SuperTrialOut"}


def test_skipped_files_are_reported_and_strict_fails(root, tmp_path, capsys):
    bad = tmp_path / "bad"
    shutil.copytree(root / "Suturing", bad / "Suturing")
    victim = bad / "Suturing" / "kinematics" / "AllGestures" / "Suturing_B001.txt"
    lines = victim.read_text().splitlines()
    victim.write_text("\n".join([*lines[:3], "1.0 2.0"]) + "\n")
    # A recording the meta file does not list (read before B001): no trial, and no error
    # even under --strict, as the distributed release's surplus files are.
    surplus = victim.with_name("Suturing_B000.txt")
    surplus.write_text("")
    args = "evaluate --root {} --task Suturing --schemes SuperTrialOut --out {} "
    assert run(args + TINY, bad, tmp_path / "out") == 0
    metrics = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert any(
        "Suturing_B001" in s["path"] and "columns" in s["reason"] for s in metrics["skipped"]
    )
    assert metrics["unlisted"] == [str(surplus)]
    assert not any("Suturing_B000" in s["path"] for s in metrics["skipped"])
    capsys.readouterr()
    assert run(args + "--strict " + TINY, bad, tmp_path / "o2") == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "Suturing_B001" in err[0]


def test_a_report_folder_reused_holds_one_run_alone(root, tmp_path):
    # The report of an earlier Suturing run in the folder, then a run refused for its input,
    # then a run of another task: the folder is always one run's report, whole.
    out = tmp_path / "out"
    args = "evaluate --root {} --task {} --schemes SuperTrialOut --out {} "
    assert run(args + TINY, root, "Suturing", out) == 0
    before = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}
    bad = tmp_path / "bad"
    shutil.copytree(root / "Suturing", bad / "Suturing")
    victim = bad / "Suturing" / "kinematics" / "AllGestures" / "Suturing_B001.txt"
    victim.write_text(victim.read_text().replace(" ", "  x ", 1))
    assert run(args + "--strict --epochs 3 " + TINY, bad, "Suturing", out) == 2
    after = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}
    assert after == before  # config.json included
    assert run(args + TINY, root, "Knot_Tying", out) == 0
    assert sorted(p.name for p in (out / "models").iterdir()) == ["Knot_Tying"]
    assert not list(out.glob("*_Suturing.png")) and list(out.glob("*_Knot_Tying.png"))
    saved = json.loads((out / "config.json").read_text())["options"]
    assert saved["task"] == "Knot_Tying"


def test_files_of_the_users_under_models_are_refused_not_removed(root, tmp_path, capsys):
    # An evaluation replaces models/<task> and removes the folders of the tasks it does not
    # run: a note of the user's in one of them was deleted without a word.
    args = "evaluate --root {} --task Suturing --schemes SuperTrialOut --out {} "
    for where in ("models/Knot_Tying/notes.txt", "models/Suturing/notes.txt", "models/x"):
        out = tmp_path / where.replace("/", "_")
        (out / where).parent.mkdir(parents=True)
        (out / where).write_text("mine")
        assert run(args + TINY, root, out) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert err == [
            f"vrirl jigsaws evaluate: error: --out {out}: {where} is not a vrirl evaluation's "
            "saved model (models/<task>/ holding model.pt, pipeline.pt, pipeline.json, "
            "gestures.pt), and this run replaces that folder; move it, or write to another "
            "folder"
        ]
        assert (out / where).read_text() == "mine"
        assert sorted(p.name for p in out.iterdir()) == ["models"]


def _tree(folder) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in folder.rglob("*") if p.is_file()}


def test_a_run_that_fails_before_its_first_fold_leaves_the_folder_as_it_was(root, tmp_path):
    # The earlier run's report, config.json and finished folds (its resume) stay byte for
    # byte when a new run into the folder fails once its input is read: here no expert.
    out = tmp_path / "out"
    args = "evaluate --root {} --task Suturing --schemes SuperTrialOut --out {} " + TINY
    assert run(args, root, out) == 0
    before = _tree(out)
    assert any(name.startswith("folds/") for name in before)
    bad = tmp_path / "bad"
    shutil.copytree(root / "Suturing", bad / "Suturing")
    meta = bad / "Suturing" / "meta_file_Suturing.txt"
    meta.write_text(meta.read_text().replace("\tE\t", "\tN\t"))
    assert run(args.replace("--schemes", "--epochs 3 --schemes"), bad, out) == 2
    assert _tree(out) == before
    fresh = tmp_path / "fresh"
    assert run(args, bad, fresh) == 2
    assert not fresh.exists() or _tree(fresh) == {}  # nothing of the failed run is left


def _one_line_error(capsys, command: str = "evaluate") -> bool:
    # Errors of the data and of the arguments alike start with the whole command.
    err = capsys.readouterr().err.strip().splitlines()
    return len(err) == 1 and err[0].startswith(f"vrirl jigsaws {command}: error: ")


def test_user_errors_exit_2(tmp_path, capsys):
    assert run("evaluate --root {} --quiet", tmp_path / "missing") == 2
    assert _one_line_error(capsys)
    assert run("evaluate --root {} --task Suturing --quiet", tmp_path) == 2  # no task folder
    assert _one_line_error(capsys)
    assert run("score --model {} --root {} --quiet", tmp_path / "nope", tmp_path) == 2
    assert _one_line_error(capsys, "score")
    with pytest.raises(SystemExit) as exc:
        run("evaluate --root {} --task Juggling", tmp_path)
    assert exc.value.code == 2
    assert _one_line_error(capsys)


def _children(pid: int) -> list[str]:
    try:
        return Path(f"/proc/{pid}/task/{pid}/children").read_text().split()
    except OSError:
        return []


def _alive(pid: str) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"  # a zombie has ended: it waits only to be reaped


@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="reads /proc")
@pytest.mark.parametrize("when", ["spawning", pytest.param("fitting", marks=pytest.mark.slow)])
def test_ctrl_c_with_workers_stops_at_once_without_a_traceback(root, tmp_path, when):
    # Ctrl-C goes to the terminal's whole process group: the workers' own and the parent's.
    # Interrupted while its workers start (importing torch) or while they fit, the command
    # ends in seconds with one line and status 130, and leaves no worker behind.
    argv = [sys.executable, "-m", "vrirl.cli", "jigsaws", "evaluate", f"--root={root}"]
    argv += f"--task Suturing {TINY} --epochs 100 --workers 2 --out {tmp_path / 'o'}".split()
    argv.remove("--quiet")  # the progress bar says when the first model is fit
    proc = subprocess.Popen(
        argv,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,  # a group of its own, as a terminal's job has
        # A shell's background job starts with SIGINT ignored; a terminal's does not.
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    err: list[str] = []
    reader = threading.Thread(target=lambda: err.extend(iter(lambda: proc.stderr.read(1), "")))
    reader.start()
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        if len(_children(proc.pid)) >= 3 if when == "spawning" else "models fit" in "".join(err):
            break  # spawning: the resource tracker and the two workers exist
        time.sleep(0.01)
    workers = _children(proc.pid)
    os.killpg(proc.pid, signal.SIGINT)
    t0 = time.monotonic()
    code = proc.wait(timeout=60)
    seconds = time.monotonic() - t0
    reader.join(timeout=10)
    proc.stderr.close()
    text = "".join(err)
    assert code == 130, text[-2000:]
    assert "Traceback" not in text and text.rstrip().endswith("vrirl jigsaws evaluate: interrupted")
    assert seconds < 10, seconds  # the fits (about 5 s each here) are not waited out
    # The workers (and the resource tracker, which follows its parent) end too.
    while time.monotonic() < t0 + 30 and any(_alive(pid) for pid in workers):
        time.sleep(0.1)
    assert not [pid for pid in workers if _alive(pid)]


def test_the_alarm_quantile_flag_refuses_what_the_model_refuses(capsys):
    # A quantile must leave mass on both sides: the flag checks (0, 1), as the model does,
    # and names itself (its check once took 0, which the model then refused by field name).
    for value in ("0", "1"):
        with pytest.raises(SystemExit) as exc:
            run(f"evaluate --synthetic --alarm-quantile {value} --quiet")
        assert exc.value.code == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "argument --alarm-quantile: expected a number in (0, 1)" in err[0]


def test_the_evaluation_refuses_unrated_trials_by_name(root, tmp_path):
    import dataclasses

    from vrirl.datasets.jigsaws import load_jigsaws
    from vrirl.experiments.jigsaws import run_task
    from vrirl.experiments.jigsaws_config import JigsawsConfig

    trials = load_jigsaws(root, "Suturing").by_task("Suturing")
    unrated = dataclasses.replace(trials[0], skill=None, grs=float("nan"))
    with pytest.raises(
        ValueError, match=f"the evaluation needs every trial's skill; unrated: {unrated.name}"
    ):
        run_task("Suturing", [unrated, *trials[1:]], JigsawsConfig())


def test_the_csv_scores_are_written_in_full():
    """Rounded to 6 digits, close NLLs tie and a correlation recomputed from the file
    differs from the report's; every digit reads back to the same float."""
    import numpy as np

    from vrirl.cli.jigsaws import _csv

    values = [2.0794415416798357, np.float64(2.0794419), float("nan")]
    text = _csv([{"trial": f"t{i}", "nll": v} for i, v in enumerate(values)])
    read = [float(r["nll"]) for r in csv.DictReader(text.splitlines())]
    assert read[:2] == [float(v) for v in values[:2]] and math.isnan(read[2])


def test_a_fresh_evaluation_does_not_replace_an_unfinished_ones_folds(
    evaluated, root, tmp_path, capsys
):
    """Without --resume, an evaluation into a folder of unfinished folds replaced them at
    its first fold, though --resume would have continued them. A finished one's are
    replaced, as before, and finished is the manifest's own mark: a copy of a finished
    folder whose files' times changed (as ``cp -r`` leaves them) is still finished."""
    from vrirl.cli.report_dir import refuse_unfinished
    from vrirl.experiments.fold_cache import FoldCache, unfinished
    from vrirl.surgical import SurgicalModel

    done = tmp_path / "done"
    shutil.copytree(evaluated, done, copy_function=shutil.copy)  # times not kept
    manifest = done / "folds" / "manifest.json"
    later = (done / "metrics.json").stat().st_mtime_ns + 10**9
    os.utime(manifest, ns=(later, later))  # copied after the report
    assert not unfinished(done / "folds")
    refuse_unfinished(done)  # finished: no refusal

    # An evaluation stopped after its first fold: its manifest is not marked done.
    stopped = tmp_path / "stopped"
    shutil.copytree(evaluated, stopped)
    saved = json.loads((stopped / "folds" / "manifest.json").read_text())
    model = SurgicalModel.load(evaluated / "models" / "Suturing")
    FoldCache(stopped / "folds", saved["fingerprint"]).store(["key"], model, [])
    assert unfinished(stopped / "folds")
    before = sorted(p.name for p in (stopped / "folds").iterdir())
    capsys.readouterr()
    assert run("evaluate --root {} --task Suturing --out {} " + TINY, root, stopped) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "holds an unfinished evaluation's folds" in err[0]
    assert f"--resume {stopped}" in err[0]
    assert sorted(p.name for p in (stopped / "folds").iterdir()) == before
    # Nor does another command's run (its report would replace the evaluation's config).
    grid = "grid --dims 2 --size 4 --objects 2 --trajectories 20 --steps 2 --quiet --out"
    assert main([*grid.split(), str(stopped)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "holds an unfinished evaluation's folds" in err[0]
    assert f"continue it with vrirl jigsaws evaluate --resume {stopped}," in err[0]
    assert sorted(p.name for p in (stopped / "folds").iterdir()) == before


def test_a_scheme_twice_and_thousands_of_workers_are_refused(root, tmp_path, capsys):
    """--schemes UserOut,UserOut ran the scheme twice; --workers 100000 spawned a process
    per model without a cap, as --threads has."""
    base = "evaluate --root {} --task Suturing --out {} " + TINY
    for extra, fragment in (
        (" --schemes UserOut,UserOut", "--schemes: UserOut,UserOut names a scheme twice"),
        (" --workers 100000", "argument --workers: expected at most"),
        # No scheme: the report had no classifier and said nothing of why.
        (" --schemes ,", "argument --schemes: expected SuperTrialOut and/or UserOut, got none"),
        (" --schemes Userout", "argument --schemes: expected SuperTrialOut and/or UserOut, got"),
    ):
        capsys.readouterr()
        assert run(base + extra, root, tmp_path / "x") == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and fragment in err[0], err


def test_a_resume_may_change_the_workers(evaluated, tmp_path):
    """--workers only sets how many processes fit at once (the folds' fingerprint leaves it
    out), but --resume refused it as a conflict with the saved run's."""
    out = tmp_path / "again"
    shutil.copytree(evaluated, out)
    before = (out / "trials.csv").read_text()
    assert run("evaluate --resume {} --workers 2 --quiet", out) == 0
    assert (out / "trials.csv").read_text() == before


def _keep_skills(root: Path, out: Path, skills: str) -> Path:
    """A copy of the synthetic Suturing release whose meta file lists only ``skills``."""
    shutil.copytree(root / "Suturing", out / "Suturing")
    meta = out / "Suturing" / "meta_file_Suturing.txt"
    rows = [r for r in meta.read_text().splitlines() if r.strip() and r.split()[1] in skills]
    meta.write_text("\n".join(rows) + "\n")
    return out


def test_one_skill_level_claims_no_ordering_and_no_accuracy(root, tmp_path, capsys):
    """With experts alone, E < I < N compared nothing and was reported True, and every
    trial "classified right" gave accuracies of 1.000 beside the published ones."""
    data = _keep_skills(root, tmp_path / "data", "E")
    out = tmp_path / "run"
    capsys.readouterr()
    assert run("evaluate --root {} --task Suturing --out {} " + TINY.replace(" --quiet", ""),
               data, out) == 0  # fmt: skip
    printed = capsys.readouterr().out
    task = json.loads((out / "metrics.json").read_text())["tasks"]["Suturing"]
    assert task["ordering"]["expert_lt_intermediate_lt_novice"] is None
    for c in task["classification"].values():
        assert c["micro_accuracy"] is None and c["macro_accuracy"] is None
        assert c["skill_levels"] == ["E"]
    assert "(I, N: no trials): n/a" in printed and "n/a (one skill level" in printed
    assert "True" not in printed


def test_two_skill_levels_are_ordered_between_themselves(evaluated):
    from vrirl.experiments.jigsaws_metrics import skill_ordering

    nan = float("nan")
    assert skill_ordering({"E": 1.0, "I": nan, "N": 2.0}) is True
    assert skill_ordering({"E": 2.0, "I": None, "N": 1.0}) is False
    assert skill_ordering({"E": 1.0, "I": nan, "N": nan}) is None


def test_the_ordering_line_reads_e_i_n_whatever_order_the_report_holds():
    """The report's dict holds N, I, E: the line read "N 0.900 < I 0.700 < E 0.500: True"."""
    from vrirl.experiments.jigsaws_summary import ordered_text

    nll = {"N": 0.9, "I": 0.7, "E": 0.5}
    assert ordered_text(nll, True) == "E 0.500 < I 0.700 < N 0.900: True"
    assert ordered_text({"N": 0.9, "I": float("nan"), "E": 0.5}, True) == (
        "E 0.500 < N 0.900 (I: no trials): True"
    )


def test_a_task_that_cannot_be_evaluated_is_refused_before_any_fit(root, tmp_path, capsys):
    """--task all fitted every fold of the other tasks before it met a task without an
    expert (and --resume met it again); --n-actions above a vocabulary's frames was met
    at that vocabulary, after the folds before it."""
    data = tmp_path / "data"
    shutil.copytree(root, data)
    meta = data / "Suturing" / "meta_file_Suturing.txt"
    rows = [r.split() for r in meta.read_text().splitlines() if r.strip()]
    meta.write_text("".join(" ".join([r[0], "I", *r[2:]]) + "\n" for r in rows))
    base = "evaluate --root {} --out {} " + TINY
    for extra, fragment, out in (
        (" --task all", "Suturing: no expert trials to learn from", tmp_path / "a"),
        (
            " --task Knot_Tying --n-actions 100000",
            "argument --n-actions: 100000 clusters need at least as many frames; a Knot_Tying "
            "model's action vocabulary",
            tmp_path / "b",
        ),
    ):
        capsys.readouterr()
        args = base if "--n-actions" not in extra else base.replace(" --n-actions 12", "")
        assert run(args + extra, data, out) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and fragment in err[0], err
        # Nothing was fitted: no fold of any task was saved.
        assert not (out / "folds").exists() or not any((out / "folds").iterdir())


def test_a_folds_folder_of_the_users_own_is_not_replaced(root, tmp_path, capsys):
    """--out D whose D/folds held the user's own files: the first finished fold deleted
    the folder, whoever it belonged to."""
    out = tmp_path / "run"
    (out / "folds").mkdir(parents=True)
    (out / "folds" / "split_0.txt").write_text("mine\n")
    capsys.readouterr()
    assert run("evaluate --root {} --task Suturing --out {} " + TINY, root, out) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "holds files that are not a vrirl evaluation's folds" in err[0]
    assert f"--out {out}" in err[0]
    assert (out / "folds" / "split_0.txt").read_text() == "mine\n"
    # vrirl's own folder with a damaged manifest (a run killed as it started) is replaced.
    (out / "folds" / "split_0.txt").unlink()
    (out / "folds" / "manifest.json").write_text('{"format": "vrirl.jigs')
    assert run("evaluate --root {} --task Suturing --out {} " + TINY, root, out) == 0


def test_a_per_gesture_evaluation_can_be_run_again_into_its_folder(root, tmp_path):
    # Its models/<task> also holds gestures.pt, which the check of the user's files there
    # first did not know: the second run was refused, and no other task's run could follow.
    out = tmp_path / "out"
    args = "evaluate --root {} --task {} --schemes SuperTrialOut --per-gesture --out {} "
    for task in ("Suturing", "Suturing", "Knot_Tying"):
        assert run(args + TINY, root, task, out) == 0
    assert sorted(p.name for p in (out / "models").iterdir()) == ["Knot_Tying"]
    saved = sorted(p.name for p in (out / "models" / "Knot_Tying").iterdir())
    assert saved == ["gestures.pt", "model.pt", "pipeline.json", "pipeline.pt"]


def test_the_table_says_which_schemes_did_not_run_and_over_which_levels(root, tmp_path, capsys):
    # One expert trial (D001) is left: no other expert user, so user-out cannot run, and
    # it is held out by no supertrial-out fold, so those rows hold N and I alone. The
    # console printed no user-out row and read the two-level accuracies as three-way ones.
    thin = tmp_path / "thin"
    shutil.copytree(root / "Suturing", thin / "Suturing")
    for path in (thin / "Suturing" / "kinematics" / "AllGestures").glob("Suturing_[DE]*.txt"):
        if path.name != "Suturing_D001.txt":
            path.unlink()
    args = "evaluate --root {} --task Suturing --schemes SuperTrialOut,UserOut --out {} "
    assert run(args + TINY.replace(" --quiet", ""), thin, tmp_path / "out") == 0
    out = capsys.readouterr().out
    lines = {line.split("  ")[0]: line for line in out.splitlines()}
    assert (
        "n/a (not run: UserOut needs experts in at least two users"
        in lines["Suturing skill accuracy UserOut"]
    )
    row = lines["Suturing skill accuracy SuperTrialOut (micro/macro)"]
    assert row.endswith("(over N, I alone: chance macro 0.500)") or row.endswith(
        "(over I, N alone: chance macro 0.500)"
    ), row
    summary = (tmp_path / "out" / "summary.md").read_text()
    assert "alone: chance macro 0.500" in summary
