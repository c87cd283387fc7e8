"""CPU seconds of one JIGSAWS evaluation fit job at one thread, by phase.

``vrirl jigsaws evaluate --workers N`` hands each distinct scoring model (``FitSpec``) to a
worker process of one torch thread, which fits it (k-means vocabulary, 20 epochs of the
fused likelihood, a learning-curve point per epoch on its held-out trials) and scores the
trials the plan scores with it. This script runs such jobs (``_fit_in_worker``) one by one,
each in a fresh process at one thread, on one task of the synthetic data at the real
dataset's size (``vrirl jigsaws synth --scale 1``, built once under ``--data``), and prints
each job's CPU seconds split into training updates, learning-curve evaluations, scoring
and k-means, beside the frames each phase covers.

``--against SRC`` (another checkout's ``src`` folder) runs every job under both trees,
alternating job by job, and prints the CPU ratio per job: a before/after measured side by
side on the same machine state. ``--native`` does the same for this tree's eager kernels
against the compiled ones (``VRIRL_NATIVE=1``, ``vrirl.native``, built once before the
timed jobs and loaded before each job's clock starts).

    python benchmarks/bench_jigsaws_fits.py --task Suturing --jobs 0,10,15,27
    python benchmarks/bench_jigsaws_fits.py --against ../main/src --jobs 0,15
    python benchmarks/bench_jigsaws_fits.py --native --jobs 0,15
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
SRC = HERE.parent / "src"


def _job(root: str, task: str, index: int) -> dict[str, Any]:
    """Run job ``index`` of ``task``'s plan here (one thread); its phases' CPU seconds."""
    import torch

    torch.set_num_threads(1)
    from vrirl import native
    from vrirl.datasets.jigsaws import load_jigsaws
    from vrirl.experiments import jigsaws as jig

    try:  # the fits' own module; trees before it fitted in jigsaws (--against)
        from vrirl.experiments import jigsaws_fits as fits
    except ImportError:
        fits = jig
    from vrirl.fit import continuous
    from vrirl.surgical import model as surgical_model

    cpu: collections.Counter[str] = collections.Counter()

    def timed(owner: Any, name: str, phase: str) -> None:
        inner = getattr(owner, name)

        def wrapper(*args: Any, **kwargs: Any) -> Any:
            t0 = time.process_time()
            try:
                return inner(*args, **kwargs)
            finally:
                cpu[phase] += time.process_time() - t0

        setattr(owner, name, wrapper)

    timed(continuous.ContinuousNLL, "backward", "training")
    timed(surgical_model.SurgicalModel, "log_prob", "curve_and_alarms")
    timed(surgical_model.SurgicalModel, "score", "scoring")
    timed(fits, "fit_action_space", "kmeans")
    trials = [t for t in load_jigsaws(root, tasks=[task]).by_task(task) if t.n_frames >= 2]
    cfg = jig.JigsawsConfig()
    try:  # the plan's own module; trees before it kept the plan in jigsaws (--against)
        from vrirl.experiments.jigsaws_plan import fit_specs, scored_by, task_plans
    except ImportError:
        task_plans, fit_specs, scored_by = jig._task_plans, jig._specs, jig._scored_by
    plans = task_plans(trials, cfg, cfg.vocabulary)
    specs = fit_specs(plans)
    evals: dict[Any, list[str]] = {}
    for folds in plans["folds"].values():
        for f in folds:
            for spec in f.outer:
                evals.setdefault(spec, []).extend(f.test)
    need = scored_by(plans)
    spec = specs[index]
    if hasattr(fits, "_worker_inputs"):  # the worker now starts from a file of its inputs
        with fits._worker_inputs(trials, cfg, evals) as inputs:
            fits._start_worker(inputs)
    else:  # trees before it passed the inputs themselves (--against)
        fits._start_worker(trials, cfg, evals)
    by_name = {t.name: t for t in trials}

    def frames(names: Any) -> int:
        return sum(by_name[n].n_frames for n in dict.fromkeys(names))

    native.online_kernel()  # VRIRL_NATIVE=1: loaded (the build checked) before the clock
    t0 = time.process_time()
    fits._fit_in_worker(spec, need.get(spec, []))
    total = time.process_time() - t0
    return {
        "job": index,
        "jobs": len(specs),
        "train_frames": frames(spec.train),
        "curve_frames": frames(evals.get(spec, [])),
        "scored_frames": frames(need.get(spec, [])),
        "cpu_s": total,
        **{k: cpu[k] for k in ("training", "curve_and_alarms", "scoring", "kmeans")},
    }


def _run(src: Path, root: str, task: str, index: int, native: bool = False) -> dict[str, Any]:
    env = dict(os.environ, PYTHONPATH=str(src), OMP_NUM_THREADS="1", VRIRL_NATIVE=str(int(native)))
    cmd = [sys.executable, __file__, "--job", str(index), "--data", root, "--task", task]
    out = subprocess.run(cmd, env=env, check=True, capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default="runs/jigsaws-synth-scale1", help="synthetic data folder")
    ap.add_argument("--task", default="Suturing")
    ap.add_argument("--jobs", default="0,10,15,27", help="job indices in the plan's order")
    ap.add_argument("--against", default=None, help="another tree's src folder (before)")
    ap.add_argument(
        "--native", action="store_true", help="eager against VRIRL_NATIVE=1, job by job"
    )
    ap.add_argument("--job", type=int, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--out", default=None, help="JSON file for the rows")
    args = ap.parse_args()
    if args.job is not None:
        print(json.dumps(_job(args.data, args.task, args.job)))
        return
    if not (Path(args.data) / args.task).is_dir():
        env = dict(os.environ, PYTHONPATH=str(SRC))
        synth = [sys.executable, "-m", "vrirl", "jigsaws", "synth", "--scale", "1"]
        subprocess.run([*synth, "--out", args.data], env=env, check=True)
    # (name, src, native): the variants each job runs under, alternating; the ratio is the
    # first's CPU over the last's.
    variants = [("this", SRC, False)]
    if args.against is not None:
        variants.insert(0, ("before", Path(args.against), False))
    if args.native:
        env = dict(os.environ, PYTHONPATH=str(SRC), VRIRL_NATIVE="1")
        build = "from vrirl import native; m, why = native.build(); assert m is not None, why"
        subprocess.run([sys.executable, "-c", build], env=env, check=True)
        variants.append(("native", SRC, True))
    rows = []
    for index in (int(j) for j in args.jobs.split(",")):
        for name, src, native in variants:
            row = _run(src, args.data, args.task, index, native) | {"tree": name}
            rows.append(row)
            print(
                f"job {index:2d} {name:6s} cpu {row['cpu_s']:6.1f} s  training "
                f"{row['training']:5.1f} ({row['train_frames']} frames)  curve+alarms "
                f"{row['curve_and_alarms']:5.1f} ({row['curve_frames']})  scoring "
                f"{row['scoring']:4.1f} ({row['scored_frames']})  k-means {row['kmeans']:4.1f}",
                flush=True,
            )
        if len(variants) > 1:
            first, last = rows[-len(variants)], rows[-1]
            ratio = first["cpu_s"] / last["cpu_s"]
            pair = f"{first['tree']}/{last['tree']}"
            print(f"job {index:2d} {pair} CPU ratio {ratio:.2f}", flush=True)
    load = os.getloadavg() if hasattr(os, "getloadavg") else None
    print(f"load average {load}")
    if args.out:
        Path(args.out).write_text(json.dumps({"rows": rows, "load": load}, indent=1))


if __name__ == "__main__":
    main()
