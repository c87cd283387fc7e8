"""The JIGSAWS evaluation as one self-contained HTML page (``report.html``).

Per task: the skill table (held-out NLL per frame, its state-free baseline and the gain, the
rationality, alarms), the classification under each scheme beside its state-free control,
the Spearman correlations with GRS, with rewards per gesture their section (held-out NLL
per gesture beside the single reward's, gains and rationality by skill, the classifier
with per-gesture scores), the figures (learning curves, alarm timeline, GRS scatter,
rationality, per gesture), the skipped files and the protocol. Figures are embedded as base64
``data:`` URIs and there is no script or link, so the page opens anywhere without a
network. Built with the standard library only (``html.escape`` and string templates), from
``metrics.json``'s dictionary and the PNG bytes the caller already wrote.
"""

from __future__ import annotations

import base64
import html
import math
from collections.abc import Mapping, Sequence
from string import Template
from typing import Any

__all__ = ["FIGURES", "own_reward_text", "render_report", "row_counts"]

# The figures of one task, in page order: (file-name prefix, caption).
FIGURES = (
    ("curves", "NLL per frame by skill over training epochs (held-out groups)"),
    ("alarms", "Alarm timeline of the least skilled operator's trial with the most alarms"),
    ("grs", "Per-trial score against GRS"),
    ("rationality", "Per-trial rationality beta_hat by skill"),
    ("gestures", "Rewards per gesture: what each adds to the held-out NLL, and gain by skill"),
)

_PAGE = Template(
    """<!DOCTYPE html>
<html lang="en">
<head>
<meta charset="utf-8">
<title>$title</title>
<style>
body { font-family: sans-serif; margin: 2em auto; max-width: 70em; color: #222; }
table { border-collapse: collapse; margin: 0.5em 0 1.5em; }
th, td { border: 1px solid #bbb; padding: 0.25em 0.6em; text-align: right; }
th:first-child, td:first-child { text-align: left; }
figure { display: inline-block; margin: 0.5em; max-width: 33em; vertical-align: top; }
img { max-width: 100%; }
.protocol { background: #f4f4f4; padding: 0.6em 1em; }
</style>
</head>
<body>
<h1>$title</h1>
<p>$source</p>
$tasks
<h2>Published kinematics-only skill classification</h2>
$published
<h2>All skipped data files</h2>
$skipped
</body>
</html>
"""
)

_TASK = Template(
    """<section id="$anchor">
<h2>$task</h2>
<h3>Protocol</h3>
$protocol
<h3>Scores by skill (held out)</h3>
$skill
$skill_user_out
<h3>Skill classification</h3>
$classification
<h3>Spearman correlation with GRS</h3>
$spearman
$gestures
<h3>Figures</h3>
$figures
<h3>Skipped files</h3>
$skipped
</section>
"""
)


def _num(v: Any, digits: int = 3) -> str:
    if v is None:
        return "n/a"
    if isinstance(v, bool):
        return str(v)
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return "n/a" if not math.isfinite(v) else f"{v:.{digits}f}"
    return str(v)


def _table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    """An HTML table; every cell escaped. A table without rows says so in one cell."""
    head = "".join(f"<th>{html.escape(h)}</th>" for h in header)
    if not rows:
        rows = [["none", *([""] * (len(header) - 1))]]
    body = "\n".join(
        "<tr>" + "".join(f"<td>{html.escape(_num(c))}</td>" for c in r) + "</tr>" for r in rows
    )
    return f"<table>\n<tr>{head}</tr>\n{body}\n</table>"


_SKILL_KEYS = (
    ("trials", "trials"),
    ("nll", "NLL/frame"),
    ("baseline_nll", "state-free NLL"),
    ("nll_gain", "gain (nats/frame)"),
    ("beta_hat", "beta_hat"),
    ("alarms_per_min", "alarms/min"),
)


def _skill_table(by_skill: Mapping[str, Mapping[str, Any]]) -> str:
    header = ["skill", *(label for _, label in _SKILL_KEYS)]
    rows = [
        [skill, *(e.get(k, math.nan) for k, _ in _SKILL_KEYS)]
        for skill, e in by_skill.items()
        if e.get("trials")
    ]
    return _table(header, rows)


def _classification_table(classification: Mapping[str, Mapping[str, Any]]) -> str:
    rows = []
    for scheme, c in classification.items():
        free = c.get("state_free", {})
        rows.append(
            [
                scheme,
                c.get("micro_accuracy"),
                c.get("macro_accuracy"),
                free.get("micro_accuracy", math.nan),
                free.get("macro_accuracy", math.nan),
                c.get("test_rows", math.nan),
                ", ".join(c.get("skill_levels") or ()),  # chance macro is 1 / their number
                c.get("fits", math.nan),
            ]
        )
    header = [
        "scheme",
        "micro accuracy",
        "macro accuracy",
        "state-free micro",
        "state-free macro",
        "test trials",
        "skill levels",
        "fits",
    ]
    return _table(header, rows)


def _gestures_section(tm: Mapping[str, Any]) -> str:
    """The rewards-per-gesture section (``metrics["gestures"]``); empty without it."""
    g = tm.get("gestures")
    if not g:
        return ""
    held = g.get("held_out", {})
    experts = g.get("by_skill", {}).get("E", {})
    lead = (
        "<p>One VR function per gesture of a model's training trials (the all-experts "
        f"model's: {html.escape(', '.join(g.get('vocabulary', [])) or 'none')}; a held-out "
        "frame is scored by its fold's model, whose gestures are in the 'own reward' column; "
        "other frames: the shared one). Held-out experts' NLL per frame "
        f"{_num(experts.get('nll'))} against {_num(experts.get('nll_single'))} for the single "
        f"reward (gain {_num(experts.get('nll_gain_single'))} nats/frame); every held-out "
        f"trial: {_num(held.get('nll'))} against {_num(held.get('nll_single'))}.</p>"
    )
    skills = ("E", "I", "N")
    rows = []
    for name, e in g.get("by_gesture", {}).items():
        per = e.get("by_skill", {})
        rows.append(
            [
                name,
                own_reward_text(e),
                int(e.get("frames", 0)),
                e.get("nll"),
                e.get("nll_single"),
                *(per.get(s, {}).get("nll_gain", math.nan) for s in skills),
                *(per.get(s, {}).get("beta_hat", math.nan) for s in skills),
            ]
        )
    header_g = [
        "gesture",
        "own reward",
        "frames",
        "NLL/frame",
        "single-reward NLL",
        *(f"gain {s}" for s in skills),
        *(f"beta_hat {s}" for s in skills),
    ]
    accuracy = []
    for scheme, c in tm.get("classification", {}).items():
        gf = c.get("gesture_features")
        if gf is None:
            continue
        folds = gf.get("folds")
        with_columns = gf.get("folds_with_gesture_columns")
        accuracy.append(
            [
                scheme,
                gf.get("micro_accuracy"),
                gf.get("macro_accuracy"),
                _feature_count(gf.get("features", [])),
                "" if folds is None else f"{with_columns} of {folds}",
                # Without a per-gesture column it would be the usual classifier again.
                f"not run: {gf['not_run']}" if gf.get("not_run") else "",
            ]
        )
    header = [
        "scheme",
        "micro accuracy",
        "macro accuracy",
        "features per fold",
        "folds with per-gesture columns",
        "note",
    ]
    return (
        "<h3>Rewards per gesture (held out)</h3>\n"
        + lead
        + "\n"
        + _table(header_g, rows)
        + "\n<p>Skill classification with the per-gesture scores added:</p>\n"
        + _table(header, accuracy)
    )


def own_reward_text(e: Mapping[str, Any]) -> str:
    """Whether a gesture's held-out frames had its own reward (``gestures.by_gesture``'s
    entry): ``yes``, ``partly`` or ``shared``, with the folds whose models have its head
    of the folds that scored its frames (the fold models, not the all-experts model,
    scored them); an older report without the fold counts: ``yes`` or ``shared``. Shared
    by ``report.html`` and ``summary.md``."""
    if "scored_folds" not in e:
        return "yes" if e.get("own_reward") else "shared"
    n, k = int(e.get("own_reward_folds", 0)), int(e["scored_folds"])
    word = "yes" if e.get("own_reward") else "shared" if n == 0 else "partly"
    return f"{word} ({n} of {k} folds)"


def _feature_count(features: Any) -> str:
    """How many features the classifier read: one count, or the range over its folds
    (``classify_skill``'s features per held-out group)."""
    per_fold = features.values() if isinstance(features, dict) else [features]
    counts = sorted({len(v) for v in per_fold}) or [0]
    return str(counts[0]) if len(counts) == 1 else f"{counts[0]}-{counts[-1]}"


def _spearman_table(tm: Mapping[str, Any]) -> str:
    sto = tm.get("spearman", {})
    uo = tm.get("spearman_user_out", {})
    rows = [
        [name, c.get("grs"), c.get("skill"), uo.get(name, {}).get("grs", math.nan)]
        for name, c in sto.items()
    ]
    header = ["score", "GRS (supertrial-out)", "skill (supertrial-out)", "GRS (user-out)"]
    return _table(header, rows)


def _protocol(tm: Mapping[str, Any]) -> str:
    """Each scheme's protocol, as paragraphs: the whole text, its caveats included (the
    fallback rows, whose models saw the row's own operator, are what the nested sentence
    does not cover), and the row counts behind it (``row_counts``)."""
    parts = []
    for scheme, c in tm.get("classification", {}).items():
        text = str(c.get("protocol", "")).strip()
        text = text if not text or text.endswith(".") else text + "."
        counts = row_counts(c)
        more = f" {counts}" if counts else ""
        parts.append(
            f'<p class="protocol"><b>{html.escape(scheme)}.</b> {html.escape(text + more)}</p>'
        )
    return "\n".join(parts) or "<p>No classification was run.</p>"


def row_counts(c: Mapping[str, Any]) -> str:
    """The sentence on a scheme's classifier rows (``classification[scheme]``): test and
    training rows, and how many training rows were fallback rows (scored by models that
    saw the row's own operator) or dropped; empty where the metrics hold no counts (an
    older report). Shared by ``report.html`` and ``summary.md``."""
    if "training_rows" not in c:
        return ""
    fallback = int(c.get("fallback_rows", 0))
    text = (
        f"Classifier rows: {_num(c.get('test_rows'))} test, {_num(c.get('training_rows'))} "
        f"training; fallback rows: {fallback} of {_num(c.get('training_rows'))} training rows"
    )
    if fallback:
        # The nested sentence of the protocol does not hold for these rows: say so here.
        text += " (scored by models that left out the row's supertrial, not its operator)"
    dropped = int(c.get("dropped_rows", 0))
    if dropped:
        text += f"; {dropped} dropped (no expert model could score them)"
    return text + "."


def _figure(png: bytes, caption: str) -> str:
    data = base64.b64encode(png).decode("ascii")
    alt = html.escape(caption, quote=True)
    return (
        f'<figure><img alt="{alt}" src="data:image/png;base64,{data}">'
        f"<figcaption>{html.escape(caption)}</figcaption></figure>"
    )


def _skipped_table(skipped: Sequence[Mapping[str, Any]]) -> str:
    rows = [
        [s.get("path"), "" if s.get("line") is None else s["line"], s.get("reason")]
        for s in skipped
    ]
    return _table(["file", "line", "reason"], rows)


def _task_section(
    task: str,
    tm: Mapping[str, Any],
    images: Mapping[str, bytes],
    skipped: Sequence[Mapping[str, Any]],
) -> str:
    user_out = tm.get("by_skill_user_out")
    skill_uo = ""
    if user_out:
        skill_uo = "<p>Leave-one-user-out (each operator held out):</p>\n" + _skill_table(user_out)
    figures = "\n".join(
        _figure(images[name], caption) for name, caption in FIGURES if name in images
    )
    return _TASK.substitute(
        anchor=html.escape(task, quote=True),
        task=html.escape(task),
        protocol=_protocol(tm),
        skill="<p>Leave-one-supertrial-out (the paper's scheme):</p>\n"
        + _skill_table(tm.get("by_skill", {})),
        skill_user_out=skill_uo,
        classification=_classification_table(tm.get("classification", {})),
        spearman=_spearman_table(tm),
        gestures=_gestures_section(tm),
        figures=figures or "<p>No figures.</p>",
        skipped=_skipped_table(skipped),
    )


def render_report(metrics: Mapping[str, Any], images: Mapping[str, Mapping[str, bytes]]) -> str:
    """The page for ``metrics`` (``run_jigsaws``' metrics, as in ``metrics.json``).

    ``images[task][name]``: the PNG bytes of figure ``name`` (``FIGURES``' prefixes) of
    each task; figures not given are left out. Returns the HTML text (UTF-8 safe).
    """
    source = metrics.get("source", {})
    if source.get("synthetic"):
        what = f"Synthetic data (scale {source.get('scale')}, seed {source.get('seed')})."
        if source.get("root"):
            what = f"Synthetic data from {source['root']} (vrirl jigsaws synth: scale "
            what += f"{source.get('scale')}, seed {source.get('seed')})."
    else:
        what = f"Data: {source.get('root', 'JIGSAWS')}."
    seconds = metrics.get("total_seconds", metrics.get("seconds"))
    what += f" Run time {_num(seconds, 0)} s; action vocabulary: {metrics.get('vocabulary')}."
    every = list(metrics.get("skipped", []))
    tasks = "\n".join(
        _task_section(
            task, tm, images.get(task, {}), [s for s in every if task in str(s.get("path"))]
        )
        for task, tm in metrics.get("tasks", {}).items()
    )
    published = _table(
        ["method", "accuracy", "note"],
        [
            [p.get("method"), p.get("accuracy"), p.get("note")]
            for p in metrics.get("published_skill_accuracy", [])
        ],
    )
    skipped = _skipped_table(every)
    return _PAGE.substitute(
        title="JIGSAWS evaluation",
        source=html.escape(what),
        tasks=tasks,
        published=published,
        skipped=skipped,
    )
