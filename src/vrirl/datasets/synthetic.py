"""Synthetic JIGSAWS: trials in the real layout, generated from a known reward.

Each task has a fixed sequence of goals, one target point per slave arm (PSML, PSMR) per goal
(``synthetic_goals``). A trial pursues the goals in order and gets one gesture segment per goal,
so the goal a frame pursues is the ordinal of its gesture segment (``goal_index``). The reward
is known in closed form:

    r_t = - sum over arms of || p_t(arm) - g_{k_t}(arm) ||      (metres; higher is better)

with ``p_t`` the PSM position and ``k_t = goal_index(gestures)[t]`` (``synthetic_reward``).

How a trial moves. A per-trial proficiency ``u`` in (0, 1) (subject level, learning over
trials, noise) sets the controller and, with noise, the GRS. Each arm is a velocity servo
toward the current target: ``v_des = clip(omega_n (target - p), v_max)``,
``a = (v_des - v) / tau_v + g d`` with ``d`` an Ornstein-Uhlenbeck disturbance whose gain ``g``
grows with the commanded speed (motor noise is signal dependent, so holding still is steady).
Experts have a higher ``v_max`` and gain, a quicker servo and small ``d``; novices are slower,
noisier, and at random moments move the wrong way or hesitate (hold still); detours through a
via point are most frequent for low ``u``. A goal is reached when both arms are within
tolerance and nearly at rest; the arm dwells a few frames (grasp) and moves on. Orientation
follows the same kind of servo toward a per-goal orientation and the gripper a per-goal
open/closed angle.

Velocities in the file are the integrator's own, which is exactly the physics a downstream
model assumes, per frame (``dt = 1/30`` s): ``p' = p + v dt + a dt^2 / 2``, ``v' = v + a dt``,
``w' = w + alpha dt``, ``R' = R exp([w]x dt)`` (body-frame ``w``, Rodrigues' formula, with an
SVD re-orthonormalisation every few frames that moves R by ~1e-15). So
``(p[t+1] - p[t]) / dt = (v[t] + v[t+1]) / 2`` holds to rounding. Master arms (MTM) are the
slave motion times ``MOTION_SCALE`` (the console's 3:1 scaling) about a fixed centre plus
smooth noise integrated the same way, so their velocities are consistent too; their
orientation follows the slave's angular velocity plus small noise.

Magnitudes: PSM workspace a few cm (goals within about +-3 cm of each arm's centre), speeds
about 0.01 m/s (peaks ~0.03 m/s), gripper 0 (closed) to ~1.2 rad. At ``scale = 1`` trials run
about 750-1 400 frames for experts and 1 400-4 000 for novices (a slow novice goal gives up
after 400 frames, so the longest novice trials reach ~5 000). ``scale`` multiplies the trial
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

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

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
    "goal_index",
    "make_synthetic_jigsaws",
    "synthetic_goals",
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
_GOAL_HALF_BOX = np.array([0.030, 0.025, 0.012])  # goals lie within centre +- this
_GOAL_STEP = (0.015, 0.050)  # distance between consecutive goals of one arm
_ROT_GOAL_MAX = 0.4  # rad, orientation goals within this of the nominal orientation
_GRIP_OPEN, _GRIP_CLOSED = 0.75, 0.10  # rad
_GRIP_RANGE = (-0.05, 1.25)
_GOAL_SEED = 917_403  # goals are a property of the task, not of the generator seed

_PSM_COLS = {m: columns(m) for m in ("PSML", "PSMR")}


def _scale_plan(task: str, scale: float) -> tuple[int, float]:
    """Number of goals and the time factor ``f`` for a task at ``scale``."""
    if not (np.isfinite(scale) and scale > 0):
        raise ValueError(f"scale: expected a positive number, got {scale!r}")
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
    prev = _PSM_CENTRE.copy()
    for k in range(n):
        for arm in range(2):
            # Rejection keeps consecutive goals a plausible reach apart, inside the box.
            while True:
                g = _PSM_CENTRE[arm] + rng.uniform(-_GOAL_HALF_BOX, _GOAL_HALF_BOX)
                if _GOAL_STEP[0] <= np.linalg.norm(g - prev[arm]) <= _GOAL_STEP[1]:
                    break
            goals[k, arm] = g
            prev[arm] = g
            rot_vec[k, arm] = _unit(rng.standard_normal(3)) * rng.uniform(0.0, _ROT_GOAL_MAX)
            grip[k, arm] = _GRIP_CLOSED if rng.uniform() < 0.5 else _GRIP_OPEN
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
    learning = {"E": 0.0, "I": 0.015, "N": 0.035}[skill]
    # A subject's offset is shared by all their trials and tasks.
    subject_rng = np.random.default_rng([seed, 1_000 + ord(subject)])
    offset = 0.05 * subject_rng.standard_normal()
    difficulty = {"Knot_Tying": 0.0, "Needle_Passing": -0.03, "Suturing": -0.02}[task]
    u = base + offset + learning * (trial - 1) + difficulty + 0.04 * rng.standard_normal()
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


class _TrialStream:
    """A trial's own random numbers: fixed pre-draws, then noise in fixed-size chunks."""

    def __init__(self, rng: np.random.Generator, n_goals: int) -> None:
        self.rng = rng
        self.pool_size = 4 * n_goals + 16
        self.buf = np.empty((0, _NOISE_DIMS))
        self.ubuf = np.empty((0, 2))
        self.offset = 0

    def chunk(self, t: int) -> tuple[np.ndarray, np.ndarray]:
        i = t - self.offset
        if i >= self.buf.shape[0]:
            self.offset += self.buf.shape[0]
            self.buf = self.rng.standard_normal((_CHUNK, _NOISE_DIMS))
            self.ubuf = self.rng.uniform(size=(_CHUNK, 2))
            i = t - self.offset
        return self.buf[i], self.ubuf[i]


def _simulate_task(task: str, keys: list[tuple[str, int]], scale: float, seed: int) -> list[Trial]:
    """Simulate all (subject, trial) ``keys`` of one task together, vectorised over trials."""
    plan = _task_plan(task, scale)
    n, f = plan.goals.shape[0], plan.f
    c = np.sqrt(f)
    b_n = len(keys)
    t_idx = TASKS.index(task)

    # Per-trial draws, in a fixed order so each trial's stream is its own.
    u = np.empty(b_n)
    grs: list[tuple[int, tuple[int, ...]]] = []
    lead_in = np.empty(b_n, dtype=np.int64)
    lead_out = np.empty(b_n, dtype=np.int64)
    p0 = np.empty((b_n, 2, 3))
    r0 = np.empty((b_n, 2, 3))
    dwell = np.empty((b_n, n), dtype=np.int64)
    detour_u = np.empty((b_n, n))
    detour_vec = np.empty((b_n, n, 2, 3))
    streams = []
    pools = []
    for b, (subject, number) in enumerate(keys):
        rng = np.random.default_rng([seed, t_idx, ord(subject), number])
        u[b] = _proficiency(seed, task, subject, number, rng)
        grs.append(_grs(u[b], rng))
        lead_in[b] = max(3, round(f * rng.uniform(8, 25)))
        lead_out[b] = max(3, round(f * rng.uniform(8, 25)))
        p0[b] = _PSM_CENTRE + c * rng.uniform(-0.005, 0.005, size=(2, 3))
        r0[b] = c * rng.uniform(-0.1, 0.1, size=(2, 3))
        dwell[b] = np.maximum(2, np.round(f * (rng.uniform(8, 20, n) + 15 * (1 - u[b]))))
        detour_u[b] = rng.uniform(size=n)
        detour_vec[b] = (
            c * rng.uniform(0.010, 0.020, (n, 2, 1)) * _unit(rng.standard_normal((n, 2, 3)))
        )
        stream = _TrialStream(rng, n)
        m = stream.pool_size
        pools.append(
            {
                "wrong_len": np.maximum(2, np.round(f * rng.uniform(10, 30, m))).astype(int),
                "wrong_dir": rng.standard_normal((m, 2, 3)),
                "hes_len": np.maximum(2, np.round(f * rng.uniform(20, 90, m))).astype(int),
            }
        )
        streams.append(stream)

    # Controller parameters from proficiency, at full scale, then time/space scaled by f.
    tf = 1.0 / f  # rates and gains
    acc = c / f**2  # accelerations (length / time^2)
    v_max = (0.005 + 0.020 * u) * c * tf
    omega_n = (1.6 + 1.0 * u) * tf
    tau_v = (0.30 - 0.10 * u) * f
    # The disturbance's correlation time is floored at 1.5 frames so that it stays smooth at
    # 30 Hz when time is compressed.
    sigma_a = (0.003 + 0.08 * (1 - u) ** 2) * acc
    rho_a = np.exp(-DT / max(0.08 * f, 0.05))
    h_wrong = 0.006 * (1 - u) ** 2 * tf
    h_hes = 0.006 * (1 - u) ** 2 * tf
    p_detour = 0.6 * (1 - u)
    w_max = (0.25 + 0.35 * u) * c * tf
    sigma_alpha = (0.03 + 0.25 * (1 - u) ** 2) * acc
    tau_g = (0.30 - 0.15 * u) * f
    s_g = 0.01 + 0.05 * (1 - u)
    wrong_dist = 0.02 * c
    tol, v_tol, via_tol = 0.005 * c, 0.02 * c * tf, 0.008 * c
    cap = round(400 * f)
    # Master-arm noise: a critically damped second-order process driven by smooth (OU)
    # forcing, a millimetre or two, so master accelerations stay small.
    omega_m = 2.0 * tf
    sigma_q = (0.004 + 0.006 * (1 - u)) * acc
    rho_q = np.exp(-DT / (0.3 * f))
    rho_eta = np.exp(-DT / (0.5 * f))
    s_eta = 0.03 * c * tf

    # State.
    p = p0.copy()
    v = np.zeros((b_n, 2, 3))
    d = np.zeros((b_n, 2, 3))
    r_s = _NOMINAL_ROT[None] @ _expm_so3(r0)
    w = np.zeros((b_n, 2, 3))
    d_w = np.zeros((b_n, 2, 3))
    grip = np.full((b_n, 2), 0.5)
    n_m = np.zeros((b_n, 2, 3))
    u_m = np.zeros((b_n, 2, 3))
    q_m = np.zeros((b_n, 2, 3))
    r_m = _MTM_ROT_OFFSET[None] @ r_s
    eta = np.zeros((b_n, 2, 3))
    grip_m_noise = np.zeros((b_n, 2))

    phase = np.zeros(b_n, dtype=np.int64)  # 0 lead-in, 1..n goal k = phase-1, n+1 lead-out
    phase_t = np.zeros(b_n, dtype=np.int64)
    dwell_left = np.full(b_n, -1)
    event = np.zeros(b_n, dtype=np.int64)  # 0 none, 1 wrong-direction move, 2 hesitation
    event_left = np.zeros(b_n, dtype=np.int64)
    event_target = np.zeros((b_n, 2, 3))
    pool_i = np.zeros(b_n, dtype=np.int64)
    via_on = np.zeros(b_n, dtype=bool)
    via_point = np.zeros((b_n, 2, 3))
    length = np.zeros(b_n, dtype=np.int64)
    hold = p0.copy()
    hold_rot = r_s.copy()

    rows: list[np.ndarray] = []
    labels: list[np.ndarray] = []
    t = 0
    t_cap = int(lead_in.max() + lead_out.max() + n * (cap + 2) + 10)
    ar = np.arange(b_n)
    while True:
        active = phase <= n + 1
        if not active.any():
            break
        if t > t_cap:  # pragma: no cover - the per-goal cap makes this unreachable
            raise RuntimeError("synthetic trial did not terminate")
        noise = np.empty((b_n, _NOISE_DIMS))
        unif = np.empty((b_n, 2))
        for b in range(b_n):
            noise[b], unif[b] = streams[b].chunk(t)
        xi_a = noise[:, 0:6].reshape(b_n, 2, 3)
        xi_w = noise[:, 6:12].reshape(b_n, 2, 3)
        xi_g = noise[:, 12:14]
        xi_m = noise[:, 14:20].reshape(b_n, 2, 3)
        xi_eta = noise[:, 20:26].reshape(b_n, 2, 3)
        xi_gm = noise[:, 26:28]

        in_goal = (phase >= 1) & (phase <= n)
        k = np.clip(phase - 1, 0, n - 1)
        goal_p = np.where((phase == 0)[:, None, None], hold, plan.goals[k])
        goal_r = np.where((phase == 0)[:, None, None, None], hold_rot, plan.rot_goals[k])
        goal_g = np.where((phase == 0)[:, None], 0.5, plan.grip_goals[k])
        target = np.where(via_on[:, None, None], via_point, goal_p)
        target = np.where((event > 0)[:, None, None], event_target, target)

        # Accelerations for this frame.
        v_des = _clip_norm(omega_n[:, None, None] * (target - p), v_max[:, None])
        # Signal-dependent motor noise: large while moving fast, small while holding still.
        gain = 0.25 + 0.75 * np.linalg.norm(v_des, axis=-1) / v_max[:, None]
        a = (v_des - v) / tau_v[:, None, None] + gain[..., None] * d
        e_rot = _logm_so3(np.swapaxes(r_s, -1, -2) @ goal_r)
        w_des = _clip_norm(omega_n[:, None, None] * e_rot, w_max[:, None])
        alpha = (w_des - w) / tau_v[:, None, None] + d_w
        b_m = -(omega_m**2) * n_m - 2 * omega_m * u_m + q_m

        # Record frame t (state before the update) for the trials still running.
        p_m = _MTM_CENTRE + MOTION_SCALE * (p - _PSM_CENTRE) + n_m
        v_m = MOTION_SCALE * v + u_m
        w_m = w + eta
        grip_m = 0.15 + 0.7 * grip + grip_m_noise
        row = np.empty((b_n, N_COLUMNS))
        for arm, (mtm, psm) in enumerate((("MTML", "PSML"), ("MTMR", "PSMR"))):
            for name, pos, rot, vel, ang, g in (
                (mtm, p_m, r_m, v_m, w_m, grip_m),
                (psm, p, r_s, v, w, grip),
            ):
                base = MANIPULATORS.index(name) * 19
                row[:, base : base + 3] = pos[:, arm]
                row[:, base + 3 : base + 12] = rot[:, arm].reshape(b_n, 9)
                row[:, base + 12 : base + 15] = vel[:, arm]
                row[:, base + 15 : base + 18] = ang[:, arm]
                row[:, base + 18] = g[:, arm]
        rows.append(row)
        labels.append(np.where(in_goal, plan.labels[k], 0))
        length += active

        # Integrate: exactly the physics the module docstring states.
        p = p + v * DT + 0.5 * a * DT**2
        v = v + a * DT
        r_s = r_s @ _expm_so3(w * DT)
        w = w + alpha * DT
        n_m = n_m + u_m * DT + 0.5 * b_m * DT**2
        u_m = u_m + b_m * DT
        r_m = r_m @ _expm_so3(w_m * DT)
        if t % 16 == 15:
            r_s = _orthonormalise(r_s)
            r_m = _orthonormalise(r_m)
        d = rho_a * d + np.sqrt(1 - rho_a**2) * sigma_a[:, None, None] * xi_a
        d_w = rho_a * d_w + np.sqrt(1 - rho_a**2) * sigma_alpha[:, None, None] * xi_w
        q_m = rho_q * q_m + np.sqrt(1 - rho_q**2) * sigma_q[:, None, None] * xi_m
        eta = rho_eta * eta + np.sqrt(1 - rho_eta**2) * s_eta * xi_eta
        kg = DT / tau_g[:, None]
        grip = grip + kg * (goal_g - grip) + s_g[:, None] * np.sqrt(2 * kg) * xi_g
        grip = np.clip(grip, *_GRIP_RANGE)
        grip_m_noise = 0.9 * grip_m_noise + 0.01 * np.sqrt(1 - 0.81) * xi_gm

        # Phase logic, after the step.
        t += 1
        phase_t += 1
        dist = np.linalg.norm(p - goal_p, axis=-1).max(axis=-1)
        speed = np.linalg.norm(v, axis=-1).max(axis=-1)
        via_on &= ~(np.linalg.norm(p - via_point, axis=-1).max(axis=-1) < via_tol)
        # Running events count down; new ones start only while approaching a goal.
        event_left = np.where(event > 0, event_left - 1, event_left)
        event = np.where(event_left <= 0, 0, event)
        free = in_goal & (event == 0) & (dwell_left < 0)
        pi = np.minimum(pool_i, streams[0].pool_size - 1)
        start_wrong = free & (unif[:, 0] < h_wrong)
        start_hes = free & ~start_wrong & (unif[:, 1] < h_hes)
        if start_wrong.any() or start_hes.any():
            pool_wl = np.array([pools[b]["wrong_len"][pi[b]] for b in range(b_n)])
            pool_wd = np.stack([pools[b]["wrong_dir"][pi[b]] for b in range(b_n)])
            pool_hl = np.array([pools[b]["hes_len"][pi[b]] for b in range(b_n)])
            away = _unit(_unit(p - goal_p) + 0.7 * pool_wd)
            event_target = np.where(start_wrong[:, None, None], p + wrong_dist * away, event_target)
            event_target = np.where(start_hes[:, None, None], p, event_target)
            event = np.where(start_wrong, 1, np.where(start_hes, 2, event))
            event_left = np.where(start_wrong, pool_wl, np.where(start_hes, pool_hl, event_left))
            pool_i += start_wrong | start_hes
        reached = free & ~via_on & (dist < tol) & (speed < v_tol)
        dwell_left = np.where(reached, dwell[ar, k], dwell_left)
        dwelling = in_goal & (dwell_left >= 0)
        dwell_left = np.where(dwelling, dwell_left - 1, dwell_left)
        advance = (phase == 0) & (phase_t >= lead_in)
        advance |= in_goal & ((dwelling & (dwell_left < 0)) | (phase_t >= cap))
        advance |= (phase == n + 1) & (phase_t >= lead_out)
        if advance.any():
            nxt = np.clip(phase, 0, n - 1)  # index of the next goal, if any
            to_goal = advance & (phase < n)
            via_on = np.where(to_goal, detour_u[ar, nxt] < p_detour, via_on & ~advance)
            mid = 0.5 * (p + plan.goals[nxt])
            via_point = np.where(to_goal[:, None, None], mid + detour_vec[ar, nxt], via_point)
            event = np.where(advance, 0, event)
            dwell_left = np.where(advance, -1, dwell_left)
            phase = phase + advance
            phase_t = np.where(advance, 0, phase_t)

    kin_all = np.stack(rows)
    lab_all = np.stack(labels)
    out = []
    for b, (subject, number) in enumerate(keys):
        total, items = grs[b]
        out.append(
            Trial(
                name=f"{task}_{subject}{number:03d}",
                task=task,
                subject=subject,
                trial=number,
                skill=SKILL_BY_SUBJECT.get(subject, "N"),
                grs=float(total),
                grs_items=items,
                kinematics=kin_all[: length[b], b].copy(),
                gestures=lab_all[: length[b], b].copy(),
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
    """
    trials = make_synthetic_jigsaws(scale=scale, seed=seed, tasks=tasks, subjects=subjects)
    write_jigsaws(root, trials, experimental_setup=experimental_setup)
    written = tuple(dict.fromkeys(t.task for t in trials))
    return load_jigsaws(root, tasks=written, strict=True)
