"""Cross-validation folds: from the release's ``Experimental_setup`` files or derived from
the trials' names (``folds``, ``folds_from_names``)."""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

from vrirl.datasets.jigsaws.format import (
    _FOLD_RE,
    _PREFERRED_SETUP,
    _SEGMENT_RE,
    _TRIAL_RE,
    SCHEMES,
    Fold,
    JigsawsDataset,
    JigsawsFormatError,
    _check_task,
    parse_trial_name,
)
from vrirl.datasets.jigsaws.read import (
    _ROOT_ROLE,
    _read_lines,
    _require_folder,
    _shown,
    load_jigsaws,
)


def folds_from_names(names: Iterable[str], scheme: str = "SuperTrialOut") -> list[Fold]:
    """Cross-validation folds derived from trial names (of one task).

    ``"SuperTrialOut"``: fold ``k_Out`` tests on trial number ``k`` of every subject.
    ``"UserOut"``: one fold per subject, numbered as in the distributed setup files
    (B = 1_Out ... I = 8_Out). Folds with an empty test set are left out; folds are in
    numeric order and each trial list is sorted.
    """
    _check_scheme(scheme)
    parsed = {n: parse_trial_name(n) for n in set(names)}
    if scheme == "SuperTrialOut":
        keys = {n: p[2] for n, p in parsed.items()}
    else:
        # Letter position from A, so that B..I give the distributed 1_Out..8_Out numbering.
        keys = {n: ord(p[1]) - ord("A") for n, p in parsed.items()}
    out = []
    for k in sorted(set(keys.values())):
        test = tuple(sorted(n for n, v in keys.items() if v == k))
        train = tuple(sorted(n for n, v in keys.items() if v != k))
        out.append(Fold(name=f"{k}_Out", train=train, test=test))
    return out


def _check_scheme(scheme: str) -> None:
    if scheme not in SCHEMES:
        raise ValueError(f"scheme: expected one of {SCHEMES}, got {scheme!r}")


def _find_setup_dir(root: Path, task: str, scheme: str) -> Path | None:
    base = root / "Experimental_setup" / task
    preferred = base.joinpath(*_PREFERRED_SETUP, scheme)
    if preferred.is_dir():
        return preferred
    for balance in ("Balanced", "unBalanced"):
        folder = base / balance
        if not folder.is_dir():
            continue
        for setup in sorted(p for p in folder.iterdir() if p.is_dir()):
            if (setup / scheme).is_dir():
                return setup / scheme
    return None


def _read_fold_file(path: Path) -> tuple[str, ...]:
    if not path.is_file():
        raise FileNotFoundError(f"JIGSAWS fold file not found: {path}")
    names: set[str] = set()
    for i, line in enumerate(_read_lines(path), 1):
        parts = line.split()
        if not parts:
            continue
        m = _SEGMENT_RE.fullmatch(parts[0])
        if m is None or _TRIAL_RE.fullmatch(m["trial"]) is None:
            raise JigsawsFormatError(
                path, i, f"expected '<trial>_<start>_<end>.txt G<k>', got {_shown(line.strip())}"
            )
        names.add(m["trial"])
    return tuple(sorted(names))


def _read_setup_folds(scheme_dir: Path) -> list[Fold]:
    numbered = []
    for d in scheme_dir.iterdir():
        m = _FOLD_RE.fullmatch(d.name)
        if d.is_dir() and m is not None:
            numbered.append((int(m[1]), d))
    if not numbered:
        raise JigsawsFormatError(scheme_dir, None, "no <k>_Out fold folders")
    read = [
        Fold(
            name=d.name,
            train=_read_fold_file(d / "itr_1" / "Train.txt"),
            test=_read_fold_file(d / "itr_1" / "Test.txt"),
        )
        for _, d in sorted(numbered)
    ]
    # As in folds_from_names: a fold that tests nothing is no fold (the release's
    # Needle_Passing UserOut/6_Out, an empty Test.txt: user G has no trial of that task).
    return [f for f in read if f.test]


def folds(
    source: str | Path | JigsawsDataset, task: str, scheme: str = "SuperTrialOut"
) -> list[Fold]:
    """Cross-validation folds for ``task`` under ``scheme`` (``"SuperTrialOut"`` or ``"UserOut"``).

    ``source`` is a dataset root or a loaded ``JigsawsDataset`` (its ``root`` is used). When
    ``Experimental_setup/<task>`` has the scheme, folds are read from ``<k>_Out/itr_1/Train.txt``
    and ``Test.txt`` (Balanced/GestureClassification if present, else the first setup that has
    the scheme) and each gesture-segment line is collapsed to its trial name. Those files
    list transcribed trials only, and in the release not every one of them
    (Needle_Passing_H002 is in no fold), so a trial can be in none; a fold with an empty
    test set is left out, as ``folds_from_names`` leaves it. Given a loaded dataset, the
    folds hold its trials alone (a file it skipped, say a truncated one, is in none).
    Otherwise folds come from ``folds_from_names`` over the task's trials: the dataset's,
    or, for a bare root, those ``load_jigsaws`` loads from it (a kinematics file the meta
    file does not list, or one it skips, is no trial).
    """
    _check_task(task)
    _check_scheme(scheme)
    root = source.root if isinstance(source, JigsawsDataset) else Path(source)
    _require_folder(root, _ROOT_ROLE)
    setup_dir = _find_setup_dir(root, task, scheme)
    if setup_dir is not None:
        read = _read_setup_folds(setup_dir)
        if not isinstance(source, JigsawsDataset):
            return read
        loaded = {t.name for t in source.by_task(task)}
        kept = [
            Fold(
                f.name,
                tuple(n for n in f.train if n in loaded),
                tuple(n for n in f.test if n in loaded),
            )
            for f in read
        ]
        return [f for f in kept if f.test]
    if not isinstance(source, JigsawsDataset):
        source = load_jigsaws(root, task)
    return folds_from_names([t.name for t in source.by_task(task)], scheme)
