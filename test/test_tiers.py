"""The test tiers (pytest.ini, docs/testing.md): the markers are registered, and the rclpy
oracles (rclpy.serialization, rclpy.time: the CDR and stamp tests of test_bag and
test_ros_lockstep) are not skipped where rclpy is installed."""
import ast
import configparser
import functools
import importlib
import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_markers_are_registered():
    cfg = configparser.ConfigParser()
    cfg.read(ROOT / 'pytest.ini')
    names = {line.split(':')[0].strip() for line in cfg['pytest']['markers'].splitlines()
             if line.strip()}
    assert {'ros', 'slow'} <= names


@functools.cache
def _test_modules() -> tuple[tuple[str, ast.Module], ...]:
    """Every test module's name and syntax tree (parsed once for the checks below)."""
    return tuple((p.name, ast.parse(p.read_text()))
                 for p in sorted((ROOT / 'test').glob('test_*.py')))


def _marks(decorators) -> set[str]:
    """The names of the pytest marks among ``decorators`` (``@pytest.mark.NAME[(...)]``)."""
    out = set()
    for d in decorators:
        d = d.func if isinstance(d, ast.Call) else d
        if isinstance(d, ast.Attribute) and isinstance(d.value, ast.Attribute) \
                and d.value.attr == 'mark':
            out.add(d.attr)
    return out


def _oracles() -> dict[str, tuple[set[str], set[str]]]:
    """The rclpy oracles: the tests that call ``pytest.importorskip('rclpy.<module>')`` in
    their own body (rclpy.serialization, rclpy.time: the oracle of a codec), as {node id: (the modules
    they importorskip, their marks and their module's)}."""
    out = {}
    for name, tree in _test_modules():
        module_marks = {m for node in tree.body if isinstance(node, ast.Assign)
                        and any(getattr(t, 'id', '') == 'pytestmark' for t in node.targets)
                        for m in _marks([node.value])}
        for node in tree.body:
            if not (isinstance(node, ast.FunctionDef) and node.name.startswith('test_')):
                continue
            names = {str(c.args[0].value) for c in ast.walk(node)
                     if isinstance(c, ast.Call) and isinstance(c.func, ast.Attribute)
                     and c.func.attr == 'importorskip' and c.args
                     and isinstance(c.args[0], ast.Constant)}
            if any(n.startswith('rclpy.') for n in names):     # an rclpy function as the oracle
                out[f'test/{name}::{node.name}'] = (
                    names, _marks(node.decorator_list) | module_marks)
    return out


def test_the_rclpy_oracles_are_in_the_fast_tier():
    """The byte-identity oracles run in ``make test-fast``: none is marked ros or slow."""
    found = _oracles()
    assert len(found) >= 4, sorted(found)
    bad = {k: sorted(m) for k, (_, m) in found.items() if m & {'ros', 'slow'}}
    assert not bad, f'rclpy oracles outside the fast tier: {bad}'


@pytest.mark.skipif(importlib.util.find_spec('rclpy') is None,
                    reason='rclpy is not installed (pip install .[ros]): its oracles skip')
def test_no_rclpy_oracle_is_skipped_where_rclpy_is_installed():
    """rclpy is installed: every module an oracle test importorskips must import (and the
    message packages they use), so that a broken install (a missing shared library, a wrong
    Python) fails here instead of quietly skipping the byte-identity tests."""
    names = {n for mods, _ in _oracles().values() for n in mods}
    names |= {'geometry_msgs.msg', 'rosgraph_msgs.msg', 'std_msgs.msg'}
    for name in sorted(names):
        try:
            importlib.import_module(name)
        except Exception as e:        # noqa: BLE001 - any failure is the finding
            pytest.fail(f'rclpy is installed but {name} does not import ({type(e).__name__}: '
                        f'{e}): the rclpy oracle tests would be skipped')


def test_modules_that_need_rclpy_as_a_whole_are_marked_ros():
    """A test module that skips as a whole without rclpy (a module-level
    ``pytest.importorskip('rclpy')``) starts nodes: its ``pytestmark`` has ``ros``."""
    bad = []
    for name, tree in _test_modules():
        needs = any(isinstance(n, (ast.Expr, ast.Assign)) and isinstance(n.value, ast.Call)
                    and getattr(n.value.func, 'attr', '') == 'importorskip'
                    and n.value.args and getattr(n.value.args[0], 'value', '') == 'rclpy'
                    for n in tree.body)
        marks = {m for n in tree.body if isinstance(n, ast.Assign)
                 and any(getattr(t, 'id', '') == 'pytestmark' for t in n.targets)
                 for m in _marks([n.value])}
        if needs and 'ros' not in marks:
            bad.append(name)
    assert not bad, f'modules without pytestmark = pytest.mark.ros: {bad}'
