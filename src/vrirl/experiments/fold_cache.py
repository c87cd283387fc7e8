"""Finished folds of a JIGSAWS evaluation on disk, so that a killed evaluation resumes.

Every scoring model the evaluation fits (one per ``FitSpec``: the trials it learns from,
and the trials its learning curve follows) is a fold's result. With a ``FoldCache``
active (``FoldCache.activate``), ``fit_once`` saves each model as it finishes, under
``<root>/<key>/``: the model folder (``SurgicalModel.save``) and, written last, ``fold.pt``
(a ``vrirl.checkpoint`` file: the history, the SHA-256 of the model's files and the run's
fingerprint). A resumed evaluation loads the folds that have a ``fold.pt`` and fits the
others; the models are fit from their own seed, independently of one another, so its
result equals the uninterrupted evaluation's.

``<root>/manifest.json`` holds the fingerprint of what the folds depend on: the settings
and a SHA-256 of every trial (its name, labels and kinematics); and ``done``, whether the
evaluation finished and wrote its report (``mark_finished``), which tells a fresh run
whether it may replace the folds (``unfinished``). A resume with other settings or data is
refused, naming the differences. Only rank 0 writes under ``torchrun``; every rank reads,
so ``<root>`` must be a directory all ranks see.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from contextvars import ContextVar
from dataclasses import asdict
from pathlib import Path
from typing import Any

from vrirl.checkpoint import CheckpointError, config_differences, load_checkpoint, save_checkpoint
from vrirl.datasets.jigsaws import Trial
from vrirl.parallel import current
from vrirl.report import atomic_write_json
from vrirl.surgical import SurgicalModel
from vrirl.surgical.config import SAVED_BEFORE

__all__ = [
    "FORMAT",
    "FoldCache",
    "FoldCacheError",
    "fingerprint",
    "fit_once",
    "mark_finished",
    "saved",
    "store",
    "unfinished",
]

FORMAT = "vrirl.jigsaws-folds/1"
_KIND = "jigsaws_fold"
_ACTIVE: ContextVar[FoldCache | None] = ContextVar("_ACTIVE", default=None)

Fold = tuple[SurgicalModel, list[dict[str, Any]]]


def _with_older_settings(saved: Any) -> Any:
    """A saved fingerprint with the surgical settings added since (``SAVED_BEFORE``) at
    the values its folds were fit with, where it lacks them."""
    surgical = saved.get("settings", {}).get("surgical") if isinstance(saved, dict) else None
    if isinstance(surgical, dict):
        for name, value in SAVED_BEFORE.items():
            surgical.setdefault(name, value)
    return saved


class FoldCacheError(ValueError):
    """Finished folds that cannot be used: another run's, or a damaged file (named)."""


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def fingerprint(trials: Sequence[Trial], tasks: Sequence[str], config: Any) -> dict[str, Any]:
    """What every fold depends on: ``config`` (a dataclass; its ``device`` and ``workers``
    fields left out, as a resumed run may move or fit in more processes) and a SHA-256
    over the trials' names, labels and kinematics, in order, with the tasks; with rewards
    per gesture (``per_gesture``) the gesture labels too (the hash of a run without them is
    unchanged)."""
    per_gesture = bool(getattr(getattr(config, "surgical", None), "per_gesture", False))
    h = hashlib.sha256()
    for t in trials:
        labels = [t.name, t.task, t.subject, t.trial, t.skill, t.grs, list(t.grs_items)]
        h.update(json.dumps(labels).encode() + str(t.kinematics.shape).encode())
        h.update(t.kinematics.astype("<f8", copy=False).tobytes())
        if per_gesture:
            h.update(json.dumps(t.transcribed).encode())
            h.update(t.gestures.astype("<i8", copy=False).tobytes())
    settings = asdict(config)
    settings.get("surgical", {}).pop("device", None)
    settings.pop("device", None)
    settings.pop("workers", None)  # how many processes fit the folds changes none of them
    surgical = getattr(config, "surgical", None)
    held = bool(getattr(surgical, "holdout", 0.0)) or per_gesture
    return {
        "settings": json.loads(json.dumps(settings, default=str)),
        "tasks": list(tasks),
        "trials": len(trials),
        "data_sha256": h.hexdigest(),
        # Folds that hold trajectories out are scored with the pi0 their fits used; those
        # saved before were scored with every training trial's, so they must not mix (the
        # key is absent otherwise: those folds are as they were).
        **({"pi0": "the fit's own"} if held else {}),
    }


class FoldCache:
    """The finished folds under ``root`` for the run ``fingerprint`` describes.

    ``FoldCache(root, fp)`` starts afresh: it loads no fold (every rank alike: the run
    holds its own folds in memory), and its first ``store`` replaces what ``root`` held
    (vrirl's own folder), so that a run which fails before it finishes a fold leaves an
    earlier run's folds, and so its report, as they were.
    ``FoldCache(root, fp, resume=True)`` continues: ``root/manifest.json`` must exist and
    hold ``fp`` (``FoldCacheError`` otherwise). A run stopped before its first fold has
    no ``root``, and so nothing to continue (``--resume`` says so, as for a checkpoint).
    """

    def __init__(self, root: Path, fp: dict[str, Any], resume: bool = False) -> None:
        self.root, self.fingerprint = Path(root), fp
        self.fresh = not resume
        self._started = resume  # a fresh run's folder is replaced at its first store
        manifest = self.root / "manifest.json"
        if not resume and self.root.is_dir() and any(self.root.iterdir()):
            # The first store replaces the folder: only vrirl's own folds are replaced (a
            # folder with vrirl's manifest, readable or not: a damaged one is replaced).
            if not manifest.is_file():
                raise FoldCacheError(
                    f"{self.root}: holds files that are not a vrirl evaluation's folds (no "
                    f"{manifest.name}); move them, or write to another folder"
                )
        if resume:
            if not manifest.is_file():
                raise FoldCacheError(f"{self.root}: no finished folds ({manifest.name} is missing)")
            try:
                saved = json.loads(manifest.read_text(encoding="utf-8"))
                if saved.get("format") != FORMAT:
                    raise ValueError(f"not {FORMAT}")
            except (OSError, ValueError, AttributeError) as exc:
                raise FoldCacheError(f"{manifest}: unreadable ({exc})") from None
            diffs = config_differences(_with_older_settings(saved.get("fingerprint")), fp)
            if diffs:
                more = f" (and {len(diffs) - 3} more)" if len(diffs) > 3 else ""
                raise FoldCacheError(
                    f"{self.root}: the finished folds are of other settings or data: "
                    f"{'; '.join(diffs[:3])}{more}"
                )

    def _start(self) -> None:
        """A fresh run's first store: replace the folder's folds with this run's manifest."""
        if not self._started:
            shutil.rmtree(self.root, ignore_errors=True)
            _write_manifest(self.root, self.fingerprint, done=False)
            self._started = True

    @contextmanager
    def activate(self) -> Iterator[FoldCache]:
        """Make this the cache ``fit_once`` uses inside the block."""
        token = _ACTIVE.set(self)
        try:
            yield self
        finally:
            _ACTIVE.reset(token)

    def _dir(self, key: Any) -> Path:
        text = json.dumps(key, default=list)
        return self.root / hashlib.sha256(text.encode()).hexdigest()[:20]

    def load(self, key: Any, device: str) -> Fold | None:
        """The fold ``key``'s model and history, or None when it did not finish (always in a
        fresh run: what the folder held is an earlier run's)."""
        if self.fresh:
            return None
        folder = self._dir(key)
        path = folder / "fold.pt"
        if not path.is_file():
            return None
        try:
            state = load_checkpoint(path, self._config(key), kind=_KIND)
        except CheckpointError as exc:
            raise FoldCacheError(str(exc)) from None
        for name, digest in state["files"].items():
            if not (folder / name).is_file() or _sha256(folder / name) != digest:
                raise FoldCacheError(f"{folder / name}: missing or changed since its fold ended")
        return SurgicalModel.load(folder / "model", device=device), list(state["history"])

    def store(self, key: Any, model: SurgicalModel, history: list[dict[str, Any]]) -> None:
        """Save a finished fold (rank 0 only): the model first, ``fold.pt`` last."""
        if not current().is_main:
            return
        self._start()
        folder = self._dir(key)
        model.save(folder / "model")
        names = ["model/model.pt", "model/pipeline.pt", "model/pipeline.json"]
        if (folder / "model" / "gestures.pt").is_file():  # rewards per gesture
            names.append("model/gestures.pt")
        files = {n: _sha256(folder / n) for n in names}
        save_checkpoint(
            folder / "fold.pt",
            {"kind": _KIND, "config": self._config(key), "files": files, "history": history},
        )

    def _config(self, key: Any) -> dict[str, Any]:
        return {"fingerprint": self.fingerprint, "key": json.loads(json.dumps(key, default=list))}


def _write_manifest(root: Path, fp: Any, done: bool) -> None:
    atomic_write_json(root / "manifest.json", {"format": FORMAT, "fingerprint": fp, "done": done})


def _manifest(root: Path) -> dict[str, Any] | None:
    try:
        saved = json.loads((Path(root) / "manifest.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return saved if isinstance(saved, dict) and saved.get("format") == FORMAT else None


def mark_finished(root: Path) -> None:
    """Record in ``root``'s manifest that its evaluation finished, its report written
    (``"done": true``): a fresh run into the folder may then replace the folds."""
    saved = _manifest(root)
    if saved is not None and saved.get("done") is False:
        _write_manifest(Path(root), saved.get("fingerprint"), done=True)


def unfinished(root: Path) -> bool:
    """Whether ``root`` holds an evaluation's folds that it did not finish (its manifest
    says ``"done": false``), which ``FoldCache(root, fp, resume=True)`` continues. A
    missing or unreadable manifest, or one saved before manifests recorded it, is not."""
    saved = _manifest(root)
    return saved is not None and saved.get("done") is False


def saved(key: Any, device: str) -> Fold | None:
    """What the active ``FoldCache`` saved of fold ``key``; None without one or unfinished."""
    cache = _ACTIVE.get()
    return None if cache is None else cache.load(key, device)


def store(key: Any, model: SurgicalModel, history: list[dict[str, Any]]) -> None:
    """Save a finished fold in the active ``FoldCache`` (nothing without one)."""
    cache = _ACTIVE.get()
    if cache is not None:
        cache.store(key, model, history)


def fit_once(key: Any, fit: Callable[[], Fold], device: str) -> Fold:
    """``fit()`` (a fold's model and history), or what the active ``FoldCache`` saved of
    it; the result of a fit is saved there. Without an active cache, just ``fit()``."""
    done = saved(key, device)
    if done is not None:
        return done
    model, history = fit()
    store(key, model, history)
    return model, history
