"""Human progress on stderr (tqdm), silent when asked; one place to configure it."""

from __future__ import annotations

import sys


def progress(iterable=None, total=None, desc: str = "", enabled: bool = True, unit: str = "it"):
    """A tqdm bar on stderr, or the bare iterable when disabled or tqdm is missing (inside Blender)."""
    if not enabled:
        return iterable if iterable is not None else _NullBar()
    try:
        from tqdm import tqdm
    except ImportError:  # Blender's Python has no tqdm: progress is the add-on's job there
        return iterable if iterable is not None else _NullBar()
    return tqdm(iterable, total=total, desc=desc, unit=unit, file=sys.stderr, leave=False,
                dynamic_ncols=True, mininterval=0.5)


class _NullBar:
    def update(self, n=1):
        pass

    def set_postfix(self, *a, **k):
        pass

    def close(self):
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


def parse_event(line: str) -> dict | None:
    """The JSON event of a ``--progress-jsonl`` line (an object with an "event" key), or None for human text."""
    import json  # noqa: PLC0415

    s = line.strip()
    if not (s.startswith("{") and s.endswith("}")):
        return None
    try:
        doc = json.loads(s)
    except ValueError:
        return None
    return doc if isinstance(doc, dict) and "event" in doc else None


def say(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)
