"""Function-local imports only where they are needed, each with its reason.

In every module of the packages (virtual_cavity and its layers, the nodes, the orchestration,
the paper, the command line, and the controller packages) an import inside a function is
allowed only with a ``# local: <reason>`` comment on its line or on the comment lines just above
its block of imports: an optional dependency (dask, pyarrow, a ROS 2 install), matplotlib's
backend chosen only when a figure is drawn, the start-up time of the command line (the layers
a command runs on, the numba kernels), rclpy only when a node or a replay runs.  Every other
import is at module level, where test_layers sees the layer it crosses.
"""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

from test_layers import PACKAGES, modules

ROOT = Path(__file__).resolve().parent.parent
COVERED = ['virtual_cavity', 'llrf_controller', 'tuner_controller']
FILES = sorted(str(p.relative_to(ROOT)) for d in COVERED for p in (ROOT / d).rglob('*.py'))


def unexplained(source: str) -> list[int]:
    """Lines of the function-level imports of ``source`` without a ``# local:`` reason."""
    lines = source.splitlines()
    tree = ast.parse(source)
    bad = []

    def explained(lineno: int) -> bool:
        if '# local:' in lines[lineno - 1]:
            return True
        i = lineno - 2          # walk up over the imports, comments and matplotlib.use(...)
        while i >= 0:
            s = lines[i].strip()
            if not s.startswith(('import ', 'from ', '#', 'matplotlib.use(')):
                return False
            if '# local:' in s:
                return True
            i -= 1
        return False

    def visit(node, in_function):
        for child in ast.iter_child_nodes(node):
            f = in_function or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef))
            if in_function and isinstance(child, (ast.Import, ast.ImportFrom)):
                if not explained(child.lineno):
                    bad.append(child.lineno)
            visit(child, f)
    visit(tree, False)
    return bad


@pytest.mark.parametrize('path', FILES)
def test_function_local_imports_give_their_reason(path):
    src = (ROOT / path).read_text()
    bad = unexplained(src)
    lines = src.splitlines()
    assert not bad, '\n'.join(f'{path}:{n}: {lines[n - 1].strip()} (move it to module level or '
                              f'say why it is local: "# local: <reason>")' for n in bad)


def test_every_package_module_is_covered():
    assert set(COVERED) == set(PACKAGES)
    assert {str(p.relative_to(ROOT)) for p in modules().values()} == set(FILES)
    assert 'virtual_cavity/ros/cavity_node.py' in FILES and 'virtual_cavity/cli/run.py' in FILES


def test_the_check_sees_an_unexplained_local_import():
    src = '''
import math


def a():
    import json
    return json


def b():
    # local: optional dependency
    import dask
    from dask import delayed
    return dask, delayed


def c():
    import matplotlib  # local: the backend only when drawing
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    return plt


def d():
    x = 1  # local: not about the import below
    import yaml
    return x, yaml
'''
    assert unexplained(src) == [6, 26]
