"""The report document: sections of blocks (:class:`Report`) and their writers.

Markdown and self-contained HTML are written from the same blocks (headings, paragraphs,
markdown tables, figures, code), so no markdown converter is needed; :func:`manifest` lists
every figure and table (``report.json``). Used by the reproduction report
(:mod:`dqjl_marl.report.report`) and by :mod:`dqjl_marl.report.build`.
"""

from __future__ import annotations

import base64
import html
import json
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from dqjl_marl.runs import write_atomic

Block = tuple[str, Any]


def _rel(path: Path, root: Path) -> str:
    return os.path.relpath(path, root).replace(os.sep, "/")


@dataclass
class Report:
    """Sections of blocks: ``("p", text)``, ``("table", (name, markdown lines))``,
    ``("img", (name, path, caption))`` (a PNG, or a GIF animation), ``("code", text)``."""

    title: str
    sections: list[tuple[str, list[Block]]] = field(default_factory=list)

    def section(self, heading: str) -> list[Block]:
        blocks: list[Block] = []
        self.sections.append((heading, blocks))
        return blocks


_INLINE = [(re.compile(r"\*\*(.+?)\*\*"), r"<b>\1</b>"), (re.compile(r"`([^`]+)`"),
                                                        r"<code>\1</code>")]


def _inline_html(text: str) -> str:
    s = html.escape(text, quote=False)
    for pat, rep in _INLINE:
        s = pat.sub(rep, s)
    return s


def _md_table_html(lines: list[str]) -> str:
    rows = [[c.strip() for c in ln.strip().strip("|").split("|")] for ln in lines
            if not re.fullmatch(r"\|(\s*:?-+:?\s*\|)+", ln.strip())]
    if not rows:
        return ""
    head = "".join(f"<th>{_inline_html(c)}</th>" for c in rows[0])
    body = "".join("<tr>" + "".join(f"<td>{_inline_html(c)}</td>" for c in r) + "</tr>"
                   for r in rows[1:])
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def render_markdown(rep: Report, root: Path, image_map: dict[Path, str] | None = None) -> str:
    out = [f"# {rep.title}", ""]
    for heading, blocks in rep.sections:
        out += [f"## {heading}", ""]
        for kind, val in blocks:
            if kind == "p":
                out += [val, ""]
            elif kind == "list":
                out += [f"- {item}" for item in val] + [""]
            elif kind == "code":
                out += ["```bash", val, "```", ""]
            elif kind == "table":
                out += [*val[1], ""]
            elif kind == "img":
                _name, path, cap = val
                ref = image_map[path] if image_map else _rel(path, root)
                out += [f"![{cap}]({ref})", "", f"*{cap}*", ""]
    return "\n".join(out)


_CSS = ("body{font-family:sans-serif;max-width:1100px;margin:2em auto;padding:0 1em;"
        "line-height:1.4}table{border-collapse:collapse;margin:1em 0;font-size:0.85em}"
        "td,th{border:1px solid #ccc;padding:3px 6px}th{background:#eee}img{max-width:100%}"
        "pre{background:#f4f4f4;padding:0.6em;overflow-x:auto}figcaption{font-size:0.85em;"
        "color:#444}")


def render_html(rep: Report) -> str:
    out = ["<!DOCTYPE html><html><head><meta charset='utf-8'>",
           f"<title>{html.escape(rep.title)}</title><style>{_CSS}</style></head><body>",
           f"<h1>{html.escape(rep.title)}</h1>"]
    for heading, blocks in rep.sections:
        out.append(f"<h2>{_inline_html(heading)}</h2>")
        for kind, val in blocks:
            if kind == "p":
                out.append(f"<p>{_inline_html(val)}</p>")
            elif kind == "list":
                out.append("<ul>" + "".join(f"<li>{_inline_html(i)}</li>" for i in val)
                           + "</ul>")
            elif kind == "code":
                out.append(f"<pre>{html.escape(val)}</pre>")
            elif kind == "table":
                out.append(_md_table_html(val[1]))
            elif kind == "img":
                _name, path, cap = val
                data = base64.b64encode(Path(path).read_bytes()).decode()
                mime = "gif" if Path(path).suffix.lower() == ".gif" else "png"
                out.append(f"<figure><img alt='{html.escape(cap, quote=True)}' "
                           f"src='data:image/{mime};base64,{data}'><figcaption>"
                           f"{_inline_html(cap)}</figcaption></figure>")
    out.append("</body></html>")
    return "\n".join(out)


def manifest(rep: Report, root: Path) -> dict[str, Any]:
    """Every figure (path, bytes) and table (data rows) of the report."""
    figs, tables = {}, {}
    for _h, blocks in rep.sections:
        for kind, val in blocks:
            if kind == "img":
                figs[val[0]] = {"path": _rel(val[1], root), "bytes": Path(val[1]).stat().st_size}
            elif kind == "table":
                rows = [ln for ln in val[1][2:] if ln.startswith("|")]
                tables[val[0]] = {"rows": len(rows)}
    return {"figures": figs, "tables": tables}


def _small_png(src: Path, dst: Path, max_px: int = 900, colors: int = 64) -> None:
    """A downscaled, palette-quantized copy of a PNG (Pillow, a matplotlib dependency)."""
    from PIL import Image

    with Image.open(src) as im:
        im = im.convert("RGB")
        im.thumbnail((max_px, max_px))
        im = im.quantize(colors=colors)
        write_atomic(dst, lambda tmp: im.save(tmp, optimize=True))


def copy_for_docs(rep: Report, docs_copy: str | Path) -> str:
    """``report.md`` with downscaled, palette-quantized PNGs under ``img/`` (small enough to
    commit) in ``docs_copy``; returns that folder."""
    dst = Path(docs_copy)
    (dst / "img").mkdir(parents=True, exist_ok=True)
    imap: dict[Path, str] = {}
    for _h, blocks in rep.sections:
        for kind, val in blocks:
            if kind == "img" and Path(val[1]).suffix.lower() == ".gif":  # already small
                write_atomic(dst / "img" / f"{val[0]}.gif", Path(val[1]).read_bytes())
                imap[val[1]] = f"img/{val[0]}.gif"
            elif kind == "img":
                _small_png(val[1], dst / "img" / f"{val[0]}.png")
                imap[val[1]] = f"img/{val[0]}.png"
    write_atomic(dst / "report.md", render_markdown(rep, dst, imap))
    return str(dst)


def write_documents(rep: Report, out: str | Path,
                    docs_copy: str | Path | None = None) -> dict[str, Any]:
    """``report.md``, ``report.html`` and ``report.json`` (the manifest) of ``rep`` into
    ``out``, and the small-PNG copy of ``report.md`` into ``docs_copy`` when given; returns
    the manifest (every report of the package ends here)."""
    out = Path(out)
    write_atomic(out / "report.md", render_markdown(rep, out))
    write_atomic(out / "report.html", render_html(rep))
    man = manifest(rep, out)
    write_atomic(out / "report.json", json.dumps(man, indent=2))
    if docs_copy:
        man["docs_copy"] = copy_for_docs(rep, docs_copy)
    return man

