"""MkDocs hooks for the reference site (mkdocs.yml ``hooks:``); no state, one job per function.

- README sections: a page line ``<!-- readme: section NAME -->`` is replaced by the README's
  ``## NAME`` section, and ``<!-- readme: all-but NAME | NAME ... -->`` by the README's title,
  introduction and every section but those named. The README stays the one source of that text. A
  missing section fails the build naming it.
- Links: relative links are written for the repository (README) or for ``docs/``; a target inside
  ``docs/`` is rewritten relative to the page, a repository file outside ``docs/`` (``LICENSE``,
  ``benchmarks/LOG.md``, a module) has no copy on the site and becomes its link text.
- API pages: a page line ``<!-- api: PACKAGE -->`` becomes the package's docstring and one
  mkdocstrings block per public module found on disk (``_private`` ones left out), so a new module
  appears with no edit.
- Docstring roles: the Sphinx roles of the docstrings (``:func:`x```, ``:class:`~a.b.C```) become
  links to the object's entry on the API pages when the name (a full path, or its tail) names exactly
  one documented object, else plain code; Markdown would render the role's name literally.
- Math: pymdownx.arithmatex spans become MathML (latex2mathml), which browsers draw with no script
  and no network.
"""

from __future__ import annotations

import html
import posixpath
import re
from pathlib import Path

from latex2mathml.converter import convert as latex_to_mathml
from mkdocs.exceptions import PluginError

_DIRECTIVE = re.compile(r"^<!--\s*readme:\s*(section|all-but)\s+(.*?)\s*-->\s*$", re.M)
_HEADING = re.compile(r"^## +(.+?)\s*$", re.M)
_FENCE = re.compile(r"^(```|~~~).*?^\1[ \t]*$", re.M | re.S)
_API = re.compile(r"^<!--\s*api:\s*([A-Za-z_]\w*)\s*-->\s*$", re.M)
_LINK = re.compile(r"(!?\[[^\]\n]*\])\(([^)\s]+)\)")
_ROLE = re.compile(r":(?:py:)?(?:class|func|meth|attr|data|mod|obj|exc|const):<code>(~?)([\w.]+)</code>")
_ROLE_MARK = re.compile(r'<code data-role-ref="([\w.]+)">([\w.]+)</code>')
_OBJECT_ID = re.compile(r'<h\d id="([A-Za-z_][\w.]*)"')
_MATH = re.compile(r'<(span|div) class="arithmatex">(.*?)</\1>', re.S)


def _readme_sections(text: str) -> tuple[str, dict[str, str]]:
    """The README split into its introduction (up to the first ``## ``) and ``{name: section}``."""
    heads = list(_HEADING.finditer(text))
    intro = text[:heads[0].start()] if heads else text
    sections = {}
    for i, h in enumerate(heads):
        end = heads[i + 1].start() if i + 1 < len(heads) else len(text)
        sections[h.group(1)] = text[h.start():end]
    return intro, sections


def _expand(markdown: str, readme: str, page: str) -> str:
    """``markdown`` with its README directives replaced by README text (see the module docstring)."""
    intro, sections = _readme_sections(readme)

    def one(m: re.Match) -> str:
        kind, arg = m.group(1), m.group(2)
        names = [n.strip() for n in arg.split("|") if n.strip()]
        missing = [n for n in names if n not in sections]
        if missing:
            raise PluginError(f"{page}: README.md has no section '## {missing[0]}' "
                              f"(its sections: {', '.join(sections)}); fix the page's readme directive")
        if kind == "section":
            return "".join(sections[n] for n in names)
        return intro + "".join(s for n, s in sections.items() if n not in names)

    return _DIRECTIVE.sub(one, markdown)


def _rewrite_links(markdown: str, base: Path, page_dir: Path, docs_dir: Path, repo: Path) -> str:
    """Relative links of ``markdown`` (written relative to ``base``) made relative to ``page_dir``;
    a repository file outside ``docs_dir`` becomes the link's text. Fenced code is left alone."""

    def link(m: re.Match) -> str:
        label, target = m.group(1), m.group(2)
        path, sep, anchor = target.partition("#")
        if not path or re.match(r"[a-z][a-z0-9+.-]*:", path) or path.startswith("/"):
            return m.group(0)
        dest = (base / path).resolve()
        if dest == docs_dir or docs_dir in dest.parents:
            rel = posixpath.relpath(dest.as_posix(), page_dir.as_posix())
            return f"{label}({rel}{sep}{anchor})"
        if (dest == repo or repo in dest.parents) and dest.exists() and not label.startswith("!"):
            return label[1:-1]
        return m.group(0)

    out, last = [], 0
    for fence in _FENCE.finditer(markdown):
        out.append(_LINK.sub(link, markdown[last:fence.start()]))
        out.append(fence.group(0))
        last = fence.end()
    out.append(_LINK.sub(link, markdown[last:]))
    return "".join(out)


def public_modules(repo: Path, package: str) -> list[str]:
    """Dotted names of the public modules of ``package`` (a folder of ``repo``), sorted; subpackages
    included, names starting with ``_`` (and their contents) left out."""
    root = repo / package
    if not (root / "__init__.py").is_file():
        raise PluginError(f"API page: {root} is not a package (no __init__.py); fix the page's api directive")
    names = []
    for path in sorted(root.rglob("*.py")):
        parts = path.relative_to(repo).with_suffix("").parts
        if parts[-1] == "__init__":
            parts = parts[:-1]
        if len(parts) > 1 and not any(p.startswith("_") for p in parts[1:]):
            names.append(".".join(parts))
    return names


def _api_blocks(markdown: str, repo: Path) -> str:
    """``markdown`` with each ``<!-- api: PACKAGE -->`` line replaced by mkdocstrings blocks: the
    package's docstring alone, then every public module (members one heading level down)."""

    def one(m: re.Match) -> str:
        package = m.group(1)
        blocks = [f"::: {package}\n    options:\n      members: false\n      show_root_heading: false\n"]
        blocks += [f"::: {name}\n" for name in public_modules(repo, package)]
        return "\n".join(blocks)

    return _API.sub(one, markdown)


def on_page_markdown(markdown, page, config, files):
    """README directives expanded, then every relative link checked against ``docs/``."""
    docs_dir = Path(config["docs_dir"]).resolve()
    repo = Path(config["config_file_path"]).resolve().parent
    src = Path(page.file.abs_src_path).resolve()
    if src.suffix != ".md":
        return markdown
    page_dir = src.parent
    markdown = _api_blocks(markdown, repo)
    if _DIRECTIVE.search(markdown):
        readme = _rewrite_links((repo / "README.md").read_text(encoding="utf-8"), repo, page_dir,
                                docs_dir, repo)
        markdown = _expand(markdown, readme, page.file.src_uri)
    return _rewrite_links(markdown, page_dir, page_dir, docs_dir, repo)


def _mathml(m: re.Match) -> str:
    """One arithmatex span/div as MathML; its TeX is ``\\(...\\)`` or ``\\[...\\]``, HTML-escaped."""
    tex = html.unescape(m.group(2)).strip()
    block = tex.startswith("\\[")
    # latex2mathml reads \sim as a tilde; \thicksim is the same relation (U+223C).
    tex = re.sub(r"\\sim(?![A-Za-z])", r"\\thicksim", tex[2:-2].strip())
    return latex_to_mathml(tex, display="block" if block else "inline")


def _mark_role(m: re.Match) -> str:
    """A role as a marked code span; ``~a.b.c`` shows ``c``, as in Sphinx."""
    target = m.group(2)
    shown = target.rsplit(".", 1)[-1] if m.group(1) else target
    return f'<code data-role-ref="{target}">{shown}</code>'


def on_page_content(html_text, page, config, files):
    """Docstring roles marked for :func:`on_env` and math rendered as MathML."""
    return _MATH.sub(_mathml, _ROLE.sub(_mark_role, html_text))


def resolve_name(name: str, known: set[str]) -> str | None:
    """The one documented object ``name`` denotes: itself if documented, else the only object whose
    dotted path ends with ``.name``; ``None`` if none or several do."""
    if name in known:
        return name
    tail = [k for k in known if k.endswith("." + name)]
    return tail[0] if len(tail) == 1 else None


def on_env(env, config, files):
    """Marked roles become optional autorefs (mkdocs-autorefs turns them into links afterwards, in its
    own ``on_env`` of lower priority) or plain code spans."""
    pages = [f.page for f in files if f.page is not None and f.page.content]
    known = {i for p in pages if p.file.src_uri.startswith("api/") for i in _OBJECT_ID.findall(p.content)}

    def link(m: re.Match) -> str:
        full = resolve_name(m.group(1), known)
        code = f"<code>{m.group(2)}</code>"
        return f'<autoref identifier="{full}" optional>{code}</autoref>' if full else code

    for p in pages:
        p.content = _ROLE_MARK.sub(link, p.content)
    return env
