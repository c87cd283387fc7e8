"""Memory planning for large tabular fits: estimate before allocating, refuse what won't fit.

The estimate, per process, counts what a full-batch IRL step holds at its peak:

- held through the fit: the interpreter and libraries, the tables (``successors [S, A, K]``
  int64 as ``TabularMDP`` stores them, ``probs`` float32, ``features [N, d]``), the counts
  ``[S, A]``, the demonstrations and, when ranks share the work (or ``chunk_rows`` is
  set), the gathered f and its gradient;
- the largest of the phases that do not overlap: building the tables (``TabularMDP``'s
  checks, at most 20 bytes per successor entry, measured) or a step: the network, whose rows keep
  their activations for the backward pass, at most ``4 (d + 2 sum(h) + max(h) + 8)`` bytes
  per row (measured on CPU: 1070 bytes per row for d = 8 and 64-64 tanh, against 1344
  estimated), and Q with its log-softmax and their gradients, about ``12 + 8 K`` bytes per
  (state, action) (measured).

``chunk_rows`` bounds the rows (and states) evaluated at once; ranks divide S. The plan is
an upper bound within a few tens of percent: it is there to refuse a run that would swap
or be killed, and to say which option would make it fit.
"""

from __future__ import annotations

import itertools
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

__all__ = [
    "GIB",
    "MemoryPlan",
    "available_memory",
    "check_plan",
    "plan_grid_experiment",
    "plan_tabular_irl",
    "suggest",
]

GIB = 1024**3
_F32, _I64 = 4, 8
# Resident memory of a process that has imported torch, numpy, scipy and vrirl (measured
# about 0.27 GiB on CPU; more with CUDA's libraries).
_BASE = 320 * 1024**2


def available_memory() -> int | None:
    """Bytes available to new allocations: ``MemAvailable`` from ``/proc/meminfo``.

    Falls back to the free physical pages (``os.sysconf``); None where neither exists.
    """
    try:
        with open("/proc/meminfo", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return int(os.sysconf("SC_AVPHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
    except (AttributeError, ValueError, OSError):  # pragma: no cover - non-POSIX systems
        return None


@dataclass
class MemoryPlan:
    """Estimated peak bytes per process, item by item, and what the process may use.

    Attributes:
        items: ``name -> bytes`` held through the whole fit (per process).
        phases: ``phase -> {name -> bytes}`` of arrays that live only during one phase
            (building the tables, a training step, ...); phases do not overlap, so the
            peak counts the largest.
        available: bytes this process may use (None: unknown, never refused).
        world_size: ranks that share the fit.
        chunk_rows: rows (and states) evaluated at once; None for all.
        notes: the shapes the estimate assumed.
    """

    items: dict[str, int]
    phases: dict[str, dict[str, int]] = field(default_factory=dict)
    available: int | None = None
    world_size: int = 1
    chunk_rows: int | None = None
    notes: dict[str, Any] = field(default_factory=dict)

    @property
    def peak_phase(self) -> str | None:
        """The phase with the largest arrays (None without phases)."""
        if not self.phases:
            return None
        return max(self.phases, key=lambda k: sum(self.phases[k].values()))

    @property
    def total(self) -> int:
        """The estimated peak, in bytes: everything held plus the largest phase."""
        peak = self.peak_phase
        extra = sum(self.phases[peak].values()) if peak is not None else 0
        return int(sum(self.items.values()) + extra)

    @property
    def fits(self) -> bool:
        """True when the total is within ``available`` (or nothing is known)."""
        return self.available is None or self.total <= self.available

    def as_dict(self) -> dict[str, Any]:
        """A JSON-ready form (bytes and GiB), as stored in ``metrics.json``."""
        return {
            "items_bytes": dict(self.items),
            "phases_bytes": {k: dict(v) for k, v in self.phases.items()},
            "peak_phase": self.peak_phase,
            "total_bytes": self.total,
            "total_gib": self.total / GIB,
            "available_bytes": self.available,
            "available_gib": None if self.available is None else self.available / GIB,
            "world_size": self.world_size,
            "chunk_rows": self.chunk_rows,
            "fits": self.fits,
            **self.notes,
        }

    def format(self, itemised: bool | None = None) -> str:
        """The plan as text: one line, or (``itemised``; default for plans of 1 GiB or
        more) one line per item and the total against what is available."""
        avail = "unknown" if self.available is None else f"{self.available / GIB:.3g} GiB"
        ranks = f"{self.world_size} ranks" if self.world_size > 1 else "1 process"
        head = f"memory plan ({ranks}): {self.total / GIB:.3g} GiB per process of {avail}"
        if itemised is None:
            itemised = self.total >= GIB
        rows = list(self.items.items())
        for phase, items in self.phases.items():
            mark = " (peak)" if phase == self.peak_phase else ""
            rows += [(f"{phase}{mark}: {name}", size) for name, size in items.items()]
        if not itemised:
            largest = max(rows, key=lambda r: r[1])[0]
            return f"{head} (largest: {largest})"
        width = max(len(k) for k, _ in rows)
        lines = [head]
        for name, size in rows:
            lines.append(f"  {name.ljust(width)}  {size / GIB:8.3f} GiB")
        return "\n".join(lines)


def _net_bytes_per_row(n_features: int, hidden: Sequence[int]) -> int:
    widths = [int(h) for h in hidden]
    return _F32 * (n_features + 2 * sum(widths) + max(widths, default=0) + 8)


def _n_params(n_features: int, hidden: Sequence[int]) -> int:
    """The parameters of f's MLP, ``d -> hidden... -> 1``, weights and biases."""
    widths = [int(n_features), *(int(h) for h in hidden), 1]
    return sum((a + 1) * b for a, b in itertools.pairwise(widths))


# Per parameter: itself, its gradient, Adam's two moments and the best step's copy
# (early stopping's), all float32.
_PARAM_COPIES = 5


def plan_tabular_irl(
    n_states: int,
    n_actions: int,
    n_successors: int,
    n_features: int,
    hidden: Sequence[int],
    *,
    n_rows: int | None = None,
    n_pairs: int = 0,
    world_size: int = 1,
    chunk_rows: int | None = None,
    batch_size: int | None = None,
    sharded_tables: bool = False,
    available: int | None = None,
) -> MemoryPlan:
    """The per-process peak of a tabular IRL fit (``vrirl.fit.fit_irl``).

    Args:
        n_states, n_actions, n_successors, n_features: S, A, K and d.
        hidden: f's hidden widths.
        n_rows: N, the feature rows (default S).
        n_pairs: demonstrated pairs M (each rank holds all of them).
        world_size: ranks that share the states.
        chunk_rows: rows of f and states of Q evaluated at once (None: all of a rank's).
        batch_size: pairs per update (None: full batch).
        sharded_tables: each rank holds only its own states' tables (``object_grid_shard``)
            rather than the whole MDP.
        available: bytes this process may use (default: ``available_memory()`` divided
            among the ranks of this node, ``LOCAL_WORLD_SIZE``).
    """
    s, a, k, d = int(n_states), int(n_actions), int(n_successors), int(n_features)
    n = s if n_rows is None else int(n_rows)
    w = max(1, int(world_size))
    s_own, n_own = -(-s // w), -(-n // w)
    s_tab, n_tab = (s_own, n_own) if sharded_tables else (s, n)
    if available is None:
        total = available_memory()
        local = int(os.environ.get("LOCAL_WORLD_SIZE", w if w > 1 else 1))
        available = None if total is None else total // max(local, 1)
    sharded_fit = w > 1 or chunk_rows is not None
    f_rows = n_own if sharded_fit else n
    q_states = s_own if sharded_fit else s
    if batch_size is not None:
        q_states = min(q_states, int(batch_size))
    if chunk_rows is not None:
        f_rows, q_states = min(f_rows, int(chunk_rows)), min(q_states, int(chunk_rows))
    items = {
        "python and libraries": _BASE,
        "successors": s_tab * a * k * _I64,
        "probs": s_tab * a * k * _F32,
        "features": n_tab * d * _F32,
        "counts": s_own * a * _F32,
        "demonstrations": int(n_pairs) * 6 * _I64,
        "parameters and optimiser state": _n_params(d, hidden) * _PARAM_COPIES * _F32,
    }
    if sharded_fit:
        items["gathered f"] = n * 3 * _F32
    phases = {
        # TabularMDP's checks (masks and float64 row sums: 20 bytes an entry at K = 1,
        # 17.5 at K = 2, measured) and the temporaries that aggregate the counts.
        "build": {
            "table checks": s_tab * a * k * 20,
            # pair_counts' int64 bincount; the sharded fit sorts the pairs instead.
            "count aggregation": int(n_pairs) * 3 * _I64 if sharded_fit else s * a * _I64,
        },
        "step": {
            "network (forward+backward)": f_rows * _net_bytes_per_row(d, hidden),
            "Q and likelihood": q_states * a * (12 + 8 * k),
        },
    }
    if batch_size is not None:
        # The draw of a minibatch step: its indices, states and actions, their unique pass
        # (sort, inverse) and weights, per drawn pair, however few states it covers.
        phases["step"]["minibatch draw"] = int(batch_size) * (6 * _I64 + _F32)
    notes = {
        "n_states": s,
        "n_actions": a,
        "n_successors": k,
        "n_rows": n,
        "n_features": d,
        "hidden": [int(h) for h in hidden],
        "n_pairs": int(n_pairs),
        "sharded_tables": bool(sharded_tables),
    }
    return MemoryPlan(items, phases, available, w, chunk_rows, notes)


def plan_grid_experiment(
    dims: int,
    size: int,
    n_objects: int,
    slip: float,
    hidden: Sequence[int],
    *,
    trajectories: int = 0,
    length: int = 0,
    mode: str = "irl",
    world_size: int = 1,
    chunk_rows: int | None = None,
    batch_size: int | None = None,
    available: int | None = None,
    learn_model: bool = False,
) -> MemoryPlan:
    """``plan_tabular_irl`` for ``vrirl grid``, plus what the experiment itself builds.

    The experiment builds the whole ``ObjectGrid`` on every rank (coordinates, distances
    and their temporaries), solves it by value iteration (float64 ``[S, A]`` arrays) for the
    true Q* the demonstrations follow, and measures the fit on ``[S, A]`` arrays. With
    ``learn_model`` it also holds the learned model (its tables, the total variation and
    visits ``[S, A]``) and, while estimating it, the transitions' ``(s, a, s')`` triples
    and the sorts over their integer keys (``vrirl.estimate``).
    """
    s = int(size) ** int(dims)
    a = 3 ** int(dims)
    k = 2 if slip > 0 else 1
    pairs = int(trajectories) * int(length) if mode == "irl" else 0
    plan = plan_tabular_irl(
        s,
        a,
        k,
        n_objects,
        hidden,
        n_pairs=pairs,
        world_size=world_size,
        chunk_rows=chunk_rows,
        batch_size=batch_size,
        available=available,
    )
    if mode == "rl":
        plan.items["counts"] = 0  # fit_rl has observed rewards [S], no counts
    plan.items["grid (coordinates, distances)"] = s * (dims * _I64 + n_objects * 8)
    plan.items["true Q* (value iteration)"] = s * a * 8
    plan.phases["build"]["grid temporaries"] = s * n_objects * dims * 8 * 3
    plan.phases["reference solution"] = {"value iteration and sampling": s * a * 8 * 3}
    plan.phases["measure"] = {"report arrays": s * a * _F32 * 5}
    if learn_model:
        plan.items["learned model (tables, TV, visits)"] = s * a * (k * (_I64 + _F32) + 16)
        # int64 s, a, s' per transition; its keys, their sort (values and order) and the
        # unique pass's inverse: measured 0.78 GiB at 9e6 transitions, 10^4 states.
        plan.phases["estimate"] = {"transitions, keys and sorts": pairs * 9 * _I64}
    plan.notes.update({"dims": int(dims), "size": int(size), "mode": mode})
    return plan


def suggest(plan_for: Any, plan: MemoryPlan) -> str:
    """The first option that would make a refused plan fit, as a phrase (or ``""``).

    ``plan_for(world_size, chunk_rows)`` re-plans with other settings. Chunking is tried
    first (it needs no more machines), then 2, 4, 8 and 16 ranks with chunks.
    """
    if plan.available is None:
        return ""
    budget_total = plan.available * plan.world_size
    tries: list[tuple[int, int | None]] = []
    if plan.chunk_rows is None:
        tries.append((plan.world_size, 1 << 16))
    tries += [(w, plan.chunk_rows or 1 << 16) for w in (2, 4, 8, 16) if w > plan.world_size]
    for w, c in tries:
        other = plan_for(w, c)
        need = f"{other.total / GIB:.2f} GiB per rank"
        if w == plan.world_size:
            if other.total <= plan.available:
                return f"--chunk-rows {c} would need {other.total / GIB:.2f} GiB"
        elif other.total * w <= budget_total:  # ranks on this node share its memory
            return f"torchrun --nproc_per_node={w} with --chunk-rows {c} would need {need}"
        elif other.total <= plan.available:  # one rank per node brings its own memory
            return f"{w} ranks on {w} nodes (torchrun --nnodes={w}) would need {need}"
    return ""


def check_plan(plan: MemoryPlan, advice: str = "", *, bound: str = "--max-memory") -> None:
    """Raise ``MemoryError`` with a one-line message when the plan does not fit: the
    total, its largest item (what to make smaller), and what set the bound (``bound``:
    the flag, or where the available memory was read)."""
    if plan.fits:
        return
    assert plan.available is not None
    hint = f"; {advice}" if advice else ""
    peak = plan.peak_phase
    held = {**plan.items, **(plan.phases[peak] if peak is not None else {})}
    largest = ""
    if held:
        name, size = max(held.items(), key=lambda kv: kv[1])
        largest = f" (the largest part {name}, {size / GIB:.2f} GiB)"
    raise MemoryError(
        f"memory plan: needs {plan.total / GIB:.2f} GiB per process{largest} but "
        f"{plan.available / GIB:.2f} GiB are available ({bound}){hint}"
    )
