"""A contact sheet of previews: one self-contained HTML page with relative links to the PNGs.

The page carries its own style and no script; images are linked by paths relative to the page,
so the output folder can be moved or copied whole and the sheet still shows them. Opened in any
browser; each thumbnail links to the full-size file.
"""

from __future__ import annotations

import html
import os
from pathlib import Path

from usdrelight.atomic import atomic_output_path

THUMBNAIL_WIDTH_PX = 320  # CSS width of a grid cell; previews keep their aspect ratio

_STYLE = f"""
body {{ background: #1e1e1e; color: #ddd; font: 14px sans-serif; margin: 1.5em; }}
h1 {{ font-size: 1.3em; }} h2 {{ font-size: 1.1em; margin-top: 2em; border-bottom: 1px solid #444; }}
.grid {{ display: grid; grid-template-columns: repeat(auto-fill, minmax({THUMBNAIL_WIDTH_PX}px, 1fr)); gap: 1em; }}
figure {{ margin: 0; }} img {{ width: 100%; background: #000; }}
figcaption {{ font-size: 0.85em; word-break: break-all; color: #aaa; }} a {{ color: inherit; }}
"""


def caption(path: Path) -> str:
    """A preview's caption: its file name without the extension, underscores as spaces."""
    return Path(path).stem.replace("_", " ").strip()


def contact_sheet_html(sheet_path: Path, title: str, sections: list[tuple[str, list[Path]]]) -> str:
    """The page: a heading per ``(name, previews)`` section, then its previews in a grid, each
    captioned (:func:`caption`) and linked relative to ``sheet_path``'s folder."""
    folder = Path(sheet_path).resolve().parent
    parts = [f"<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n<title>{html.escape(title)}</title>",
             f"<style>{_STYLE}</style>\n</head>\n<body>\n<h1>{html.escape(title)}</h1>"]
    for name, previews in sections:
        parts.append(f"<h2>{html.escape(name)} ({len(previews)})</h2>\n<div class=\"grid\">")
        for preview in previews:
            link = html.escape(Path(os.path.relpath(Path(preview).resolve(), folder)).as_posix(), quote=True)
            text = html.escape(caption(preview))
            parts.append(f"<figure><a href=\"{link}\"><img src=\"{link}\" alt=\"{text}\" loading=\"lazy\"></a>"
                         f"<figcaption>{text}</figcaption></figure>")
        parts.append("</div>")
    parts.append("</body>\n</html>\n")
    return "\n".join(parts)


def write_contact_sheet(sheet_path: Path, title: str, sections: list[tuple[str, list[Path]]]) -> Path:
    """Write :func:`contact_sheet_html` to ``sheet_path`` atomically; returns ``sheet_path``.

    sections : ``(name, previews)`` in page order; previews are paths of image files (PNG)
    """
    sheet_path = Path(sheet_path)
    text = contact_sheet_html(sheet_path, title, sections)
    with atomic_output_path(sheet_path) as temporary:
        Path(temporary).write_text(text, encoding="utf-8")
    return sheet_path
