"""A training run's one-page HTML report (`humanego report RUN`): its config, training curves,
offline metrics, success per condition with 95% Wilson intervals, and its failure modes with
a thumbnail of where each failed trial ended.

`report_html` builds the page from registry rows and thumbnails; `failure_thumbnails` reads the
trials' MP4s. Every image is a data URI inside the page: one file that opens anywhere, can be
mailed or attached to an issue, and does not break when it is moved or the evals folder is not.
"""

from __future__ import annotations

import io
from html import escape
from pathlib import Path
from typing import Any

from schemas.overrides import leaf_keys
from storage.registry.models import Evaluation, TrainingRun
from tasks.plots import (
    COUNTERS,
    PLAN_PREFIX,
    data_uri,
    is_number,
    success_png,
    training_curves_png,
)

THUMBNAIL_WIDTH = 320
Thumbnails = dict[str, bytes | None]  # a failed trial's mp4 path -> JPEG, None if it is missing


def failure_thumbnails(evaluations: list[Evaluation]) -> Thumbnails:
    """A JPEG of the last frame of every failed trial's MP4 (None where the MP4 is gone)."""
    mp4s = [t["mp4"] for e in evaluations for t in e.trials_detail if not t["success"]]
    return {mp4: video_thumbnail(Path(mp4)) if Path(mp4).exists() else None for mp4 in mp4s}


def video_thumbnail(mp4: Path, width: int = THUMBNAIL_WIDTH) -> bytes:
    """The last frame of `mp4` as a JPEG `width` pixels wide: where the trial ended up."""
    import av

    with av.open(str(mp4)) as container:
        stream = container.streams.video[0]
        if stream.duration is not None:  # decode from the last keyframe, not the first frame
            container.seek((stream.start_time or 0) + stream.duration, stream=stream)
        last = None
        for frame in container.decode(stream):
            last = frame
    if last is None:
        raise ValueError(f"{mp4}: no video frame to make a thumbnail of")
    height = round(last.height * width / last.width / 2) * 2
    buffer = io.BytesIO()
    last.reformat(width=width, height=height, format="rgb24").to_image().save(buffer, "JPEG")
    return buffer.getvalue()


def report_html(run: TrainingRun, evaluations: list[Evaluation], thumbnails: Thumbnails) -> str:
    """The page of `run`: `evaluations` are the ones to show (one per condition), `thumbnails`
    those of their failed trials (`failure_thumbnails`)."""
    sections = [
        _summary(run),
        _section("Training curves", _curves(run.metrics)),
        _section("Offline metrics", _offline_metrics(run.metrics)),
        _section("Success per condition", _success(run.id, evaluations)),
        _section("Failure modes", _failures(evaluations, thumbnails)),
        _section("Config", _config(run.config)),
    ]
    return (
        f"<!doctype html>\n<html lang='en'><head><meta charset='utf-8'>"
        f"<title>Run {escape(run.id)}</title><style>{STYLE}</style></head>"
        f"<body>{''.join(sections)}</body></html>\n"
    )


STYLE = """
body { font: 14px/1.4 system-ui, sans-serif; margin: 24px auto; max-width: 1100px; color: #222 }
h1 { font-size: 22px; margin-bottom: 4px } h2 { font-size: 17px; margin: 24px 0 8px;
  border-bottom: 1px solid #ddd } h3 { font-size: 14px; margin: 12px 0 6px }
table { border-collapse: collapse; font-size: 13px } td, th { padding: 2px 10px;
  border-bottom: 1px solid #eee; text-align: left }
code { font-size: 12px } .muted { color: #666 } img.plot { max-width: 100% }
.config { display: flex; gap: 24px; flex-wrap: wrap; align-items: flex-start }
.gallery { display: flex; gap: 12px; flex-wrap: wrap }
figure { margin: 0; width: 320px } figcaption { font-size: 12px; color: #444 }
"""


def _section(title: str, body: str) -> str:
    return f"<h2>{escape(title)}</h2>{body}"


def _summary(run: TrainingRun) -> str:
    wall_min = (run.updated_at - run.created_at).total_seconds() / 60
    facts = [
        ("dataset", run.dataset_id),
        ("profile", run.profile),
        ("status", run.status),
        ("code", run.code_version),
        ("started", f"{run.created_at:%Y-%m-%d %H:%M} UTC"),
        ("wall time", f"{wall_min:.1f} min"),
        ("checkpoint", run.checkpoint or "none yet"),
    ]
    error = f"<p><b>error:</b> {escape(run.error)}</p>" if run.error else ""
    return (
        f"<h1>Training run <code>{escape(run.id)}</code></h1><p class='muted'>"
        + " &middot; ".join(f"{k} <code>{escape(str(v))}</code>" for k, v in facts)
        + f"</p>{error}"
    )


def _curves(metrics: list[dict]) -> str:
    rows = [r for r in metrics if "step" in r]
    if not rows:
        return "<p>No checkpoint yet.</p>"
    png = training_curves_png(rows)
    return f"<img class='plot' alt='training curves' src='{data_uri(png)}'>"


def _offline_metrics(metrics: list[dict]) -> str:
    """The last checkpoint's metrics, each beside its plan variant."""
    if not metrics:
        return "<p>No checkpoint yet.</p>"
    last = metrics[-1]
    rows = [
        [escape(k), _number(v), _number(last.get(PLAN_PREFIX + k))]
        for k, v in last.items()
        if is_number(v) and k not in COUNTERS and not k.startswith(PLAN_PREFIX)
    ]
    head = ["metric", "sampled from noise", "plan (x0 = 0)"]
    caption = f"<p class='muted'>at the last checkpoint: step {last.get('step')}</p>"
    return caption + _table(head, rows)


def _success(run_id: str, evaluations: list[Evaluation]) -> str:
    if not evaluations:
        return f"<p>No evaluation yet: <code>humanego evaluate --run {escape(run_id)}</code></p>"
    rows = [
        [
            escape(e.task),
            escape(e.condition),
            f"{e.successes}/{e.trials}",
            f"{100 * e.success_rate:.0f}%",
            f"{100 * e.ci_low:.0f}-{100 * e.ci_high:.0f}%",
            f"<code>{escape(e.id)}</code>",
        ]
        for e in evaluations
    ]
    head = ["task", "condition", "successes", "rate", "95% Wilson", "evaluation"]
    png = success_png(evaluations)
    image = f"<img class='plot' alt='success per condition' src='{data_uri(png)}'>"
    return image + _table(head, rows)


def _failures(evaluations: list[Evaluation], thumbnails: Thumbnails) -> str:
    failed = [(e, t) for e in evaluations for t in e.trials_detail if not t["success"]]
    if not failed:
        return "<p>No failed trial.</p>"
    parts = []
    for mode in sorted({str(t["failure_mode"]) for _, t in failed}):
        of_mode = [(e, t) for e, t in failed if str(t["failure_mode"]) == mode]
        figures = "".join(_thumbnail(e, t, thumbnails.get(t["mp4"])) for e, t in of_mode)
        parts.append(
            f"<h3>{escape(mode)} ({len(of_mode)})</h3><div class='gallery'>{figures}</div>"
        )
    return "".join(parts)


def _thumbnail(e: Evaluation, trial: dict[str, Any], jpeg: bytes | None) -> str:
    video = escape(Path(trial["mp4"]).absolute().as_uri())
    caption = (
        f"{escape(e.condition)} &middot; seed {trial['seed']} &middot; "
        f"{trial['duration_s']:.1f} s &middot; <a href='{video}'>mp4</a>"
    )
    if jpeg is None:
        return (
            f"<figure><p class='muted'>MP4 missing</p><figcaption>{caption}</figcaption></figure>"
        )
    src = data_uri(jpeg, "image/jpeg")
    alt = f"{trial['failure_mode']}, seed {trial['seed']}"
    return (
        f"<figure><img class='thumbnail' alt='{escape(alt)}' src='{src}' "
        f"width='{THUMBNAIL_WIDTH}'><figcaption>{caption}</figcaption></figure>"
    )


def _config(config: dict[str, Any]) -> str:
    """A table per top-level section of the resolved config, side by side."""
    tables = []
    for section, values in config.items():
        if isinstance(values, dict):
            rows = [[escape(k), escape(str(_leaf(values, k)))] for k in leaf_keys(values)]
            tables.append(f"<div><h3>{escape(section)}</h3>{_table(['key', 'value'], rows)}</div>")
        else:
            tables.insert(
                0, f"<div><h3>{escape(section)}</h3><code>{escape(str(values))}</code></div>"
            )
    return f"<div class='config'>{''.join(tables)}</div>"


def _leaf(data: dict[str, Any], dotted: str) -> object:
    for key in dotted.split("."):
        data = data[key]
    return data


def _number(value: object) -> str:
    return f"{value:.4g}" if is_number(value) else ""


def _table(head: list[str], rows: list[list[str]]) -> str:
    """An HTML table; `head` is text, `rows` are HTML already escaped."""
    header = "".join(f"<th>{escape(h)}</th>" for h in head)
    body = "".join("<tr>" + "".join(f"<td>{c}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table><tr>{header}</tr>{body}</table>"
