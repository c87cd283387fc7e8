"""Checkpoints of a mixture's EM (``fit_irl_mixture``, ``select_intentions``), so that an
interrupted fit resumes from its last finished EM iteration.

One file holds a run's EM state, one entry per number of intentions K (one entry for
``fit_irl_mixture``, one per candidate K for ``select_intentions``): after each EM
iteration the entry of its K is saved whole — the K models' parameters, the mixing
weights, the responsibilities, the trajectories' log-likelihoods under each component
(the next generalised-EM test reads them), the history and each component's last M-step
summary. Every M-step is a ``fit_irl`` from its own seed, and the E-step is exact, so a
run continued from an entry computes what the uninterrupted run would have computed; what
an interrupted M-step had done is lost and that M-step runs again.

The file is a ``vrirl.checkpoint`` file (``kind`` ``"irl_mixture"``, written atomically,
its digest checked on loading). Its ``config`` holds fingerprints of the MDP and the
trajectories and every EM setting, so a resume with other data or settings is refused,
naming the differences. ``done`` says whether every K it was made for has finished, and
``step`` how many EM iterations its entries hold, as a fit's checkpoint says how many
steps it holds.
"""

from __future__ import annotations

import os
from dataclasses import asdict
from pathlib import Path
from typing import Any

import torch

from vrirl.checkpoint import (
    load_checkpoint,
    mdp_fingerprint,
    pairs_fingerprint,
    plain,
    save_checkpoint,
    vector_fingerprint,
)
from vrirl.demos import DemoPairs
from vrirl.result import FitResult

__all__ = ["KIND", "EMCheckpoint", "em_config", "fits_of"]

KIND = "irl_mixture"
_FIT_FIELDS = ("history", "steps", "seconds", "stopped_early", "best_step", "optimizer")


def em_config(mdp: Any, pairs: DemoPairs, models: Any, settings: dict[str, Any]) -> dict[str, Any]:
    """What a mixture's EM state depends on: the MDP's and the trajectories' fingerprints
    (pairs and their trajectory ids, and the pairs' own weights where they carry them),
    a component's configuration (its seed aside) and the shapes of its parameters, and
    ``settings`` (the EM options, plain numbers and strings; an ``[n, K]`` init array by
    its fingerprint)."""
    shapes = {name: list(p.shape) for name, p in models[0].state_dict().items()}
    # Shapes alone let a resume continue with another activation or backup: another
    # network from the same numbers, or other rewards read from the same f (eq. 8).
    component = {k: v for k, v in models[0].config().items() if k != "seed"}
    return {
        "mdp": mdp_fingerprint(mdp),
        "pairs": pairs_fingerprint(pairs.states, pairs.actions),
        "trajectories": vector_fingerprint(pairs.group),
        # The weights enter the E-step (eq. 11 weighted) and every M-step, so a resume on
        # other weights would continue another fit; fingerprinted as fit_irl's checkpoint
        # does, and absent for unweighted pairs (their files stay as they were).
        **({} if pairs.weight is None else {"weights": vector_fingerprint(pairs.weight)}),
        "component": plain(component),
        "parameters": shapes,
        "settings": plain(settings),
    }


class EMCheckpoint:
    """A run's EM checkpoint file ``path`` (see the module), for the numbers of
    intentions ``keys``.

    ``EMCheckpoint(path, config, keys)`` starts afresh (its first ``save`` replaces the
    file); with ``resume=True`` it reads the file, which must hold ``config``
    (``vrirl.checkpoint.CheckpointError`` naming the file and the differences otherwise).
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        config: dict[str, Any],
        keys: list[int],
        resume: bool = False,
    ) -> None:
        self.path, self.config, self.keys = Path(path), config, list(keys)
        self.entries: dict[str, dict[str, Any]] = {}
        if resume:
            # A file from before the component's configuration was recorded still resumes.
            state = load_checkpoint(self.path, config, kind=KIND, added=("component",))
            self.entries = dict(state.get("entries", {}))

    def entry(self, k: int) -> dict[str, Any] | None:
        """K's saved EM state (None where none was saved)."""
        return self.entries.get(str(k))

    def save(
        self,
        k: int,
        models: Any,
        result: Any,
        log_lik: torch.Tensor | None,
        done: bool,
    ) -> None:
        """Save K's state after an EM iteration: ``models``, ``result`` (a
        ``MixtureResult``), the trajectories' log-likelihoods ``log_lik`` float64
        ``[n, K]`` and whether K's EM has ended (``done``)."""
        start = None if result.start is None else asdict(result.start)
        self.entries[str(k)] = {
            "iteration": result.iterations,
            "done": done,
            "models": [m.state_dict() for m in models],
            "weights": result.weights,
            "responsibilities": result.responsibilities,
            "log_lik": log_lik,
            "log_likelihood": result.log_likelihood,
            "history": result.history,
            "fits": [{name: getattr(f, name) for name in _FIT_FIELDS} for f in result.fits],
            "converged": result.converged,
            "seconds": result.seconds,
            "start": start,
        }
        finished = all((self.entry(j) or {}).get("done", False) for j in self.keys)
        total = sum(int(e["iteration"]) for e in self.entries.values())
        state = {
            "kind": KIND,
            "config": self.config,
            "entries": self.entries,
            "done": finished,
            "step": total,
        }
        save_checkpoint(self.path, state)


def fits_of(entry: dict[str, Any], motion: Any) -> list[FitResult]:
    """The components' last M-step summaries of a saved entry, as ``FitResult``s (their
    ``motion`` the mixture's own, which has no parameters)."""
    return [
        FitResult(**{**fit, "history": list(fit["history"])}, motion=motion)
        for fit in entry["fits"]
    ]
