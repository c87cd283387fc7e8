"""``vrirl jigsaws evaluate``'s ``summary.md``: the per-task tables and orderings, as
markdown, from the run's metrics (``summary_markdown``), and the printed table's
ordering and accuracy cells (``ordered_text``, ``accuracy_text``)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from vrirl.checks import is_finite_number
from vrirl.experiments.jigsaws_html import own_reward_text, row_counts

__all__ = [
    "accuracy_text",
    "gesture_folds_text",
    "levels_text",
    "ordered_text",
    "summary_markdown",
]


def ordered_text(nll: dict[str, float | None], ok: bool | None) -> str:
    """NLL per frame by skill as the ordering it is tested for, ``E < I < N``, over the
    levels scored, and the test's outcome (``n/a`` where fewer than two were scored)."""
    # In the order tested, E, I, N, whatever order the report's dict holds them in.
    scored = {s: nll[s] for s in ("E", "I", "N") if is_finite_number(nll.get(s))}
    text = " < ".join(f"{s} {v:.3f}" for s, v in scored.items())
    absent = [s for s in ("E", "I", "N") if s not in scored]
    if absent:
        text += f" ({', '.join(absent)}: no trials)"
    return f"{text}: {'n/a' if ok is None else ok}"


def accuracy_text(
    micro: float | None, macro: float | None, levels: Sequence[str] | None = None
) -> str:
    """Micro / macro accuracy; ``n/a`` where the rows held one skill level. ``levels``:
    the skill levels the test rows held (``skill_levels``); fewer than the three are said,
    with the macro accuracy of chance over them (0.500 over two, not 0.333)."""
    if micro is None or macro is None:
        return "n/a (one skill level: nothing to tell apart)"
    text = f"{micro:.3f} / {macro:.3f}"
    return text + levels_text(levels)


def levels_text(levels: Sequence[str] | None) -> str:
    """`` (over N, I alone: chance macro 0.500)`` where the rows held fewer than three
    skill levels; empty otherwise."""
    if not levels or len(levels) >= 3:
        return ""
    return f" (over {', '.join(levels)} alone: chance macro {1 / len(levels):.3f})"


def summary_markdown(m: dict[str, Any]) -> str:
    """The text of ``summary.md`` from the evaluation's metrics (``run_jigsaws``')."""

    lines = ["# JIGSAWS evaluation", ""]
    for task, tm in m["tasks"].items():
        lines += [
            f"## {task}",
            "",
            "| skill | trials | NLL/frame | baseline NLL | gain | top-1 | alarms/min |",
            "|---|---|---|---|---|---|---|",
        ]
        for skill, e in tm["by_skill"].items():
            lines.append(
                f"| {skill} | {e['trials']} | {e['nll']:.3f} | {e['baseline_nll']:.3f} "
                f"| {e['nll_gain']:.3f} | {_num(e.get('top1'))} | "
                f"{e['alarms_per_min']:.1f} |"
            )
        order = tm["ordering"]
        if any("top1" not in e for e in tm["by_skill"].values()):
            lines += ["", "top-1 n/a: a top-k hit rate is scored only for k below the actions."]
        lines += [
            "",
            "Ordering E < I < N, supertrial-out (a held-out expert's own operator is in its "
            "model's training): "
            + ordered_text(order["nll"], order["expert_lt_intermediate_lt_novice"]),
            "",
        ]
        if "nll_user_out" in order:
            lines += [
                "Ordering E < I < N, user-out (no operator seen in training): "
                + ordered_text(
                    order["nll_user_out"], order["expert_lt_intermediate_lt_novice_user_out"]
                ),
                "",
            ]
        for scheme, why in tm.get("schemes_not_run", {}).items():
            lines += [f"{scheme} not run: {why}.", ""]
        if tm.get("not_held_out"):
            lines += [
                "Not held out, left out of the table and every statistic (trials of a "
                "supertrial with no expert outside it, scored by the all-experts model that "
                "was fit on them or clustered its actions on them): "
                f"{', '.join(tm['not_held_out'])}.",
                "",
            ]
        for scheme, c in tm["classification"].items():
            lines.append(
                f"- skill classification {scheme}: micro {_num(c['micro_accuracy'])}, "
                f"macro {_num(c['macro_accuracy'])}{levels_text(c.get('skill_levels'))}"
            )
        for scheme, c in tm["classification"].items():
            # The whole protocol, its fallback caveat included, and the rows it covers: the
            # fallback rows' models saw the row's operator, which the nested sentence denies.
            text = " ".join(x for x in (c.get("protocol", ""), row_counts(c)) if x)
            if text:
                lines.append(f"- protocol {scheme}: {text}")
        for name, c in tm["spearman"].items():
            lines.append(f"- Spearman {name}: GRS {_num(c['grs'])}, skill {_num(c['skill'])}")
        lines += _gestures_markdown(tm)
        lines.append("")
    lines += ["## Published kinematics-only skill classification", ""]
    for p in m["published_skill_accuracy"]:
        lines.append(f"- {p['method']}: {p['accuracy']} ({p['note']})")
    if m.get("unlisted"):
        lines += ["", "## Kinematics files no meta file lists (not trials)", ""]
        lines += [f"- {path}" for path in m["unlisted"]]
    if m.get("clipped"):
        lines += ["", "## Transcription segments clipped to their recording's last frame", ""]
        lines += [
            f"- {c['path']} line {c['line']}: {c['start']}-{c['end']} read as "
            f"{c['start']}-{c['n_frames']}"
            for c in m["clipped"]
        ]
    if m["skipped"]:
        lines += ["", "## Skipped data files", ""]
        lines += [
            f"- {s['path']}{'' if s.get('line') is None else ' line ' + str(s['line'])}: "
            f"{s['reason']}"
            for s in m["skipped"]
        ]
    return "\n".join(lines) + "\n"


def _gestures_markdown(tm: dict[str, Any]) -> list[str]:
    """The rewards-per-gesture lines of a task's summary (none without them)."""

    g = tm.get("gestures")
    if not g:
        return []
    held, experts = g["held_out"], g["by_skill"].get("E", {})
    lines = [
        "",
        f"Rewards per gesture ({', '.join(g['vocabulary'])}): held-out experts' NLL/frame "
        f"{_num(experts.get('nll'))} vs {_num(experts.get('nll_single'))} for the single "
        f"reward; every held-out trial {_num(held['nll'])} vs {_num(held['nll_single'])}",
        "",
        "| gesture | own reward | frames | NLL/frame | single-reward NLL | gain E | gain I "
        "| gain N |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, e in g["by_gesture"].items():
        per = e["by_skill"]
        gains = " | ".join(_num(per.get(skill, {}).get("nll_gain")) for skill in "EIN")
        lines.append(
            f"| {name} | {own_reward_text(e)} | {int(e['frames'])} "
            f"| {_num(e['nll'])} | {_num(e['nll_single'])} | {gains} |"
        )
    lines.append("")
    for scheme, c in tm["classification"].items():
        if "gesture_features" in c:
            gf = c["gesture_features"]
            if gf.get("not_run"):
                lines.append(
                    f"- skill classification {scheme} with per-gesture scores: n/a (not run: "
                    f"{gf['not_run']})"
                )
                continue
            lines.append(
                f"- skill classification {scheme} with per-gesture scores: micro "
                f"{_num(gf['micro_accuracy'])}, macro {_num(gf['macro_accuracy'])}"
                + gesture_folds_text(gf.get("folds_with_gesture_columns"), gf.get("folds"))
            )
    return lines


def gesture_folds_text(with_columns: int | None, folds: int | None) -> str:
    """`` (per-gesture columns in n of k folds)``: how many folds' classifiers read one
    (the others read the usual features alone); empty for an older report."""
    if with_columns is None or folds is None:
        return ""
    return f" (per-gesture columns in {with_columns} of {folds} folds)"


def _num(v: Any) -> str:
    return "n/a" if v is None or v != v else f"{v:.3f}"
