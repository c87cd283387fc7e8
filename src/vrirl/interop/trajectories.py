"""Demonstrations in: imitation ``Trajectory`` sequences and Minari datasets on local disk.

Both become vrirl's variable-length form, a list of per-trajectory state arrays
``[L_i + 1]`` and a list of action arrays ``[L_i]`` (``vrirl.demos.as_pairs`` accepts it
wherever ``states``/``actions`` are taken, and the hold-out keeps each trajectory whole).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import numpy as np

from vrirl.demos import PAD
from vrirl.extras import require
from vrirl.interop.gym_mdp import _discrete_size

__all__ = ["from_imitation", "from_minari", "state_indices", "to_imitation"]

Demos = tuple[list[np.ndarray], list[np.ndarray]]

# Relative distance under which an observation is a table row (float32 round-off).
_MATCH = 1e-6


def state_indices(obs: Any, observations: Any = None, name: str = "obs") -> np.ndarray:
    """State indices int64 ``[L]`` of a trajectory's observations.

    Args:
        obs: ``[L]`` (or ``[L, 1]``) integer states of a ``Discrete`` space, or ``[L, d]``
            observation vectors.
        observations: how vectors map to states: an ``[S, d]`` table whose row ``s`` is
            state ``s``'s observation (seals' ``observation_matrix``, one-hot rows, ...),
            matched exactly or to float32 round-off; or a callable ``obs [L, ...] -> int
            [L]``; None for integer observations.
        name: names ``obs`` in errors.

    Raises:
        ValueError: naming ``name``, for non-integer observations without a table, or
            the first observation that matches no row of the table.
    """
    arr = np.asarray(obs)
    if callable(observations):
        return _integers(np.asarray(observations(arr)).reshape(-1), name)
    if observations is None:
        if arr.ndim == 2 and arr.shape[1] == 1:
            arr = arr[:, 0]
        if arr.ndim != 1:
            raise ValueError(
                f"{name}: observations of shape {list(arr.shape)} are not state indices; "
                "pass observations= (an [S, d] table or a callable)"
            )
        return _integers(arr, name)
    table = np.asarray(observations)
    if table.ndim != 2:
        raise ValueError(f"observations: expected an [S, d] table, got shape {list(table.shape)}")
    if table.dtype.kind != "f":
        # An integer table is matched in the observations' type: cast to the table's, a
        # float observation was truncated (0.7 read as 0) and matched a row it is not.
        table = table.astype(np.result_type(table.dtype, arr.dtype), copy=False)
    rows = {row.tobytes(): s for s, row in enumerate(table)}
    if len(rows) != table.shape[0]:
        raise ValueError("observations: two states share one observation, so it names neither")
    if arr.ndim != 2 or arr.shape[1] != table.shape[1]:
        raise ValueError(
            f"{name}: expected [L, {table.shape[1]}] observations (the table's width), "
            f"got shape {list(arr.shape)}"
        )
    out = np.empty(arr.shape[0], dtype=np.int64)
    tol = _MATCH * (1.0 + float(np.abs(table).max(initial=0.0)))
    for t, row in enumerate(arr.astype(table.dtype, copy=False)):
        s = rows.get(row.tobytes())
        if s is None:
            # Observations that went through float32 (a vector env, a saved dataset) miss
            # the exact bytes: the nearest row, if it is that close.
            gap = np.abs(table - row).max(-1)
            s = int(gap.argmin())
            if gap[s] > tol:
                raise ValueError(f"{name}[{t}] = {row.tolist()} is no row of observations")
        out[t] = s
    return out


def _integers(arr: np.ndarray, name: str) -> np.ndarray:
    if arr.dtype.kind in "iu":
        return arr.astype(np.int64)
    if arr.dtype.kind == "f" and np.all(np.isfinite(arr)) and np.all(arr == np.round(arr)):
        return arr.astype(np.int64)
    raise ValueError(f"{name}: expected integer states or actions, got dtype {arr.dtype}")


def _actions(acts: Any, name: str) -> np.ndarray:
    arr = np.asarray(acts)
    if arr.ndim == 2 and arr.shape[1] == 1:
        arr = arr[:, 0]
    if arr.ndim != 1:
        raise ValueError(
            f"{name}: expected Discrete actions [L], got shape {list(arr.shape)} "
            "(vrirl's models have enumerated actions)"
        )
    return _integers(arr, name)


def from_imitation(
    trajectories: Iterable[Any], observations: Any | Callable[[np.ndarray], Any] = None
) -> Demos:
    """imitation's ``Trajectory`` / ``TrajectoryWithRew`` sequence as vrirl trajectories.

    Args:
        trajectories: ``imitation.data.types.Trajectory`` objects (``obs [L_i + 1, ...]``,
            ``acts [L_i]``), e.g. from ``imitation.data.rollout`` or a saved dataset.
        observations: see ``state_indices`` (None for ``Discrete`` observations).

    Returns:
        ``(states, actions)``: lists of int64 ``[L_i + 1]`` and ``[L_i]`` arrays, for
        ``fit_irl(model, states, actions)``.

    Raises:
        TypeError: for an entry that is not a ``Trajectory``.
        ValueError: for dict observations, non-discrete actions or unmatched observations.
    """
    types = require("imitation.data.types", "from_imitation")
    states, actions = [], []
    for i, traj in enumerate(trajectories):
        if not isinstance(traj, types.Trajectory):
            raise TypeError(
                f"trajectories[{i}]: expected an imitation Trajectory, got {type(traj).__name__}"
            )
        if isinstance(traj.obs, types.DictObs):
            raise ValueError(f"trajectories[{i}].obs: dict observations name no tabular state")
        states.append(state_indices(traj.obs, observations, f"trajectories[{i}].obs"))
        actions.append(_actions(traj.acts, f"trajectories[{i}].acts"))
    if not states:
        raise ValueError("trajectories: none given")
    return states, actions


def to_imitation(states: Any, actions: Any) -> list[Any]:
    """vrirl trajectories as imitation ``Trajectory`` objects; the reverse of
    ``from_imitation``.

    Args:
        states: int ``[n, L+1]`` (or a list of ``[L_i + 1]`` arrays), integer observations
            of a ``Discrete`` space, as imitation's tabular algorithms count them.
        actions: int ``[n, L]`` (or a list of ``[L_i]`` arrays). A row padded after its
            end with ``vrirl.demos.PAD`` (-1, vrirl's own format for shorter trajectories)
            is cut there: its ``L_i`` actions before the first padded one and the
            ``L_i + 1`` states they join (imitation would count -1 as the last state).

    Returns:
        ``[Trajectory(obs [L_i + 1], acts [L_i], infos=None, terminal=True), ...]``.

    Raises:
        ValueError: when the lengths do not pair up, a negative index is not padding, or a
            row has no action.
    """
    types = require("imitation.data.types", "to_imitation")
    obs_list, act_list = list(np.asarray(s) for s in states), list(np.asarray(a) for a in actions)
    if len(obs_list) != len(act_list):
        raise ValueError(f"states, actions: {len(obs_list)} and {len(act_list)} trajectories")
    out = []
    for i, (obs, acts) in enumerate(zip(obs_list, act_list, strict=True)):
        obs, acts = _integers(obs.reshape(-1), f"states[{i}]"), _actions(acts, f"actions[{i}]")
        if len(obs) != len(acts) + 1:
            raise ValueError(
                f"states[{i}], actions[{i}]: expected L + 1 states for L actions, got "
                f"{len(obs)} and {len(acts)}"
            )
        padded = np.flatnonzero(acts == PAD)
        if padded.size:  # the row ends at its first padded action
            n = int(padded[0])
            if (acts[n:] != PAD).any():
                raise ValueError(f"actions[{i}]: an action follows the padding -1")
            obs, acts = obs[: n + 1], acts[:n]
        if not len(acts):
            raise ValueError(
                f"actions[{i}]: no action (an imitation Trajectory needs at least one); "
                "leave the row out"
            )
        for name, arr in ((f"states[{i}]", obs), (f"actions[{i}]", acts)):
            if (arr < 0).any():
                raise ValueError(f"{name}: negative index {int(arr[arr < 0][0])} (not padding)")
        out.append(types.Trajectory(obs=obs, acts=acts, infos=None, terminal=True))
    return out


def _open_minari(dataset: Any, minari: Any) -> Any:
    """A ``MinariDataset`` from itself, a dataset directory (or its ``data`` folder), or
    the id of a dataset on local disk (never downloaded)."""
    if isinstance(dataset, minari.MinariDataset):
        return dataset
    if not isinstance(dataset, str | os.PathLike):
        raise TypeError(
            f"dataset: expected a MinariDataset, a directory or a dataset id, got "
            f"{type(dataset).__name__}"
        )
    path = Path(dataset)
    if path.is_dir():
        data = path / "data" if (path / "data").is_dir() else path
        return minari.MinariDataset(data)
    try:
        return minari.load_dataset(str(dataset), download=False)
    except FileNotFoundError:
        raise ValueError(
            f"dataset: {str(dataset)!r} is neither a directory nor a Minari dataset on local "
            "disk (MINARI_DATASETS_PATH); vrirl does not download datasets"
        ) from None


def _frames(parts: tuple | list, name: str) -> np.ndarray:
    """A ``Tuple`` space's observations, one array per part (``[L + 1, ...]`` each), as
    one row per frame ``[L + 1, d]``: the parts flattened and side by side, in order, so
    parts of different widths (``Discrete`` and ``Box(2,)``: 1 + 2 columns) join too."""
    columns = []
    for i, part in enumerate(parts):
        if isinstance(part, dict | tuple | list):
            raise ValueError(
                f"{name} part {i}: a nested {type(part).__name__} space names no tabular state"
            )
        arr = np.asarray(part)
        if arr.ndim == 0 or len(arr) != len(np.asarray(parts[0])):
            raise ValueError(
                f"{name} part {i}: expected one entry per frame like part 0, got shape "
                f"{list(arr.shape)}"
            )
        columns.append(arr.reshape(len(arr), -1))
    return np.concatenate(columns, axis=1)


def from_minari(dataset: Any, observations: Any | Callable[[np.ndarray], Any] = None) -> Demos:
    """A Minari dataset's episodes as vrirl trajectories (discrete spaces).

    Args:
        dataset: a ``minari.MinariDataset``, the path of a dataset directory (the one
            holding ``data/``, or ``data/`` itself), or the id of a dataset on local disk.
        observations: see ``state_indices`` (None for ``Discrete`` observations). Minari
            returns a ``Tuple`` space's observations as one array per part; they reach
            ``observations`` side by side as ``[L_i + 1, d]``, each part flattened to its
            columns in order (Blackjack's ``(sum, card, ace)`` rows; ``(Discrete(3),
            Box(2,))`` gives 3 columns), as ``state_indices`` documents.

    Returns:
        ``(states, actions)``: lists of int64 ``[L_i + 1]`` and ``[L_i]`` arrays.

    Raises:
        ValueError: for a non-``Discrete`` action space, a ``Discrete`` action or
            observation space that does not start at 0, a ``Dict`` observation space, an
            episode whose states are not its actions plus one, or a dataset not on local
            disk.
        ImportError: without minari (``pip install "vrirl[minari]"``).
    """
    minari = require("minari", "from_minari")
    spaces = require("gymnasium.spaces", "from_minari")
    ds = _open_minari(dataset, minari)
    if not isinstance(ds.action_space, spaces.Discrete):
        raise ValueError(f"dataset: expected a Discrete action space, got {ds.action_space}")
    # Values of Discrete(n, start=k) are not indices: refused as from_gymnasium does.
    _discrete_size(ds.action_space, spaces, "dataset.action_space")
    if isinstance(ds.observation_space, spaces.Discrete):
        _discrete_size(ds.observation_space, spaces, "dataset.observation_space")
    if isinstance(ds.observation_space, spaces.Dict):
        raise ValueError("dataset: dict observations name no tabular state")
    states, actions = [], []
    for episode in ds.iterate_episodes():
        name = f"episode {episode.id}"
        obs = episode.observations
        if isinstance(obs, tuple | list):  # a Tuple space: one array per part
            obs = _frames(obs, f"{name} observations")
        s_i = state_indices(obs, observations, f"{name} observations")
        a_i = _actions(episode.actions, f"{name} actions")
        if len(s_i) != len(a_i) + 1:
            raise ValueError(
                f"{name}: {len(s_i)} states for {len(a_i)} actions (expected one more state "
                "than actions)"
            )
        states.append(s_i)
        actions.append(a_i)
    if not states:
        raise ValueError("dataset: no episodes")
    return states, actions
