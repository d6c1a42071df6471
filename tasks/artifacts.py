"""What each flow shows in the Prefect UI: artifact keys, tables and markdown from its result.

Pure builders (no Prefect here): each flow's last task publishes what they return
(flows/<verb>.py). Keys are per robot task or run, so the UI keeps a history of each one.
"""

from __future__ import annotations

import re
from typing import TYPE_CHECKING

from storage.registry.models import BestRun, Evaluation, TrainingRun
from tasks.plots import data_uri, is_number, success_png, training_curves_png

if TYPE_CHECKING:  # the builders read these; importing them would import every stage
    from tasks.ingest import IngestSummary
    from tasks.pipeline import PreprocessSummary
    from tasks.study import StudyRow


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
        *sorted({k for r in rows for k, v in r.items() if k != "step" and is_number(v)}),
    ]
    curves = data_uri(training_curves_png(rows))
    lines += [
        f"![training curves]({curves})",
        "",
        *_table([{c: r.get(c) for c in columns} for r in rows]),
    ]
    return "\n".join(lines)


def evaluation_markdown(run_id: str, of_run: list[Evaluation]) -> str:
    """The run's success per condition (the newest evaluation of each), plotted and tabled."""
    latest = latest_per_condition(of_run)
    return "\n".join([
        f"# Evaluations of `{run_id}`", "",
        f"![success per condition]({data_uri(success_png(latest))})", "",
        *_table(evaluation_rows(latest)),
    ])  # fmt: skip


def study_markdown(
    title: str, study_id: str, rows: list[StudyRow], png: bytes, paths: dict[str, str]
) -> str:
    """A study's plot and table, and where its PNG, SVG and CSV files are."""
    table = [
        {"group": r.group, "point": r.label, "successes": f"{r.successes}/{r.trials}",
         "success_rate": round(r.success_rate, 3), "ci95": f"{r.ci_low:.2f}-{r.ci_high:.2f}",
         "per_seed": " ".join(f"{rate:.2f}" for rate in r.seed_rates)}
        for r in rows
    ]  # fmt: skip
    heading, _, subtitle = title.partition("\n")  # the plot's title: its second line is small
    files = ", ".join(f"{kind.upper()} `{path}`" for kind, path in paths.items())
    return "\n".join([
        f"# {heading}", "", f"{subtitle}; study `{study_id}`; {files}", "",
        f"![{heading}]({data_uri(png)})", "", *(_table(table) if table else ["No point yet."]),
    ])  # fmt: skip


def latest_per_condition(evaluations: list[Evaluation]) -> list[Evaluation]:
    """The newest of each (task, condition) of `evaluations` (oldest first), nominal first."""
    latest = {(e.task, e.condition): e for e in evaluations}
    return sorted(latest.values(), key=lambda e: (e.task, e.condition != "nominal", e.condition))


def _table(rows: list[dict]) -> list[str]:
    """Markdown table lines of `rows` (the first row's keys are the columns)."""
    columns = list(rows[0])
    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    return lines + ["| " + " | ".join(_cell(r.get(c)) for c in columns) + " |" for r in rows]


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
