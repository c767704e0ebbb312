"""The report as a list of sections, rendered to Markdown (figures beside it) or to one self-contained HTML."""

from __future__ import annotations

import base64
import html
import math
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pandas as pd


def format_number(value: float | None, digits: int = 2) -> str:
    """``digits`` decimals; counts (whole numbers of 10 or more, e.g. a budget of samples) without any."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "n/a"
    if float(value).is_integer() and abs(value) >= 10:
        return f"{value:.0f}"
    return f"{value:.{digits}f}"


@dataclass
class Section:
    """One part of the document, rendered to Markdown and HTML alike."""

    kind: str  # heading | text | table | figure | code
    content: Any
    level: int = 2
    caption: str = ""


def table_rows(frame: pd.DataFrame) -> tuple[list[str], list[list[str]]]:
    header = [str(c) for c in frame.columns]
    # A column of whole numbers (modes, budgets) is printed without decimals.
    whole_columns = {
        str(name)
        for name in frame.columns
        if pd.api.types.is_numeric_dtype(frame[name])
        and len(frame[name].dropna())
        and bool((frame[name].dropna() % 1 == 0).all())
    }
    body = []
    for _, row in frame.iterrows():
        cells = []
        for name, value in zip(header, row, strict=True):
            if isinstance(value, float) and name in whole_columns and not math.isnan(value):
                cells.append(f"{value:.0f}")
            elif isinstance(value, float):
                cells.append(format_number(value, 3))
            elif value is None or (isinstance(value, float) and math.isnan(value)):
                cells.append("")
            else:
                cells.append(str(value))
        body.append(cells)
    return header, body


#: the start of an HTML tag, comment or declaration (``<script``, ``</td``, ``<!--``), not a comparison ("a < b")
_TAG_START = re.compile(r"<(?=[A-Za-z/!?])")


def no_raw_html(text: str) -> str:
    """``text`` with every HTML tag start written as ``&lt;``: a result file's value (an error message, an
    axis value) is shown as text in ``report.md``, never run as HTML by a Markdown viewer (the HTML report
    escapes everything already). Text without tags is unchanged."""
    return _TAG_START.sub("&lt;", text)


def render_markdown(sections: Sequence[Section], figure_dir: str, figure_root: Path | None = None) -> str:
    """Markdown linking each figure as ``figure_dir/<name>`` (its path under ``figure_root`` when given,
    so that figures in subfolders, one per model, keep their folder). Raw HTML in any text is shown as
    text (:func:`no_raw_html`)."""
    lines: list[str] = []
    for section in sections:
        if section.kind == "heading":
            lines += ["#" * section.level + " " + no_raw_html(section.content), ""]
        elif section.kind == "text":
            lines += [no_raw_html(section.content), ""]
        elif section.kind == "table":
            header, body = table_rows(section.content)
            if section.caption:
                lines += [f"*{no_raw_html(section.caption)}*", ""]
            lines.append("| " + " | ".join(no_raw_html(cell) for cell in header) + " |")
            lines.append("|" + "---|" * len(header))
            lines += ["| " + " | ".join(no_raw_html(cell).replace("|", "\\|") for cell in row) + " |" for row in body]
            lines.append("")
        elif section.kind == "figure":
            path = Path(section.content)
            name = path.relative_to(figure_root).as_posix() if figure_root is not None else path.name
            caption = no_raw_html(section.caption)
            lines += [f"![{caption}]({figure_dir}/{name})", "", f"*{caption}*", ""]
        elif section.kind == "code":
            lines += ["```", section.content, "```", ""]
    return "\n".join(lines)


_CSS = """
body { font-family: system-ui, -apple-system, Segoe UI, Roboto, sans-serif; max-width: 1200px; margin: 2em auto;
       padding: 0 1em; color: #222; line-height: 1.45; }
table { border-collapse: collapse; margin: 0.5em 0 1.5em; font-size: 0.85em;
        display: block; max-width: 100%; overflow-x: auto; }
th, td { border: 1px solid #ccc; padding: 3px 8px; text-align: left; vertical-align: top; }
td { max-width: 36em; overflow-wrap: break-word; }
th { background: #f2f2f2; }
tr:nth-child(even) td { background: #fafafa; }
td.reproduced { background: #d9f2d9 !important; } td.not-reproduced { background: #f8d7d7 !important; }
td.not-enough-data { background: #eeeeee !important; color: #666; }
figure { margin: 1em 0 2em; } figure img { max-width: 100%; border: 1px solid #ddd; }
figcaption { font-size: 0.9em; color: #444; }
pre { background: #f6f6f6; padding: 0.8em; overflow-x: auto; font-size: 0.8em; }
"""


def render_html(sections: Sequence[Section], title: str) -> str:
    parts = [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        f"<title>{html.escape(title)}</title><style>{_CSS}</style></head><body>",
    ]
    for section in sections:
        if section.kind == "heading":
            level = min(max(section.level, 1), 6)
            parts.append(f"<h{level}>{html.escape(section.content)}</h{level}>")
        elif section.kind == "text":
            parts.append(f"<p>{html.escape(section.content)}</p>")
        elif section.kind == "table":
            header, body = table_rows(section.content)
            if section.caption:
                parts.append(f"<p><em>{html.escape(section.caption)}</em></p>")
            parts.append("<table><thead><tr>" + "".join(f"<th>{html.escape(h)}</th>" for h in header) + "</tr></thead>")
            parts.append("<tbody>")
            for row in body:
                cells = []
                for cell in row:
                    css = cell.replace(" ", "-") if cell in ("reproduced", "not reproduced", "not enough data") else ""
                    cls = f' class="{css}"' if css else ""
                    cells.append(f"<td{cls}>{html.escape(cell)}</td>")
                parts.append("<tr>" + "".join(cells) + "</tr>")
            parts.append("</tbody></table>")
        elif section.kind == "figure":
            data = base64.b64encode(Path(section.content).read_bytes()).decode("ascii")
            parts.append(
                f'<figure><img alt="{html.escape(section.caption)}" src="data:image/png;base64,{data}">'
                f"<figcaption>{html.escape(section.caption)}</figcaption></figure>"
            )
        elif section.kind == "code":
            parts.append(f"<pre>{html.escape(section.content)}</pre>")
    parts.append("</body></html>")
    return "\n".join(parts)


def insert_before_appendix(sections: Sequence[Section], extra: Sequence[Section]) -> list[Section]:
    """``sections`` with ``extra`` before the failed runs / run configs (at the end when neither is there)."""
    out = list(sections)
    where = next(
        (
            i
            for i, s in enumerate(out)
            if s.kind == "heading" and s.level == 2 and s.content in ("Failed runs", "Run configs")
        ),
        len(out),
    )
    return [*out[:where], *extra, *out[where:]]
