"""The public API of the physics and of the controllers has numpydoc docstrings.

Checked on the source (ast), for the modules listed below:

- every public class has a docstring; one whose constructor takes values (``__init__``
  arguments, or the fields of a dataclass) has a ``Parameters`` or ``Attributes`` section
  naming each of them;
- every public function and method (in the physics: all of them; in the controllers: ``step``,
  ``reset`` and the module-level functions) has a docstring, with a ``Parameters`` section naming
  each argument when it takes any and a ``Returns`` (or ``Yields``) section when it returns a
  value (an annotation other than ``None``, or a ``return`` with a value);
- properties need a docstring only.

Units: the sections name them in the type line or the description (``[Hz]``, ``[s]``, ``[V]``);
this test checks the sections exist and name every argument, which is what fails on a missing
one.
"""
from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PHYSICS = [f'virtual_cavity/model/{m}.py' for m in
           ('cavity', 'mechanics', 'piezo', 'microphonics', 'amplifier', 'beam', 'plant', 'params')]
CONTROLLERS = sorted(str(p.relative_to(ROOT)) for pkg in ('llrf_controller', 'tuner_controller',
                                                           'virtual_cavity/control')
                     for p in (ROOT / pkg).glob('*.py')
                     if p.name not in ('node.py', 'kernels.py', '__init__.py'))
#: the methods of a controller class that are checked (the others are helpers)
CONTROLLER_METHODS = ('step', 'reset')


def section(doc: str, *names: str) -> str | None:
    """The body of the first numpydoc section of ``doc`` called one of ``names``, or None."""
    lines = doc.splitlines()
    for i in range(len(lines) - 1):
        if lines[i].strip() in names and re.fullmatch(r'\s*-{3,}\s*', lines[i + 1]):
            body = []
            for ln in lines[i + 2:]:
                if body and re.fullmatch(r'\s*-{3,}\s*', ln):
                    body.pop()          # the heading of the next section
                    break
                body.append(ln)
            return '\n'.join(body)
    return None


def documented_names(body: str) -> set[str]:
    """The names a Parameters/Attributes section documents (``name : type`` or ``a, b : t``)."""
    out = set()
    for ln in body.splitlines():
        m = re.match(r'^\s*([A-Za-z_*][\w*]*(?:\s*,\s*[A-Za-z_*][\w*]*)*)\s*(?::|$)', ln)
        if m and (':' in ln or ln.strip() == m.group(1)):
            out.update(n.strip().lstrip('*') for n in m.group(1).split(','))
    return out


def arguments(fn: ast.FunctionDef) -> list[str]:
    a = fn.args
    names = [x.arg for x in a.posonlyargs + a.args + a.kwonlyargs]
    if a.vararg:
        names.append(a.vararg.arg)
    if a.kwarg:
        names.append(a.kwarg.arg)
    return [n for n in names if n not in ('self', 'cls')]


def returns_value(fn: ast.FunctionDef) -> bool:
    if fn.returns is not None:
        return not (isinstance(fn.returns, ast.Constant) and fn.returns.value is None) and \
            ast.unparse(fn.returns) not in ('None', "'None'")
    for node in ast.walk(fn):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)) and node is not fn:
            continue
        if isinstance(node, ast.Return) and node.value is not None:
            return True
    return False


def is_property(fn: ast.FunctionDef) -> bool:
    return any(ast.unparse(d) in ('property', 'cached_property', 'functools.cached_property')
               or ast.unparse(d).endswith('.setter') for d in fn.decorator_list)


def is_dataclass(cls: ast.ClassDef) -> bool:
    return any('dataclass' in ast.unparse(d) for d in cls.decorator_list)


def check_function(where: str, fn: ast.FunctionDef) -> list[str]:
    doc = ast.get_docstring(fn)
    if not doc:
        return [f'{where}: no docstring']
    if is_property(fn):
        return []
    bad = []
    args = arguments(fn)
    if args:
        body = section(doc, 'Parameters', 'Other Parameters')
        if body is None:
            bad.append(f'{where}: no Parameters section (takes {", ".join(args)})')
        else:
            missing = [a for a in args if a not in documented_names(body)]
            if missing:
                bad.append(f'{where}: Parameters does not name {", ".join(missing)}')
    if returns_value(fn) and section(doc, 'Returns', 'Yields') is None:
        bad.append(f'{where}: returns a value but has no Returns section')
    return bad


def check_class(where: str, cls: ast.ClassDef) -> list[str]:
    doc = ast.get_docstring(cls)
    if not doc:
        return [f'{where}: no docstring']
    if is_dataclass(cls):
        fields = [n.target.id for n in cls.body
                  if isinstance(n, ast.AnnAssign) and isinstance(n.target, ast.Name)
                  and 'ClassVar' not in ast.unparse(n.annotation)]
    else:
        init = next((n for n in cls.body if isinstance(n, ast.FunctionDef) and n.name == '__init__'),
                    None)
        fields = arguments(init) if init is not None else []
    if not fields:
        return []
    body = section(doc, 'Parameters', 'Attributes')
    if body is None:
        return [f'{where}: no Parameters/Attributes section (takes {", ".join(fields)})']
    missing = [f for f in fields if f not in documented_names(body)]
    return [f'{where}: Parameters/Attributes does not name {", ".join(missing)}'] if missing else []


def problems(path: str, physics: bool) -> list[str]:
    tree = ast.parse((ROOT / path).read_text(), path)
    bad = []
    for node in tree.body:
        if isinstance(node, ast.FunctionDef) and not node.name.startswith('_'):
            bad += check_function(f'{path}:{node.lineno} {node.name}', node)
        elif isinstance(node, ast.ClassDef) and not node.name.startswith('_'):
            bad += check_class(f'{path}:{node.lineno} {node.name}', node)
            for m in node.body:
                if not isinstance(m, ast.FunctionDef) or m.name.startswith('_'):
                    continue
                if physics or m.name in CONTROLLER_METHODS:
                    bad += check_function(f'{path}:{m.lineno} {node.name}.{m.name}', m)
    return bad


@pytest.mark.parametrize('path', PHYSICS)
def test_the_physics_has_numpydoc_docstrings(path):
    bad = problems(path, physics=True)
    assert not bad, '\n'.join(bad)


@pytest.mark.parametrize('path', CONTROLLERS)
def test_the_controllers_have_numpydoc_docstrings(path):
    bad = problems(path, physics=False)
    assert not bad, '\n'.join(bad)


def test_the_check_fails_on_a_missing_section():
    """The checker itself: a function without Parameters, one that does not name an argument,
    one without Returns, a class without Parameters all fail; a complete one passes."""
    src = '''
def a(x_hz):
    """No sections."""
    return x_hz

def b(x_hz, y_s):
    """Partial.

    Parameters
    ----------
    x_hz : float
        [Hz]

    Returns
    -------
    float
    """
    return x_hz

def c(x_hz):
    """No Returns.

    Parameters
    ----------
    x_hz : float
        [Hz]
    """
    return x_hz

class D:
    """No Parameters."""
    def __init__(self, ts_s):
        pass

def ok(x_hz, y_s=0.0):
    """Complete.

    Parameters
    ----------
    x_hz, y_s : float
        [Hz], [s]

    Returns
    -------
    float
    """
    return x_hz
'''
    tree = ast.parse(src)
    got = {}
    for n in tree.body:
        got[n.name] = (check_class(n.name, n) if isinstance(n, ast.ClassDef)
                       else check_function(n.name, n))
    assert got['a'] and 'Parameters' in got['a'][0]
    assert got['b'] == ['b: Parameters does not name y_s']
    assert got['c'] == ['c: returns a value but has no Returns section']
    assert got['D'] and 'Parameters' in got['D'][0]
    assert got['ok'] == []
