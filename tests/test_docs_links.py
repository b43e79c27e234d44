"""Links and images of README.md and docs/**/*.md resolve (no network: external ones are only
checked for form).

- A relative link or image must name an existing file or folder (relative to the page).
- ``#anchor`` (alone, or after a ``.md`` target) must match a heading of the target page, with
  GitHub's slugs: the heading's text lower-cased, punctuation except ``-`` and ``_`` dropped,
  spaces turned into ``-``, and ``-1``, ``-2`` ... appended to repeats. Explicit
  ``<a name="...">`` / ``id="..."`` anchors count too.
- ``http(s)://`` links must be well formed (a scheme and a host, no spaces); they are not
  fetched. ``mailto:`` needs an address.

Links inside fenced code blocks and inline code are not links and are ignored.
"""

from __future__ import annotations

import re
from pathlib import Path
from urllib.parse import unquote, urlsplit

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = sorted(p for p in [ROOT / "README.md", *(ROOT / "docs").rglob("*.md")] if p.is_file())

FENCE = re.compile(r"^(```|~~~).*?^\1[ \t]*$", re.MULTILINE | re.DOTALL)
INLINE_CODE = re.compile(r"(`+)(?!`).+?(?<!`)\1(?!`)", re.DOTALL)
INLINE_LINK = re.compile(
    r"!?\[(?:[^\[\]]|\[[^\[\]]*\])*\]"  # [text] or ![alt], one level of nested brackets
    r"\(\s*(<[^>]*>|[^()\s]*(?:\([^()\s]*\)[^()\s]*)*)"  # (target, balanced parentheses
    r"(?:\s+(?:\"[^\"]*\"|'[^']*'|\([^)]*\)))?\s*\)"  # optional "title")
)
REF_DEF = re.compile(r"^[ ]{0,3}\[[^\]]+\]:\s*(<[^>]*>|\S+)", re.MULTILINE)
HTML_ATTR = re.compile(r"<(?:a|img|source)\b[^>]*?\b(?:href|src)\s*=\s*[\"']([^\"']+)[\"']", re.I)
HTML_ANCHOR = re.compile(r"<[^>]+\b(?:name|id)\s*=\s*[\"']([^\"']+)[\"']", re.I)
HEADING = re.compile(r"^[ ]{0,3}(#{1,6})[ \t]+(.+?)[ \t]*#*[ \t]*$", re.MULTILINE)


def strip_code(text: str) -> str:
    """``text`` with fenced blocks and inline code blanked (newlines kept for line numbers)."""

    def blank(m: re.Match) -> str:
        return re.sub(r"[^\n]", " ", m.group(0))

    return INLINE_CODE.sub(blank, FENCE.sub(blank, text))


def slug(heading: str) -> str:
    """GitHub's anchor of a heading's Markdown text (before de-duplication)."""
    text = re.sub(r"!?\[([^\]]*)\]\([^)]*\)", r"\1", heading)  # links -> their text
    text = re.sub(r"<[^>]+>", "", text)  # inline HTML
    text = text.replace("`", "")
    text = re.sub(r"(\*\*|__|\*|~~)", "", text)  # emphasis markers (GitHub keeps `_`)
    text = text.strip().lower()
    text = re.sub(r"[^\w\- ]", "", text)
    return text.replace(" ", "-")


def anchors(path: Path) -> set[str]:
    """Every anchor a page defines: heading slugs (with GitHub's ``-N`` repeats) and HTML ids."""
    text = path.read_text(encoding="utf-8")
    out: set[str] = set(HTML_ANCHOR.findall(FENCE.sub("", text)))
    seen: dict[str, int] = {}
    for m in HEADING.finditer(FENCE.sub("", text)):
        base = slug(m.group(2))
        n = seen.get(base, 0)
        out.add(base if n == 0 else f"{base}-{n}")
        seen[base] = n + 1
    return out


def links(path: Path) -> list[tuple[int, str]]:
    """``(line, target)`` of every link, image, reference definition and HTML href/src."""
    text = strip_code(path.read_text(encoding="utf-8"))
    found = []
    for rx in (INLINE_LINK, REF_DEF, HTML_ATTR):
        for m in rx.finditer(text):
            target = m.group(1).strip()
            if target.startswith("<") and target.endswith(">"):
                target = target[1:-1]
            found.append((text.count("\n", 0, m.start()) + 1, target))
    return sorted(found)


def problem(page: Path, target: str) -> str | None:
    """Why ``target`` (a link on ``page``) is broken, or ``None``."""
    if not target:
        return "empty link target"
    parts = urlsplit(target)
    if parts.scheme in ("http", "https"):
        if not parts.netloc or " " in target or "." not in parts.netloc:
            return "malformed URL"
        return None
    if parts.scheme == "mailto":
        return None if "@" in parts.path else "malformed mailto"
    if parts.scheme:
        return f"unsupported scheme {parts.scheme!r}"
    rel, _, fragment = target.partition("#")
    dest = page if not rel else (page.parent / unquote(rel)).resolve()
    if not dest.exists():
        return f"{rel} does not exist"
    if fragment and dest.suffix == ".md" and dest.is_file():
        if unquote(fragment).lower() not in anchors(dest):
            where = dest.relative_to(ROOT) if dest.is_relative_to(ROOT) else dest
            return f"no heading #{fragment} in {where}"
    return None


def test_slug_and_parser(tmp_path):
    assert slug("3a. The PettingZoo env through `PettingZooWrapper`") == (
        "3a-the-pettingzoo-env-through-pettingzoowrapper"
    )
    assert slug("Policies (`dqjl_marl.policies`)") == "policies-dqjl_marlpolicies"
    assert slug("Q & A: what's new?") == "q--a-whats-new"
    sample = (
        '[a](x.md#b) ![i](img/p.png "t") `[no](code)` [u](https://e.org/x_(y))\n'
        '```\n[no](fence)\n```\n[r]: ref.md\n<img src="h.png">\n'
    )
    tmp = tmp_path / "sample.md"
    tmp.write_text(sample, encoding="utf-8")
    targets = [t for _, t in links(tmp)]
    assert sorted(targets) == sorted(
        ["x.md#b", "img/p.png", "https://e.org/x_(y)", "ref.md", "h.png"]
    )


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_links_resolve(page: Path):
    broken = [
        f"{page.relative_to(ROOT)}:{line}: {target} ({why})"
        for line, target in links(page)
        if (why := problem(page, target))
    ]
    assert not broken, "broken links:\n" + "\n".join(broken)


def test_problem_reports_broken_targets(tmp_path):
    (tmp_path / "other.md").write_text("# Title `x`\n## Repeat\n## Repeat\n", encoding="utf-8")
    page = tmp_path / "page.md"
    page.write_text("# Here\n", encoding="utf-8")
    assert problem(page, "other.md#title-x") is None
    assert problem(page, "other.md#repeat-1") is None
    assert problem(page, "#here") is None
    assert "no heading" in problem(page, "other.md#nope")
    assert "does not exist" in problem(page, "missing.png")
    assert problem(page, "https://example.org/a b") == "malformed URL"
    assert problem(page, "http:/x") == "malformed URL"
