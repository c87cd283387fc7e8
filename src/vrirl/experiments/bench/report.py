"""The benchmark's results as GitHub markdown tables (``bench.md``)."""

from __future__ import annotations

import math
from typing import Any

from vrirl.experiments.bench.config import Row

__all__ = ["markdown_report"]


def _load(load: Any) -> str:
    return "n/a" if not load else "/".join(f"{x:.1f}" for x in load)


def _fmt(x: Any, digits: int = 3) -> str:
    if x is None:
        return "never"
    if isinstance(x, float):
        return f"{x:.{digits}g}" if abs(x) < 1e4 else f"{x:.3e}"
    return str(x)


def _exponent(x: Any) -> str:
    """A fitted exponent, or why there is none (too few points at 10^4 states or more:
    a NaN, or the JSON's null, printed "nan")."""
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "n/a (fewer than two points at 10^4 states or more)"
    return _fmt(x)


def _unit(x: Any, unit: str) -> str:
    """A quantity with its unit, or ``never`` (a level that was not reached: no unit)."""
    return "never" if x is None else f"{_fmt(x)}{unit}"


def _cpus(machine: Row) -> str:
    """``N CPUs``, or ``n of N CPUs usable`` where the process was pinned to fewer."""
    usable, total = machine.get("usable_cpus"), machine.get("cpu_count")
    return f"{total} CPUs" if usable in (None, total) else f"{usable} of {total} CPUs usable"


def _config(config: Row) -> str:
    """A configuration as the tables write it: ``lr 0.01, scale 1, ...``."""
    return ", ".join(f"{k} {v}" for k, v in config.items())


def _ratio_line(sp: Row, name: str, what: str) -> str:
    if sp.get(f"vr_at_start_{name}"):
        return (
            f"- to {what} ({sp[f'level_{name}']:.4f}): VR-IRL is there before its first "
            "step (no ratio)"
        )
    conf = sp.get(f"deep_config_to_{name}")
    which = f" ({_config(conf)})" if conf else ""
    return (
        f"- to {what} ({sp[f'level_{name}']:.4f}): Deep MaxEnt{which} "
        f"{_unit(sp[f'deep_seconds_to_{name}'], ' s')} "
        f"(step {_fmt(sp[f'deep_steps_to_{name}'])}), "
        f"VR-IRL {_unit(sp[f'vr_seconds_to_{name}'], ' s')} "
        f"(step {_fmt(sp[f'vr_steps_to_{name}'])}): **{_unit(sp[f'ratio_to_{name}'], 'x')}** "
        f"measured, {_unit(sp[f'modelled_ratio_to_{name}'], 'x')} as steps x probed s/step"
    )


def _versus_md(cmp_: Row) -> list[str]:
    """Per peer: VR's time to its best Pearson against its own (wall and CPU), and whether
    VR is at least as accurate at every time budget."""
    lines = [
        "| peer | its best Pearson (step) | peer s to it (CPU s) | VR-IRL s to it (CPU s, "
        "step) | ratio wall | ratio CPU | ratio wall, set-ups counted (s: VR, peer) "
        "| VR >= peer at every budget: plotted / best so far "
        "| the same, set-ups counted |",
        "|---|---:|---:|---:|---:|---:|---:|---|---|",
    ]
    for v in cmp_["versus"].values():
        dom = v["dominance"]
        # VR-IRL at the peer's best before its first step: no ratio, as in the speed-up.
        at_start = bool(v.get("vr_at_start"))

        def times(x: Any, at_start: bool = at_start) -> str:
            if at_start:
                return "no ratio (VR-IRL there at step 0)"
            return _unit(x, "x")

        def holds(d: Row) -> str:
            if d["holds"]:
                return "yes"
            worst, at = _fmt(d["worst_margin"]), _fmt(d["worst_at_seconds"])
            until = _fmt(d.get("last_violation_seconds"))
            return f"no ({d['violations']}, worst {worst} at {at} s, last at {until} s)"

        def with_setup(d: Row | None) -> str:  # reports from before it have none
            return "n/a" if d is None else f"{holds(d['current'])} / {holds(d['best'])}"

        lines.append(
            f"| {v['method']} | {v['level_best']:.4f} ({v['peer_step_of_best']}) "
            f"| {_fmt(v['peer_seconds_to_best'])} ({_fmt(v['peer_cpu_seconds_to_best'])}) "
            f"| {_fmt(v['vr_seconds_to_best'])} ({_fmt(v['vr_cpu_seconds_to_best'])}, "
            f"{_fmt(v['vr_steps_to_best'])}) | **{times(v['ratio_to_best'])}** "
            f"| {times(v['cpu_ratio_to_best'])} | {times(v.get('ratio_with_setup'))} "
            f"({_fmt(v.get('vr_setup_seconds'))}, {_fmt(v.get('peer_setup_seconds'))}) "
            f"| {holds(dom['current'])} / {holds(dom['best'])} "
            f"| {with_setup(v.get('dominance_with_setup'))} |"
        )
    return lines


def _compare_md(cmp_: Row, title: str = "Time to accuracy") -> list[str]:
    g = cmp_["grid"]
    target = cmp_["methods"]["vr"]["target"]
    lines = [
        f"## {title}",
        "",
        f"{g['dims']}-D grid of {g['size']} cells ({g['n_states']} states, {g['n_actions']} "
        f"actions), {g['n_objects']} objects, {g['trajectories']} trajectories of length "
        f"{g['length']}, beta {g['beta']:g}; all methods on the same demonstrations, one after "
        "the other in one process. Fit seconds exclude the per-step evaluations; s / step is "
        "the median of short fits of the three methods timed in turn. Each method is its "
        "best configuration (highest Pearson with the true reward ever reached: an oracle "
        "choice, the same for every method) of the tuning table below. "
        f"VR-IRL's likelihood (eq. 9) is given the demonstrator's beta {g['beta']:g}; linear "
        "MaxEnt learns its reward's scale in w, and Deep MaxEnt's and MCE IRL's reward "
        "temperature is a tuning dimension (the reward scale column below). MaxEnt and Deep "
        "MaxEnt fit soft value iteration at unit temperature over the demonstrations' length "
        "with the grid's gamma (fit_maxent's recursion 'discounted'). Every method's "
        "reward reads the same standardised features.",
        "",
        f"| method | configuration | s / step | s to Pearson {target:g} (step) "
        "| best Pearson (s, step) | final Pearson | EVD | peak RSS MiB (+ during fit) |",
        "|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    for row in cmp_["methods"].values():
        conf = _config(row["config"])
        lines.append(
            f"| {row['method']} | {conf} | {_fmt(row['seconds_per_step'])} "
            f"| {_fmt(row['seconds_to_target'])} ({_fmt(row['steps_to_target'])}) "
            f"| {row['best_pearson']:.4f} ({_fmt(row['seconds_to_best'])} s, "
            f"{row['step_of_best']}) | {row['final_pearson']:.4f} | {_fmt(row.get('evd'))} "
            f"| {row['peak_rss_mib']:.0f} (+{row['peak_extra_mib']:.0f}) |"
        )
    sp = cmp_["speedup"]
    lines += [
        "",
        f"Least-squares linear reward on the features: Pearson "
        f"{g['least_squares_linear_pearson']:.4f} (the ceiling of linear MaxEnt).",
        "",
        f"Deep MaxEnt IRL's best Pearson is {sp['deep_best_pearson']:.4f}; a Deep MaxEnt step "
        f"costs {_fmt(sp['step_cost_ratio'])}x a VR step.",
        "",
        _ratio_line(sp, "best", "Deep MaxEnt's best Pearson"),
        _ratio_line(sp, "99", "99% of it"),
    ]
    d = sp.get("vr_default_lr")
    if d:
        lines.append(
            f"- VR-IRL at fit_irl's default learning rate: {_fmt(d['ratio_to_best'])}x "
            f"(modelled {_fmt(d['modelled_ratio_to_best'])}x) to the best, "
            f"{_fmt(d['ratio_to_99'])}x (modelled {_fmt(d['modelled_ratio_to_99'])}x) to 99%"
        )
    if "versus" in cmp_:
        lines += ["", "VR-IRL against each other method, times in fit seconds:", ""]
        lines += _versus_md(cmp_)
    # How much each method was tuned: the presets give them grids of unequal sizes.
    effort = []
    for key in cmp_["tuning"]:
        table = cmp_["tuning"][key]
        steps = sorted({str(r["config"].get("steps", "?")) for r in table if "diverged" not in r})
        name = next((r["method"] for r in table if "diverged" not in r), key)
        effort.append(f"{name} {len(table)} of {'/'.join(steps) or '?'} steps")
    lines += [
        "",
        "### Tuning (every configuration tried)",
        "",
        f"Configurations per method: {'; '.join(effort)}.",
        "",
        "| method | optimizer | activation | lr | reward scale | best Pearson | at s (step) "
        f"| final Pearson | s to {target:g} | traced s / step |",
        "|---|---|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for key in cmp_["tuning"]:
        for row in cmp_["tuning"][key]:
            if "diverged" in row:  # no figures: the fit stopped at a non-finite loss
                lines.append(f"| {row['method']} | diverged: {row['diverged']} |||||||||")
                continue
            c = row["config"]
            lr = c["lr"] if isinstance(c["lr"], str) else f"{c['lr']:g}"
            optimizer = c.get("optimizer", "adam")
            lines.append(
                f"| {row['method']} | {optimizer} | {c.get('activation', '-')} | {lr} "
                f"| {c.get('scale', '-')} "
                f"| {row['best_pearson']:.4f} | {_fmt(row['seconds_to_best'])} "
                f"({row['step_of_best']}) | {row['final_pearson']:.4f} "
                f"| {_fmt(row['seconds_to_target'])} | {_fmt(row['traced_seconds_per_step'])} |"
            )
    lines.append("")
    return lines


def markdown_report(results: Row) -> str:
    """The benchmark's tables as GitHub markdown."""
    lines: list[str] = ["# vrirl bench", ""]
    m = results.get("machine", {})
    lines.append(
        f"torch {m.get('torch')}, {m.get('threads')} thread(s), {_cpus(m)}, "
        f"load average at start {_load(m.get('loadavg'))}, at end "
        f"{_load(m.get('loadavg_end'))} (the machine was shared with other jobs)."
    )
    lines.append("")
    cmp_ = results.get("compare")
    if cmp_:
        lines += _compare_md(cmp_)
    pe = results.get("peers")
    if pe:
        mem = pe["memory"]
        lines += _compare_md(pe, "Peers: imitation's MCE IRL, side by side")
        lines += [
            f"The peers' grid has {pe['grid']['size']} cells ({mem['chosen_by']}): MCE IRL's "
            f"arrays need {mem['mce_bytes_estimate'] / 2**30:.2f} GiB (the dense S x A x S "
            f"transition array {mem['dense_transition_bytes'] / 2**30:.2f} GiB), measured peak "
            f"RSS growth {mem['measured_peak_extra_bytes'] / 2**30:.2f} GiB; "
            f"{pe['grid']['size'] + 1} cells would need "
            f"{mem['next_size_bytes_estimate'] / 2**30:.2f} GiB"
            + (
                f", over {mem['peer_gib']:g} GiB."
                if mem["next_size_bytes_estimate"] > mem["peer_gib"] * 2**30
                else "."
            ),
            "",
        ]
    sc = results.get("scaling")
    if sc:
        lines += [
            "## Seconds per VR step",
            "",
            "| series | dims | side | S | A | S*A*K | s / step |",
            "|---|---:|---:|---:|---:|---:|---:|",
        ]
        for name in ("states", "actions"):
            for r in sc[name]:
                lines.append(
                    f"| {name} | {r['dims']} | {r['size']} | {r['n_states']} "
                    f"| {r['n_actions']} | {r['sak']} | {_fmt(r['seconds_per_step'])} |"
                )
        lines += [
            "",
            f"Fitted exponent of s/step in S*A*K: states series "
            f"{sc['exponent_states']:.3f}, actions series {sc['exponent_actions']:.3f}, "
            f"all points {sc['exponent_all']:.3f}; states series from 10^4 states: "
            f"{_exponent(sc['exponent_states_ge_1e4'])}. Slopes between neighbouring points: "
            f"states {[round(x, 2) for x in sc['local_exponents_states']]}, actions "
            f"{[round(x, 2) for x in sc['local_exponents_actions']]}.",
            "",
        ]
    rf = results.get("roofline")
    if rf:
        mm = rf["matmul_flops_per_second"]
        lines += [
            "## Roofline",
            "",
            "Each pass of a step (``vr_step_ops``) at max(FLOPs / matmul rate, bytes / copy "
            "bandwidth), summed; the matmul rate is the better of the two shapes measured.",
            "",
            f"Copy bandwidth {rf['copy_bytes_per_second'] / 1e9:.2f} GB/s; matmul "
            f"{mm['square'] / 1e9:.1f} GFLOP/s (square), {mm['thin'] / 1e9:.1f} GFLOP/s "
            f"([rows, 64] @ [64, 64]); network {tuple(rf['hidden'])}.",
            "",
            "| dims | side | S | A | GFLOP | MB | roofline s | measured s | measured / roofline "
            "| roofline s at the thin-GEMM rate |",
            "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
        ]
        for r in rf["points"]:
            lines.append(
                f"| {r['dims']} | {r['size']} | {r['n_states']} | {r['n_actions']} "
                f"| {r['flops'] / 1e9:.3g} | {r['bytes'] / 1e6:.4g} "
                f"| {_fmt(r['roofline_seconds'])} | {_fmt(r['measured_seconds'])} "
                f"| {r['ratio']:.2f} | {_fmt(r.get('roofline_thin_seconds'))} |"
            )
        lines.append("")
    mi = results.get("million")
    if mi:
        lines += [
            "## Tabular IRL at scale",
            "",
            f"{mi['dims']}-D grid of {mi['size']} cells ({mi['n_states']} states, "
            f"{mi['n_actions']} actions), {mi['trajectories']} trajectories of length "
            f"{mi['length']}, network {tuple(mi['hidden'])}, {mi['threads']} thread(s).",
            "",
            "| setup s | s / step | s to Pearson "
            f"{mi['target']:g} (step) | best Pearson | peak RSS MiB (process / fit) |",
            "|---:|---:|---:|---:|---:|",
            f"| {mi['setup_seconds']:.0f} | {_fmt(mi['seconds_per_step'])} "
            f"| {_fmt(mi['seconds_to_target'])} ({_fmt(mi['steps_to_target'])}) "
            f"| {mi['best_pearson']:.4f} | {mi['process_peak_rss_mib']:.0f} / "
            f"{mi['fit_peak_rss_mib']:.0f} |",
            "",
        ]
    return "\n".join(lines)
