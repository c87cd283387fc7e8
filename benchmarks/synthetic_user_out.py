"""Leave-one-user-out skill accuracy on the synthetic JIGSAWS data, per task, one command.

``run_task`` on ``make_synthetic_jigsaws`` trials (scale 0.2, seed 0) at the ``--synthetic``
preset (64 actions, 8 epochs, hidden (32, 32), batch 64, lr 1e-2), user-out only, one
torch thread. Per task: user-out micro / macro accuracy and the confusion matrix (rows
true N, I, E; columns predicted), the state-free control's macro accuracy, the held-out
experts' NLL gain over ``pi0``, the distinct fits, the fallback rows (the other expert's
rows when an expert user is held out), the macro accuracy of the same rows with the
fallback rows left out of the classifier's training, and the CPU seconds.

    python benchmarks/synthetic_user_out.py                       # the defaults, 3 tasks
    python benchmarks/synthetic_user_out.py --user-out pooled     # one model per fold
    python benchmarks/synthetic_user_out.py --epochs 5 --holdout 0.2 --tasks Suturing
    python benchmarks/synthetic_user_out.py --data-seed 1 --epochs 15   # another cohort
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import torch

import vrirl.experiments.jigsaws as jig
from vrirl.datasets.jigsaws import TASKS
from vrirl.datasets.synthetic import make_synthetic_jigsaws
from vrirl.surgical import SurgicalConfig

PRESET = {"n_actions": 64, "epochs": 8, "hidden": (32, 32), "batch_size": 64, "lr": 1e-2}


def _task(task: str, cfg: jig.JigsawsConfig, data_seed: int = 0) -> dict:
    trials = make_synthetic_jigsaws(scale=0.2, seed=data_seed, tasks=task)
    t0 = time.process_time()
    run = jig.run_task(task, trials, cfg)
    seconds = time.process_time() - t0
    c = run.metrics["classification"]["UserOut"]
    cv = run.cv["UserOut"]
    test = [cv.test[t.name].row for t in trials if t.name in cv.test]
    strict = {g: [r.row for r in rs if not r.fallback] for g, rs in cv.train.items()}
    no_fallback = jig.classify_skill(test, "subject", train_rows=strict)
    return {
        "micro": c["micro_accuracy"],
        "macro": c["macro_accuracy"],
        "confusion": c["confusion"],
        "state_free_macro": c["state_free"]["macro_accuracy"],
        "expert_gain": run.metrics["by_skill_user_out"]["E"]["nll_gain"],
        "nll_user_out": run.metrics["ordering"]["nll_user_out"],
        "user_out_fits": c["fits"],
        "task_fits": run.metrics["fits"],
        "fallback_rows": c["fallback_rows"],
        "macro_without_fallback_rows": no_fallback["macro_accuracy"],
        "cpu_seconds": seconds,
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--user-out", choices=jig.USER_OUT_SCORERS, default="matched")
    p.add_argument("--epochs", type=int, default=PRESET["epochs"])
    p.add_argument("--holdout", type=float, default=0.0)
    p.add_argument("--tasks", nargs="+", default=list(TASKS), choices=TASKS)
    p.add_argument(
        "--data-seed",
        type=int,
        default=0,
        help="the generator's seed: another seed is another cohort of synthetic operators "
        "(seed 1 is the validation cohort on which the preset's epochs were chosen)",
    )
    p.add_argument("--out", type=Path, default=None, help="also write the results as JSON")
    args = p.parse_args()
    torch.set_num_threads(1)
    surgical = SurgicalConfig(
        **{**PRESET, "epochs": args.epochs}, holdout=args.holdout, device="cpu"
    )
    cfg = jig.JigsawsConfig(surgical=surgical, schemes=("UserOut",), user_out=args.user_out)
    res = {}
    for task in args.tasks:
        r = res[task] = _task(task, dataclasses.replace(cfg), args.data_seed)
        print(
            f"{task}: user-out micro {r['micro']:.2f} macro {r['macro']:.2f} "
            f"(confusion {r['confusion']}), state-free macro {r['state_free_macro']:.2f}, "
            f"experts' gain {r['expert_gain']:+.2f}, fits {r['user_out_fits']} "
            f"({r['task_fits']} in the task), fallback rows {r['fallback_rows']} "
            f"(macro without them {r['macro_without_fallback_rows']:.2f}), "
            f"{r['cpu_seconds']:.0f} CPU-s",
            flush=True,
        )
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(res, indent=1) + "\n")


if __name__ == "__main__":
    main()
