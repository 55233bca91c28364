"""HTML rendering of the report's sections (one self-contained page; figures are PNGs beside it)."""

from __future__ import annotations

from collections.abc import Sequence
from html import escape

from pipeline.report.markdown import Section

__all__ = ["render"]

_STYLE = """
body { font-family: system-ui, sans-serif; max-width: 1200px; margin: 2em auto; padding: 0 1em; color: #222; }
table { border-collapse: collapse; margin: 0.5em 0 1.5em; font-size: 0.9em; }
th, td { border: 1px solid #ccc; padding: 0.25em 0.6em; text-align: right; }
th { background: #f0f0f0; }
td:first-child, th:first-child { text-align: left; }
figure { display: inline-block; margin: 0.5em; vertical-align: top; }
figure img { max-width: 560px; border: 1px solid #ddd; }
figcaption { font-size: 0.85em; color: #555; max-width: 560px; }
code { background: #f6f6f6; padding: 0 0.2em; }
"""


def _inline(text: str) -> str:
    """Escape, then turn `code` spans into <code> (the only Markdown the paragraphs use)."""
    parts = escape(text).split("`")
    return "".join(f"<code>{p}</code>" if k % 2 else p for k, p in enumerate(parts))


def render(title: str, sections: Sequence[Section]) -> str:
    """The whole report as one HTML page."""
    out = [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        f"<title>{escape(title)}</title><style>{_STYLE}</style></head><body>",
        f"<h1>{escape(title)}</h1>",
    ]
    for s in sections:
        h = min(max(s.level, 2), 6)
        out.append(f"<h{h}>{escape(s.title)}</h{h}>")
        for para in s.text:
            out.append(f"<p>{_inline(para)}</p>")
        if s.headers:
            out.append("<table><thead><tr>" + "".join(f"<th>{escape(x)}</th>" for x in s.headers) + "</tr></thead>")
            out.append("<tbody>")
            for row in s.rows:
                out.append("<tr>" + "".join(f"<td>{escape(str(c))}</td>" for c in row) + "</tr>")
            out.append("</tbody></table>")
        for name, caption in s.figures:
            out.append(
                f'<figure><a href="{escape(name)}"><img src="{escape(name)}" alt="{escape(caption)}"></a>'
                f"<figcaption>{escape(caption)}</figcaption></figure>"
            )
    out.append("</body></html>")
    return "\n".join(out) + "\n"
