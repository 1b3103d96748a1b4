"""`report.html`: the benchmark's `report.md` as a page of the inspection site's templates,
its figures inline. The report is markdown trustloc writes itself (headings, paragraphs,
lists, pipe tables, `code`, **bold**), so this reads exactly that subset; every text is
escaped before the two inline marks are applied."""

from __future__ import annotations

import base64
import re
from pathlib import Path

from markupsafe import Markup, escape


def inline(text: str) -> Markup:
    """Escaped text with `code` and **bold** made into elements."""
    html = str(escape(text))
    html = re.sub(r"`([^`]+)`", r"<code>\1</code>", html)
    return Markup(re.sub(r"\*\*([^*]+)\*\*", r"<strong>\1</strong>", html))


def blocks(markdown: str) -> list[dict]:
    """The report as blocks: heading (level, text), table (header, rows), list (entries),
    paragraph (text)."""
    out: list[dict] = []
    for chunk in re.split(r"\n\s*\n", markdown.strip()):
        lines = [line for line in chunk.splitlines() if line.strip()]
        if not lines:
            continue
        if lines[0].startswith("#"):
            level = len(lines[0]) - len(lines[0].lstrip("#"))
            out.append({"kind": "heading", "level": min(level, 4),
                        "text": inline(lines[0][level:].strip())})
            lines = lines[1:]
            if not lines:
                continue
        if all(line.lstrip().startswith("|") for line in lines):
            cells = [[inline(c.strip()) for c in line.strip().strip("|").split("|")]
                     for line in lines if not re.fullmatch(r"\|?[\s\-|:]+\|?", line.strip())]
            out.append({"kind": "table", "header": cells[0], "rows": cells[1:]})
        elif all(line.lstrip().startswith("- ") for line in lines):
            out.append({"kind": "list",
                        "entries": [inline(line.lstrip()[2:]) for line in lines]})
        else:
            out.append({"kind": "paragraph", "text": inline(" ".join(lines))})
    return out


def figures(folder: Path) -> list[dict]:
    """Every PNG of `folder`, as data URIs (the page stands alone)."""
    return [{"name": path.stem.replace("_", " "),
             "uri": "data:image/png;base64," + base64.b64encode(path.read_bytes()).decode()}
            for path in sorted(folder.glob("*.png"))]


def write(out: Path, markdown: str, title: str) -> Path:
    """OUT/report.html from the report's markdown and OUT/eval's figures."""
    from core.atomic import atomic_write_text

    from .inspection import environment

    page = environment().get_template("report.html").render(
        title=title, blocks=blocks(markdown), figures=figures(out / "eval"),
        site="site/index.html" if (out / "site" / "index.html").is_file() else None)
    path = out / "report.html"
    atomic_write_text(path, page)
    return path
