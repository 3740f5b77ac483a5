"""A document as a list of blocks, and its Markdown and HTML renderings.

The fit report and the load-transfer analysis are built as lists of :class:`Heading`,
:class:`Paragraph`, :class:`Table`, :class:`Bullets` and :class:`Image` blocks; Markdown and HTML
are rendered from the same list, so the two never disagree. HTML is one self-contained page
(inline CSS, every text escaped). The number formats the documents share are here too.
"""

from __future__ import annotations

import html
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

__all__ = [
    "Block",
    "Bullets",
    "Heading",
    "Image",
    "Paragraph",
    "Table",
    "blocks_to_html",
    "blocks_to_markdown",
    "fmt_finite",
    "fmt_fix",
    "fmt_g",
    "fmt_payload",
    "fmt_pct",
    "fmt_sci",
    "fmt_speed",
]


@dataclass(frozen=True)
class Heading:
    level: int
    text: str


@dataclass(frozen=True)
class Paragraph:
    text: str


@dataclass(frozen=True)
class Table:
    """``align`` has one character per column: ``l`` left, ``r`` right."""

    headers: tuple[str, ...]
    rows: tuple[tuple[str, ...], ...]
    align: str = ""


@dataclass(frozen=True)
class Bullets:
    items: tuple[str, ...]
    kind: str = ""  # "warning" renders highlighted in HTML


@dataclass(frozen=True)
class Image:
    name: str
    src: str
    alt: str = ""


Block = Heading | Paragraph | Table | Bullets | Image


def _md_text(text: str) -> str:
    # "<" would let a run name open raw HTML inside Markdown.
    return str(text).replace("<", "&lt;").replace("\n", " ")


def _md_cell(text: str) -> str:
    return _md_text(text).replace("|", "\\|")


def blocks_to_markdown(blocks: Sequence[Block]) -> str:
    """Markdown (CommonMark with GitHub tables) of ``blocks``."""
    out: list[str] = []
    for b in blocks:
        if isinstance(b, Heading):
            out += ["#" * b.level + " " + _md_text(b.text), ""]
        elif isinstance(b, Paragraph):
            out += [_md_text(b.text), ""]
        elif isinstance(b, Table):
            align = b.align or "l" * len(b.headers)
            out.append("| " + " | ".join(_md_cell(h) for h in b.headers) + " |")
            out.append("|" + "|".join("---:" if a == "r" else "---" for a in align) + "|")
            out += ["| " + " | ".join(_md_cell(c) for c in row) + " |" for row in b.rows]
            out.append("")
        elif isinstance(b, Bullets):
            out += [f"- {_md_text(i)}" for i in b.items] + [""]
        elif isinstance(b, Image):
            alt = _md_text(b.alt or b.name).replace("[", "(").replace("]", ")")
            out += [f"![{alt}]({b.src.replace(' ', '%20')})", ""]
    return "\n".join(out).rstrip("\n") + "\n"


_CSS = """
body { font-family: system-ui, -apple-system, "Segoe UI", sans-serif; margin: 2em auto;
       max-width: 1100px; padding: 0 1em; color: #1b1b1b; line-height: 1.45; }
h1, h2, h3 { line-height: 1.2; }
h2 { border-bottom: 1px solid #ccc; padding-bottom: .2em; margin-top: 2em; }
table { border-collapse: collapse; margin: .8em 0; font-size: .92em; }
th, td { border: 1px solid #ccc; padding: .25em .6em; }
th { background: #f2f2f2; }
td.r, th.r { text-align: right; font-variant-numeric: tabular-nums; }
ul.warning { background: #fff4e5; border-left: 4px solid #e69500; padding: .5em 1em .5em 2em; }
figure { margin: 1em 0; }
figure img { max-width: 100%; height: auto; border: 1px solid #eee; }
figcaption { font-size: .85em; color: #555; }
""".strip()


def blocks_to_html(blocks: Sequence[Block], *, title: str = "hitchfit report") -> str:
    """One self-contained HTML page of ``blocks`` (inline CSS, every text escaped)."""
    e = html.escape
    body: list[str] = []
    for b in blocks:
        if isinstance(b, Heading):
            level = min(max(b.level, 1), 6)
            body.append(f"<h{level}>{e(b.text)}</h{level}>")
        elif isinstance(b, Paragraph):
            body.append(f"<p>{e(b.text)}</p>")
        elif isinstance(b, Table):
            align = b.align or "l" * len(b.headers)
            head = "".join(f'<th class="{a}">{e(h)}</th>' for h, a in zip(b.headers, align, strict=True))
            rows = "".join(
                "<tr>" + "".join(f'<td class="{a}">{e(c)}</td>' for c, a in zip(row, align, strict=True))
                + "</tr>" for row in b.rows)
            body.append(f"<table><thead><tr>{head}</tr></thead><tbody>{rows}</tbody></table>")
        elif isinstance(b, Bullets):
            cls = f' class="{e(b.kind)}"' if b.kind else ""
            body.append(f"<ul{cls}>" + "".join(f"<li>{e(i)}</li>" for i in b.items) + "</ul>")
        elif isinstance(b, Image):
            body.append(f'<figure><img src="{e(b.src)}" alt="{e(b.alt or b.name)}" loading="lazy">'
                        f"<figcaption>{e(b.name)}</figcaption></figure>")
    return ("<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n"
            f"<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">\n"
            f"<title>{e(title)}</title>\n<style>\n{_CSS}\n</style>\n</head>\n<body>\n"
            + "\n".join(body) + "\n</body>\n</html>\n")


# -- number formatting ----------------------------------------------------------------------

def fmt_finite(x: Any) -> bool:
    return x is not None and isinstance(x, int | float) and math.isfinite(x)


def fmt_sci(x: Any, digits: int = 4) -> str:
    """Thesis-style ``3.232e4``."""
    if not fmt_finite(x):
        return "n/a"
    if x == 0:
        return "0"
    mantissa, exponent = f"{x:.{digits - 1}e}".split("e")
    exponent = int(exponent)
    return mantissa if exponent == 0 else f"{mantissa}e{exponent}"


def fmt_fix(x: Any, digits: int = 2) -> str:
    return f"{x:.{digits}f}" if fmt_finite(x) else "n/a"


def fmt_g(x: Any, digits: int = 4) -> str:
    return f"{x:.{digits}g}" if fmt_finite(x) else "n/a"


def fmt_pct(x: Any) -> str:
    if not fmt_finite(x):
        return "n/a"
    return f"{x:.4f}" if abs(x) < 0.01 else f"{x:.3g}" if abs(x) < 10 else f"{x:.1f}"


def fmt_payload(p: float | None) -> str:
    return "all runs" if p is None else f"{p / 1e3:g} t"


def fmt_speed(s: float | None) -> str:
    return "?" if s is None else f"{s:g} km/h"
