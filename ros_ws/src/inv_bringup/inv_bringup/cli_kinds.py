"""Commands with kinds (``./run up`` / ``up --fleet``, ``./run admit`` / ``admit --fleet``):
one argparse parser whose options of one kind only are an error with another.

A command declares, per kind, ``{dest: default}`` of the options only that kind takes and
of the options every kind takes but with a default of its own (``shared``); the parser
gives those options ``default=None`` so that "given" is "not None".
"""

from __future__ import annotations

import argparse

__all__ = ['resolve_kind']


def resolve_kind(ap: argparse.ArgumentParser, args: argparse.Namespace, kind: str,
                 kinds: dict, labels: dict, shared=()) -> argparse.Namespace:
    """``args`` with ``kind`` set and every default of that kind filled in.

    An option of another kind that was given is ``ap.error`` (exit 2, naming the option
    and both kinds by ``labels``)."""
    args.kind = kind
    for other, defaults in kinds.items():
        for dest, default in defaults.items():
            if other == kind:
                if getattr(args, dest) is None:
                    setattr(args, dest, default)
            elif dest not in shared and dest not in kinds[kind] \
                    and getattr(args, dest) is not None:
                ap.error(f'--{dest.replace("_", "-")} is an option of {labels[other]}, not of '
                         f'{labels[kind]}')
    return args
