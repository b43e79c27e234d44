"""Every reference to the normative model resolves to docs/model.md and to a section it has.

The model lives in the repository (docs/model.md); code, configs and docs cite it as
``docs/model.md §N`` (or ``§N.M`` for item M of section N's numbered list, ``§N-M`` for a range).
A reference to a file outside the repository (``SPEC.md``, "the SPEC") fails this test.
"""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MODEL = ROOT / "docs" / "model.md"
SCANNED = ("dqjl_marl", "tests", "docs", "benchmarks", "scripts")
SUFFIXES = {".py", ".md", ".yaml", ".yml", ".toml", ".txt", ".html", ".sh", ".cfg"}
REF = re.compile(r"model\.md\s+§(\d+)(?:\.(\d+))?(?:-(\d+))?((?:,\s*§\d+(?:\.\d+)?)*)")
SECTION_REF = re.compile(r"§(\d+)(?:\.(\d+))?(?:-(\d+))?")


def _files() -> list[Path]:
    out = [ROOT / "README.md"]
    for top in SCANNED:
        for p in (ROOT / top).rglob("*"):
            if p.is_file() and p.suffix in SUFFIXES and "__pycache__" not in p.parts:
                out.append(p)
    out.remove(Path(__file__).resolve())  # this file spells the bad references on purpose
    return out


def _sections() -> dict[int, set[int]]:
    """Section number -> the numbers of its numbered-list items (``1. ...``)."""
    secs: dict[int, set[int]] = {}
    current = None
    for line in MODEL.read_text(encoding="utf-8").splitlines():
        m = re.match(r"## (\d+)\. ", line)
        if m:
            current = int(m.group(1))
            secs[current] = set()
            continue
        m = re.match(r"(\d+)\. ", line)
        if m and current is not None:
            secs[current].add(int(m.group(1)))
    return secs


def _check(ref: re.Match, secs: dict[int, set[int]]) -> str | None:
    sec, item, end = ref.group(1), ref.group(2), ref.group(3)
    if int(sec) not in secs:
        return f"§{sec}"
    if item is not None and int(item) not in secs[int(sec)]:
        return f"§{sec}.{item}"
    if end is not None and int(end) not in secs:
        return f"§{sec}-{end}"
    return None


def test_model_has_numbered_sections():
    secs = _sections()
    assert set(range(1, 16)) <= set(secs), sorted(secs)
    assert {1, 2, 3, 4, 5, 6, 7} <= secs[4]  # the numbered transition


def test_no_reference_outside_the_repository():
    bad = []
    for p in _files():
        text = p.read_text(encoding="utf-8", errors="replace")
        for no, line in enumerate(text.splitlines(), 1):
            if "SPEC.md" in line or re.search(r"\bSPEC\b", line):
                bad.append(f"{p.relative_to(ROOT)}:{no}: {line.strip()}")
    assert not bad, "references to a model file outside the repository:\n" + "\n".join(bad)


def test_every_section_reference_exists():
    secs = _sections()
    bad = []
    for p in _files():
        text = p.read_text(encoding="utf-8", errors="replace")
        refs = list(REF.finditer(text))
        if p == MODEL:  # the page refers to its own sections as plain "§N"
            refs = list(SECTION_REF.finditer(text))
        for ref in refs:
            missing = [_check(ref, secs)]
            if p != MODEL and ref.group(4):
                missing += [_check(r, secs) for r in SECTION_REF.finditer(ref.group(4))]
            missing = [m for m in missing if m]
            if missing:
                bad.append(f"{p.relative_to(ROOT)}: {ref.group(0)!r} (no {', '.join(missing)})")
    assert not bad, "references to sections docs/model.md does not have:\n" + "\n".join(bad)


def test_the_checker_catches_a_bad_reference():
    secs = _sections()
    assert _check(REF.search("see docs/model.md §99"), secs) == "§99"
    assert _check(REF.search("see docs/model.md §4.9"), secs) == "§4.9"
    assert _check(REF.search("see docs/model.md §4.4"), secs) is None
