"""The topic table of the documentation, generated from :mod:`virtual_cavity.lockstep.topics`.

``docs/distributed.md`` holds the table between the lines :data:`BEGIN` and :data:`END`;
``python -m virtual_cavity.lockstep.topic_table --write [FILE ...]`` rewrites it there from
``topics.TYPES``, ``topics.FRAME_IDS`` and ``topics.DESCRIPTIONS`` (a topic added to ``TYPES``
appears in it; without a description it says so); test/test_topic_table.py checks that every copy
equals the generated table.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from virtual_cavity import docblock
from virtual_cavity.lockstep import topics as T

BEGIN = '<!-- topic table: generated from virtual_cavity/lockstep/topics.py; do not edit -->'
END = '<!-- end of the topic table -->'
#: the files that hold a copy of the table (relative to the repository root)
COPIES = ('docs/distributed.md',)
_UNDESCRIBED = ('(not described: add it to topics.DESCRIPTIONS)', '?')


def _cell(text: str) -> str:
    """A markdown table cell: the pipe escaped."""
    return text.replace('|', '\\|')


def markdown() -> str:
    """The topic table (markdown): topic, type, content, frame_id, published by; the topics
    in the order of ``topics.TYPES``."""
    lines = ['| topic | type | content | frame_id | published by |',
             '|---|---|---|---|---|']
    for topic, typ in T.TYPES.items():
        content, by = T.DESCRIPTIONS.get(topic, _UNDESCRIBED)
        fid = T.FRAME_IDS.get(topic)
        lines.append(f'| `{topic}` | `{typ}` | {_cell(content)} | '
                     f'{f"`{fid}`" if fid else "-"} | {_cell(by)} |')
    return '\n'.join(lines)


def block() -> str:
    """The table with its begin and end lines, as it stands in a copy."""
    return docblock.wrap(BEGIN, markdown(), END)


def current(text: str) -> str | None:
    """The block of ``text`` between BEGIN and END (both included), None when it has none."""
    return docblock.current(text, BEGIN, END)


def rewrite(path: str | Path) -> bool:
    """Put the generated block into the file ``path`` (in the place of its old block); True
    when the file changed.  ValueError when it has no block."""
    return docblock.rewrite(path, BEGIN, END, block(), 'topic table')


def main(argv: list[str] | None = None) -> int:
    """Print the table, or ``--write`` it into its copies (default: COPIES)."""
    p = argparse.ArgumentParser(prog='python -m virtual_cavity.lockstep.topic_table',
                                description=__doc__.splitlines()[0])
    p.add_argument('--write', nargs='*', metavar='FILE', default=None,
                   help='rewrite the table in these files (default: ' + ', '.join(COPIES) + ')')
    args = p.parse_args(argv)
    if args.write is None:
        print(markdown())
        return 0
    root = Path(__file__).resolve().parents[2]
    for f in args.write or [root / c for c in COPIES]:
        print(f'{f}: {"rewritten" if rewrite(f) else "unchanged"}', file=sys.stderr)
    return 0


if __name__ == '__main__':
    sys.exit(main())
