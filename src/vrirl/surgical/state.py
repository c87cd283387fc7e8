"""The state of the surgical MDP: which kinematics columns form ``x``, and each frame's action.

State ``x``: the slave arms' (PSML, PSMR) positions, rotation matrices, linear and angular
velocities and grippers, 2 x 19 = 38 numbers as in the seed paper (``StateSpec`` selects
other columns). The action taking frame t to frame t+1 is the per-frame linear and angular
acceleration of each arm,

    a_t = (v_{t+1} - v_t) / dt,    alpha_t = (w_{t+1} - w_t) / dt        (6 per arm),

read off the recording at ``DT = 1 / FRAME_RATE`` seconds per frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vrirl.datasets.jigsaws import FIELDS, FRAME_RATE, MANIPULATORS, Trial, columns

__all__ = ["DT", "StateSpec", "trial_accelerations", "trial_pairs", "trial_states"]

DT = 1.0 / FRAME_RATE
_ACTION_FIELDS = ("vel", "ang_vel")  # the columns differentiated into actions


@dataclass(frozen=True)
class StateSpec:
    """Which kinematics columns form the state: manipulators x fields, in canonical order.

    ``fields`` are names from ``vrirl.datasets.jigsaws.FIELDS`` (pos, rot, vel, ang_vel,
    gripper); they are put in that order whatever order they are given in. ``vel`` and
    ``ang_vel`` are required: the actions act on them. Default: the paper's 38 slave-arm
    columns.
    """

    manipulators: tuple[str, ...] = ("PSML", "PSMR")
    fields: tuple[str, ...] = tuple(FIELDS)

    def __post_init__(self) -> None:
        mans = (self.manipulators,) if isinstance(self.manipulators, str) else self.manipulators
        flds = (self.fields,) if isinstance(self.fields, str) else self.fields
        for m in mans:
            if m not in MANIPULATORS:
                raise ValueError(f"manipulators: expected names from {MANIPULATORS}, got {m!r}")
        for f in flds:
            if f not in FIELDS:
                raise ValueError(f"fields: expected names from {tuple(FIELDS)}, got {f!r}")
        for f in _ACTION_FIELDS:
            if f not in flds:
                raise ValueError(f"fields: {f!r} is required (the actions change it)")
        if not mans or len(set(mans)) != len(mans):
            raise ValueError(f"manipulators: expected distinct names, got {mans!r}")
        object.__setattr__(self, "manipulators", tuple(mans))
        object.__setattr__(self, "fields", tuple(f for f in FIELDS if f in flds))

    @property
    def columns(self) -> np.ndarray:
        """Indices into the 76 kinematics columns, ``int64 [d]``."""
        return columns(self.manipulators, self.fields)

    @property
    def dim(self) -> int:
        """d, the state dimension (38 for the default)."""
        return int(self.columns.size)

    def offsets(self, manipulator: int, name: str) -> slice:
        """Where field ``name`` of the ``manipulator``-th selected arm sits in the state."""
        per_arm = sum(FIELDS[f].stop - FIELDS[f].start for f in self.fields)
        start = manipulator * per_arm
        for f in self.fields:
            width = FIELDS[f].stop - FIELDS[f].start
            if f == name:
                return slice(start, start + width)
            start += width
        raise KeyError(name)

    @property
    def action_dim(self) -> int:
        """Numbers per action: linear and angular acceleration per arm (12 for two arms)."""
        return 6 * len(self.manipulators)


def trial_states(trial: Trial, spec: StateSpec) -> np.ndarray:
    """The state of every frame, ``float64 [T, d]``."""
    return trial.kinematics[:, spec.columns]


def trial_accelerations(trial: Trial, spec: StateSpec, dt: float = DT) -> np.ndarray:
    """Per-frame accelerations ``float64 [T-1, 6 n_arms]`` from velocity differences.

    Row t is ``[a, alpha]`` of each arm in turn, ``(v[t+1] - v[t]) / dt`` and
    ``(w[t+1] - w[t]) / dt``: the action that takes frame t to frame t+1.
    """
    parts = []
    for m in spec.manipulators:
        cols = columns(m, _ACTION_FIELDS)
        parts.append(np.diff(trial.kinematics[:, cols], axis=0) / dt)
    return np.concatenate(parts, axis=1)


def trial_pairs(trial: Trial, spec: StateSpec, dt: float = DT) -> tuple[np.ndarray, np.ndarray]:
    """States ``[T-1, d]`` and accelerations ``[T-1, 6 n_arms]``: frame t and its action."""
    return trial_states(trial, spec)[:-1], trial_accelerations(trial, spec, dt)
