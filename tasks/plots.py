"""The figures people look at: registry rows (training checkpoints, evaluations, studies) -> PNG
(and a study's SVG) bytes.

One module for every plot the flows publish as artifacts and `humanego report` embeds. Figures
are drawn on matplotlib's Agg canvas without pyplot: no display, no global figure state, so
flows may plot from worker threads. matplotlib is imported inside the functions: the command
line's help and list commands must not pay for it.
"""

from __future__ import annotations

import base64
import io
import math
from collections.abc import Sequence
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from matplotlib.figure import Figure

    from storage.registry.models import Evaluation
    from tasks.study import StudyRow

# A checkpoint row holds the policy's metrics twice: sampled from noise, and as its plan
# (x0 = 0, what the robot executes); the two share a panel.
PLAN_PREFIX = "plan_"
COUNTERS = ("step", "epoch")  # where a checkpoint row is, not what it measured
DPI = 100


def data_uri(image: bytes, mime: str = "image/png") -> str:
    """`image` as a data URI, so markdown artifacts and the report carry their images inside."""
    return f"data:{mime};base64," + base64.b64encode(image).decode()


def training_curves_png(rows: Sequence[dict]) -> bytes:
    """Every numeric metric of the checkpoint `rows` against `step`, a panel per metric, the
    sampled and the plan variant of a metric on the same panel."""
    from matplotlib.figure import Figure
    from matplotlib.ticker import MaxNLocator

    steps = [r["step"] for r in rows]
    names = [k for k in dict.fromkeys(k for r in rows for k in r) if _plotted(rows, k)]
    families = list(dict.fromkeys(k.removeprefix(PLAN_PREFIX) for k in names))
    columns = min(3, len(families)) or 1
    panels = math.ceil(len(families) / columns) or 1
    fig = Figure(figsize=(3.6 * columns, 2.4 * panels), layout="constrained")
    axes = fig.subplots(panels, columns, squeeze=False).ravel()
    for ax, family in zip(axes, families, strict=False):
        for name, style, label in ((family, "-", "sampled"), (PLAN_PREFIX + family, "--", "plan")):
            if name in names:
                ax.plot(steps, [_number(r.get(name)) for r in rows], style, marker="o", ms=3,
                        label=label)  # fmt: skip
        ax.set_title(family.replace("_", " "), fontsize=10)
        ax.set_xlabel("step", fontsize=8)
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.tick_params(labelsize=8)
        ax.grid(alpha=0.3)
        if PLAN_PREFIX + family in names and family in names:
            ax.legend(fontsize=7)
    for ax in axes[len(families) :]:
        ax.set_visible(False)
    return _png(fig)


def success_png(evaluations: Sequence[Evaluation]) -> bytes:
    """Success rate per condition with its 95% Wilson interval (left), and what the failed
    trials failed of, as a share of the trials (right); one row per evaluation."""
    from matplotlib.figure import Figure

    labels = [f"{e.condition} ({e.successes}/{e.trials})" for e in evaluations]
    if len({e.task for e in evaluations}) > 1:
        labels = [f"{e.task} / {label}" for e, label in zip(evaluations, labels, strict=True)]
    y = list(range(len(evaluations)))
    fig = Figure(figsize=(9, 1.2 + 0.45 * len(evaluations)), layout="constrained")
    rates, modes = fig.subplots(1, 2, sharey=True)
    rate = [e.success_rate for e in evaluations]
    # max: a Wilson bound at 0 or 1 can miss the rate by a rounding error of the wrong sign
    error = [[max(0.0, r - e.ci_low) for r, e in zip(rate, evaluations, strict=True)],
             [max(0.0, e.ci_high - r) for r, e in zip(rate, evaluations, strict=True)]]  # fmt: skip
    rates.errorbar(rate, y, xerr=error, fmt="o", color="#1f77b4", capsize=4)
    rates.set(xlim=(-0.02, 1.02), yticks=y, xlabel="success rate (95% Wilson interval)")
    rates.set_yticklabels(labels, fontsize=9)
    rates.invert_yaxis()
    rates.grid(axis="x", alpha=0.3)
    left = [0.0] * len(evaluations)
    for mode in sorted({m for e in evaluations for m, n in e.failures.items() if n}):
        share = [e.failures.get(mode, 0) / e.trials for e in evaluations]
        modes.barh(y, share, left=left, label=mode.replace("_", " "))
        left = [a + b for a, b in zip(left, share, strict=True)]
    modes.set(xlim=(0, 1), xlabel="share of trials failed, by failure mode")
    modes.grid(axis="x", alpha=0.3)
    if any(left):
        modes.legend(fontsize=8, loc="lower left", bbox_to_anchor=(0, 1), ncols=3, frameon=False)
    return _png(fig)


def study_plots(rows: Sequence[StudyRow], title: str) -> tuple[bytes, bytes]:
    """A study's success rate per point with its 95% Wilson interval (trials pooled over the
    training seeds, each seed's own rate a small dot beside it), as PNG and SVG: against minutes
    when every point has an x (data efficiency), else a panel per group, with the nominal
    condition's rate as a dashed line in a conditions study."""
    from matplotlib.figure import Figure

    groups = list(dict.fromkeys(r.group for r in rows))
    numeric = all(r.x is not None for r in rows)
    sizes = [1] if numeric else [sum(r.group == g for r in rows) for g in groups]
    fig = Figure(figsize=(max(5.0, 1.1 * sum(sizes) + 2), 4), layout="constrained")
    axes = fig.subplots(1, len(sizes), sharey=True, squeeze=False, width_ratios=sizes).ravel()
    for ax, group in zip(axes, [None] if numeric else groups, strict=True):
        shown = [r for r in rows if group is None or r.group == group]
        x = [r.x if numeric else i for i, r in enumerate(shown)]
        rate = [r.success_rate for r in shown]
        # max: a Wilson bound at 0 or 1 can miss the rate by a rounding error of the wrong sign
        error = [[max(0.0, r.success_rate - r.ci_low) for r in shown],
                 [max(0.0, r.ci_high - r.success_rate) for r in shown]]  # fmt: skip
        several = any(len(r.seed_rates) > 1 for r in shown)
        label = "pooled over training seeds" if several else "success"
        ax.errorbar(x, rate, yerr=error, fmt="o-" if numeric else "o", color="#1f77b4",
                    capsize=4, label=label)  # fmt: skip
        if several:
            offset = 0.0 if numeric else 0.15
            seeds = [(xi + offset, s) for xi, r in zip(x, shown, strict=True) for s in r.seed_rates]
            ax.plot(*zip(*seeds, strict=True), ".", color="#7f7f7f", label="one training seed")
        nominal = [r for r in shown if r.group == "condition" and r.label == "nominal"]
        if nominal:
            ax.axhline(nominal[0].success_rate, ls="--", color="#7f7f7f", label="nominal")
        ax.set(ylim=(-0.02, 1.02), xticks=x)
        ax.margins(x=0.08 if numeric else 0.15)
        if numeric:
            ax.set_xlabel("minutes of human demonstration")
        else:
            ax.set_title(group, fontsize=10)
            ax.set_xticklabels([f"{r.label}\n({r.successes}/{r.trials})" for r in shown],
                               fontsize=8, rotation=20)  # fmt: skip
        ax.grid(axis="y", alpha=0.3)
    axes[0].set_ylabel("success rate (95% Wilson interval)")
    axes[0].legend(fontsize=8, loc="best")
    fig.suptitle(title, fontsize=10)
    return _png(fig), _save(fig, "svg")


def _plotted(rows: Sequence[dict], key: str) -> bool:
    return key not in COUNTERS and any(math.isfinite(_number(r.get(key))) for r in rows)


def is_number(value: object) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _number(value: object) -> float:
    """A metric as a float; anything else (None, text) is NaN, which matplotlib leaves out."""
    return float(value) if is_number(value) else math.nan  # type: ignore[arg-type]


def _png(fig: Figure) -> bytes:
    return _save(fig, "png")


def _save(fig: Figure, format: str) -> bytes:
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    FigureCanvasAgg(fig)  # Agg, whatever backend the process chose
    buffer = io.BytesIO()
    fig.savefig(buffer, format=format, dpi=DPI)
    return buffer.getvalue()
