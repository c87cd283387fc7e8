"""Writing trials back in the release's layout (``write_jigsaws``), atomically."""

from __future__ import annotations

from collections.abc import Iterable
from functools import partial
from pathlib import Path
from typing import IO

import numpy as np

from vrirl.datasets.jigsaws.folds import (
    folds_from_names,
)
from vrirl.datasets.jigsaws.format import (
    _FLOAT_FMT,
    _PREFERRED_SETUP,
    SCHEMES,
    Trial,
    _check_task,
    meta_file,
)
from vrirl.report import atomic_group, atomic_write, atomic_write_text


def _fmt_score(x: float) -> str:
    x = float(x)
    return str(int(x)) if x.is_integer() else repr(x)


def write_jigsaws(
    root: str | Path, trials: Iterable[Trial], experimental_setup: bool = True
) -> None:
    """Write ``trials`` under ``root`` in the distributed layout (see the module docstring).

    Per task: one kinematics file per trial (``%.8e``, space separated), the meta file (fields
    separated by runs of tabs, as in the distributed files), a transcription per transcribed
    trial, and with ``experimental_setup`` the Balanced/GestureClassification SuperTrialOut and
    UserOut folds from ``folds_from_names``, one line per gesture segment. Existing files of the
    same name are overwritten, all of them atomically as one group (``vrirl.report``); the meta
    file holds only the trials given here, so write a dataset in one call. An unrated trial
    (``skill`` None) gets its files and no meta line: it reads back as unlisted (or, with
    ``load_jigsaws(..., unrated=True)``, unrated).
    """
    root = Path(root)
    by_task: dict[str, list[Trial]] = {}
    for t in trials:
        by_task.setdefault(_check_task(t.task), []).append(t)
    # One atomic group: an interrupted or failed write leaves the previous files, never a
    # dataset half old and half new (or a torn kinematics file the reader would skip).
    with atomic_group():
        for task, group in by_task.items():
            _write_task(root, task, group, experimental_setup)


def _write_task(root: Path, task: str, group: list[Trial], experimental_setup: bool) -> None:
    """``write_jigsaws`` for one task's trials."""
    group = sorted(group, key=lambda t: t.name)
    names = [t.name for t in group]
    if len(set(names)) != len(names):
        raise ValueError(f"duplicate trial names in {task}")
    task_dir = root / task
    kin_dir = task_dir / "kinematics" / "AllGestures"
    tr_dir = task_dir / "transcriptions"
    meta_lines = []
    for t in group:
        atomic_write(kin_dir / f"{t.name}.txt", partial(_write_kinematics, t.kinematics))
        if t.transcribed:
            lines = [f"{s} {e} G{k} \n" for s, e, k in t.segments()]
            atomic_write_text(tr_dir / f"{t.name}.txt", "".join(lines))
        if t.skill is None:  # unrated: a recording the meta file does not list
            continue
        # Tab runs with empty fields between them, like the distributed meta files.
        items = "\t".join(_fmt_score(x) for x in t.grs_items)
        meta_lines.append(f"{t.name}\t\t{t.skill}\t\t{_fmt_score(t.grs)}\t\t\t{items}\n")
    atomic_write_text(task_dir / meta_file(task), "".join(meta_lines) + "\n")
    if experimental_setup:
        _write_setup(root / "Experimental_setup" / task, group)


def _write_kinematics(kinematics: np.ndarray, fh: IO[bytes]) -> None:
    """One trial's kinematics rows, ``%.8e`` separated by three spaces (the distributed
    files' layout); an empty trial is an empty file."""
    if kinematics.shape[0]:
        np.savetxt(fh, kinematics, fmt=_FLOAT_FMT, delimiter="   ")


def _write_setup(base: Path, group: list[Trial]) -> None:
    by_name = {t.name: t for t in group}

    def segment_lines(names: tuple[str, ...]) -> str:
        return "".join(
            f"{n}_{s:06d}_{e:06d}.txt           G{k}\n"
            for n in names
            for s, e, k in by_name[n].segments()
        )

    for scheme in SCHEMES:
        for fold in folds_from_names(by_name, scheme):
            d = base.joinpath(*_PREFERRED_SETUP, scheme, fold.name, "itr_1")
            d.mkdir(parents=True, exist_ok=True)
            atomic_write_text(d / "Train.txt", segment_lines(fold.train))
            atomic_write_text(d / "Test.txt", segment_lines(fold.test))
