"""Reading a YAML file the suite's way: one line that says which file and what is wrong."""

from __future__ import annotations

from pathlib import Path

import yaml

__all__ = ['read_yaml']


def read_yaml(path, error=ValueError, what: str | None = None):
    """The parsed content of the YAML file ``path``.

    Raises ``error`` (an exception class taking one message) with one line: ``<what>: cannot
    read: <why>`` (missing, unreadable, not UTF-8) or ``<what>: not valid YAML at line N:
    <problem>``; ``what`` defaults to the path.
    """
    path = Path(path)
    what = str(path) if what is None else what
    try:
        text = path.read_text(encoding='utf-8')
    except (OSError, UnicodeDecodeError) as exc:
        why = getattr(exc, 'strerror', None) or exc
        raise error(f'{what}: cannot read: {why}') from None
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, 'problem_mark', None)
        at = f' at line {mark.line + 1}' if mark is not None else ''
        raise error(f'{what}: not valid YAML{at}: {getattr(exc, "problem", None) or exc}') \
            from None
