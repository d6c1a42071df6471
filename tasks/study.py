"""The paper's studies as plans and summaries (sections 4.2-4.4): which points a study trains and
evaluates, how many demonstrations make M minutes, what keys a point, and the success per point
pooled over training seeds. Pure functions; the study flows (flows/study.py) run them.

Minutes of demonstration are the recordings' whole length (walk-in, sweep, manipulation, hold):
the paper's x axis is data collection time.
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

from pydantic import BaseModel

from storage.registry.models import Evaluation, StudyPoint
from storage.studies import content_key

# Section 4.4's representation study: which input streams the policy sees.
REPRESENTATION: dict[str, tuple[str, ...]] = {
    "image only": ("model.use_ict=false",),
    "ICT only": ("model.use_image=false",),
    "image + ICT": (),
}
_HEADS = {
    "object motion": "model.object_motion",
    "2D trace": "model.trace_2d",
    "latent consistency": "model.latent_consistency",
}
# Section 4.4's auxiliary study: no head, each head alone, all three.
AUXILIARY: dict[str, tuple[str, ...]] = {
    "none": tuple(f"{key}=false" for key in _HEADS.values()),
    **{
        name: tuple(f"{other}=false" for other in _HEADS.values() if other != key)
        for name, key in _HEADS.items()
    },
    "all three": (),
}
# Evaluation settings that change how fast trials run, not what they measure.
NOT_IN_KEY = ("workers", "torch_threads", "camera_every")


class PointPlan(BaseModel, frozen=True):
    """One point to train (unless `minutes` is None: the run under study) and evaluate."""

    group: str  # the plot's panel
    label: str
    x: float | None = None  # minutes (data efficiency), the plot's x axis
    seed: int | None = None  # training seed
    minutes: float | None = None  # of demonstration in the point's dataset
    overrides: tuple[str, ...] = ()  # policy config key=value: the variant and the seed
    condition: str = "nominal"

    @property
    def name(self) -> str:
        """Its place in the study: two points of a study may be one experiment (one key)."""
        seed = "" if self.seed is None else f" / seed {self.seed}"
        return f"{self.group} / {self.label}{seed}"


def _seeded(seed: int, overrides: tuple[str, ...]) -> tuple[str, ...]:
    return (*overrides, f"train.seed={seed}")


def data_efficiency_plan(minutes: Sequence[float], seeds: int) -> list[PointPlan]:
    """Every (minutes, training seed), fewest minutes first."""
    return [
        PointPlan(group="minutes", label=f"{m:g} min", x=m, seed=s, minutes=m,
                  overrides=_seeded(s, ()))
        for m in sorted(minutes)
        for s in range(seeds)
    ]  # fmt: skip


def ablation_plan(
    representation_minutes: float, auxiliary_minutes: float, seeds: int
) -> list[PointPlan]:
    """The representation variants at `representation_minutes` (the paper: 30) and the
    auxiliary variants at `auxiliary_minutes` (the paper: 15), each per training seed."""
    studies = (
        ("representation", representation_minutes, REPRESENTATION),
        ("auxiliary heads", auxiliary_minutes, AUXILIARY),
    )
    return [
        PointPlan(group=f"{group} ({m:g} min)", label=label, seed=s, minutes=m,
                  overrides=_seeded(s, variant))
        for group, m, variants in studies
        for label, variant in variants.items()
        for s in range(seeds)
    ]  # fmt: skip


def conditions_plan(conditions: Sequence[str]) -> list[PointPlan]:
    """One point per condition, the nominal one first."""
    ordered = sorted(conditions, key=lambda c: c != "nominal")
    return [PointPlan(group="condition", label=c, condition=c) for c in ordered]


def point_key(
    dataset_id: str | None, run_id: str | None, config: dict | None, evaluation: dict[str, Any]
) -> str:
    """What a point trains (dataset and resolved policy config) or which run it takes, and how
    it is evaluated; equal keys are the same experiment."""
    return content_key({
        "dataset_id": dataset_id, "run_id": run_id, "config": config,
        "evaluation": {k: v for k, v in evaluation.items() if k not in NOT_IN_KEY},
    })  # fmt: skip


def episodes_for(durations_s: Sequence[float], minutes: float) -> int | None:
    """The fewest leading demonstrations whose durations add up to `minutes`; None when all of
    them fall short."""
    total = 0.0
    for count, duration in enumerate(durations_s, start=1):
        total += duration
        if total >= minutes * 60 - 1e-6:
            return count
    return None


def episodes_missing(durations_s: Sequence[float], minutes: float, nominal_s: float) -> int:
    """How many more demonstrations of about the mean length (`nominal_s` with none yet) reach
    `minutes`; 0 when the ones there do."""
    if episodes_for(durations_s, minutes) is not None:
        return 0
    mean = sum(durations_s) / len(durations_s) if durations_s else nominal_s
    return max(1, math.ceil((minutes * 60 - sum(durations_s)) / mean))


CSV_COLUMNS = ("group", "label", "x", "successes", "trials", "success_rate", "ci_low", "ci_high",
               "seed_rates", "runs", "evaluations")  # fmt: skip


@dataclass
class StudyRow:
    """One plotted point: a label's evaluations pooled over training seeds."""

    group: str
    label: str
    x: float | None
    successes: int
    trials: int
    ci_low: float  # 95% Wilson interval of the pooled trials
    ci_high: float
    seed_rates: list[float] = field(default_factory=list)  # one per training seed
    runs: list[str] = field(default_factory=list)
    evaluations: list[str] = field(default_factory=list)

    @property
    def success_rate(self) -> float:
        return self.successes / self.trials if self.trials else 0.0

    def as_row(self) -> dict[str, Any]:
        """The CSV's columns, JSON-ready."""
        return {c: getattr(self, c) for c in CSV_COLUMNS}


def summarise(
    points: Sequence[tuple[StudyPoint, Evaluation]],
    interval: Callable[[int, int], tuple[float, float]],
) -> list[StudyRow]:
    """The points grouped by (group, label, x) in the order they come, trials pooled over the
    training seeds; `interval(successes, trials)` is the Wilson interval."""
    rows: dict[tuple, StudyRow] = {}
    for point, evaluation in points:
        row = rows.setdefault(
            (point.group, point.label, point.x),
            StudyRow(point.group, point.label, point.x, 0, 0, 0.0, 1.0),
        )
        row.successes += evaluation.successes
        row.trials += evaluation.trials
        row.seed_rates.append(evaluation.success_rate)
        row.runs.append(point.run_id)
        row.evaluations.append(evaluation.id)
    for row in rows.values():
        row.ci_low, row.ci_high = interval(row.successes, row.trials)
    return list(rows.values())


def rows_csv(rows: Sequence[StudyRow]) -> str:
    """The study's table as CSV; lists (per training seed) are space-separated."""
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(CSV_COLUMNS)
    for r in rows:
        writer.writerow([
            r.group, r.label, "" if r.x is None else f"{r.x:g}", r.successes, r.trials,
            f"{r.success_rate:.4f}", f"{r.ci_low:.4f}", f"{r.ci_high:.4f}",
            " ".join(f"{rate:.4f}" for rate in r.seed_rates), " ".join(r.runs),
            " ".join(r.evaluations),
        ])  # fmt: skip
    return out.getvalue()
