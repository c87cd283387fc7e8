"""Leave-one-user-out skill accuracy where the labels say nothing of the motion: chance.

Matched user-out scores a held-out expert by one expert model (the other expert's) and
anyone else by the mean of two, so how many models score a row follows its own label.
This checks that the classifier draws no accuracy from that count. The synthetic trials
(``make_synthetic_jigsaws``, Suturing, scale 0.2) keep their motion, whose proficiency
is a per-user style, and each seed relabels the users by a random permutation of the
real cohort's levels (two experts, two intermediates, four novices), so a label is
unrelated to the motion. A protocol that leaks, or a count that signals, lifts the
macro accuracy above chance (1/3); one without either stays around it. The first row,
the trials' own labels, is the control: there the motion does say the level.

    python benchmarks/jigsaws_null_labels.py                  # seeds 0-7, both scorers
    python benchmarks/jigsaws_null_labels.py --seeds 0 1 --epochs 2
    python benchmarks/jigsaws_null_labels.py --out benchmarks/results/jigsaws_null_labels.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np
import torch

import vrirl.experiments.jigsaws as jig
from vrirl.datasets.synthetic import make_synthetic_jigsaws
from vrirl.surgical import SurgicalConfig

PRESET = {"n_actions": 16, "epochs": 4, "hidden": (16, 16), "batch_size": 64, "lr": 1e-2}
LEVELS = ("E", "E", "I", "I", "N", "N", "N", "N")  # D, E; C, F; B, G, H, I in JIGSAWS


def relabelled(trials: list, seed: int) -> tuple[list, dict[str, str]]:
    """The trials with each user's skill replaced by a random permutation of ``LEVELS``."""
    users = sorted({t.subject for t in trials})
    levels = np.random.default_rng(seed).permutation(LEVELS[: len(users)])
    skill = dict(zip(users, (str(v) for v in levels), strict=True))
    return [dataclasses.replace(t, skill=skill[t.subject]) for t in trials], skill


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, nargs="+", default=list(range(8)))
    p.add_argument("--epochs", type=int, default=PRESET["epochs"])
    p.add_argument("--out", type=Path, default=None, help="also write the results as JSON")
    args = p.parse_args()
    torch.set_num_threads(1)
    trials = make_synthetic_jigsaws(scale=0.2, seed=0, tasks="Suturing")
    surgical = SurgicalConfig(**{**PRESET, "epochs": args.epochs}, device="cpu")
    rows = []
    print("| seed | experts | scorer | user-out micro | user-out macro | CPU s |")
    print("|---:|---|---|---:|---:|---:|")
    own = {t.subject: t.skill for t in trials}
    for seed in [None, *args.seeds]:
        labelled, skill = (trials, own) if seed is None else relabelled(trials, seed)
        experts = "".join(u for u, s in skill.items() if s == "E")
        for scorer in jig.USER_OUT_SCORERS:
            cfg = jig.JigsawsConfig(surgical=surgical, schemes=("UserOut",), user_out=scorer)
            t0 = time.process_time()
            c = jig.run_task("Suturing", labelled, cfg).metrics["classification"]["UserOut"]
            row = {
                "seed": seed,
                "skill": skill,
                "user_out": scorer,
                "micro": c["micro_accuracy"],
                "macro": c["macro_accuracy"],
                "confusion": c["confusion"],
                "cpu_seconds": time.process_time() - t0,
            }
            rows.append(row)
            name = "own labels" if seed is None else seed
            print(
                f"| {name} | {experts} | {scorer} | {row['micro']:.3f} | {row['macro']:.3f} "
                f"| {row['cpu_seconds']:.0f} |",
                flush=True,
            )
    for scorer in jig.USER_OUT_SCORERS:
        macro = [r["macro"] for r in rows if r["user_out"] == scorer and r["seed"] is not None]
        print(f"{scorer}: mean macro {np.mean(macro):.3f} over {len(macro)} seeds (chance 0.333)")
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"preset": PRESET, "rows": rows}, indent=1) + "\n")


if __name__ == "__main__":
    main()
