"""Synthetic JIGSAWS: trials in the real layout, generated from a known reward.

Each task has a fixed sequence of goals, one target point per slave arm (PSML, PSMR) per goal
(``synthetic_goals``): each arm goes round a closed loop of six goals (a radius apart) with
their orientations and grips, so where an arm heads next is a function of where it is. A
trial pursues the goals in order and gets one gesture segment per goal, so the goal a frame
pursues is the ordinal of its gesture segment (``goal_index``). The reward is known in closed
form:

    r_t = - sum over arms of || p_t(arm) - g_{k_t}(arm) ||      (metres; higher is better)

with ``p_t`` the PSM position and ``k_t = goal_index(gestures)[t]`` (``synthetic_reward``).

How a trial moves. Each arm is a velocity servo toward the current target: ``v_des =
clip(omega_n (target - p), v_max)``, ``a = (v_des - v_hat) / tau_v + g d`` with ``d`` a
small Ornstein-Uhlenbeck disturbance whose gain ``g`` grows with the commanded speed
(signal-dependent motor noise) and ``v_hat`` the velocity the operator believes it has: it
integrates the servo's own commands and leaks toward the true ``v`` over 2 s. Orientation
follows the same kind of servo toward a per-goal orientation and the gripper a per-goal
open/closed angle. The servo and its noise are the same for every operator. Skill is
goal-directedness alone: a per-trial proficiency ``u`` in (0, 1) (subject level, learning
over trials, noise) sets the fraction ``goal_directedness(u)`` of frames whose accelerations
are the servo's; on the other frames the operator replays its own servo accelerations
(linear and angular, both arms) of a random earlier frame of the trial. A replay is drawn
from the trial's own action distribution, and the slow belief spreads its correction over
many frames, so experts and novices use the acceleration clusters about equally often (a
state-free histogram of actions cannot tell them apart), but a replayed action does not
depend on the state: only a model of how actions depend on the state separates the skills.
Rarer wrong-direction moves and detours through a via point, most frequent for low ``u``,
make novices' paths longer. A goal is reached when both arms are within tolerance and nearly
at rest; the arm dwells a few frames (grasp) and moves on. ``u`` also sets, with noise, the
GRS.

Velocities in the file are the integrator's own, which is exactly the physics a downstream
model assumes, per frame (``dt = 1/30`` s): ``p' = p + v dt + a dt^2 / 2``, ``v' = v + a dt``,
``w' = w + alpha dt``, ``R' = exp([w]x dt) R`` (``w`` in the base frame, as the real files'
rotational velocities are; Rodrigues' formula, with an SVD re-orthonormalisation every few
frames that moves R by ~1e-15). So
``(p[t+1] - p[t]) / dt = (v[t] + v[t+1]) / 2`` holds to rounding. Master arms (MTM) are the
slave motion times ``MOTION_SCALE`` (the console's 3:1 scaling) about a fixed centre plus
smooth noise integrated the same way, so their velocities are consistent too; their
orientation follows the slave's angular velocity plus small noise.

Magnitudes: PSM workspace a few cm (goals within about +-2 cm of each arm's centre), speeds
about 0.01 m/s (peaks ~0.03 m/s), gripper 0 (closed) to ~1.2 rad. At ``scale = 1`` trials run
about 650-1 100 frames for experts and 1 500-5 500 for novices (a slow novice goal gives up
after 400 frames). ``scale`` multiplies the trial
length: it sets the number of goals, ``max(2, round(scale * n_full))``; when that rounding
would make trials too long the motion is also sped up in time by ``f`` and shrunk in space by
``sqrt(f)`` (speeds grow by ``1/sqrt(f)``, accelerations by ``f^(-3/2)``), with ``f >= 0.25``,
so ``scale = 0.05`` gives about 40-300 frames (median ~70).

Skill follows ``SKILL_BY_SUBJECT`` (D, E expert; C, F intermediate; B, G, H, I novice), five
trials each. GRS totals are ``6 + 24 u`` plus noise, rounded and clipped to 6..30, so they
order with skill with overlap; the six items (1..5 each) sum to the total. Everything is
deterministic given ``seed``; a trial depends only on (seed, task, subject, trial, scale), not
on which other trials are generated with it. Goals depend only on the task and ``scale``.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vrirl.datasets.jigsaws import (
    FRAME_RATE,
    MANIPULATORS,
    N_COLUMNS,
    SKILL_BY_SUBJECT,
    SUBJECTS,
    TASKS,
    JigsawsDataset,
    Trial,
    columns,
    load_jigsaws,
    write_jigsaws,
)

__all__ = [
    "DT",
    "MOTION_SCALE",
    "SCALE_MAX",
    "SYNTHETIC_MARK",
    "goal_directedness",
    "goal_index",
    "make_synthetic_jigsaws",
    "synthetic_goals",
    "synthetic_mark",
    "synthetic_reward",
    "write_synthetic_jigsaws",
]

DT = 1.0 / FRAME_RATE
MOTION_SCALE = 3.0  # master motion / slave motion, the console's usual 3:1 scaling
TRIALS = (1, 2, 3, 4, 5)

# Goals per trial at scale 1; suturing is the longest task, knot tying the shortest.
_N_GOALS_FULL = {"Knot_Tying": 12, "Needle_Passing": 14, "Suturing": 16}
# Gesture vocabulary (JIGSAWS G-numbers): opening gestures, a repeated cycle, G11 to finish.
# Neighbours always differ, so each goal is its own transcription segment.
_GESTURE_PLAN = {
    "Knot_Tying": ((1,), (12, 13, 14, 15)),
    "Needle_Passing": ((1, 5), (2, 3, 6, 4)),
    "Suturing": ((1, 5, 8), (2, 3, 6, 4)),
}
_FINAL_GESTURE = 11
_MIN_F = 0.25  # below this the explicit servo integration would get stiff at 30 Hz

# Slave arm (PSML, PSMR) and master arm (MTML, MTMR) workspace centres, metres.
_PSM_CENTRE = np.array([[-0.035, 0.020, -0.090], [0.035, 0.025, -0.095]])
_MTM_CENTRE = np.array([[-0.120, -0.030, -0.380], [0.120, -0.030, -0.380]])
_LOOP_GOALS = 6  # goals per loop: consecutive goals a radius apart
_LOOP_RADII = np.array([0.026, 0.020, 0.008])  # the loop's half-extent per axis, metres
_ROT_GOAL_MAX = 0.4  # rad, orientation goals within this of the nominal orientation
_GRIP_OPEN, _GRIP_CLOSED = 0.75, 0.10  # rad
_GRIP_RANGE = (-0.05, 1.25)
_GOAL_SEED = 917_403  # goals are a property of the task, not of the generator seed

_PSM_COLS = {m: columns(m) for m in ("PSML", "PSMR")}


SCALE_MAX = 1000.0
"""The largest ``scale``. A task's trials are simulated together, and their frames (76
float64 columns each, the replay history and the stacked copy) peak at about 0.4 GB per
unit of scale (measured: 194 MB for Suturing's 40 trials at 0.5, about 10 s), so 1000
would need some 400 GB and hours per task: no machine this runs on holds it. Past it,
a scale such as 1e20 failed deep in numpy ("Maximum allowed dimension exceeded") or
overflowed, naming no argument; JIGSAWS itself is scale 1."""


def _scale_plan(task: str, scale: float) -> tuple[int, float]:
    """Number of goals and the time factor ``f`` for a task at ``scale``."""
    if not (np.isfinite(scale) and 0 < scale <= SCALE_MAX):
        raise ValueError(
            f"scale: expected a positive number of at most {SCALE_MAX:g} (about 0.4 GB of "
            f"frames per unit of scale and task), got {scale!r}"
        )
    n_full = _N_GOALS_FULL[task]
    n = max(2, round(scale * n_full))
    f = min(1.0, max(_MIN_F, scale * n_full / n))
    return n, f


def _skew(v: np.ndarray) -> np.ndarray:
    """``[..., 3] -> [..., 3, 3]`` cross-product matrices."""
    z = np.zeros(v.shape[:-1])
    x, y, w = v[..., 0], v[..., 1], v[..., 2]
    return np.stack(
        [np.stack([z, -w, y], -1), np.stack([w, z, -x], -1), np.stack([-y, x, z], -1)], -2
    )


def _expm_so3(phi: np.ndarray) -> np.ndarray:
    """Rodrigues: rotation vectors ``[..., 3]`` (rad) -> rotation matrices ``[..., 3, 3]``."""
    theta2 = np.sum(phi * phi, axis=-1)
    theta = np.sqrt(theta2)
    small = theta < 1e-4
    safe = np.where(small, 1.0, theta)
    # Series below 1e-4 rad, where the closed forms lose digits to cancellation.
    a = np.where(small, 1.0 - theta2 / 6.0, np.sin(safe) / safe)
    b = np.where(small, 0.5 - theta2 / 24.0, (1.0 - np.cos(safe)) / (safe * safe))
    k = _skew(phi)
    eye = np.broadcast_to(np.eye(3), k.shape)
    return eye + a[..., None, None] * k + b[..., None, None] * (k @ k)


def _logm_so3(r: np.ndarray) -> np.ndarray:
    """Rotation matrices ``[..., 3, 3]`` -> rotation vectors ``[..., 3]`` (angles below pi)."""
    cos = np.clip((np.trace(r, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    theta = np.arccos(cos)
    vee = np.stack(
        [r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0], r[..., 1, 0] - r[..., 0, 1]],
        -1,
    )
    sin = np.sin(theta)
    factor = np.where(theta < 1e-6, 0.5, theta / (2.0 * np.where(sin < 1e-12, 1.0, sin)))
    return factor[..., None] * vee


def _orthonormalise(r: np.ndarray) -> np.ndarray:
    """Nearest rotation (polar factor) of each ``[..., 3, 3]`` matrix."""
    u, _, vt = np.linalg.svd(r)
    return u @ vt


def _clip_norm(x: np.ndarray, limit: np.ndarray) -> np.ndarray:
    """Scale each vector ``x[..., 3]`` down to norm ``limit[...]`` where it is longer."""
    n = np.linalg.norm(x, axis=-1)
    return x * np.minimum(1.0, limit / np.maximum(n, 1e-12))[..., None]


def _unit(x: np.ndarray) -> np.ndarray:
    return x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), 1e-12)


@dataclass(frozen=True)
class _TaskPlan:
    goals: np.ndarray  # [n, 2, 3] m
    rot_goals: np.ndarray  # [n, 2, 3, 3]
    grip_goals: np.ndarray  # [n, 2] rad
    labels: np.ndarray  # [n] gesture numbers
    f: float


def _task_plan(task: str, scale: float) -> _TaskPlan:
    n, f = _scale_plan(task, scale)
    rng = np.random.default_rng([_GOAL_SEED, TASKS.index(task)])
    c = np.sqrt(f)
    goals = np.empty((n, 2, 3))
    rot_vec = np.empty((n, 2, 3))
    grip = np.empty((n, 2))
    # Each arm goes round a closed loop of _LOOP_GOALS goals (its orientation and grip
    # goals repeat with it), so where an arm should head next is a function of where it is:
    # the goal-directed motion is a stationary policy of the state, as a VR function
    # f(x) can express it.
    for arm in range(2):
        theta0 = rng.uniform(0.0, 2.0 * np.pi)
        sense = 1.0 if rng.uniform() < 0.5 else -1.0
        lift = rng.uniform(0.0, 2.0 * np.pi)
        loop_rot = _unit(rng.standard_normal((_LOOP_GOALS, 3))) * rng.uniform(
            0.0, _ROT_GOAL_MAX, (_LOOP_GOALS, 1)
        )
        loop_grip = np.where(np.arange(_LOOP_GOALS) % 2 == 0, _GRIP_CLOSED, _GRIP_OPEN)
        for k in range(n):
            theta = theta0 + sense * 2.0 * np.pi * k / _LOOP_GOALS
            offset = _LOOP_RADII * np.array([np.cos(theta), np.sin(theta), np.sin(theta + lift)])
            goals[k, arm] = _PSM_CENTRE[arm] + offset + rng.normal(0.0, 0.001, 3)
            rot_vec[k, arm] = loop_rot[k % _LOOP_GOALS]
            grip[k, arm] = loop_grip[k % _LOOP_GOALS]
    # Shrink about the centre by sqrt(f) when time is compressed (see module docstring).
    goals = _PSM_CENTRE + c * (goals - _PSM_CENTRE)
    rot_goals = _NOMINAL_ROT[None] @ _expm_so3(c * rot_vec)
    prefix, cycle = _GESTURE_PLAN[task]
    body = list(prefix) + list(cycle) * n
    labels = np.array([*body[: n - 1], _FINAL_GESTURE], dtype=np.int64)
    return _TaskPlan(goals, rot_goals, grip, labels, f)


# Nominal tool orientations of PSML, PSMR and the fixed master-to-slave rotation offsets.
_NOMINAL_ROT = _expm_so3(np.array([[2.2, 0.3, -0.4], [2.1, -0.35, 0.45]]))
_MTM_ROT_OFFSET = _expm_so3(np.array([[0.0, 0.3, 1.2], [0.0, -0.3, -1.2]]))


def synthetic_goals(task: str, scale: float = 1.0) -> np.ndarray:
    """The goal sequence of ``task`` at ``scale``: ``float64 [n_goals, 2, 3]`` metres.

    Axis 1 is the slave arm (0 = PSML, 1 = PSMR). Trials generated at this scale pursue these
    goals in order, one gesture segment per goal.
    """
    if task not in TASKS:
        raise ValueError(f"task: expected one of {TASKS}, got {task!r}")
    return _task_plan(task, scale).goals.copy()


def goal_index(gestures: np.ndarray) -> np.ndarray:
    """Per-frame goal index ``int64 [T]`` from gesture labels ``[T]`` (0 = unlabelled).

    Frame ``t`` pursues goal ``k`` where ``k + 1`` labelled segments have started by ``t``;
    unlabelled frames before the first segment count as goal 0, those after a segment as the
    goal of that segment.
    """
    g = np.asarray(gestures)
    prev = np.concatenate(([0], g[:-1])) if g.size else g
    starts = (g != 0) & (g != prev)
    return np.maximum(np.cumsum(starts) - 1, 0).astype(np.int64)


def synthetic_reward(
    trial: Trial, scale: float = 1.0, goals: np.ndarray | None = None
) -> np.ndarray:
    """The generating reward of a synthetic trial, ``float64 [T]`` (metres, <= 0).

    ``r_t = -sum_arm || p_t(arm) - goals[k_t, arm] ||`` with PSM positions ``p_t`` and
    ``k_t = goal_index(trial.gestures)``. ``goals`` defaults to ``synthetic_goals(trial.task,
    scale)``; pass the ``scale`` the trial was generated at.
    """
    if goals is None:
        goals = synthetic_goals(trial.task, scale)
    goals = np.asarray(goals, dtype=np.float64)
    k = goal_index(trial.gestures)
    n_segments = len(trial.segments())
    if n_segments != goals.shape[0]:
        raise ValueError(
            f"{trial.name}: {n_segments} gesture segments but {goals.shape[0]} goals; "
            "was the trial generated at this scale?"
        )
    pos = np.stack([trial.kinematics[:, _PSM_COLS[m][:3]] for m in ("PSML", "PSMR")], axis=1)
    return -np.linalg.norm(pos - goals[k], axis=-1).sum(axis=-1)


def _proficiency(seed: int, task: str, subject: str, trial: int, rng: np.random.Generator) -> float:
    """Per-trial proficiency ``u``: skill level + subject offset + learning + trial noise."""
    skill = SKILL_BY_SUBJECT.get(subject, "N")
    base = {"E": 0.85, "I": 0.60, "N": 0.30}[skill]
    learning = {"E": 0.0, "I": 0.01, "N": 0.02}[skill]
    # A subject's offset is shared by all their trials and tasks.
    subject_rng = np.random.default_rng([seed, 1_000 + ord(subject)])
    offset = 0.03 * subject_rng.standard_normal()
    difficulty = {"Knot_Tying": 0.0, "Needle_Passing": -0.03, "Suturing": -0.02}[task]
    u = base + offset + learning * (trial - 1) + difficulty + 0.02 * rng.standard_normal()
    return float(np.clip(u, 0.15, 0.98))


def _grs(u: float, rng: np.random.Generator) -> tuple[int, tuple[int, ...]]:
    """GRS total (6..30) and six items (1..5) summing to it."""
    total = int(np.clip(round(6 + 24 * u + 2.5 * rng.standard_normal()), 6, 30))
    items = np.full(6, total // 6)
    items[rng.permutation(6)[: total % 6]] += 1
    # A few sum-preserving swaps so the items are not all equal.
    for _ in range(3):
        i, j = rng.choice(6, size=2, replace=False)
        if items[i] < 5 and items[j] > 1:
            items[i] += 1
            items[j] -= 1
    return total, tuple(int(x) for x in items)


_CHUNK = 256  # noise is drawn per trial in chunks of this many frames
_NOISE_DIMS = 6 + 6 + 2 + 6 + 6 + 2  # accel, ang accel, grip, master pos, master ang, master grip
_UNIFORMS = 3  # per frame: a wrong-direction move starts; a replay; which past frame
# The motor proficiency every operator's servo has, whatever the skill: skill lives in
# goal-directedness alone, so the action-frequency marginals match (module docstring).
_U_MOTOR = 0.7
# Seconds over which an operator's believed velocity catches up with a replay's effect.
_T_LEAK = 2.0
_MIN_HISTORY = 8  # frames of own servo history before a replay can draw from it


def goal_directedness(u: np.ndarray | float) -> np.ndarray:
    """The fraction ``g(u) = clip(1.2 u - 0.05, 0.1, 1)`` of frames whose acceleration is the
    servo's (goal-directed); the others replay the operator's own servo acceleration from a
    random earlier frame (the same marginal, no dependence on the state). ``u`` the
    proficiency: about 0.97 for experts, 0.67 for intermediates, 0.31 for novices."""
    return np.clip(1.2 * np.asarray(u, dtype=np.float64) - 0.05, 0.1, 1.0)


class _TrialStream:
    """A trial's own random numbers: fixed pre-draws, then noise in fixed-size chunks."""

    def __init__(self, rng: np.random.Generator, n_goals: int) -> None:
        self.rng = rng
        self.pool_size = 4 * n_goals + 16
        self.buf = np.empty((0, _NOISE_DIMS))
        self.ubuf = np.empty((0, _UNIFORMS))
        self.offset = 0

    def chunk(self, t: int) -> tuple[np.ndarray, np.ndarray]:
        i = t - self.offset
        if i >= self.buf.shape[0]:
            self.offset += self.buf.shape[0]
            self.buf = self.rng.standard_normal((_CHUNK, _NOISE_DIMS))
            self.ubuf = self.rng.uniform(size=(_CHUNK, _UNIFORMS))
            i = t - self.offset
        return self.buf[i], self.ubuf[i]


@dataclass
class _Draws:
    """Each trial's fixed draws (``[B, ...]``), made in a fixed order from its own stream."""

    u: np.ndarray
    grs: list[tuple[int, tuple[int, ...]]]
    lead_in: np.ndarray
    lead_out: np.ndarray
    p0: np.ndarray
    r0: np.ndarray
    dwell: np.ndarray
    detour_u: np.ndarray
    detour_vec: np.ndarray
    wrong_len: np.ndarray  # [B, pool]
    wrong_dir: np.ndarray  # [B, pool, 2, 3]
    streams: list[_TrialStream]


def _draw_trials(task: str, keys: list[tuple[str, int]], plan: _TaskPlan, seed: int) -> _Draws:
    """Per-trial draws; a trial's stream depends on (seed, task, subject, trial) only."""
    n, f = plan.goals.shape[0], plan.f
    c = np.sqrt(f)
    t_idx = TASKS.index(task)
    rows: list[dict[str, Any]] = []
    for subject, number in keys:
        rng = np.random.default_rng([seed, t_idx, ord(subject), number])
        u = _proficiency(seed, task, subject, number, rng)
        d: dict[str, Any] = {"u": u, "grs": _grs(u, rng)}
        d["lead_in"] = max(3, round(f * rng.uniform(8, 25)))
        d["lead_out"] = max(3, round(f * rng.uniform(8, 25)))
        d["p0"] = _PSM_CENTRE + c * rng.uniform(-0.005, 0.005, size=(2, 3))
        d["r0"] = c * rng.uniform(-0.1, 0.1, size=(2, 3))
        # Dwell (grasping) at a goal: the same for every skill, as it is near-zero motion.
        d["dwell"] = np.maximum(2, np.round(f * (rng.uniform(8, 20, n) + 15 * (1 - _U_MOTOR))))
        d["detour_u"] = rng.uniform(size=n)
        d["detour_vec"] = (
            c * rng.uniform(0.010, 0.020, (n, 2, 1)) * _unit(rng.standard_normal((n, 2, 3)))
        )
        stream = _TrialStream(rng, n)
        m = stream.pool_size
        d["wrong_len"] = np.maximum(2, np.round(f * rng.uniform(10, 30, m))).astype(int)
        d["wrong_dir"] = rng.standard_normal((m, 2, 3))
        d["stream"] = stream
        rows.append(d)

    def stack(key: str, dtype: Any = None) -> np.ndarray:
        return np.array([r[key] for r in rows], dtype=dtype)

    return _Draws(
        u=stack("u"),
        grs=[r["grs"] for r in rows],
        lead_in=stack("lead_in", np.int64),
        lead_out=stack("lead_out", np.int64),
        p0=stack("p0"),
        r0=stack("r0"),
        dwell=stack("dwell", np.int64),
        detour_u=stack("detour_u"),
        detour_vec=stack("detour_vec"),
        wrong_len=stack("wrong_len", np.int64),
        wrong_dir=stack("wrong_dir"),
        streams=[r["stream"] for r in rows],
    )


@dataclass(frozen=True)
class _Controller:
    """The servo and noise parameters, at full scale then time/space scaled by ``f``.

    The servo (speeds, gains) is one operator's for every skill (``_U_MOTOR``); what depends
    on the proficiency ``u [B]`` is goal-directedness: the replay probability, and rarer
    wrong-direction moves and detours.
    """

    v_max: float
    omega_n: float
    tau_v: float
    t_leak: float
    sigma_a: float
    rho_a: float
    w_max: float
    sigma_alpha: float
    tau_g: float
    s_g: float
    p_replay: np.ndarray
    h_wrong: np.ndarray
    p_detour: np.ndarray
    wrong_dist: float
    tol: float
    v_tol: float
    via_tol: float
    cap: int
    omega_m: float
    sigma_q: np.ndarray
    rho_q: float
    rho_eta: float
    s_eta: float


def _controller(u: np.ndarray, f: float) -> _Controller:
    c, tf = np.sqrt(f), 1.0 / f  # lengths, rates and gains
    acc = c / f**2  # accelerations (length / time^2)
    um = _U_MOTOR
    return _Controller(
        v_max=(0.005 + 0.020 * um) * c * tf,
        omega_n=(1.6 + 1.0 * um) * tf,
        tau_v=(0.30 - 0.10 * um) * f,
        t_leak=_T_LEAK * f,
        sigma_a=0.004 * acc,
        # The disturbance's correlation time is floored at 1.5 frames so that it stays
        # smooth at 30 Hz when time is compressed.
        rho_a=float(np.exp(-DT / max(0.08 * f, 0.05))),
        w_max=(0.25 + 0.35 * um) * c * tf,
        sigma_alpha=0.03 * acc,
        tau_g=(0.30 - 0.15 * um) * f,
        s_g=0.01 + 0.05 * (1 - um),
        p_replay=1.0 - goal_directedness(u),
        h_wrong=0.002 * (1 - u) ** 2 * tf,
        p_detour=0.2 * (1 - u),
        wrong_dist=0.02 * c,
        tol=0.005 * c,
        v_tol=0.02 * c * tf,
        via_tol=0.008 * c,
        cap=round(400 * f),
        # Master-arm noise: a critically damped second-order process driven by smooth (OU)
        # forcing, a millimetre or two, so master accelerations stay small.
        omega_m=2.0 * tf,
        sigma_q=(0.004 + 0.006 * (1 - u)) * acc,
        rho_q=float(np.exp(-DT / (0.3 * f))),
        rho_eta=float(np.exp(-DT / (0.5 * f))),
        s_eta=0.03 * c * tf,
    )


class _Sim:
    """The state of ``B`` trials of one task simulated together, frame by frame.

    ``step`` records frame t (the state before the update), integrates exactly the physics
    of the module docstring and advances each trial's phase: 0 lead-in, 1..n goal
    ``phase - 1``, n + 1 lead-out, n + 2 done.
    """

    def __init__(self, plan: _TaskPlan, draws: _Draws, ctl: _Controller, t_cap: int) -> None:
        self.plan, self.draws, self.ctl = plan, draws, ctl
        b_n, n = len(draws.u), plan.goals.shape[0]
        self.b_n, self.n = b_n, n
        self.p = draws.p0.copy()
        self.v = np.zeros((b_n, 2, 3))
        self.v_hat = np.zeros((b_n, 2, 3))
        self.w_hat = np.zeros((b_n, 2, 3))
        self.servo: tuple[np.ndarray, np.ndarray] = (self.v, self.v)
        self.d = np.zeros((b_n, 2, 3))
        self.r_s = _NOMINAL_ROT[None] @ _expm_so3(draws.r0)
        self.w = np.zeros((b_n, 2, 3))
        self.d_w = np.zeros((b_n, 2, 3))
        self.grip = np.full((b_n, 2), 0.5)
        self.n_m = np.zeros((b_n, 2, 3))
        self.u_m = np.zeros((b_n, 2, 3))
        self.q_m = np.zeros((b_n, 2, 3))
        self.r_m = _MTM_ROT_OFFSET[None] @ self.r_s
        self.eta = np.zeros((b_n, 2, 3))
        self.grip_m_noise = np.zeros((b_n, 2))
        self.phase = np.zeros(b_n, dtype=np.int64)
        self.phase_t = np.zeros(b_n, dtype=np.int64)
        self.dwell_left = np.full(b_n, -1)
        self.event = np.zeros(b_n, dtype=np.int64)  # 0 none, 1 wrong-direction move
        self.event_left = np.zeros(b_n, dtype=np.int64)
        self.event_target = np.zeros((b_n, 2, 3))
        self.pool_i = np.zeros(b_n, dtype=np.int64)
        self.via_on = np.zeros(b_n, dtype=bool)
        self.via_point = np.zeros((b_n, 2, 3))
        self.length = np.zeros(b_n, dtype=np.int64)
        self.hold = draws.p0.copy()
        self.hold_rot = self.r_s.copy()
        # Each trial's own servo accelerations so far (linear and angular), for replays.
        self.history = np.zeros((b_n, t_cap + 1, 2, 2, 3))
        self.rows: list[np.ndarray] = []
        self.labels: list[np.ndarray] = []
        self.t = 0

    @property
    def active(self) -> np.ndarray:
        return self.phase <= self.n + 1

    def _goals(self) -> tuple[np.ndarray, ...]:
        """This frame's goal index ``k``, goal position, orientation, grip and target."""
        plan, phase = self.plan, self.phase
        k = np.clip(phase - 1, 0, self.n - 1)
        lead = phase == 0
        goal_p = np.where(lead[:, None, None], self.hold, plan.goals[k])
        goal_r = np.where(lead[:, None, None, None], self.hold_rot, plan.rot_goals[k])
        goal_g = np.where(lead[:, None], 0.5, plan.grip_goals[k])
        target = np.where(self.via_on[:, None, None], self.via_point, goal_p)
        target = np.where((self.event > 0)[:, None, None], self.event_target, target)
        return k, goal_p, goal_r, goal_g, target

    def _accelerations(
        self, target: np.ndarray, goal_r: np.ndarray, unif: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """The servo's accelerations toward ``target`` and ``goal_r``, or, on replay frames,
        the trial's own servo accelerations of a random earlier frame."""
        ctl = self.ctl
        v_des = _clip_norm(ctl.omega_n * (target - self.p), np.full((self.b_n, 2), ctl.v_max))
        # Signal-dependent motor noise: large while moving fast, small while holding still.
        gain = 0.25 + 0.75 * np.linalg.norm(v_des, axis=-1) / ctl.v_max
        # The servo acts on the velocity the operator believes it has (v_hat, w_hat): it
        # integrates the servo's own commands and learns of a replay's effect slowly.
        a = (v_des - self.v_hat) / ctl.tau_v + gain[..., None] * self.d
        e_rot = _logm_so3(goal_r @ np.swapaxes(self.r_s, -1, -2))  # world frame, as w
        w_des = _clip_norm(ctl.omega_n * e_rot, np.full((self.b_n, 2), ctl.w_max))
        alpha = (w_des - self.w_hat) / ctl.tau_v + self.d_w
        self.servo = (a, alpha)
        ar, t = np.arange(self.b_n), self.t
        self.history[:, t, 0], self.history[:, t, 1] = a, alpha
        replay = (t >= _MIN_HISTORY) & (unif[:, 1] < ctl.p_replay)
        if replay.any():
            past = np.minimum((unif[:, 2] * t).astype(np.int64), t - 1)
            old = self.history[ar, past]
            a = np.where(replay[:, None, None], old[:, 0], a)
            alpha = np.where(replay[:, None, None], old[:, 1], alpha)
        return a, alpha

    def _w_master(self) -> np.ndarray:
        """The master arms' angular velocity ``[b, 2, 3]``: their orientation is the
        slave's behind a fixed rotation, ``r_m = O r_s``, which in the base frame turns at
        ``O w`` (``d(O r_s) = O [w]x r_s = [O w]x O r_s``), plus their own noise."""
        return np.einsum("aij,baj->bai", _MTM_ROT_OFFSET, self.w) + self.eta

    def _record(self, in_goal: np.ndarray, k: np.ndarray) -> None:
        """Frame t's kinematics row (all 76 columns) and gesture label."""
        b_n = self.b_n
        p_m = _MTM_CENTRE + MOTION_SCALE * (self.p - _PSM_CENTRE) + self.n_m
        v_m = MOTION_SCALE * self.v + self.u_m
        w_m = self._w_master()
        grip_m = 0.15 + 0.7 * self.grip + self.grip_m_noise
        row = np.empty((b_n, N_COLUMNS))
        for arm, (mtm, psm) in enumerate((("MTML", "PSML"), ("MTMR", "PSMR"))):
            for name, pos, rot, vel, ang, g in (
                (mtm, p_m, self.r_m, v_m, w_m, grip_m),
                (psm, self.p, self.r_s, self.v, self.w, self.grip),
            ):
                base = MANIPULATORS.index(name) * 19
                row[:, base : base + 3] = pos[:, arm]
                row[:, base + 3 : base + 12] = rot[:, arm].reshape(b_n, 9)
                row[:, base + 12 : base + 15] = vel[:, arm]
                row[:, base + 15 : base + 18] = ang[:, arm]
                row[:, base + 18] = g[:, arm]
        self.rows.append(row)
        self.labels.append(np.where(in_goal, self.plan.labels[k], 0))
        self.length += self.active

    def _integrate(self, a: np.ndarray, alpha: np.ndarray, goal_g: np.ndarray, noise: np.ndarray):
        """One frame of the physics, then the noise processes."""
        ctl, b_n = self.ctl, self.b_n
        xi = {
            "a": noise[:, 0:6].reshape(b_n, 2, 3),
            "w": noise[:, 6:12].reshape(b_n, 2, 3),
            "g": noise[:, 12:14],
            "m": noise[:, 14:20].reshape(b_n, 2, 3),
            "eta": noise[:, 20:26].reshape(b_n, 2, 3),
            "gm": noise[:, 26:28],
        }
        b_m = -(ctl.omega_m**2) * self.n_m - 2 * ctl.omega_m * self.u_m + self.q_m
        w_m = self._w_master()
        self.p = self.p + self.v * DT + 0.5 * a * DT**2
        self.v = self.v + a * DT
        self.r_s = _expm_so3(self.w * DT) @ self.r_s
        self.w = self.w + alpha * DT
        # The believed velocities follow the servo's commands and leak toward the true ones
        # over ctl.t_leak: a replay's disturbance is corrected gently, over many frames, so
        # the corrections do not change the acceleration marginal.
        leak = DT / ctl.t_leak
        a_servo, alpha_servo = self.servo
        self.v_hat = self.v_hat + a_servo * DT + leak * (self.v - self.v_hat)
        self.w_hat = self.w_hat + alpha_servo * DT + leak * (self.w - self.w_hat)
        self.n_m = self.n_m + self.u_m * DT + 0.5 * b_m * DT**2
        self.u_m = self.u_m + b_m * DT
        self.r_m = _expm_so3(w_m * DT) @ self.r_m
        if self.t % 16 == 15:
            self.r_s = _orthonormalise(self.r_s)
            self.r_m = _orthonormalise(self.r_m)
        rho_a, rho_q, rho_eta = ctl.rho_a, ctl.rho_q, ctl.rho_eta
        self.d = rho_a * self.d + np.sqrt(1 - rho_a**2) * ctl.sigma_a * xi["a"]
        self.d_w = rho_a * self.d_w + np.sqrt(1 - rho_a**2) * ctl.sigma_alpha * xi["w"]
        self.q_m = rho_q * self.q_m + np.sqrt(1 - rho_q**2) * ctl.sigma_q[:, None, None] * xi["m"]
        self.eta = rho_eta * self.eta + np.sqrt(1 - rho_eta**2) * ctl.s_eta * xi["eta"]
        kg = DT / ctl.tau_g
        grip = self.grip + kg * (goal_g - self.grip) + ctl.s_g * np.sqrt(2 * kg) * xi["g"]
        self.grip = np.clip(grip, *_GRIP_RANGE)
        self.grip_m_noise = 0.9 * self.grip_m_noise + 0.01 * np.sqrt(1 - 0.81) * xi["gm"]

    def _advance(self, in_goal: np.ndarray, k: np.ndarray, goal_p: np.ndarray, unif: np.ndarray):
        """Events, goals reached, dwelling and phase changes, after the step."""
        ctl, dr, n, ar = self.ctl, self.draws, self.n, np.arange(self.b_n)
        self.phase_t += 1
        dist = np.linalg.norm(self.p - goal_p, axis=-1).max(axis=-1)
        speed = np.linalg.norm(self.v, axis=-1).max(axis=-1)
        near_via = np.linalg.norm(self.p - self.via_point, axis=-1).max(axis=-1) < ctl.via_tol
        self.via_on &= ~near_via
        # Running events count down; new ones start only while approaching a goal.
        self.event_left = np.where(self.event > 0, self.event_left - 1, self.event_left)
        self.event = np.where(self.event_left <= 0, 0, self.event)
        free = in_goal & (self.event == 0) & (self.dwell_left < 0)
        start_wrong = free & (unif[:, 0] < ctl.h_wrong)
        if start_wrong.any():
            pi = np.minimum(self.pool_i, dr.wrong_len.shape[1] - 1)
            away = _unit(_unit(self.p - goal_p) + 0.7 * dr.wrong_dir[ar, pi])
            target = self.p + ctl.wrong_dist * away
            self.event_target = np.where(start_wrong[:, None, None], target, self.event_target)
            self.event = np.where(start_wrong, 1, self.event)
            self.event_left = np.where(start_wrong, dr.wrong_len[ar, pi], self.event_left)
            self.pool_i += start_wrong
        reached = free & ~self.via_on & (dist < ctl.tol) & (speed < ctl.v_tol)
        self.dwell_left = np.where(reached, dr.dwell[ar, k], self.dwell_left)
        dwelling = in_goal & (self.dwell_left >= 0)
        self.dwell_left = np.where(dwelling, self.dwell_left - 1, self.dwell_left)
        phase, phase_t = self.phase, self.phase_t
        advance = (phase == 0) & (phase_t >= dr.lead_in)
        advance |= in_goal & ((dwelling & (self.dwell_left < 0)) | (phase_t >= ctl.cap))
        advance |= (phase == n + 1) & (phase_t >= dr.lead_out)
        if advance.any():
            nxt = np.clip(phase, 0, n - 1)  # index of the next goal, if any
            to_goal = advance & (phase < n)
            self.via_on = np.where(
                to_goal, dr.detour_u[ar, nxt] < ctl.p_detour, self.via_on & ~advance
            )
            mid = 0.5 * (self.p + self.plan.goals[nxt])
            via = mid + dr.detour_vec[ar, nxt]
            self.via_point = np.where(to_goal[:, None, None], via, self.via_point)
            self.event = np.where(advance, 0, self.event)
            self.dwell_left = np.where(advance, -1, self.dwell_left)
            self.phase = phase + advance
            self.phase_t = np.where(advance, 0, phase_t)

    def step(self) -> None:
        """Simulate frame t of every trial (finished trials run on, unrecorded)."""
        noise = np.empty((self.b_n, _NOISE_DIMS))
        unif = np.empty((self.b_n, _UNIFORMS))
        for b, stream in enumerate(self.draws.streams):
            noise[b], unif[b] = stream.chunk(self.t)
        in_goal = (self.phase >= 1) & (self.phase <= self.n)
        k, goal_p, goal_r, goal_g, target = self._goals()
        a, alpha = self._accelerations(target, goal_r, unif)
        self._record(in_goal, k)
        self._integrate(a, alpha, goal_g, noise)
        self.t += 1
        self._advance(in_goal, k, goal_p, unif)


def _simulate_task(task: str, keys: list[tuple[str, int]], scale: float, seed: int) -> list[Trial]:
    """Simulate all (subject, trial) ``keys`` of one task together, vectorised over trials."""
    plan = _task_plan(task, scale)
    draws = _draw_trials(task, keys, plan, seed)
    ctl = _controller(draws.u, plan.f)
    n = plan.goals.shape[0]
    t_cap = int(draws.lead_in.max() + draws.lead_out.max() + n * (ctl.cap + 2) + 10)
    sim = _Sim(plan, draws, ctl, t_cap)
    while sim.active.any():
        if sim.t > t_cap:  # pragma: no cover - the per-goal cap makes this unreachable
            raise RuntimeError("synthetic trial did not terminate")
        sim.step()
    kin_all, lab_all = np.stack(sim.rows), np.stack(sim.labels)
    out = []
    for b, (subject, number) in enumerate(keys):
        total, items = draws.grs[b]
        out.append(
            Trial(
                name=f"{task}_{subject}{number:03d}",
                task=task,
                subject=subject,
                trial=number,
                skill=SKILL_BY_SUBJECT.get(subject, "N"),
                grs=float(total),
                grs_items=items,
                kinematics=kin_all[: sim.length[b], b].copy(),
                gestures=lab_all[: sim.length[b], b].copy(),
            )
        )
    return out


def make_synthetic_jigsaws(
    scale: float = 1.0,
    seed: int = 0,
    tasks: str | Iterable[str] = TASKS,
    subjects: Sequence[str] = SUBJECTS,
    trials: Sequence[int] = TRIALS,
) -> list[Trial]:
    """Synthetic trials, ordered by task, subject and trial number.

    ``scale`` multiplies the trial length (1 -> about 1 000-4 000 frames, 0.05 -> about
    50-200); ``seed`` makes it reproducible; ``subjects`` are letters (skill from
    ``SKILL_BY_SUBJECT``, novice for others) and ``trials`` numbers 1..999. Each trial's
    kinematics is ``float64 [T, 76]`` at 30 Hz in the JIGSAWS column layout.
    """
    task_list = (tasks,) if isinstance(tasks, str) else tuple(tasks)
    for task in task_list:
        if task not in TASKS:
            raise ValueError(f"task: expected one of {TASKS}, got {task!r}")
    for s in subjects:
        if not (isinstance(s, str) and len(s) == 1 and s.isupper()):
            raise ValueError(f"subject: expected one capital letter, got {s!r}")
    for number in trials:
        if not 1 <= int(number) <= 999:
            raise ValueError(f"trial: expected a number in 1..999, got {number!r}")
    seed = int(seed)
    if seed < 0:
        raise ValueError(f"seed: expected a non-negative integer, got {seed}")
    _scale_plan(TASKS[0], scale)  # validates scale before any work
    keys = [(s, int(number)) for s in subjects for number in trials]
    out: list[Trial] = []
    for task in task_list:
        if keys:
            out.extend(_simulate_task(task, keys, scale, seed))
    return out


SYNTHETIC_MARK = "vrirl-synthetic.json"
"""The file ``write_synthetic_jigsaws`` leaves in a root it wrote: a later write may
replace that data (and no real release holds it)."""


def synthetic_mark(root: str | Path) -> dict[str, Any] | None:
    """What ``write_synthetic_jigsaws`` recorded of the data in ``root`` (``synthetic``,
    ``scale``, ``seed``), or None where it wrote none there (real data, or a mark that is
    not its own)."""
    path = Path(root) / SYNTHETIC_MARK
    try:
        mark = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if not (isinstance(mark, dict) and mark.get("synthetic") is True):
        return None
    return {k: mark[k] for k in ("synthetic", "scale", "seed") if k in mark}


def write_synthetic_jigsaws(
    root: str | Path,
    scale: float = 1.0,
    seed: int = 0,
    tasks: str | Iterable[str] = TASKS,
    subjects: Sequence[str] = SUBJECTS,
    experimental_setup: bool = True,
) -> JigsawsDataset:
    """Generate synthetic trials, write them under ``root`` in the JIGSAWS layout, read back.

    Returns the dataset loaded strictly from the written files (so values carry the file's
    nine significant digits). See ``make_synthetic_jigsaws`` for the arguments.

    The synthetic trials bear the release's names (``Suturing_B001``, ...), so writing them
    over a real release would replace it: a ``root`` that holds a task folder is refused
    (``ValueError``) unless synthetic data were written there (``SYNTHETIC_MARK``, written
    first).
    """
    root = Path(root)
    held = [t for t in TASKS if (root / t).exists()]
    if held and not (root / SYNTHETIC_MARK).is_file():
        raise ValueError(
            f"{root}: holds {held[0]}/, which is not synthetic data written here (no "
            f"{SYNTHETIC_MARK}): the synthetic trials would replace its files; write them "
            "to a new or empty folder"
        )
    trials = make_synthetic_jigsaws(scale=scale, seed=seed, tasks=tasks, subjects=subjects)
    root.mkdir(parents=True, exist_ok=True)
    (root / SYNTHETIC_MARK).write_text(
        json.dumps({"synthetic": True, "scale": float(scale), "seed": int(seed)}) + "\n",
        encoding="utf-8",
    )
    write_jigsaws(root, trials, experimental_setup=experimental_setup)
    written = tuple(dict.fromkeys(t.task for t in trials))
    return load_jigsaws(root, tasks=written, strict=True)
