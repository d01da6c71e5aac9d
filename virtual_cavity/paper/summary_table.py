"""The README's table of the reproduction's verdicts, generated from
``docs/reproduction/reproduction.json`` (the verdicts as data of :mod:`virtual_cavity.paper.verdicts`).

``README.md`` holds the table between :data:`BEGIN` and :data:`END`;
``python -m virtual_cavity.paper.summary_table --write`` rewrites it there after ``vcav paper
--out docs/reproduction``; test/test_paper_verdicts.py checks that the copy is the generated one.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

from virtual_cavity import docblock
from virtual_cavity.paper.verdicts import CLAIMS

BEGIN = '<!-- verdicts: generated from docs/reproduction/reproduction.json; do not edit -->'
END = '<!-- end of the verdicts -->'
ROOT = Path(__file__).resolve().parents[2]
SOURCE = ROOT / 'docs' / 'reproduction' / 'reproduction.json'
COPY = ROOT / 'README.md'


def markdown(doc: dict) -> str:
    """The table: claim, the paper's statement, the verdict, of the summary ``doc``."""
    V = doc['verdicts']
    lines = ['| claim | the paper | verdict |', '|---|---|---|']
    lines += [f"| {k} | {CLAIMS[k]} | {V[k]['verdict']} |" for k in CLAIMS]
    return '\n'.join(lines)


def block(source: Path = SOURCE) -> str:
    """The table of ``source`` with its begin and end lines."""
    return docblock.wrap(BEGIN, markdown(json.loads(Path(source).read_text())), END)


def current(text: str) -> str | None:
    """The block of ``text``, None when it has none."""
    return docblock.current(text, BEGIN, END)


def main(argv: list[str] | None = None) -> int:
    """Print the table, or ``--write`` it into the README."""
    return docblock.show_or_write(argv, 'python -m virtual_cavity.paper.summary_table',
                                  __doc__.splitlines()[0], f'rewrite the table in {COPY.name}',
                                  lambda: print(block()), _write)


def _write() -> None:
    changed = docblock.rewrite(COPY, BEGIN, END, block(), 'verdicts table')
    print(f'{COPY}: {"rewritten" if changed else "unchanged"}', file=sys.stderr)

if __name__ == '__main__':
    sys.exit(main())
