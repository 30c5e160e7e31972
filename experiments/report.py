"""A single self-contained HTML report: inline CSS, PNGs as base64 data URIs.

A report is a title plus a list of :class:`Section` s.  A section has a
heading, an optional explanation (what the metric means, how to read the
plot) and a list of blocks, each one of:

* ``str`` -- a paragraph (escaped; blank lines split paragraphs);
* :class:`Table` -- a table from rows of dicts, a dict of columns, a dict of
  key/value pairs, or a list of lists;
* :class:`Image` -- a PNG (path or bytes), embedded as a data URI;
* :class:`Section` -- a subsection.

Plain dicts ``{"heading": ..., "explanation": ..., "blocks": [...]}`` are
accepted for sections.  All text is escaped with :func:`html.escape`; no
external asset (font, script, stylesheet, image) is referenced.
"""

from __future__ import annotations

import base64
import dataclasses
import html
import json
import math
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Union

from hhmm_jax.fileio import atomic_write_text
from hhmm_jax.provenance import environment_line

CSS = """
body { font-family: -apple-system, "Segoe UI", Helvetica, Arial, sans-serif; color: #222;
       max-width: 1100px; margin: 2em auto; padding: 0 1.2em; line-height: 1.5; }
h1 { border-bottom: 2px solid #345; padding-bottom: .3em; }
h2 { border-bottom: 1px solid #ccd; padding-bottom: .2em; margin-top: 2em; }
h3, h4 { margin-top: 1.5em; }
p.subtitle { color: #555; margin-top: -.5em; }
p.explanation { background: #f4f6fa; border-left: 4px solid #89a; padding: .5em .8em; }
nav.toc { background: #fafafa; border: 1px solid #e3e3e3; padding: .5em 1.2em; }
nav.toc ul { margin: .3em 0; }
table { border-collapse: collapse; margin: .8em 0; font-size: .9em; }
th, td { border: 1px solid #d5d8dc; padding: .25em .6em; text-align: right; }
th { background: #eef1f5; }
td.text, th.text { text-align: left; }
caption { caption-side: top; text-align: left; font-weight: 600; padding-bottom: .3em; }
figure { margin: 1em 0; }
figure img { max-width: 100%; height: auto; border: 1px solid #eee; }
figcaption { color: #555; font-size: .9em; }
footer { color: #777; font-size: .85em; margin-top: 3em; border-top: 1px solid #ddd; }
"""


@dataclasses.dataclass(frozen=True)
class Table:
    """A table block.

    ``data`` is one of: a list of dicts (one row each; columns = union of the
    keys in first-seen order), a dict of equal-length lists (columns), a dict
    of scalars (a two-column key / value table), or a list of lists (rows;
    give ``columns`` for a header).  Floats are printed with
    ``float_digits`` significant digits, NaN / None as an en dash, nested
    lists / dicts as compact JSON.
    """

    data: Any
    caption: str = ""
    columns: Sequence[str] | None = None
    float_digits: int = 3


@dataclasses.dataclass(frozen=True)
class Image:
    """An image block: ``source`` is a PNG path or PNG bytes."""

    source: Union[str, Path, bytes]
    caption: str = ""
    alt: str = ""


@dataclasses.dataclass(frozen=True)
class Section:
    """A heading, an optional explanation and a list of blocks."""

    heading: str
    explanation: str = ""
    blocks: Sequence[Any] = ()


Block = Union[str, Table, Image, Section]


def _slug(text: str, used: set[str]) -> str:
    base = re.sub(r"[^a-z0-9]+", "-", text.lower()).strip("-") or "section"
    slug, i = base, 2
    while slug in used:
        slug, i = f"{base}-{i}", i + 1
    used.add(slug)
    return slug


def format_cell(value: Any, float_digits: int = 3) -> str:
    """A table cell as escaped text."""
    if value is None:
        return "&ndash;"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if hasattr(value, "item") and not isinstance(value, (list, tuple, dict)) and getattr(value, "ndim", 0) == 0:
        value = value.item()
    if isinstance(value, float):
        if not math.isfinite(value):
            return "&ndash;" if math.isnan(value) else html.escape(str(value))
        return html.escape(f"{value:.{float_digits}g}")
    if isinstance(value, (list, tuple, dict)) or hasattr(value, "tolist"):
        from experiments.metrics import to_jsonable

        return html.escape(json.dumps(to_jsonable(value), separators=(",", ":")))
    return html.escape(str(value))


def _table_rows(table: Table) -> tuple[list[str] | None, list[list[Any]]]:
    data = table.data
    if isinstance(data, Mapping):
        values = list(data.values())
        if values and all(isinstance(v, (list, tuple)) or hasattr(v, "tolist") for v in values):
            columns = [str(k) for k in data]
            cols = [list(v.tolist() if hasattr(v, "tolist") else v) for v in values]
            if len({len(c) for c in cols}) > 1:
                raise ValueError("dict-of-columns table needs equal-length columns")
            return columns, [list(row) for row in zip(*cols)]
        columns = list(table.columns) if table.columns else ["name", "value"]
        return columns, [[k, v] for k, v in data.items()]
    rows = list(data)
    if rows and all(isinstance(r, Mapping) for r in rows):
        columns = list(table.columns) if table.columns else list(dict.fromkeys(k for r in rows for k in r))
        return [str(c) for c in columns], [[r.get(c) for c in columns] for r in rows]
    return (list(table.columns) if table.columns else None), [list(r) for r in rows]


def render_table(table: Table) -> str:
    """HTML ``<table>`` for a :class:`Table` (text columns left-aligned)."""
    columns, rows = _table_rows(table)
    parts = ["<table>"]
    if table.caption:
        parts.append(f"<caption>{html.escape(table.caption)}</caption>")
    if columns is not None:
        parts.append("<thead><tr>" + "".join(f'<th class="text">{html.escape(str(c))}</th>' for c in columns)
                     + "</tr></thead>")
    parts.append("<tbody>")
    for row in rows:
        cells = []
        for value in row:
            css = "" if isinstance(value, (int, float)) and not isinstance(value, bool) else ' class="text"'
            cells.append(f"<td{css}>{format_cell(value, table.float_digits)}</td>")
        parts.append("<tr>" + "".join(cells) + "</tr>")
    parts.append("</tbody></table>")
    return "\n".join(parts)


def image_data_uri(source: Union[str, Path, bytes]) -> str:
    """``data:image/png;base64,...`` for a PNG path or PNG bytes."""
    data = source if isinstance(source, bytes) else Path(source).read_bytes()
    if not data.startswith(b"\x89PNG\r\n\x1a\n"):
        raise ValueError("only PNG images are supported")
    return "data:image/png;base64," + base64.b64encode(data).decode("ascii")


def render_image(image: Image) -> str:
    """HTML ``<figure>`` with the image embedded as a data URI."""
    alt = image.alt or image.caption or "figure"
    parts = [f'<figure><img src="{image_data_uri(image.source)}" alt="{html.escape(alt, quote=True)}">']
    if image.caption:
        parts.append(f"<figcaption>{html.escape(image.caption)}</figcaption>")
    parts.append("</figure>")
    return "".join(parts)


def render_paragraphs(text: str, css_class: str = "") -> str:
    """Escaped ``<p>`` elements; blank lines separate paragraphs."""
    attr = f' class="{css_class}"' if css_class else ""
    chunks = [c.strip() for c in re.split(r"\n\s*\n", text) if c.strip()]
    return "\n".join(f"<p{attr}>{html.escape(c)}</p>" for c in chunks)


def as_section(section: Union[Section, Mapping[str, Any]]) -> Section:
    """A :class:`Section` from a Section or a dict with the same keys."""
    if isinstance(section, Section):
        return section
    if isinstance(section, Mapping):
        unknown = set(section) - {"heading", "explanation", "blocks"}
        if unknown:
            raise ValueError(f"unknown section keys: {sorted(unknown)}")
        return Section(**section)
    raise TypeError(f"not a section: {type(section).__name__}")


def render_block(block: Block, level: int, used: set[str]) -> str:
    """HTML for one block of a section at heading ``level``."""
    if isinstance(block, str):
        return render_paragraphs(block)
    if isinstance(block, Table):
        return render_table(block)
    if isinstance(block, Image):
        return render_image(block)
    if isinstance(block, (Section, Mapping)):
        return render_section(as_section(block), level + 1, used)
    raise TypeError(f"unsupported block type: {type(block).__name__}")


def render_section(section: Section, level: int = 2, used: set[str] | None = None) -> str:
    """``<section>`` with an anchored heading, explanation and blocks."""
    used = set() if used is None else used
    section = as_section(section)
    tag = f"h{min(max(level, 1), 6)}"
    slug = _slug(section.heading, used)
    parts = [f'<section id="{slug}">', f"<{tag}>{html.escape(section.heading)}</{tag}>"]
    if section.explanation:
        parts.append(render_paragraphs(section.explanation, "explanation"))
    parts.extend(render_block(block, level, used) for block in section.blocks)
    parts.append("</section>")
    return "\n".join(parts)


def build_html_report(
    title: str,
    sections: Sequence[Union[Section, Mapping[str, Any]]],
    *,
    subtitle: str = "",
    footer: str = "",
    table_of_contents: bool = True,
) -> str:
    """The whole report as one HTML string (UTF-8, no external assets)."""
    secs = [as_section(s) for s in sections]
    used: set[str] = set()
    bodies = [render_section(s, 2, used) for s in secs]
    slugs = [re.search(r'id="([^"]+)"', b).group(1) for b in bodies]
    parts = [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        '<meta name="viewport" content="width=device-width, initial-scale=1">',
        f"<title>{html.escape(title)}</title>",
        f"<style>{CSS}</style>",
        "</head><body>",
        f"<h1>{html.escape(title)}</h1>",
    ]
    if subtitle:
        parts.append(f'<p class="subtitle">{html.escape(subtitle)}</p>')
    if table_of_contents and len(secs) > 1:
        items = "".join(f'<li><a href="#{slug}">{html.escape(s.heading)}</a></li>' for s, slug in zip(secs, slugs))
        parts.append(f'<nav class="toc"><strong>Contents</strong><ul>{items}</ul></nav>')
    parts.extend(bodies)
    if footer:
        parts.append(f"<footer>{render_paragraphs(footer)}</footer>")
    parts.append("</body></html>")
    return "\n".join(parts) + "\n"


def write_html_report(
    path,
    title: str,
    sections: Sequence[Union[Section, Mapping[str, Any]]],
    **kwargs: Any,
) -> Path:
    """Write :func:`build_html_report` to ``path`` (UTF-8, atomically) and return it.

    The footer ends with a line naming the writer (:func:`hhmm_jax.provenance.environment_line`).
    """
    written_by = f"Written by {environment_line()}."
    kwargs["footer"] = f"{kwargs['footer']}\n\n{written_by}" if kwargs.get("footer") else written_by
    return atomic_write_text(path, build_html_report(title, sections, **kwargs))
