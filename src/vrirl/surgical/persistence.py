"""Saving and loading a surgical pipeline: one folder of plain tensors, numbers and JSON.

The folder holds ``model.pt`` (the VR function's parameters, ``vrirl.VRModel/1``),
``pipeline.pt`` (format ``vrirl.SurgicalModel/1``: the settings, the action set, the
feature scaling, the baseline counts, the alarm threshold and ``meta``) and
``pipeline.json`` (the same settings, readable). Both ``.pt`` files hold plain containers,
numbers and tensors only and are read with ``weights_only=True``: no class path is stored,
so moving a class cannot break a saved model. Each ``.pt`` file carries the SHA-256 digest of
its contents (``vrirl.checkpoint.content_digest``), checked on reading, so a flipped bit
or a truncated tensor is an error naming the file rather than a silently different model
(folders saved before digests existed have none and still load).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from vrirl.checkpoint import content_digest, digest_intact, load_plain
from vrirl.report import atomic_torch_save, atomic_write_json
from vrirl.surgical.actions import ActionSpace
from vrirl.surgical.config import SAVED_BEFORE, SurgicalConfig, config_dict
from vrirl.vr import VRModel

__all__ = ["FORMAT", "SavedPipeline", "load_pipeline", "save_pipeline"]

FORMAT = "vrirl.SurgicalModel/1"


@dataclass
class SavedPipeline:
    """What a ``SurgicalModel`` is rebuilt from, besides its VR function's parameters.

    ``feature_mean, feature_std [d]`` scale the states, ``baseline_counts [A]`` are the
    expert action counts; ``meta`` is JSON-ready (e.g. the task name).
    """

    config: SurgicalConfig
    action_space: ActionSpace
    feature_mean: np.ndarray
    feature_std: np.ndarray
    baseline_counts: np.ndarray
    alarm_threshold: float
    meta: dict[str, Any] = field(default_factory=dict)
    beta: float | None = None
    """The motion model's b when fitted (``learn_beta``); None: the config's."""
    reference_counts: dict[int, np.ndarray] = field(default_factory=dict)
    """Per head key (0 the shared f, else a gesture), the action counts ``[A]`` its
    ``pi0`` was fitted against, where they are not ``baseline_counts`` (a fit that held
    trajectories out: ``SurgicalModel.reference_counts``)."""


def save_pipeline(directory: str | Path, saved: SavedPipeline, vr: VRModel) -> Path:
    """Write ``model.pt`` (``vr``'s parameters), ``pipeline.pt`` and ``pipeline.json``."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    vr.save(directory / "model.pt", include_mdp=False)
    space = saved.action_space
    payload = {
        "format": FORMAT,
        "config": config_dict(saved.config),
        "action_mean": torch.as_tensor(space.mean),
        "action_std": torch.as_tensor(space.std),
        "centroids": torch.as_tensor(space.centroids),
        "feature_mean": torch.as_tensor(saved.feature_mean),
        "feature_std": torch.as_tensor(saved.feature_std),
        "baseline_counts": torch.as_tensor(saved.baseline_counts),
        "alarm_threshold": saved.alarm_threshold,
        "meta": json.loads(json.dumps(saved.meta)),
    }
    if saved.beta is not None:
        payload["beta"] = float(saved.beta)
    if saved.reference_counts:  # absent otherwise: the files of earlier fits stay as they were
        counts = saved.reference_counts.items()
        payload["reference_counts"] = {str(k): torch.as_tensor(c) for k, c in counts}
    write_payload(payload, directory / "pipeline.pt")
    info = {
        "format": FORMAT,
        "config": config_dict(saved.config),
        "state_dim": saved.config.spec.dim,
        "alarm_threshold": saved.alarm_threshold,
        "meta": saved.meta,
    }
    if saved.beta is not None:
        info["beta"] = float(saved.beta)
    atomic_write_json(directory / "pipeline.json", info)
    return directory


def load_pipeline(
    directory: str | Path, device: str = "auto"
) -> tuple[SavedPipeline, dict[str, torch.Tensor]]:
    """Read a folder written by ``save_pipeline``: the pipeline and the VR function's
    ``state_dict``. ``device`` replaces the saved ``config.device``; ``ValueError`` if the
    folder is not a saved surgical model."""
    directory = Path(directory)
    path = directory / "pipeline.pt"
    if not path.is_file() or not (directory / "model.pt").is_file():
        raise ValueError(
            f"{directory}: not a saved surgical model (needs pipeline.pt and model.pt)"
        )
    payload = read_payload(path)
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise ValueError(f"{path}: not a vrirl surgical model")
    missing = sorted(_KEYS - set(payload))
    if missing or not isinstance(payload["config"], dict):
        what = f"lacks {', '.join(missing)}" if missing else "has no readable config"
        raise ValueError(f"{path}: not a complete vrirl surgical model ({what})")
    # Pipelines saved before the motion settings existed were eq. 9 at a fixed b; before
    # the rotation frame did, their physics took w in the body frame.
    older = {"motion": "boltzmann", "fixed_beta": True, **SAVED_BEFORE}
    try:
        config = SurgicalConfig(**(older | payload["config"] | {"device": device}))
    except TypeError as exc:  # fields this version does not know, or lacks
        raise ValueError(f"{path}: a surgical config this version cannot read ({exc})") from exc
    except ValueError as exc:  # a field's value out of range or of the wrong kind
        # Named by the file: the message alone reads like the user's own flag.
        raise ValueError(f"{path}: config: {exc}") from exc
    arrays = {key: _array(payload[key], key, path) for key in _ARRAYS}
    _check_shapes(arrays, config, path)
    alarm_threshold = _number(payload["alarm_threshold"], "alarm_threshold", path)
    beta = None if payload.get("beta") is None else _number(payload["beta"], "beta", path)
    saved = SavedPipeline(
        config=config,
        action_space=ActionSpace(
            mean=arrays["action_mean"],
            std=arrays["action_std"],
            centroids=arrays["centroids"],
        ),
        feature_mean=arrays["feature_mean"],
        feature_std=arrays["feature_std"],
        baseline_counts=arrays["baseline_counts"],
        alarm_threshold=alarm_threshold,
        meta=_meta(payload.get("meta"), path),
        beta=beta,
        reference_counts=_reference_counts(payload.get("reference_counts"), arrays, path),
    )
    state = read_payload(directory / "model.pt")
    if not isinstance(state, dict) or not isinstance(state.get("state_dict"), dict):
        raise ValueError(f"{directory / 'model.pt'}: not a vrirl model file")
    return saved, state["state_dict"]


_ARRAYS = (
    "action_mean",
    "action_std",
    "centroids",
    "feature_mean",
    "feature_std",
    "baseline_counts",
)

_KEYS = {"config", *_ARRAYS, "alarm_threshold"}


def _number(value: Any, key: str, path: Path) -> float:
    """``payload[key]`` as a float; ``ValueError`` naming the file where it is no number
    (a string such as ``"low"`` would otherwise read as the user's own flag)."""
    if isinstance(value, bool | str):
        raise ValueError(f"{path}: {key}: expected a number, got {value!r}")
    try:
        return float(value)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{path}: {key}: expected a number, got {value!r} ({exc})") from exc


def _array(value: Any, key: str, path: Path) -> np.ndarray:
    """``payload[key]`` as an array; ``ValueError`` naming the file where it is no tensor."""
    if not isinstance(value, torch.Tensor):
        raise ValueError(f"{path}: {key}: expected a tensor, got {type(value).__name__}")
    return value.numpy()


def _check_shapes(arrays: dict[str, np.ndarray], config: SurgicalConfig, path: Path) -> None:
    """``ValueError`` naming the file where the saved arrays do not fit one another or the
    config's state: checked here, since a mismatch would otherwise surface only when a
    trial is scored, as a traceback that names no file."""
    centroids = arrays["centroids"]
    if centroids.ndim != 2 or centroids.shape[0] < 1:
        raise ValueError(f"{path}: centroids: expected [A, m], got shape {centroids.shape}")
    n_actions, m = centroids.shape
    want = {
        "action_mean": (m,),
        "action_std": (m,),
        "feature_mean": (config.spec.dim,),
        "feature_std": (config.spec.dim,),
        "baseline_counts": (n_actions,),
    }
    for key, shape in want.items():
        if arrays[key].shape != shape:
            raise ValueError(
                f"{path}: {key}: expected shape {shape} (centroids {tuple(centroids.shape)}, "
                f"a state of {config.spec.dim}), got {arrays[key].shape}"
            )


def _reference_counts(
    value: Any, arrays: dict[str, np.ndarray], path: Path
) -> dict[int, np.ndarray]:
    """``payload["reference_counts"]`` checked: head keys to ``[A]`` counts (none saved:
    an empty dict, every head's ``pi0`` the baseline's, as before they were saved)."""
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise ValueError(f"{path}: reference_counts: expected a dict, got {type(value).__name__}")
    out = {}
    for key, counts in value.items():
        if not (isinstance(key, str) and key.isdigit()):
            raise ValueError(f"{path}: reference_counts: expected head numbers, got {key!r}")
        name = f"reference_counts[{key}]"
        counts = _array(counts, name, path)
        if counts.shape != arrays["baseline_counts"].shape:
            want = arrays["baseline_counts"].shape
            raise ValueError(f"{path}: {name}: expected shape {want}, got {counts.shape}")
        out[int(key)] = counts
    return out


# The meta keys ``vrirl jigsaws`` writes and reads (``score_trials``), with the kind each
# must be; other keys are the saver's own and pass as they are.
_META_STRINGS = ("task", "vocabulary")
_META_LISTS = ("trained_on", "vocabulary_from")
_META_DICTS = ("trained_on_recordings", "vocabulary_recordings")


def _meta(meta: Any, path: Path) -> dict[str, Any]:
    """The saved ``meta`` as a dict, its known keys checked (None: absent); ``ValueError``
    naming the file and the key where one has another kind (another version's writer)."""
    if meta is None:
        return {}
    if not isinstance(meta, dict):
        raise ValueError(f"{path}: meta: expected a mapping, got {type(meta).__name__}")

    def bad(key: str, want: str) -> ValueError:
        got = meta[key]
        shown = repr(got) if len(repr(got)) <= 60 else type(got).__name__
        return ValueError(f"{path}: meta.{key}: expected {want}, got {shown}")

    for key in _META_STRINGS:
        if meta.get(key) is not None and not isinstance(meta[key], str):
            raise bad(key, "a string")
    for key in _META_LISTS:
        v = meta.get(key)
        if v is not None and not (isinstance(v, list) and all(isinstance(n, str) for n in v)):
            raise bad(key, "a list of trial names")
    for key in _META_DICTS:
        v = meta.get(key)
        ok = isinstance(v, dict) and all(
            isinstance(n, str) and isinstance(d, str) for n, d in v.items()
        )
        if v is not None and not ok:
            raise bad(key, "a mapping of trial names to recording digests")
    return dict(meta)


def write_payload(payload: dict[str, Any], path: Path) -> None:
    """Save ``payload`` (plain containers, numbers, tensors) atomically at ``path``, with
    the digest of its contents under ``"digest"``."""
    atomic_torch_save(payload | {"digest": content_digest(payload)}, path)


def read_payload(path: Path) -> Any:
    """``torch.load`` without unpickling code, its digest checked (and removed) when it has
    one; a one-line ``ValueError`` naming ``path`` for an unreadable or corrupt file."""
    try:
        payload = load_plain(path)
    except ValueError as exc:
        raise ValueError(f"{path}: not readable ({exc})") from exc
    if isinstance(payload, dict) and not digest_intact(payload):
        raise ValueError(
            f"{path}: truncated or corrupt (its contents do not match the digest saved with them)"
        )
    return payload
