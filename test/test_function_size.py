"""No function a newcomer cannot read: every function and method of the package code is at most
``MAX_LINES`` lines long, from its ``def`` line to its last line (docstring included).

A longer one is split into named parts, each one concept with its docstring.  One that is long
for a good reason goes into ``ALLOWED`` with that reason; an entry that no longer names a long
function fails too, so the list only shrinks.  Checked on the source (ast); nested functions
count on their own and inside the function that holds them.
"""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ('virtual_cavity', 'llrf_controller', 'tuner_controller')
MAX_LINES = 120
#: {'path:qualified name': why it may be longer than MAX_LINES}
ALLOWED: dict[str, str] = {
    'virtual_cavity/orchestration/orchestrate.py:run_distributed':
        'the public entry point of a distributed run: its signature (22 parameters, one a line) '
        'and their numpydoc are 99 of its lines; its code is 29 (the plan, the start of the '
        'nodes, the watch and the result are functions of their own)',
}


def function_lengths(source: str) -> list[tuple[str, int, int]]:
    """(qualified name, line of its ``def``, length in lines) of every function of ``source``."""
    out = []

    def visit(node, prefix: str) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)):
                out.append((prefix + child.name, child.lineno,
                            child.end_lineno - child.lineno + 1))
                visit(child, f'{prefix}{child.name}.')
            elif isinstance(child, ast.ClassDef):
                visit(child, f'{prefix}{child.name}.')
            else:
                visit(child, prefix)
    visit(ast.parse(source), '')
    return out


def too_long(source: str, path: str, limit: int = MAX_LINES, allowed=()) -> list[str]:
    """The functions of ``source`` (the file ``path``) longer than ``limit`` lines and not in
    ``allowed``, each as 'path:line: name is N lines (limit L)'."""
    return [f'{path}:{line}: {name} is {n} lines (limit {limit})'
            for name, line, n in function_lengths(source)
            if n > limit and f'{path}:{name}' not in allowed]


def package_files() -> list[Path]:
    """Every module of the three packages."""
    return [p for pkg in PACKAGES for p in sorted((ROOT / pkg).rglob('*.py'))]


@pytest.mark.slow
def test_no_function_is_longer_than_the_limit():
    bad = []
    for p in package_files():
        bad += too_long(p.read_text(), str(p.relative_to(ROOT)), allowed=ALLOWED)
    assert not bad, ('split these into named parts, each one concept with a docstring (or '
                     'allow-list one with its reason):\n' + '\n'.join(bad))


@pytest.mark.slow
def test_every_allowed_function_exists_and_is_still_long():
    long_ones = set()
    for p in package_files():
        rel = str(p.relative_to(ROOT))
        long_ones |= {f'{rel}:{name}' for name, _, n in function_lengths(p.read_text())
                      if n > MAX_LINES}
    stale = sorted(set(ALLOWED) - long_ones)
    assert not stale, f'no longer long (or gone): remove from ALLOWED: {stale}'
    assert all(reason.strip() for reason in ALLOWED.values())


def test_the_check_names_a_long_function_and_its_length():
    body = ''.join(f'    x{i} = {i}\n' for i in range(125))
    src = ('def short():\n    """Doc."""\n    return 1\n\n\n'
           'class Holder:\n    def long(self):\n        """Doc."""\n'
           + body.replace('    x', '        x') + '        return x0\n\n\n'
           'def outer():\n' + body + '    def inner():\n        return 0\n    return inner\n')
    # Holder.long: def + docstring + 125 assignments + return; outer: def + 125 + 3
    assert function_lengths(src)[0] == ('short', 1, 3)
    assert too_long(src, 'pkg/m.py') == [
        'pkg/m.py:7: Holder.long is 128 lines (limit 120)',
        'pkg/m.py:137: outer is 129 lines (limit 120)']
    assert too_long(src, 'pkg/m.py', limit=128) == ['pkg/m.py:137: outer is 129 lines (limit 128)']
    assert too_long(src, 'pkg/m.py', allowed={'pkg/m.py:outer': 'a table'}) == [
        'pkg/m.py:7: Holder.long is 128 lines (limit 120)']
    assert ('outer.inner', 263, 2) in function_lengths(src)
