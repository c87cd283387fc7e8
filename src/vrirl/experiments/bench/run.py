"""``run_bench``: the chosen parts of the benchmark in turn, in one results dict."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import asdict

from vrirl.experiments.bench.config import BenchConfig, Row, Stage
from vrirl.experiments.bench.peer_comparison import peer_grid_size, peers
from vrirl.experiments.bench.probes import machine_info
from vrirl.experiments.bench.step_cost import roofline, scaling
from vrirl.experiments.bench.time_to_accuracy import compare

__all__ = ["check_bench", "run_bench"]


def check_bench(cfg: BenchConfig, parts: Sequence[str]) -> None:
    """Raise ``ValueError`` naming the field for a config out of range
    (``BenchConfig.validate``) or, with the peers part, a peers' grid too large for
    ``peer_gib`` (``peer_grid_size``): cheap, so a run is refused at once rather than
    after the parts before the one that would fail."""
    cfg.validate()
    if "peers" in parts:
        peer_grid_size(cfg)


def run_bench(
    cfg: BenchConfig,
    parts: Sequence[str] = ("compare", "scaling", "roofline"),
    on_stage: Stage | None = None,
    on_row: Callable[[Row], None] | None = None,
) -> Row:
    """Run the chosen parts (``compare``, ``scaling``, ``roofline``, ``peers``) and return
    ``{"machine", "config", part: result, ...}``.

    Raises:
        ValueError: naming the field, from ``check_bench``, before any part runs.
    """
    check_bench(cfg, parts)
    results: Row = {"machine": machine_info(), "config": asdict(cfg)}
    t0 = time.perf_counter()
    if "compare" in parts:
        results["compare"] = compare(cfg, on_stage, on_row)
    if "scaling" in parts or "roofline" in parts:
        results["scaling"] = scaling(cfg, on_stage)
    if "roofline" in parts:
        pts = results["scaling"]["states"] + results["scaling"]["actions"]
        results["roofline"] = roofline(cfg, pts, on_stage)
    if "peers" in parts:
        results["peers"] = peers(cfg, on_stage, on_row)
    results["machine"]["loadavg_end"] = machine_info()["loadavg"]
    results["total_seconds"] = time.perf_counter() - t0
    return results
