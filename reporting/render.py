"""Markdown and self-contained HTML from a :class:`reporting.document.Document`, written atomically.

The Markdown references the PNGs by relative path (so it reads well in a
repository browser next to its ``figures/`` folder); the HTML inlines them
as base64 data URIs, so the one file can be mailed or archived alone. Both
link each figure's SVG/PDF files (for papers and slides) beside it. Both
are written to a temporary file in the target folder and renamed into place:
an interrupted report leaves the previous REPORT.md, never half of a new one.
"""

from __future__ import annotations

import base64
import html
import re
from pathlib import Path

from pipeline import temporaries
from reporting.document import Block, Bullets, Code, Details, Document, Figure, Heading, Paragraph, Table

_INLINE = re.compile(r"\*\*(.+?)\*\*|`([^`]+)`")

CSS = """
body { font-family: system-ui, -apple-system, "Segoe UI", sans-serif; max-width: 1100px; margin: 2em auto; padding: 0 1em; color: #222; line-height: 1.45; }
table { border-collapse: collapse; margin: 0.6em 0 0.3em; font-size: 0.92em; }
th, td { border: 1px solid #ccc; padding: 0.25em 0.6em; }
th { background: #f2f2f2; }
td.r, th.r { text-align: right; }
caption, .caption { caption-side: bottom; font-size: 0.85em; color: #555; text-align: left; padding-top: 0.3em; }
figure { margin: 1em 0; }
figure img { max-width: 100%; border: 1px solid #eee; }
code, pre { background: #f6f6f6; font-family: ui-monospace, monospace; font-size: 0.88em; }
pre { padding: 0.6em; overflow-x: auto; }
details { margin: 0.4em 0; }
"""


# ---- Markdown ---------------------------------------------------------------------------


def _md_text(text: str) -> str:
    """Escape ``~`` outside code spans: GFM reads a pair of single tildes as strikethrough (1~A .. 1~E)."""
    parts = re.split(r"(`[^`]*`)", text)
    return "".join(p if p.startswith("`") and p.endswith("`") and len(p) > 1 else p.replace("~", "\\~") for p in parts)


def _md_cell(text: str) -> str:
    return _md_text(text).replace("|", "\\|").replace("\n", " ")


def _md_block(b: Block) -> str:
    if isinstance(b, Heading):
        return f"{'#' * b.level} {_md_text(b.text)}"
    if isinstance(b, Paragraph):
        return _md_text(b.text)
    if isinstance(b, Bullets):
        return "\n".join(f"- {_md_text(i)}" for i in b.items)
    if isinstance(b, Table):
        align = b.align or ["l"] + ["r"] * (len(b.header) - 1)
        lines = [
            "| " + " | ".join(_md_cell(h) for h in b.header) + " |",
            "|" + "|".join("---:" if a == "r" else ":---" for a in align) + "|",
        ]
        lines += ["| " + " | ".join(_md_cell(c) for c in row) + " |" for row in b.rows]
        if b.caption:
            lines += ["", f"*{_md_text(b.caption)}*"]
        return "\n".join(lines)
    if isinstance(b, Figure):
        return f"![{_md_text(b.alt or b.path)}]({b.path})\n\n*{_md_text(b.caption)}*{_md_alternates(b)}"
    if isinstance(b, Code):
        return f"```{b.lang}\n{b.text.rstrip()}\n```"
    if isinstance(b, Details):
        inner = "\n\n".join(_md_block(x) for x in b.blocks)
        return f"<details><summary>{html.escape(b.summary)}</summary>\n\n{inner}\n\n</details>"
    raise TypeError(f"unknown block {type(b).__name__}")


def _md_alternates(b: Figure) -> str:
    links = ", ".join(f"[{Path(p).suffix.lstrip('.').upper()}]({p})" for p in b.alternates)
    return f" Also as {links}." if links else ""


def render_markdown(doc: Document) -> str:
    return "\n\n".join([f"# {doc.title}"] + [_md_block(b) for b in doc.blocks]) + "\n"


# ---- HTML -------------------------------------------------------------------------------


def _inline(text: str) -> str:
    """Escape, then turn **x** into <strong> and `x` into <code>."""
    out, pos = [], 0
    for m in _INLINE.finditer(text):
        out.append(html.escape(text[pos : m.start()]))
        if m.group(1) is not None:
            out.append(f"<strong>{_inline(m.group(1))}</strong>")
        else:
            out.append(f"<code>{html.escape(m.group(2))}</code>")
        pos = m.end()
    out.append(html.escape(text[pos:]))
    return "".join(out)


def _data_uri(path: Path) -> str:
    return "data:image/png;base64," + base64.b64encode(path.read_bytes()).decode("ascii")


def _html_block(b: Block, base: Path) -> str:
    if isinstance(b, Heading):
        return f"<h{b.level}>{_inline(b.text)}</h{b.level}>"
    if isinstance(b, Paragraph):
        return f"<p>{_inline(b.text)}</p>"
    if isinstance(b, Bullets):
        return "<ul>" + "".join(f"<li>{_inline(i)}</li>" for i in b.items) + "</ul>"
    if isinstance(b, Table):
        align = b.align or ["l"] + ["r"] * (len(b.header) - 1)
        cls = [' class="r"' if a == "r" else "" for a in align]
        head = "".join(f"<th{c}>{_inline(h)}</th>" for h, c in zip(b.header, cls))
        body = "".join("<tr>" + "".join(f"<td{c}>{_inline(x)}</td>" for x, c in zip(row, cls)) + "</tr>" for row in b.rows)
        cap = f"<caption>{_inline(b.caption)}</caption>" if b.caption else ""
        return f"<table>{cap}<thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"
    if isinstance(b, Figure):
        src = _data_uri(base / b.path)
        # the PNG is inlined (the page stays one file); the vector files are linked beside it
        links = ", ".join(f'<a href="{html.escape(p)}">{Path(p).suffix.lstrip(".").upper()}</a>' for p in b.alternates)
        also = f" Also as {links}." if links else ""
        return f'<figure><img src="{src}" alt="{html.escape(b.alt or b.path)}"><figcaption class="caption">{_inline(b.caption)}{also}</figcaption></figure>'
    if isinstance(b, Code):
        return f"<pre><code>{html.escape(b.text.rstrip())}</code></pre>"
    if isinstance(b, Details):
        inner = "".join(_html_block(x, base) for x in b.blocks)
        return f"<details><summary>{_inline(b.summary)}</summary>{inner}</details>"
    raise TypeError(f"unknown block {type(b).__name__}")


def render_html(doc: Document, base: Path) -> str:
    """One self-contained page; ``base`` is the folder the figures' relative paths start from."""
    body = "\n".join(_html_block(b, base) for b in doc.blocks)
    return (
        "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
        f"<title>{html.escape(doc.title)}</title><style>{CSS}</style></head>\n"
        f"<body><h1>{_inline(doc.title)}</h1>\n{body}\n</body></html>\n"
    )


# ---- files ------------------------------------------------------------------------------


def write_atomic(path: Path, data: str | bytes) -> None:
    """``data`` (text as UTF-8) into ``path`` whole or not at all (:func:`pipeline.temporaries.write_atomic`)."""
    body = data.encode("utf-8") if isinstance(data, str) else data
    temporaries.write_atomic(path, lambda f: f.write(body))