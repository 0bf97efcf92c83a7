"""Argument helpers shared by the command-line entry points."""

from __future__ import annotations

from collections.abc import Iterable


def expand_list_flags(argv: list[str], flags: Iterable[str]) -> list[str]:
    """Let ``--flag A B C`` mean ``--flag A --flag B --flag C`` for the given flags.

    The usage lines promise several values after such a flag, while Typer takes one value per
    occurrence; values run until the next argument that starts with ``-``. After ``--set`` they
    also stop at the first one without ``=``, so a positional argument may follow the settings.
    """
    flags = set(flags)
    out, i = [], 0
    while i < len(argv):
        a = argv[i]
        out.append(a)
        i += 1
        if a in flags:
            first = True
            while i < len(argv) and not argv[i].startswith("-") and (a != "--set" or first or "=" in argv[i]):
                if not first:
                    out.append(a)
                out.append(argv[i])
                first = False
                i += 1
    return out
