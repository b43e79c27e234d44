"""Every ```python block of the docs runs.

The blocks of one file run in order in one namespace (the page is one script, like a notebook).
A block fenced as ```python no-run is not executed (the page says why: e.g. it needs an
optional dependency or a long run); other languages (```bash, ```yaml, ...) are not Python.
"""

from __future__ import annotations

import os
import re
import warnings
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# Every Markdown page with at least one runnable block (collected, so a page that gains one is
# tested without editing this list); the tutorial must have some.
FILES = sorted(
    str(p.relative_to(ROOT))
    for p in [ROOT / "README.md", *sorted((ROOT / "docs").glob("**/*.md"))]
    if "```python" in p.read_text() or "```py\n" in p.read_text()
)
assert "docs/tutorial_marl.md" in FILES
FENCE = re.compile(r"^```([^\n`]*)\n(.*?)^```[ \t]*$", re.MULTILINE | re.DOTALL)


def python_blocks(text: str) -> list[tuple[int, str]]:
    """``(line, code)`` of each runnable Python block (info string ``python`` or ``py``)."""
    out = []
    for m in FENCE.finditer(text):
        words = m.group(1).split()
        if words and words[0] in ("python", "py") and "no-run" not in words[1:]:
            out.append((text.count("\n", 0, m.start()) + 2, m.group(2)))
    return out


def test_python_blocks_parser():
    text = "a\n```python\nx = 1\n```\n```python no-run\ny\n```\n```bash\nls\n```\n"
    assert python_blocks(text) == [(3, "x = 1\n")]


@pytest.mark.parametrize("name", FILES)
def test_doc_python_blocks_run(name, tmp_path, monkeypatch):
    path = ROOT / name
    blocks = python_blocks(path.read_text())
    assert blocks or "no-run" in path.read_text(), f"{name}: no runnable python block"
    if not blocks:
        return  # only no-run blocks on this page
    import torch

    torch.set_num_threads(1)
    monkeypatch.setenv("MPLBACKEND", "Agg")
    # blocks may write files: run in a scratch folder with the repository importable
    monkeypatch.chdir(tmp_path)
    monkeypatch.syspath_prepend(str(ROOT))
    os.symlink(ROOT / "configs", tmp_path / "configs")
    namespace: dict = {"__name__": f"docs_{path.stem}"}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for line, code in blocks:
            try:
                exec(compile(code, f"{name}:{line}", "exec"), namespace)
            except Exception as exc:
                raise AssertionError(f"{name}, block at line {line} failed: {exc!r}") from exc
