"""A tiny document model rendered twice, to Markdown and to self-contained HTML, so that both
files carry the same text, tables and figures.

Inline text may hold ``code`` spans in backticks; everything else is literal (escaped for HTML).
"""

from __future__ import annotations

import base64
import html
import re
from dataclasses import dataclass, field
from pathlib import Path


@dataclass
class Heading:
    level: int
    text: str


@dataclass
class Para:
    text: str


@dataclass
class Bullets:
    items: list[str]


@dataclass
class Code:
    text: str


@dataclass
class Table:
    header: list[str]
    rows: list[list[str]]
    bold: set[tuple[int, int]] = field(default_factory=set)  # (row, column) cells to set in bold
    caption: str = ""


@dataclass
class Image:
    path: str  # relative to the report directory
    caption: str


Block = Heading | Para | Bullets | Code | Table | Image

CSS = """
body { font-family: -apple-system, "Segoe UI", Helvetica, Arial, sans-serif; margin: 2em auto; max-width: 1200px;
       padding: 0 1em; color: #222; line-height: 1.45; }
h1 { border-bottom: 2px solid #444; padding-bottom: .2em; }
h2 { border-bottom: 1px solid #bbb; padding-bottom: .15em; margin-top: 1.8em; }
table { border-collapse: collapse; margin: .6em 0 1.2em 0; font-size: 0.9em; }
th, td { border: 1px solid #ccc; padding: .25em .6em; text-align: right; }
th { background: #f0f0f0; }
td.text, th:first-child { text-align: left; }
caption { caption-side: bottom; font-size: .85em; color: #555; text-align: left; padding-top: .3em; }
code, pre { background: #f5f5f5; font-family: Menlo, Consolas, monospace; font-size: .9em; }
pre { padding: .6em; overflow-x: auto; white-space: pre-wrap; }
figure { margin: 1em 0 1.6em 0; }
figure img { max-width: 100%; border: 1px solid #ddd; }
figcaption { font-size: .85em; color: #555; }
""".strip()

_CODE = re.compile(r"`([^`]+)`")


_NUMERIC = re.compile(r"^(n/a|—|not run|[-+]?\d)")


def numeric_columns(t: Table) -> list[bool]:
    """Columns whose every non-empty cell is a number (right-aligned); the rest are text."""
    cols = []
    for j in range(len(t.header)):
        cells = [row[j] for row in t.rows if j < len(row) and row[j]]
        cols.append(bool(cells) and all(_NUMERIC.match(c) for c in cells))
    return cols


def _md_inline(text: str) -> str:
    return text


def _md_cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def _html_inline(text: str) -> str:
    parts = _CODE.split(text)
    return "".join(f"<code>{html.escape(p)}</code>" if k % 2 else html.escape(p) for k, p in enumerate(parts))


def to_markdown(blocks: list[Block]) -> str:
    out: list[str] = []
    for b in blocks:
        if isinstance(b, Heading):
            out.append(f"{'#' * b.level} {b.text}\n")
        elif isinstance(b, Para):
            out.append(_md_inline(b.text) + "\n")
        elif isinstance(b, Bullets):
            out.append("\n".join(f"- {_md_inline(i)}" for i in b.items) + "\n")
        elif isinstance(b, Code):
            out.append(f"```\n{b.text}\n```\n")
        elif isinstance(b, Table):
            lines = ["| " + " | ".join(_md_cell(h) for h in b.header) + " |",
                     "|" + "|".join("---:" if num else "---" for num in numeric_columns(b)) + "|"]
            for i, row in enumerate(b.rows):
                cells = [f"**{_md_cell(c)}**" if (i, j) in b.bold and c else _md_cell(c) for j, c in enumerate(row)]
                lines.append("| " + " | ".join(cells) + " |")
            if b.caption:
                lines.append(f"\n*{b.caption}*")
            out.append("\n".join(lines) + "\n")
        elif isinstance(b, Image):
            out.append(f"![{b.caption}]({b.path})\n\n*{b.caption}*\n")
        else:  # pragma: no cover - the Block union is closed
            raise TypeError(type(b).__name__)
    return "\n".join(out)


def _data_uri(path: Path) -> str:
    return "data:image/png;base64," + base64.b64encode(path.read_bytes()).decode("ascii")


def to_html(blocks: list[Block], title: str, base: Path) -> str:
    """Self-contained HTML: inline CSS, PNGs embedded as data URIs (read from ``base``/path)."""
    body: list[str] = []
    for b in blocks:
        if isinstance(b, Heading):
            body.append(f"<h{b.level}>{_html_inline(b.text)}</h{b.level}>")
        elif isinstance(b, Para):
            body.append(f"<p>{_html_inline(b.text)}</p>")
        elif isinstance(b, Bullets):
            body.append("<ul>" + "".join(f"<li>{_html_inline(i)}</li>" for i in b.items) + "</ul>")
        elif isinstance(b, Code):
            body.append(f"<pre>{html.escape(b.text)}</pre>")
        elif isinstance(b, Table):
            num = numeric_columns(b)
            rows = ["<tr>" + "".join(f"<th>{_html_inline(h)}</th>" for h in b.header) + "</tr>"]
            for i, row in enumerate(b.rows):
                cells = []
                for j, c in enumerate(row):
                    inner = _html_inline(c)
                    cls = "" if j < len(num) and num[j] else ' class="text"'
                    cells.append(f"<td{cls}><b>{inner}</b></td>" if (i, j) in b.bold and c else f"<td{cls}>{inner}</td>")
                rows.append("<tr>" + "".join(cells) + "</tr>")
            cap = f"<caption>{_html_inline(b.caption)}</caption>" if b.caption else ""
            body.append(f"<table>{cap}{''.join(rows)}</table>")
        elif isinstance(b, Image):
            body.append(f'<figure><img src="{_data_uri(base / b.path)}" alt="{html.escape(b.caption, quote=True)}">'
                        f"<figcaption>{_html_inline(b.caption)}</figcaption></figure>")
        else:  # pragma: no cover
            raise TypeError(type(b).__name__)
    return ("<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n"
            f"<title>{html.escape(title)}</title>\n<style>\n{CSS}\n</style>\n</head>\n<body>\n"
            + "\n".join(body) + "\n</body>\n</html>\n")
