"""A single self-contained HTML report: inline CSS, PNGs as base64 data URIs.

A report is a title plus a list of :class:`Section` s.  A section has a
heading, an optional explanation (what the metric means, how to read the
plot) and a list of blocks, each one of:

* ``str`` -- a paragraph (escaped; blank lines split paragraphs);
* :class:`Table` -- a table from rows of dicts, a dict of columns, a dict of
  key/value pairs, or a list of lists;
* :class:`Image` -- a PNG (path or bytes), embedded as a data URI, with alt text;
* :class:`Gallery` -- images side by side where the screen is wide enough;
* :class:`Link` -- a link to a file beside the report (also as a table cell);
* :class:`Section` -- a subsection.

Plain dicts ``{"heading": ..., "explanation": ..., "blocks": [...]}`` are
accepted for sections.  A report may open with ``lead`` blocks (the verdict
and the headline table) above its table of contents.  The page is
responsive: tables scroll sideways in their own box and images shrink to the
width, so nothing overflows a phone's screen.  All text is escaped with
:func:`html.escape`; no external asset (font, script, stylesheet, image) is
referenced.
"""

from __future__ import annotations

import base64
import dataclasses
import html
import json
import math
import numbers
import re
import struct
import urllib.parse
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Union

from hhmm_jax.fileio import atomic_write_text
from hhmm_jax.provenance import environment_line

CSS = """
*, *::before, *::after { box-sizing: border-box; }
html { -webkit-text-size-adjust: 100%; scroll-behavior: smooth; }
body { font-family: -apple-system, "Segoe UI", Helvetica, Arial, sans-serif; color: #222; background: #fff;
       margin: 0; line-height: 1.45; }
.page { max-width: 1280px; margin: 0 auto; padding: .8rem 1.2rem 2rem; }
h1 { font-size: 1.55rem; margin: .2em 0 .1em; }
h2 { border-bottom: 1px solid #ccd; padding-bottom: .2em; margin-top: 1.8em; }
h3, h4 { margin-top: 1.4em; }
[id] { scroll-margin-top: .8rem; }
p, li, figcaption { overflow-wrap: anywhere; }
p.subtitle { color: #555; margin: 0 0 .6em; }
p.explanation { background: #f4f6fa; border-left: 4px solid #89a; padding: .5em .8em; }
.lead p { margin: .4em 0; }
.lead p:first-child { background: #eef5ee; border-left: 4px solid #4a7; padding: .5em .8em; font-size: 1.05em; }
nav.toc { font-size: .92em; }
nav.toc > div { background: #fafafa; border: 1px solid #e3e3e3; padding: .4em 1em; }
nav.toc ol { margin: .3em 0; padding-left: 1.4em; }
@media (min-width: 1000px) {
  .page.with-toc { display: grid; grid-template-columns: minmax(0, 1fr) 15rem; column-gap: 2rem;
                   grid-template-rows: auto auto 1fr; grid-template-areas: "lead toc" "main toc" "foot toc"; }
  .page.with-toc > header { grid-area: lead; }
  .page.with-toc > nav.toc { grid-area: toc; }
  .page.with-toc > main { grid-area: main; }
  .page.with-toc > footer { grid-area: foot; }
  nav.toc > div { position: sticky; top: .8rem; max-height: calc(100vh - 1.6rem); overflow-y: auto; }
}
figure.table { margin: .8em 0; }
figure.table figcaption { color: inherit; font-weight: 600; font-size: .9em; padding-bottom: .3em; }
.table-wrap { overflow-x: auto; max-width: 100%; }
table { border-collapse: collapse; font-size: .9em; }
th, td { border: 1px solid #d5d8dc; padding: .25em .6em; text-align: right; vertical-align: top; }
th { background: #eef1f5; }
td.text, th.text { text-align: left; }
td.num { white-space: nowrap; font-variant-numeric: tabular-nums; }
figure { margin: 1em 0; }
.gallery { display: grid; gap: 0 1rem; align-items: start; }
img { max-width: 100%; height: auto; }
figure img { border: 1px solid #eee; }
figcaption { color: #555; font-size: .9em; }
footer { color: #777; font-size: .85em; margin-top: 3em; border-top: 1px solid #ddd; }
@media (max-width: 600px) { .page { padding: .5rem .7rem 1.5rem; } h1 { font-size: 1.3rem; } }
"""


@dataclasses.dataclass(frozen=True)
class Link:
    """A table cell or block that links to a file beside the report: ``href`` is a relative path."""

    href: str
    text: str = ""

    def __post_init__(self):
        parsed = urllib.parse.urlsplit(self.href)
        if not self.href or parsed.scheme or parsed.netloc or self.href.startswith("/"):
            raise ValueError(f"Link href {self.href!r} must be a relative path (the report is self-contained)")


@dataclasses.dataclass(frozen=True)
class Table:
    """A table block.

    ``data`` is one of: a list of dicts (one row each; columns = union of the
    keys in first-seen order), a dict of equal-length lists (columns), a dict
    of scalars (a two-column key / value table), or a list of lists (rows;
    give ``columns`` for a header).  Floats are printed with
    ``float_digits`` significant digits, NaN / None as an en dash, nested
    lists / dicts as compact JSON, a :class:`Link` as a link.  The table
    scrolls sideways inside its box when too wide; ``anchor`` (optional)
    is the box's ``id``.
    """

    data: Any
    caption: str = ""
    columns: Sequence[str] | None = None
    float_digits: int = 3
    anchor: str = ""


@dataclasses.dataclass(frozen=True)
class Image:
    """An image block: ``source`` is a PNG path or PNG bytes.

    ``alt`` says what the image shows for a reader who cannot see it; the
    caption stands in when it is empty, and one of them is required.
    """

    source: Union[str, Path, bytes]
    caption: str = ""
    alt: str = ""

    def __post_init__(self):
        if not (self.alt.strip() or self.caption.strip()):
            raise ValueError("Image needs alt= (what the image shows, for readers who cannot see it) or caption=")


@dataclasses.dataclass(frozen=True)
class Gallery:
    """Images in a grid of columns at least ``min_width`` (CSS) wide: side by side on a wide screen,
    one below the other on a phone."""

    images: Sequence[Image]
    min_width: str = "26rem"

    def __post_init__(self):
        if not all(isinstance(i, Image) for i in self.images):
            raise TypeError("Gallery takes Image blocks only")
        if not re.fullmatch(r"\d+(\.\d+)?(rem|em|px)", self.min_width):
            raise ValueError(f"Gallery min_width {self.min_width!r} must be a CSS length such as '26rem'")


@dataclasses.dataclass(frozen=True)
class Section:
    """A heading, an optional explanation and a list of blocks."""

    heading: str
    explanation: str = ""
    blocks: Sequence[Any] = ()


Block = Union[str, Table, Image, Gallery, Link, Section]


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
    if isinstance(value, Link):
        return render_link(value)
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


def render_link(link: Link) -> str:
    """``<a>`` to a relative path (percent-encoded), its text escaped (the path when no text)."""
    href = urllib.parse.quote(link.href, safe="/#")
    return f'<a href="{html.escape(href, quote=True)}">{html.escape(link.text or link.href)}</a>'


def _is_number(value: Any) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, bool)


def render_table(table: Table) -> str:
    """HTML ``<table>`` for a :class:`Table`: a figure with the caption above a sideways-scrolling box
    (text columns left-aligned, numbers right-aligned and unbroken)."""
    columns, rows = _table_rows(table)
    anchor = f' id="{html.escape(table.anchor, quote=True)}"' if table.anchor else ""
    label = f' aria-label="{html.escape(table.caption, quote=True)}"' if table.caption else ""
    parts = [f'<figure class="table"{anchor}>']
    if table.caption:  # outside the scrolling box, so it wraps at the screen's width
        parts.append(f"<figcaption>{html.escape(table.caption)}</figcaption>")
    parts.append(f'<div class="table-wrap" role="region" tabindex="0"{label}><table>')
    if columns is not None:
        parts.append("<thead><tr>" + "".join(f'<th class="text">{html.escape(str(c))}</th>' for c in columns)
                     + "</tr></thead>")
    parts.append("<tbody>")
    for row in rows:
        cells = []
        for value in row:
            css = ' class="num"' if _is_number(value) else ' class="text"'
            cells.append(f"<td{css}>{format_cell(value, table.float_digits)}</td>")
        parts.append("<tr>" + "".join(cells) + "</tr>")
    parts.append("</tbody></table></div></figure>")
    return "\n".join(parts)


def _png_bytes(source: Union[str, Path, bytes]) -> bytes:
    data = source if isinstance(source, bytes) else Path(source).read_bytes()
    if not data.startswith(b"\x89PNG\r\n\x1a\n") or data[12:16] != b"IHDR":
        raise ValueError("only PNG images are supported")
    return data


def image_data_uri(source: Union[str, Path, bytes]) -> str:
    """``data:image/png;base64,...`` for a PNG path or PNG bytes."""
    return "data:image/png;base64," + base64.b64encode(_png_bytes(source)).decode("ascii")


def render_image(image: Image) -> str:
    """HTML ``<figure>`` with the image embedded as a data URI, its pixel size given (no layout shift)."""
    data = _png_bytes(image.source)
    width, height = struct.unpack(">II", data[16:24])
    alt = html.escape(image.alt or image.caption, quote=True)
    parts = [f'<figure><img src="{image_data_uri(data)}" alt="{alt}" width="{width}" height="{height}">']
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
    if isinstance(block, Gallery):
        style = f"grid-template-columns: repeat(auto-fill, minmax(min(100%, {block.min_width}), 1fr))"
        return f'<div class="gallery" style="{style}">' + "".join(render_image(i) for i in block.images) + "</div>"
    if isinstance(block, Link):
        return f"<p>{render_link(block)}</p>"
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
    lead: Sequence[Block] = (),
) -> str:
    """The whole report as one HTML string (UTF-8, no external assets).

    The first screen holds the title, ``subtitle`` and the ``lead`` blocks
    (e.g. the verdict and the headline table; its first paragraph is
    highlighted); then a table of contents (beside the text on wide screens)
    and the sections.
    """
    secs = [as_section(s) for s in sections]
    used: set[str] = {"summary", "contents"}
    bodies = [render_section(s, 2, used) for s in secs]
    slugs = [re.search(r'id="([^"]+)"', b).group(1) for b in bodies]
    toc = table_of_contents and len(secs) > 1
    parts = [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        '<meta name="viewport" content="width=device-width, initial-scale=1">',
        f"<title>{html.escape(title)}</title>",
        f"<style>{CSS}</style>",
        "</head><body>",
        f'<div class="page{" with-toc" if toc else ""}">',
        f'<header id="summary"><h1>{html.escape(title)}</h1>',
    ]
    if subtitle:
        parts.append(f'<p class="subtitle">{html.escape(subtitle)}</p>')
    if lead:
        parts.append('<div class="lead">' + "\n".join(render_block(b, 2, used) for b in lead) + "</div>")
    parts.append("</header>")
    if toc:
        items = (['<li><a href="#summary">Summary</a></li>'] if lead else []) + [
            f'<li><a href="#{slug}">{html.escape(s.heading)}</a></li>' for s, slug in zip(secs, slugs)]
        parts.append(f'<nav class="toc" id="contents" aria-label="Contents"><div><strong>Contents</strong>'
                     f'<ol>{"".join(items)}</ol></div></nav>')
    parts.append("<main>")
    parts.extend(bodies)
    parts.append("</main>")
    if footer:
        parts.append(f"<footer>{render_paragraphs(footer)}</footer>")
    parts.append("</div></body></html>")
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
