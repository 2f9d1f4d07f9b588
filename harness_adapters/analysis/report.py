"""The comparison report: one metrics table for several agents, as JSON, Markdown and HTML.

A report folder holds ``metrics.json`` (every agent's full metrics plus the table), ``table.md``
(the table printed by ``tagavlm demo``), ``metrics.png`` (bar chart), the episode maps
(``episodes/*.png``) and ``report.html``, which shows the table and the pictures together and
references the PNGs by relative path, so the folder can be moved or zipped as a whole.

Metric names follow DUET's ``metrics.json`` keys (``lengths``, ``nav_error``, ``sr``, ...); the
table uses the short names of the papers (TL, NE, OSR, SR, SPL, nDTW).
"""
from __future__ import annotations

import html
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

TABLE_COLUMNS: tuple[tuple[str, str], ...] = (
    ("TL", "lengths"),
    ("NE", "nav_error"),
    ("OSR", "oracle_sr"),
    ("SR", "sr"),
    ("SPL", "spl"),
    ("nDTW", "nDTW"),
)
"""(short name, DUET metrics.json key) of every table column, in display order."""
LOWER_IS_BETTER = frozenset({"NE"})
"""Columns where the smallest value is the best (TL has no better direction and is never bold)."""
NO_BEST = frozenset({"TL"})

REPORT_FILES = {
    "metrics": "metrics.json",
    "table": "table.md",
    "bars": "metrics.png",
    "html": "report.html",
    "episodes": "episodes",
}
"""File names inside a report folder."""


def table_row(metrics: Mapping[str, Any], source: str = "metrics") -> dict[str, float]:
    """Short-name table row from a DUET-keyed metrics mapping (e.g. the eval runner's metrics.json).

    Short names are accepted too, so a row can be passed through unchanged. ``source`` names the
    mapping in the error when a column is missing.
    """
    row = {}
    for short, duet_key in TABLE_COLUMNS:
        if duet_key in metrics:
            value = metrics[duet_key]
        elif short in metrics:
            value = metrics[short]
        else:
            raise KeyError(f"{source}: no '{duet_key}' (or '{short}') entry; keys are {sorted(metrics)}")
        try:
            row[short] = float(value)
        except (TypeError, ValueError):
            raise ValueError(f"{source}: '{duet_key}' is not a number: {value!r}") from None
    return row


def _best(rows: Mapping[str, Mapping[str, float]], column: str) -> float | None:
    if column in NO_BEST:
        return None
    values = [r[column] for r in rows.values() if column in r and not math.isnan(r[column])]
    if not values:
        return None
    return min(values) if column in LOWER_IS_BETTER else max(values)


def _cell(value: float) -> str:
    return "—" if math.isnan(value) else f"{value:.2f}"


def interval_header(column: str, reference: str) -> str:
    """Header of the column that follows ``column`` with each agent's paired interval against ``reference``."""
    return f"Δ{column} vs {reference} [95% CI]"


def markdown_table(rows: Mapping[str, Mapping[str, float]], bold_best: bool = False,
                   intervals: Mapping[str, Mapping[str, str]] | None = None, reference: str | None = None) -> str:
    """A Markdown table, one row per agent, columns aligned so it also reads well in a terminal.

    With ``bold_best`` the best value of each column is wrapped in ``**`` (for README/HTML use);
    leave it off for terminal output. ``intervals`` (agent -> column -> text, e.g. ``"SR": "+12.1
    [+8.0, +16.3]"``, from :mod:`harness_adapters.analysis.compare`) adds after each of those columns
    one with the agent's difference from ``reference``; agents without one (the reference) show "—".
    """
    if not rows:
        raise ValueError("no rows: the table needs at least one agent")
    columns = [short for short, _ in TABLE_COLUMNS]
    with_interval = sorted({c for ivs in (intervals or {}).values() for c in ivs}, key=columns.index)
    cells = []
    for agent, row in rows.items():
        line = [agent]
        for c in columns:
            value = float(row.get(c, math.nan))
            text = _cell(value)
            best = _best(rows, c) if bold_best else None
            if best is not None and not math.isnan(value) and value == best:
                text = f"**{text}**"
            line.append(text)
            if c in with_interval:
                line.append((intervals or {}).get(agent, {}).get(c, "—"))
        cells.append(line)
    header = ["agent"]
    for c in columns:
        header.append(c)
        if c in with_interval:
            header.append(interval_header(c, reference or "reference"))
    widths = [max(len(header[i]), *(len(r[i]) for r in cells)) for i in range(len(header))]

    def fmt(items: Sequence[str]) -> str:
        first = items[0].ljust(widths[0])
        return "| " + " | ".join([first] + [s.rjust(w) for s, w in zip(items[1:], widths[1:])]) + " |"

    rule = "| " + " | ".join(["-" * widths[0]] + ["-" * (w - 1) + ":" for w in widths[1:]]) + " |"
    return "\n".join([fmt(header), rule] + [fmt(r) for r in cells])


def html_table(rows: Mapping[str, Mapping[str, float]]) -> str:
    """The same table as an HTML ``<table>``; the best value of each column is bold."""
    if not rows:
        raise ValueError("no rows: the table needs at least one agent")
    columns = [short for short, _ in TABLE_COLUMNS]
    head = "".join(f"<th>{html.escape(c)}</th>" for c in ["agent"] + columns)
    body = []
    for agent, row in rows.items():
        tds = [f"<td>{html.escape(agent)}</td>"]
        for c in columns:
            value = float(row.get(c, math.nan))
            best = _best(rows, c)
            text = html.escape(_cell(value))
            if best is not None and not math.isnan(value) and value == best:
                text = f"<b>{text}</b>"
            tds.append(f'<td class="num">{text}</td>')
        body.append("<tr>" + "".join(tds) + "</tr>")
    return f"<table>\n<thead><tr>{head}</tr></thead>\n<tbody>\n" + "\n".join(body) + "\n</tbody>\n</table>"


@dataclass(frozen=True)
class ReportPaths:
    """Where :func:`write_report` put each file."""

    folder: Path
    metrics_json: Path
    table_md: Path
    bars_png: Path
    html: Path
    episode_pngs: tuple[Path, ...] = field(default_factory=tuple)


_HTML_STYLE = """
body { font-family: sans-serif; margin: 2em; max-width: 1400px; }
table { border-collapse: collapse; margin: 1em 0; }
th, td { border: 1px solid #ccc; padding: 4px 10px; }
td.num { text-align: right; font-variant-numeric: tabular-nums; }
.episodes { display: flex; flex-wrap: wrap; gap: 12px; }
.episodes figure { margin: 0; }
.episodes img { width: 420px; border: 1px solid #ddd; }
pre { background: #f6f6f6; padding: 8px; }
"""


def render_html(title: str, rows: Mapping[str, Mapping[str, float]], bars_png: str,
                episode_pngs: Sequence[tuple[str, str]], notes: Sequence[str] = ()) -> str:
    """report.html text; image paths are relative to the report folder, captions are escaped."""
    figures = "\n".join(
        f'<figure><img src="{html.escape(src)}" alt="{html.escape(caption)}">'
        f"<figcaption>{html.escape(caption)}</figcaption></figure>"
        for src, caption in episode_pngs
    )
    notes_html = "\n".join(f"<p>{html.escape(n)}</p>" for n in notes)
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>{html.escape(title)}</title>
<style>{_HTML_STYLE}</style></head>
<body>
<h1>{html.escape(title)}</h1>
{notes_html}
<h2>Metrics</h2>
{html_table(rows)}
<img src="{html.escape(bars_png)}" alt="metrics bar chart">
<h2>Episodes</h2>
<p>Top-down maps: grey = navigation graph, green = ground truth, blue arrows = agent,
red dashed = backtracking to a visited node, square = start, star = goal (dotted circle: success
radius), cross = where the agent stopped.</p>
<div class="episodes">
{figures}
</div>
</body></html>
"""


def write_report(
    folder: str | Path,
    agent_metrics: Mapping[str, Mapping[str, Any]],
    episode_pngs: Sequence[tuple[Path, str]] = (),
    title: str = "TagaVLM evaluation",
    notes: Sequence[str] = (),
    extra: Mapping[str, Any] | None = None,
    intervals: Mapping[str, Mapping[str, str]] | None = None,
    reference: str | None = None,
) -> ReportPaths:
    """Write metrics.json, table.md, metrics.png and report.html into ``folder``.

    ``agent_metrics`` maps an agent's display name to its DUET-keyed metrics (the eval runner's
    ``metrics.json``); ``episode_pngs`` are (already written PNG, caption) pairs, ideally inside
    ``folder/episodes``; ``extra`` is stored under ``"run"`` in metrics.json (config, timings);
    ``intervals`` / ``reference`` add the paired-interval columns to table.md (see :func:`markdown_table`).
    """
    from harness_adapters.analysis.plotting import plot_metrics_bars

    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    rows = {name: table_row(m, source=f"metrics of agent {name!r}") for name, m in agent_metrics.items()}
    paths = ReportPaths(
        folder=out,
        metrics_json=out / REPORT_FILES["metrics"],
        table_md=out / REPORT_FILES["table"],
        bars_png=out / REPORT_FILES["bars"],
        html=out / REPORT_FILES["html"],
        episode_pngs=tuple(Path(p) for p, _ in episode_pngs),
    )
    payload = {"table": rows, "agents": {k: dict(v) for k, v in agent_metrics.items()}, "run": dict(extra or {})}
    paths.metrics_json.write_text(json.dumps(payload, indent=2, sort_keys=False, default=str) + "\n", encoding="utf-8")
    paths.table_md.write_text(markdown_table(rows, bold_best=True, intervals=intervals, reference=reference) + "\n",
                              encoding="utf-8")
    plot_metrics_bars(rows, paths.bars_png, title=title)

    def rel(p: Path) -> str:
        try:
            return Path(p).resolve().relative_to(out.resolve()).as_posix()
        except ValueError:
            return Path(p).resolve().as_uri()

    page = render_html(title, rows, rel(paths.bars_png), [(rel(p), c) for p, c in episode_pngs], notes)
    paths.html.write_text(page, encoding="utf-8")
    return paths
