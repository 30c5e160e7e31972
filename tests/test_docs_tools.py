"""The reference site's docstring and page rewriting (tools/griffe_docstrings.py, tools/mkdocs_hooks.py).

Skipped where the ``docs`` extra is not installed (tools/build-docs installs it).
"""

import importlib.util
from pathlib import Path

import pytest

pytest.importorskip("griffe")
pytest.importorskip("mkdocs")
pytest.importorskip("latex2mathml")

REPO = Path(__file__).resolve().parents[1]


def _load(name):
    spec = importlib.util.spec_from_file_location(name, REPO / "tools" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


gd = _load("griffe_docstrings")
hooks = _load("mkdocs_hooks")


def test_grouped_entries_split_per_name_with_their_continuation():
    text = "Summary.\n\nArgs:\n  a, b: shared\n    more.\n  c: own.\n\nReturns:\n  x, y: not a section entry to split."
    out = gd.split_grouped_entries(text)
    assert "  a: shared\n    more.\n  b: shared\n    more.\n  c: own." in out
    assert "  x, y: not a section entry to split." in out  # Returns: is left alone


def test_literal_block_fenced_at_the_paragraph_and_list_items_indented_to_four():
    text = "Format::\n\n    {\"a\": 1}\n      nested\n\n1. first\n   second line\n\n   more of the first\n2. next"
    out = gd.indent_list_items(gd.fence_literal_blocks(text))
    assert out.startswith('Format:\n\n```text\n{"a": 1}\n  nested\n```\n')
    assert "1. first\n    second line\n\n    more of the first\n\n2. next" in out


def test_fenced_code_is_not_read_as_a_list():
    text = "```text\n- not an item\n  body\n```"
    assert gd.indent_list_items(text) == text


def test_readme_directives_expand_and_a_missing_section_names_itself():
    readme = "# T\n\nIntro.\n\n## One\n\nfirst\n\n## Two\n\nsecond\n"
    assert hooks._expand("<!-- readme: section Two -->", readme, "p.md") == "## Two\n\nsecond\n"
    assert hooks._expand("<!-- readme: all-but One -->", readme, "p.md") == "# T\n\nIntro.\n\n## Two\n\nsecond\n"
    with pytest.raises(Exception, match="no section '## Three'"):
        hooks._expand("<!-- readme: section Three -->", readme, "p.md")


def test_links_rewritten_for_the_page_and_repository_files_made_text(tmp_path):
    docs = tmp_path / "docs"
    docs.mkdir()
    (docs / "method.md").write_text("x")
    (tmp_path / "LICENSE").write_text("x")
    md = "[m](docs/method.md#a) [l](LICENSE) ![p](docs/method.md) [w](https://x.org/a)\n```\n[l](LICENSE)\n```\n"
    out = hooks._rewrite_links(md, tmp_path, docs, docs, tmp_path)
    assert out == "[m](method.md#a) l ![p](method.md) [w](https://x.org/a)\n```\n[l](LICENSE)\n```\n"


def test_role_names_resolve_only_when_unique():
    known = {"pkg.a.Spec", "pkg.a.run", "pkg.b.run"}
    assert hooks.resolve_name("Spec", known) == "pkg.a.Spec"
    assert hooks.resolve_name("pkg.b.run", known) == "pkg.b.run"
    assert hooks.resolve_name("run", known) is None
    assert hooks.resolve_name("missing", known) is None


def test_public_modules_found_on_disk(tmp_path):
    pkg = tmp_path / "pkg"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "_hidden").mkdir()
    for f in ("__init__.py", "a.py", "_private.py", "sub/__init__.py", "sub/b.py", "_hidden/__init__.py",
              "_hidden/c.py"):
        (pkg / f).write_text("")
    assert hooks.public_modules(tmp_path, "pkg") == ["pkg.a", "pkg.sub", "pkg.sub.b"]


def test_math_becomes_mathml():
    html = '<p><span class="arithmatex">\\(u \\sim A &lt; 1\\)</span></p>'
    out = hooks.on_page_content(html, None, None, None)
    assert "<math" in out and 'display="inline"' in out and "&#x0223C;" in out and "arithmatex" not in out
