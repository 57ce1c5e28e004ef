"""The README and docs/ render: every fence closed where it was meant to be, every table rectangular, every relative
link and anchor resolving, and user-facing text citing experiment records, not issue numbers.

The Markdown is parsed with markdown-it-py (the CommonMark parser rich is built on, with GFM tables enabled), so
"a fence" and "a table" are what a renderer sees, not what a regex guesses. Each check is also run on a small broken
document, so a check that can no longer fail is caught too.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from markdown_it import MarkdownIt

REPO = Path(__file__).resolve().parents[1]
ISSUE = re.compile(r"\bissues? #?\d+", re.I)


def user_docs(root: Path = REPO) -> list[Path]:
    """The Markdown a user reads: the README and everything under docs/."""
    return [root / "README.md", *sorted((root / "docs").rglob("*.md"))]


def _parser() -> MarkdownIt:
    return MarkdownIt("commonmark").enable("table")


def slug(heading: str) -> str:
    """GitHub's anchor for a heading: lower case, punctuation dropped, spaces to hyphens."""
    text = re.sub(r"[`*_]", "", heading.strip().lower())
    text = re.sub(r"[^\w\- ]", "", text)
    return text.replace(" ", "-")


def anchors(path: Path) -> set[str]:
    """Every heading anchor of `path`, numbered as GitHub numbers repeated headings (-1, -2, ...)."""
    tokens = _parser().parse(path.read_text())
    seen: dict[str, int] = {}
    out = set()
    for i, tok in enumerate(tokens):
        if tok.type == "heading_open":
            base = slug(tokens[i + 1].content)
            n = seen.get(base, 0)
            seen[base] = n + 1
            out.add(base if n == 0 else f"{base}-{n}")
    return out


def _cells(line: str) -> int:
    """The cells of one table row as GFM splits it: on every pipe not escaped with a backslash."""
    row = line.strip()
    row = row[1:] if row.startswith("|") else row
    row = row[:-1] if row.endswith("|") and not row.endswith("\\|") else row
    return len(re.split(r"(?<!\\)\|", row))


def _unbalanced(text: str) -> bool:
    """True when a paragraph's prose (code spans removed) opens more round brackets than it closes."""
    prose = re.sub(r"`[^`]*`", "", text)
    prose = re.sub(r"^\s*\d+\)", "", prose, flags=re.M)  # "1)" list-like numbering
    return prose.count("(") > prose.count(")")


def problems(path: Path, root: Path = REPO) -> list[str]:
    """``file:line: what`` for every rendering fault of one Markdown file."""
    text = path.read_text()
    lines = text.splitlines()
    rel = path.relative_to(root)
    out = []
    tokens = _parser().parse(text)
    for i, tok in enumerate(tokens):
        if tok.type == "fence" and tok.map:
            start, end = tok.map
            closing = lines[end - 1].strip() if end - 1 > start else ""
            char = tok.markup[0]
            if not (closing.startswith(tok.markup) and set(closing) == {char}):
                out.append(f"{rel}:{start + 1}: a code fence that is never closed")
            for n, line in enumerate(lines[start + 1:end - 1], start + 2):
                if re.match(rf"\s*{re.escape(char) * 3}\w", line):
                    out.append(f"{rel}:{n}: a fence opened inside the code block of line {start + 1} "
                               "(a stray fence above it)")
        elif tok.type == "table_open" and tok.map:
            start, end = tok.map
            rows = [(n, line) for n, line in enumerate(lines[start:end], start + 1) if line.strip()]
            header = _cells(rows[0][1])
            for n, line in rows[1:]:
                if (k := _cells(line)) != header:
                    out.append(f"{rel}:{n}: a table row of {k} cells under a header of {header}")
        elif tok.type == "paragraph_open" and tok.map and _unbalanced(tokens[i + 1].content):
            out.append(f"{rel}:{tok.map[0] + 1}: a paragraph opens a bracket it never closes")
        if tok.type == "inline" and tok.children:
            for child in tok.children:
                if child.type == "link_open":
                    out += _link_problem(path, root, str(child.attrs.get("href", "")), (tok.map or [0])[0] + 1)
    for n, line in enumerate(lines, 1):
        if m := ISSUE.search(line):
            out.append(f"{rel}:{n}: cites {m.group(0)!r}: cite the experiment record (docs/experiments/) instead")
    return out


def _link_problem(path: Path, root: Path, href: str, line: int) -> list[str]:
    if not href or re.match(r"[a-z][a-z0-9+.-]*:", href, re.I):  # http:, https:, mailto:
        return []
    rel = path.relative_to(root)
    target, _, anchor = href.partition("#")
    dest = (path.parent / target).resolve() if target else path
    if not dest.exists():
        return [f"{rel}:{line}: link to {href!r}: {target} does not exist"]
    if anchor and dest.suffix == ".md" and anchor not in anchors(dest):
        return [f"{rel}:{line}: link to {href!r}: no heading {anchor!r} in {dest.relative_to(root)}"]
    return []


def test_the_readme_and_docs_render():
    bad = [p for path in user_docs() for p in problems(path)]
    assert not bad, "the docs do not render:\n" + "\n".join(bad)


def test_configs_cite_no_issue_numbers():
    bad = [f"{p.relative_to(REPO)}:{n}: {m.group(0)}" for p in sorted((REPO / "train" / "configs").glob("*.yaml"))
           for n, line in enumerate(p.read_text().splitlines(), 1) if (m := ISSUE.search(line))]
    assert not bad, "\n".join(bad)


def _commands(cmd, ctx):
    import click

    yield cmd, ctx
    if isinstance(cmd, click.Group):
        for name in cmd.list_commands(ctx):
            sub = cmd.get_command(ctx, name)
            yield from _commands(sub, click.Context(sub, info_name=name, parent=ctx))


def test_help_cites_no_issue_numbers():
    import click
    import typer

    from kbr.cli import app

    root = typer.main.get_command(app)
    bad = []
    for cmd, ctx in _commands(root, click.Context(root, info_name="kbr")):
        if m := ISSUE.search(cmd.get_help(ctx)):
            bad.append(f"{ctx.command_path} --help: {m.group(0)}")
    assert not bad, "\n".join(bad)


BROKEN = {  # fault -> a small document that has it
    "missing.md": "# T\n\nSee [a link](missing.md).\n",
    "#nowhere": "# T\n\nSee [an anchor](#nowhere).\n",
    "never closed": "# T\n\n```bash\necho\n",
    "a fence opened inside": "# T\n\n```\n\nprose\n\n```bash\necho\n```\n",
    "3 cells under a header of 2": "# T\n\n| a | b |\n|---|---|\n| 1 | 2 | 3 |\n",
    "opens a bracket": "# T\n\nDDAD is predicted at 416x640 (`src/core/predictors.py`\n",
    "issue 16": "# T\n\nAs issue 16 showed.\n",
}


@pytest.mark.parametrize("fault", sorted(BROKEN))
def test_the_checker_catches(tmp_path, fault):
    (tmp_path / "README.md").write_text(BROKEN[fault])
    found = problems(tmp_path / "README.md", tmp_path)
    assert any(fault in p for p in found), found


def test_the_checker_passes_a_clean_document(tmp_path):
    (tmp_path / "docs").mkdir()
    (tmp_path / "docs" / "a.md").write_text("# A page\n\n## Two words\n")
    (tmp_path / "README.md").write_text("# T\n\nSee [it](docs/a.md#two-words) (and [this](#t)).\n\n"
                                        "| a | b |\n|---|---|\n| `x\\|y` | 2 |\n\n```bash\necho\n```\n")
    assert problems(tmp_path / "README.md", tmp_path) == []
