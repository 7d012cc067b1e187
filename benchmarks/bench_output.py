# SPDX-License-Identifier: GPL-3.0-or-later
"""How a benchmark hands back its results: the table on stdout, and on request the same table in a Markdown
file (``--markdown OUT``) and the figures in a JSON file (``--json OUT``). Standard library only, so a
benchmark run by Blender (bpy) or by plain Python imports it alike."""

from __future__ import annotations

import json


def write_json(path: str, doc, indent: int = 2) -> None:
    """``doc`` as JSON at ``path`` (numpy scalars written as floats)."""
    with open(path, "w", encoding="utf-8") as f:
        json.dump(doc, f, indent=indent, default=float)


def report(text: str, markdown: str | None = None, json_path: str | None = None, doc=None) -> int:
    """Print ``text``; write it to ``markdown`` and ``doc`` to ``json_path`` where given; exit status 0."""
    print(text)
    if markdown:
        with open(markdown, "w", encoding="utf-8") as f:
            f.write(text + "\n")
    if json_path:
        write_json(json_path, doc)
    return 0
