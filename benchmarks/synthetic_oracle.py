"""What the synthetic JIGSAWS data allows: the generating reward's own gain over pi0.

Per task, on ``make_synthetic_jigsaws`` trials (``--scale``, seed 0) and the experts' own
action vocabulary (k-means, ``--n-actions``), an oracle motion model in the reference form

    P(a | x_t) ∝ pi0(a) exp(b Q(x_t, a)),    Q(x_t, a) = r(p_t + (v_t + u_a dt) H),

with ``r`` the generating reward (``synthetic_reward``'s ``-sum_arm ||p - g_k||``, at the
frame's true goal ``k``) read where the action's new velocity leads in ``H`` seconds
(``H = 0``: the position one frame on, ``p + v dt + u_a dt^2 / 2``). ``b`` is fit
leave-one-user-out on the other expert user (``rationality_mle``; Q scaled to unit RMS
spread; the non-experts scored at the b from user E's trials), ``pi0`` is the experts'
action frequencies. Reported: the held-out experts' and the others' NLL gain over ``pi0``
(nats per frame) and the AUC of the per-trial gain,
experts above intermediates: an upper bound on what a VR model with the true goal could
show. Beside it, whether the goal is a function of the state at all: the user-out accuracy
of a 5-nearest-neighbour classifier of the goal index from the 38 state numbers.

    python benchmarks/synthetic_oracle.py                 # scale 0.2, 64 actions (the preset)
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch
from sklearn.neighbors import KNeighborsClassifier
from sklearn.preprocessing import StandardScaler

from vrirl.datasets.jigsaws import TASKS, columns
from vrirl.datasets.synthetic import goal_index, make_synthetic_jigsaws, synthetic_goals
from vrirl.equations import frequency_log_prob, rationality_mle, reference_log_prob
from vrirl.surgical import fit_action_space, trial_accelerations
from vrirl.surgical.state import DT, StateSpec, trial_pairs, trial_states

SPEC = StateSpec()
HORIZONS = (0.0, 0.3, 1.0)  # seconds


def _oracle_q(trial, goals: np.ndarray, accel: np.ndarray, horizon: float) -> np.ndarray:
    """``Q [T-1, A]``: the reward where each action's new velocity leads in ``horizon`` s."""
    arms = ("PSML", "PSMR")
    pos = np.stack([trial.kinematics[:-1, columns(m, ("pos",))] for m in arms], 1)
    vel = np.stack([trial.kinematics[:-1, columns(m, ("vel",))] for m in arms], 1)
    lin = accel.reshape(len(accel), 2, 6)[:, :, :3][None]  # [1, A, 2, 3]
    if horizon == 0.0:
        nxt = pos[:, None] + vel[:, None] * DT + 0.5 * lin * DT**2
    else:
        nxt = pos[:, None] + (vel[:, None] + lin * DT) * horizon
    g = goals[goal_index(trial.gestures)[:-1]][:, None]
    return -np.linalg.norm(nxt - g, axis=-1).sum(-1)


def _task(task: str, scale: float, n_actions: int) -> dict:
    trials = make_synthetic_jigsaws(scale=scale, seed=0, tasks=task)
    experts = [t for t in trials if t.skill == "E"]
    space = fit_action_space([trial_accelerations(t, SPEC) for t in experts], n_actions, 0)
    acts = {t.name: torch.as_tensor(space.assign(trial_pairs(t, SPEC)[1])) for t in trials}
    counts = sum(torch.bincount(acts[t.name], minlength=n_actions) for t in experts)
    log_pi0 = frequency_log_prob(counts.double())
    goals = synthetic_goals(task, scale)
    out: dict = {"goals": int(goals.shape[0]), "oracle": {}}
    for h in HORIZONS:
        q = {t.name: torch.as_tensor(_oracle_q(t, goals, space.accelerations, h)) for t in trials}
        dev = torch.cat([q[t.name] - q[t.name].mean(1, keepdim=True) for t in experts])
        rms = float(dev.pow(2).mean().sqrt())
        gains: dict[str, list[float]] = {"E": [], "I": [], "N": []}
        for held in ("D", "E"):
            train = [t for t in experts if t.subject != held]
            b = rationality_mle(
                torch.cat([q[t.name] / rms for t in train]),
                torch.cat([acts[t.name] for t in train]),
                log_pi0=log_pi0,
            )
            for t in trials:
                if t.subject == held or (t.skill != "E" and held == "D"):
                    a = acts[t.name]
                    lp = reference_log_prob(q[t.name] / rms, b, log_pi0)
                    nll = -float(lp[torch.arange(len(a)), a].mean())
                    gains[t.skill].append(-float(log_pi0[a].mean()) - nll)
        auc = np.mean([(x > y) + 0.5 * (x == y) for x in gains["E"] for y in gains["I"]])
        out["oracle"][f"H={h:g}s"] = {
            "gain": {s: float(np.mean(v)) for s, v in gains.items()},
            "auc_expert_over_intermediate": float(auc),
        }
    acc = []
    for held in ("D", "E"):
        fit = [t for t in experts if t.subject != held]
        test = [t for t in trials if t.subject == held]
        xa = np.concatenate([trial_states(t, SPEC) for t in fit])
        xb = np.concatenate([trial_states(t, SPEC) for t in test])
        ya = np.concatenate([goal_index(t.gestures) for t in fit])
        yb = np.concatenate([goal_index(t.gestures) for t in test])
        scaler = StandardScaler().fit(xa)
        knn = KNeighborsClassifier(5).fit(scaler.transform(xa), ya)
        acc.append(float(np.mean(knn.predict(scaler.transform(xb)) == yb)))
    out["goal_from_state_accuracy"] = acc
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scale", type=float, default=0.2)
    p.add_argument("--n-actions", type=int, default=64)
    p.add_argument("--out", type=Path, default=Path("benchmarks/results/synthetic_oracle.json"))
    args = p.parse_args()
    torch.set_num_threads(1)
    res = {task: _task(task, args.scale, args.n_actions) for task in TASKS}
    for task, r in res.items():
        acc = ", ".join(f"{a:.2f}" for a in r["goal_from_state_accuracy"])
        print(f"{task} ({r['goals']} goals; goal from the state, user-out accuracy {acc})")
        for h, o in r["oracle"].items():
            g = o["gain"]
            print(
                f"  {h:7s} gain over pi0 E {g['E']:+.3f} I {g['I']:+.3f} N {g['N']:+.3f}"
                f"  AUC(E > I) {o['auc_expert_over_intermediate']:.2f}"
            )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(res, indent=1) + "\n")


if __name__ == "__main__":
    main()
