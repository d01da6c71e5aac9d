"""The hand-numbered parameter (prm) and state (st) layouts of the controllers' compiled
kernels (llrf_controller/kernels.py, tuner_controller/kernels.py) against their widths.

Each layout below is written from the kernels' own comments (the widths: "A_d (16, row-major)",
"(2)", ...); an alternative of a union (the PI's and the ADRC's fields share one range) starts
at the union's start.  Every offset must be where the fields before it end, the size must be
where the last one ends, and every constant of the section must be in the layout (a new field
must be added here with its width)."""
import ast
from pathlib import Path

import pytest

import llrf_controller.kernels as LK
import tuner_controller.kernels as TK

ROOT = Path(__file__).resolve().parents[1]

_QD_PRM = [(n, 1) for n in ('QD_ON', 'QD_FWD', 'QD_2WEXT', 'QD_W_NOM', 'QD_TRIP', 'QD_ALPHA',
                            'QD_VMIN2', 'QD_INV_TS', 'QD_AMP_ALPHA', 'QD_AMP_SAT', 'QD_AMP_RAPP',
                            'QD_AMP_LAT', 'QD_BEAM_RE', 'QD_BEAM_IM', 'QD_BEAM_ON',
                            'QD_BEAM_OFF')]
_QD_ST = [(n, 1) for n in ('QD_PREV_RE', 'QD_PREV_IM', 'QD_APP_RE', 'QD_APP_IM', 'QD_Y_RE',
                           'QD_Y_IM', 'QD_EST', 'QD_RAW', 'QD_STARTED', 'QD_TRIPPED', 'QD_TRIP_T',
                           'QD_HEAD', 'QD_PREV_T')]
LAYOUTS = {
    ('llrf_controller/kernels.py', 'prm'): (LK, 'PRM_SIZE', [
        ('SP_RI', 1), ('SP_RQ', 1), ('SP_RAMP', 1), ('SP_COS', 1), ('LIMIT', 1),
        ('|', [[('PI_KP', 1), ('PI_KITS', 1)],
               [('AD', 16), ('BD', 16), ('KB', 4), ('INV_B0', 1)]]),
        *_QD_PRM]),
    ('llrf_controller/kernels.py', 'st'): (LK, 'ST_SIZE', [
        ('|', [[('PI_XI', 1), ('PI_XQ', 1)], [('X_HAT', 4), ('U_PREV', 2)]]),
        *_QD_ST]),
    ('tuner_controller/kernels.py', 'prm'): (TK, 'PRM_SIZE', [
        ('FB', 1), ('FF', 1), ('V_MIN', 1), ('V_MAX', 1), ('ENABLE_S', 1), ('PI_KP', 1),
        ('PI_KITS', 1), ('AD', 4), ('BD', 4), ('K_DET', 1), ('K_F', 1), ('W0', 1), ('MU', 1),
        ('CP', 1), ('SP', 1), ('LIM', 1), ('DLY', 1), ('EA', 2), ('MA', 1), ('MB', 1),
        ('MGA', 1), ('MGB', 1), ('KR', 4), ('KK', 2), ('KO', 2), ('HIST', 1)]),
    ('tuner_controller/kernels.py', 'st'): (TK, 'ST_SIZE', [
        ('PI_X', 1), ('PI_E', 1), ('X_HAT', 2), ('V_PREV', 1), ('A1', 1), ('A2', 1),
        ('POS', 1), ('M_U', 1), ('M_D', 1), ('KX', 2), ('BUF', TK.NBUF)]),
}
#: the llrf state ends with a FIFO of variable length (QD_AMP_LAT pairs) after ST_SIZE
TAIL = {('llrf_controller/kernels.py', 'st'): ['QD_FIFO']}


def _place(spec, start):
    """{name: (offset, width)} of ``spec`` from ``start`` and its end offset."""
    out, pos = {}, start
    for name, width in spec:
        if name == '|':
            ends = []
            for alt in width:
                placed, end = _place(alt, pos)
                out.update(placed)
                ends.append(end)
            pos = max(ends)
        else:
            out[name] = (pos, width)
            pos += width
    return out, pos


def _section_constants(path: str, section: str) -> list[str]:
    """The integer constants between the '# ---- <kind> (prm|st)' header and the size."""
    tree = ast.parse((ROOT / path).read_text())
    src = (ROOT / path).read_text().splitlines()
    header = next(i for i, line in enumerate(src, 1) if line.startswith('# ----')
                  and f'({section})' in line)
    names = []
    for node in tree.body:
        if isinstance(node, ast.Assign) and node.lineno > header and isinstance(
                node.targets[0], ast.Name):
            name = node.targets[0].id
            if name.endswith('_SIZE'):
                break
            names.append(name)
    return names


@pytest.mark.parametrize('key', list(LAYOUTS), ids=lambda k: f'{k[0]}:{k[1]}')
def test_layout_is_contiguous_and_complete(key):
    mod, size_name, spec = LAYOUTS[key]
    placed, end = _place(spec, 0)
    for name, (offset, width) in placed.items():
        assert getattr(mod, name) == offset, (
            f'{key[0]}: {name} = {getattr(mod, name)}, but the fields before it end at {offset}')
    assert getattr(mod, size_name) == end, f'{key[0]}: {size_name} must be {end}'
    declared = _section_constants(*key)
    assert set(declared) == set(placed) | set(TAIL.get(key, [])), (
        f'{key[0]} ({key[1]}): constants not in this layout (add them with their widths): '
        f'{sorted(set(declared) - set(placed))}')
    for name in TAIL.get(key, []):
        assert getattr(mod, name) == end


def test_every_module_with_kernels_keys_the_cache():
    """virtual_cavity.jit keys the kernels' disk cache on the sources of KERNEL_MODULES: every
    module with an ``@kernel`` function must be there (a kernel inlined into another module's
    would otherwise keep running its old compiled code after its source changed)."""
    from virtual_cavity import jit

    with_kernels = set()
    for pkg in ('virtual_cavity', 'llrf_controller', 'tuner_controller'):
        for path in (ROOT / pkg).rglob('*.py'):
            text = path.read_text()
            if '@kernel' not in text:
                continue
            tree = ast.parse(text)
            if any(isinstance(n, ast.FunctionDef) and any(getattr(d, 'id', '') == 'kernel'
                                                          for d in n.decorator_list)
                   for n in ast.walk(tree)):
                with_kernels.add(str(path.relative_to(ROOT)))
    missing = sorted(with_kernels - set(jit.KERNEL_MODULES))
    assert not missing, f'modules with @kernel not in virtual_cavity/jit.py KERNEL_MODULES: {missing}'
