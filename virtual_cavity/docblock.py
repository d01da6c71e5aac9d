"""A generated block of a documentation file: the text between a begin and an end line, which a
generator rewrites and a test compares (:func:`current`, :func:`rewrite`).  The topic table
(:mod:`virtual_cavity.lockstep.topic_table`) and the README's verdicts of the reproduction
(:mod:`virtual_cavity.paper.summary_table`) are such blocks; :func:`show_or_write` is the command
line of a generator (the API pages' too, :mod:`virtual_cavity.api_pages`), :func:`table_command`
that of a table written into named files (the PV tables, :mod:`virtual_cavity.epics.pvs`)."""
from __future__ import annotations

import argparse
from collections.abc import Callable, Sequence
from pathlib import Path


def wrap(begin: str, body: str, end: str) -> str:
    """``body`` with its begin and end lines, as it stands in a copy."""
    return f'{begin}\n{body}\n{end}'


def current(text: str, begin: str, end: str) -> str | None:
    """The block of ``text`` between ``begin`` and ``end`` (both included), None when it has
    none."""
    i = text.find(begin)
    j = text.find(end, i + 1)
    if i < 0 or j < 0:
        return None
    return text[i:j + len(end)]


def rewrite(path: str | Path, begin: str, end: str, block: str, what: str) -> bool:
    """Put ``block`` into the file ``path`` in the place of its old block; True when the file
    changed.  ValueError naming the file and ``what`` the block is when it has none."""
    path = Path(path)
    text = path.read_text()
    old = current(text, begin, end)
    if old is None:
        raise ValueError(f'{path}: no {what} block (the lines {begin!r} ... {end!r})')
    new = text.replace(old, block)
    if new != text:
        path.write_text(new)
    return new != text


def show_or_write(argv: Sequence[str] | None, prog: str, description: str, write_help: str,
                  show: Callable[[], None], write: Callable[[], None]) -> int:
    """The command line of a generator: ``show()`` (print what it generates) without arguments,
    ``write()`` (rewrite its files) with ``--write``; returns the exit code (0)."""
    p = argparse.ArgumentParser(prog=prog, description=description)
    p.add_argument('--write', action='store_true', help=write_help)
    args = p.parse_args(argv)
    (write if args.write else show)()
    return 0


def table_command(argv: Sequence[str] | None, prog: str, description: str, block: str,
                  copies: Sequence[str], what: str) -> int:
    """The command line of a generated table: print ``block`` without arguments, ``--write
    [FILE ...]``: put it into each FILE (default: ``copies``, paths from the repository's
    root) in the place of its old block (:func:`rewrite`, ``what`` naming it), saying which
    changed; returns the exit code (0)."""
    p = argparse.ArgumentParser(prog=prog, description=description)
    p.add_argument('--write', nargs='*', metavar='FILE',
                   help=f'rewrite the table in FILE (default: {", ".join(copies)})')
    args = p.parse_args(argv)
    if args.write is None:
        print(block)
        return 0
    begin, end = block.splitlines()[0], block.splitlines()[-1]
    root = Path(__file__).resolve().parents[1]
    for f in args.write or [root / c for c in copies]:
        changed = rewrite(f, begin, end, block, what)
        print(f'{f}: {"rewritten" if changed else "unchanged"}')
    return 0
