"""Griffe extension for the reference site (mkdocs.yml): two docstring conventions made Markdown.

Both rewrite a docstring's text before griffe parses it (Google style) and mkdocstrings renders it:

- Grouped entries. The docstrings document related parameters together, ``n_resamples, confidence:
  as named.``, which Google style has no form for: griffe would take ``"n_resamples, confidence"``
  as one unknown name and warn. Each such entry of an ``Args:`` / ``Attributes:`` section (its
  continuation lines with it) is repeated once per name, so every name is checked against the
  signature and gets its own row.
- Literal blocks. A paragraph ending in ``::`` followed by an indented block (reStructuredText's
  literal block) would show the ``::`` and, inside a list item, lose the block's layout: the
  ``::`` becomes ``:`` and the block a fenced code block at the paragraph's indentation.
- List items. The docstrings indent what belongs to a list item (a nested list, a second paragraph,
  a literal block) by the width of its marker (2 for ``- ``, 3 for ``1. ``); Python-Markdown wants
  4 and would end the list there. An item's lines after its first are indented to 4.
"""

from __future__ import annotations

import re

import griffe

_SECTION = re.compile(r"^(\s*)(Args|Arguments|Parameters|Params|Attributes|Other Parameters):\s*$")
_ITEM = re.compile(r"^(\s*)([-*+]|\d+[.)])\s+\S")
_FENCE_LINE = re.compile(r"^\s*(```|~~~)")
_GROUPED = re.compile(r"^(\s+)([A-Za-z_]\w*(?:\s*,\s*[A-Za-z_]\w*)+)(\s*(?:\([^)]*\))?:(?:\s.*)?)$")


def _indent(line: str) -> int:
    return len(line) - len(line.lstrip())


def split_grouped_entries(text: str) -> str:
    """``text`` with each grouped entry ``a, b: desc`` of a parameter or attribute section written as
    ``a: desc`` and ``b: desc`` (continuation lines repeated with each); other lines unchanged."""
    lines = text.split("\n")
    out: list[str] = []
    section_indent = None
    i = 0
    while i < len(lines):
        line = lines[i]
        head = _SECTION.match(line)
        if head:
            section_indent = len(head.group(1))
            out.append(line)
            i += 1
            continue
        if section_indent is not None and line.strip() and _indent(line) <= section_indent:
            section_indent = None
        m = _GROUPED.match(line) if section_indent is not None else None
        if not m:
            out.append(line)
            i += 1
            continue
        j = i + 1
        while j < len(lines) and (not lines[j].strip() or _indent(lines[j]) > len(m.group(1))):
            j += 1
        while j > i + 1 and not lines[j - 1].strip():
            j -= 1
        for name in re.split(r"\s*,\s*", m.group(2)):
            out.append(f"{m.group(1)}{name}{m.group(3)}")
            out.extend(lines[i + 1:j])
        i = j
    return "\n".join(out)


def fence_literal_blocks(text: str) -> str:
    """``text`` with each reStructuredText literal block (a line ending in ``::``, blank lines, then
    lines indented deeper than it) as a fenced code block where the paragraph's text starts (its
    lines keep their indentation past the block's first); ``text::`` becomes ``text:``, ``text ::``
    becomes ``text`` and a lone ``::`` line goes."""
    lines = text.split("\n")
    out: list[str] = []
    i = 0
    while i < len(lines):
        line = lines[i]
        j = i + 1
        while j < len(lines) and not lines[j].strip():
            j += 1
        if not line.rstrip().endswith("::") or j == i + 1 or j == len(lines) or _indent(lines[j]) <= _indent(line):
            out.append(line)
            i += 1
            continue
        head = line.rstrip()[:-2]
        head = head.rstrip() if head.endswith(" ") else head + (":" if head.strip() else "")
        if head.strip():
            out.append(head)
        out.append("")
        block_at = _indent(lines[j])
        k = j
        while k < len(lines) and (not lines[k].strip() or _indent(lines[k]) >= block_at):
            k += 1
        while k > j and not lines[k - 1].strip():
            k -= 1
        item = _ITEM.match(line)
        pad = " " * (item.end() - 1 if item else _indent(line))   # where the paragraph's text starts
        out.append(pad + "```text")
        out.extend(pad + ln[block_at:] if ln.strip() else "" for ln in lines[j:k])
        out.append(pad + "```")
        i = k
    return "\n".join(out)


def indent_list_items(text: str) -> str:
    """``text`` with the body of every list item (its lines after the first: those indented at
    least to the item's text, and blank lines between them) indented 4 past the item's marker,
    nested items likewise, and a blank line after a body with blank lines in it; lines inside fenced
    code are moved with their block, never read."""
    return "\n".join(_indent_items(text.split("\n")))


def _indent_items(lines: list[str]) -> list[str]:
    out: list[str] = []
    i = 0
    while i < len(lines):
        line = lines[i]
        if _FENCE_LINE.match(line):
            fence = _FENCE_LINE.match(line).group(1)
            j = i + 1
            while j < len(lines) and not lines[j].lstrip().startswith(fence):
                j += 1
            out.extend(lines[i:j + 1])
            i = j + 1
            continue
        item = _ITEM.match(line)
        if not item:
            out.append(line)
            i += 1
            continue
        marker, text_at = len(item.group(1)), item.end() - 1
        j = i + 1
        while j < len(lines) and (not lines[j].strip() or _indent(lines[j]) >= text_at):
            j += 1
        while j > i + 1 and not lines[j - 1].strip():
            j -= 1
        body = _indent_items([ln[text_at:] for ln in lines[i + 1:j]])
        out.append(line)
        out.extend(" " * (marker + 4) + ln if ln.strip() else "" for ln in body)
        if "" in body and j < len(lines) and lines[j].strip():
            out.append("")   # else Python-Markdown reads what follows as the body's last paragraph
        i = j
    return out


class DocstringsAsMarkdown(griffe.Extension):
    """Applies :func:`split_grouped_entries`, :func:`fence_literal_blocks` and
    :func:`indent_list_items` to every docstring."""

    def on_object(self, *, obj: griffe.Object, loader: griffe.GriffeLoader, **kwargs) -> None:
        if obj.docstring is not None:
            text = fence_literal_blocks(split_grouped_entries(obj.docstring.value))
            obj.docstring.value = indent_list_items(text)
