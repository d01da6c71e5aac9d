"""The layers of the package, enforced: what may import what, no cycles, no rclpy below the nodes.

Layers from the bottom up (a module may import its own layer and the layers below it, at module
level or inside a function):

    virtual_cavity (version), virtual_cavity.jit, virtual_cavity.threads (one BLAS thread),
    virtual_cavity.wire (CDR codec, stamps)
    virtual_cavity.model        the physics
    virtual_cavity.control      what both controller packages use (the PI's gains, ESO helpers)
    llrf_controller, tuner_controller   the controllers (not their node modules)
    virtual_cavity.lockstep     the lockstep protocol and the topic contract
    virtual_cavity.storage      CDR, MCAP/rosbag2 I/O
    virtual_cavity.sim          configuration, engines, series (and series <-> bag)
    virtual_cavity.analysis     metrics, loop analysis, calibration, figures
    virtual_cavity.epics        the PV table and the embedded IOC of the epics_node (no rclpy)
    virtual_cavity.ros, llrf_controller.node, tuner_controller.node   the ROS 2 nodes
    virtual_cavity.orchestration  process orchestration (a run or a replay as processes)
    virtual_cavity.paper        the reproduction
    virtual_cavity.cli          the command line
"""
import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ('virtual_cavity', 'llrf_controller', 'tuner_controller')
LAYERS = [
    ('virtual_cavity', 'virtual_cavity.jit', 'virtual_cavity.threads', 'virtual_cavity.wire'),
    ('virtual_cavity.model',),
    ('virtual_cavity.control',),
    ('llrf_controller', 'tuner_controller'),
    ('virtual_cavity.lockstep',),
    ('virtual_cavity.storage',),
    ('virtual_cavity.sim',),
    ('virtual_cavity.analysis',),
    ('virtual_cavity.epics',),
    ('virtual_cavity.ros', 'llrf_controller.node', 'tuner_controller.node'),
    ('virtual_cavity.orchestration',),
    ('virtual_cavity.paper',),
    ('virtual_cavity.cli',),
]
#: the layers whose modules may import rclpy and the ROS message packages
ROS_LAYERS = ('virtual_cavity.ros', 'llrf_controller.node', 'tuner_controller.node',
              'virtual_cavity.orchestration')
ROS_MODULES = ('rclpy', 'rosgraph_msgs', 'geometry_msgs', 'std_msgs', 'builtin_interfaces',
               'rosidl_runtime_py', 'rosbag2_py')


def modules():
    """{module name: path} of every module of the three packages."""
    out = {}
    for pkg in PACKAGES:
        for p in sorted((ROOT / pkg).rglob('*.py')):
            rel = p.relative_to(ROOT).with_suffix('')
            parts = list(rel.parts)
            if parts[-1] == '__init__':
                parts = parts[:-1]
            out['.'.join(parts)] = p
    return out


def layer_of(mod: str) -> int:
    """Index of the most specific layer entry that ``mod`` is or is under."""
    best, best_len = None, -1
    for i, entries in enumerate(LAYERS):
        for e in entries:
            if (mod == e or mod.startswith(e + '.')) and len(e) > best_len:
                best, best_len = i, len(e)
    assert best is not None, f'{mod} is in no layer'
    return best


def imports(path: Path, mod: str):
    """(imported module, line, function-level) of every import of the file, resolved."""
    tree = ast.parse(path.read_text(), str(path))
    pkg = mod if path.name == '__init__.py' else mod.rpartition('.')[0]
    out = []

    def visit(node, in_function):
        for child in ast.iter_child_nodes(node):
            f = in_function or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef))
            if isinstance(child, ast.Import):
                out.extend((a.name, child.lineno, in_function) for a in child.names)
            elif isinstance(child, ast.ImportFrom):
                if child.level:
                    base = pkg.split('.')
                    base = base[:len(base) - child.level + 1]
                    name = '.'.join(base + ([child.module] if child.module else []))
                else:
                    name = child.module
                out.append((name, child.lineno, in_function))
                for a in child.names:   # 'from pkg import module'
                    out.append((f'{name}.{a.name}', child.lineno, in_function))
            visit(child, f)
    visit(tree, False)
    return out


def own(name: str, known) -> str:
    """The module of ours that ``name`` refers to (a module, or a name in a module), or ''."""
    while name and name not in known:
        name = name.rpartition('.')[0]
    return name


@pytest.mark.slow
def test_every_import_goes_down_the_layers():
    known = modules()
    bad = []
    for mod, path in known.items():
        lm = layer_of(mod)
        for name, line, _ in imports(path, mod):
            target = own(name, known)
            if not target or target == mod or mod.startswith(target + '.'):
                continue
            if layer_of(target) > lm:
                bad.append(f'{path.relative_to(ROOT)}:{line}: {mod} (layer {lm}) imports '
                           f'{target} (layer {layer_of(target)})')
    assert not bad, '\n'.join(bad)


def test_the_controller_packages_import_neither_each_other_nor_the_engines():
    """What both controller packages use is below them (virtual_cavity.control); neither
    imports its sibling, and a node module imports no engine (virtual_cavity.sim)."""
    known = modules()
    bad = []
    for mod, path in known.items():
        pkg = mod.split('.')[0]
        if pkg not in ('llrf_controller', 'tuner_controller'):
            continue
        sibling = 'tuner_controller' if pkg == 'llrf_controller' else 'llrf_controller'
        for name, line, _ in imports(path, mod):
            target = own(name, known)
            if target.split('.')[0] == sibling or target.startswith('virtual_cavity.sim.engine'):
                bad.append(f'{path.relative_to(ROOT)}:{line}: {mod} imports {target}')
    assert not bad, '\n'.join(bad)


@pytest.mark.slow
def test_no_import_cycles():
    known = modules()
    graph = {m: set() for m in known}
    for mod, path in known.items():
        for name, _, _ in imports(path, mod):
            target = own(name, known)
            # a package's __init__ is imported with any of its modules: not an edge of a cycle
            if target and target != mod and not mod.startswith(target + '.') \
                    and not target.startswith(mod + '.'):
                graph[mod].add(target)
    seen, stack, cycles = set(), [], []

    def dfs(m):
        seen.add(m)
        stack.append(m)
        for t in sorted(graph[m]):
            if t in stack:
                cycles.append(stack[stack.index(t):] + [t])
            elif t not in seen:
                dfs(t)
        stack.pop()
    for m in sorted(graph):
        if m not in seen:
            dfs(m)
    assert not cycles, '\n'.join(' -> '.join(c) for c in cycles)


@pytest.mark.slow
def test_rclpy_only_in_the_node_and_launch_layers():
    known = modules()
    bad = []
    for mod, path in known.items():
        if any(mod == e or mod.startswith(e + '.') for e in ROS_LAYERS):
            continue
        for name, line, _ in imports(path, mod):
            if name.split('.')[0] in ROS_MODULES:
                bad.append(f'{path.relative_to(ROOT)}:{line}: {mod} imports {name}')
    assert not bad, '\n'.join(bad)


BLOCKER = r'''
import importlib, sys
class NoRos:
    def find_spec(self, name, path=None, target=None):
        if name.split('.')[0] in %r:
            raise ImportError(f'{name} is made unimportable by test_layers')
        return None
sys.meta_path.insert(0, NoRos())
for m in %r:
    importlib.import_module(m)
print('imported', len(%r))
'''


@pytest.mark.slow
def test_every_layer_below_the_nodes_imports_without_rclpy():
    known = modules()
    below = [m for m in known
             if not any(m == e or m.startswith(e + '.') for e in ROS_LAYERS)
             and layer_of(m) < layer_of('virtual_cavity.ros')]
    assert 'virtual_cavity.model.plant' in below and 'virtual_cavity.sim.engine' in below
    code = BLOCKER % (ROS_MODULES, below, below)
    r = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True, timeout=120,
                       cwd=ROOT)
    assert r.returncode == 0, r.stderr[-3000:]
    assert f'imported {len(below)}' in r.stdout


@pytest.mark.parametrize('mod', ['virtual_cavity.model.plant', 'virtual_cavity.sim.engine',
                                 'virtual_cavity.analysis.metrics'])
def test_the_layer_map_knows_the_main_modules(mod):
    assert mod in modules()
