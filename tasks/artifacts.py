"""What each flow shows in the Prefect UI: artifact keys, tables and markdown from its result.

Pure builders (no Prefect here): each flow's last task publishes what they return
(flows/<verb>.py). Keys are per robot task or run, so the UI keeps a history of each one.
"""

from __future__ import annotations

import base64
import math
import re
from typing import TYPE_CHECKING

from storage.registry.models import BestRun, Evaluation, TrainingRun

if TYPE_CHECKING:  # the builders read these; importing them would import every stage
    from tasks.ingest import IngestSummary
    from tasks.pipeline import PreprocessSummary


def artifact_key(*parts: str) -> str:
    """A Prefect artifact key (lowercase letters, digits and dashes) from free text."""
    return re.sub(r"[^a-z0-9]+", "-", "-".join(parts).lower()).strip("-")


def ingest_rows(summary: IngestSummary) -> list[dict[str, str]]:
    return [
        {
            "task": r.task,
            "upload": r.name,
            "outcome": r.outcome,
            "recording": r.recording_id or "",
            "reason": r.error or "",
        }
        for r in summary.results
    ]


def dataset_markdown(summary: PreprocessSummary) -> str:
    lines = [f"# Dataset of `{summary.task}`", ""]
    if summary.dataset_id is None:
        lines.append("No dataset: every recording was left out.")
    else:
        lines += [
            "| dataset | episodes | frames | recordings | path |",
            "|---|---|---|---|---|",
            f"| `{summary.dataset_id}` | {summary.episodes} | {summary.frames} "
            f"| {len(summary.recordings)} | `{summary.dataset_path}` |",
        ]
    if summary.failures:
        lines += ["", "## Left out", "", "| recording | reason |", "|---|---|"]
        lines += [f"| `{rid}` | {reason} |" for rid, reason in summary.failures.items()]
    return "\n".join(lines)


def curve_svg(rows: list[dict], width: int = 480, height: int = 200) -> str:
    """A line plot of every numeric column of `rows` against `step`, each scaled to its range."""
    steps = [float(r["step"]) for r in rows]
    names = sorted({k for r in rows for k, v in r.items() if k != "step" and _is_number(v)})
    x0, x1 = min(steps), max(steps)
    lines, legend = [], []
    for i, name in enumerate(names):
        colour = _COLOURS[i % len(_COLOURS)]
        values = [float(r.get(name, float("nan"))) for r in rows]
        finite = [v for v in values if math.isfinite(v)]
        if not finite:
            continue
        lo, hi = min(finite), max(finite)
        points = " ".join(
            f"{10 + (width - 20) * (s - x0) / ((x1 - x0) or 1):.1f},"
            f"{height - 10 - (height - 20) * (v - lo) / ((hi - lo) or 1):.1f}"
            for s, v in zip(steps, values, strict=True)
            if math.isfinite(v)
        )
        lines.append(
            f'<polyline fill="none" stroke="{colour}" stroke-width="2" points="{points}"/>'
        )
        legend.append(f'<span style="color:{colour}">&#9632; {name} ({lo:.3g}-{hi:.3g})</span>')
    svg = (
        f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}">'
        f'<rect width="100%" height="100%" fill="white" stroke="#ccc"/>{"".join(lines)}</svg>'
    )
    data = base64.b64encode(svg.encode()).decode()
    return f"![training curves](data:image/svg+xml;base64,{data})\n\n" + " ".join(legend)


_COLOURS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2")


def _is_number(value: object) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def training_markdown(run: TrainingRun) -> str:
    rows = [r for r in run.metrics if "step" in r]
    lines = [
        f"# Training run `{run.id}`",
        "",
        f"dataset `{run.dataset_id}`, profile "
        f"`{run.profile}`, status **{run.status}**, checkpoint `{run.checkpoint}`",
        "",
    ]
    if not rows:
        return "\n".join([*lines, "No checkpoint yet."])
    columns = [
        "step",
        *sorted({k for r in rows for k, v in r.items() if k != "step" and _is_number(v)}),
    ]
    lines += [curve_svg(rows), "", "| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(_cell(r.get(c)) for c in columns) + " |" for r in rows]
    return "\n".join(lines)


def _cell(value: object) -> str:
    return f"{value:.4g}" if isinstance(value, float) else str(value if value is not None else "")


def evaluation_rows(evaluations: list[Evaluation]) -> list[dict[str, object]]:
    return [
        {
            "evaluation": e.id,
            "run": e.run_id,
            "task": e.task,
            "condition": e.condition,
            "successes": f"{e.successes}/{e.trials}",
            "success_rate": round(e.success_rate, 3),
            "ci95": f"{e.ci_low:.2f}-{e.ci_high:.2f}",
            "failures": ", ".join(f"{k}: {v}" for k, v in sorted(e.failures.items())),
        }
        for e in evaluations
    ]


def leaderboard_rows(
    evaluations: list[Evaluation], best: dict[str, BestRun]
) -> list[dict[str, object]]:
    """One row per (task, run): success rate per condition and their mean, best run first."""
    table: dict[tuple[str, str], dict[str, float]] = {}
    for e in evaluations:  # oldest first: a re-evaluation replaces the older number
        table.setdefault((e.task, e.run_id), {})[e.condition] = e.success_rate
    rows = [
        {
            "task": task,
            "run": run_id,
            "best": "yes" if task in best and best[task].run_id == run_id else "",
            "mean_success": round(sum(rates.values()) / len(rates), 3),
            **{c: round(r, 3) for c, r in sorted(rates.items())},
        }
        for (task, run_id), rates in table.items()
    ]
    return sorted(rows, key=lambda r: (r["task"], -float(r["mean_success"])))
