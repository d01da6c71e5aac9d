"""The parameter table of docs/configuration.md (moved from the README) gives the defaults the
configuration really has."""
import math
import re
from pathlib import Path

import pytest

from virtual_cavity.sim.config import load_scenario

ROOT = Path(__file__).resolve().parent.parent
SECTIONS = {'/**': 'plant', 'llrf_node': 'llrf', 'tuner_node': 'tuner'}


def table_rows():
    text = (ROOT / 'docs' / 'configuration.md').read_text()
    block = text[text.index('## Parameters'):]
    end = block.find('\n## ', 5)
    block = block if end < 0 else block[:end]
    rows = []
    for line in block.splitlines():
        cells = [c.strip() for c in line.strip().strip('|').split('|')]
        if len(cells) == 3 and cells[0].startswith('`') and cells[0] != 'section.key':
            rows.append(cells)
    return rows


def lookup(sc, dotted: str):
    section, _, rest = dotted.partition('.') if not dotted.startswith('/**') else ('/**', '', dotted[4:])
    obj = getattr(sc, SECTIONS[section])
    if section == '/**' and rest.startswith('run.'):
        obj, rest = sc.run, rest[len('run.'):]
    for part in rest.split('.'):
        obj = getattr(obj, part)
    return obj


def expand(keys_cell: str):
    keys = re.findall(r'`([^`]+)`', keys_cell)
    first = keys[0]
    prefix = first.rsplit('.', 1)[0]
    out = [first]
    for k in keys[1:]:
        out.append(k if not k.startswith('.') else prefix + k)
    return out


def check(sc, key: str, shown: str):
    if key.endswith('.*'):
        base = lookup(sc, key[:-2])
        if shown == 'off':     # an ideal amplifier, no beam
            off = {'amplifier': ('bandwidth_hz', 'saturation', 'latency_samples'),
                   'beam': ('current_a',)}[key[:-2].rsplit('.', 1)[1]]
            assert all(getattr(base, f) == 0 for f in off), (key, base)
            return
        m = re.fullmatch(r'(\d+) modes', shown)
        assert m, (key, shown)
        assert len(base.omega_n_rad_s) == int(m.group(1))
        return
    if '/.' in key:                                        # .v_min/.v_max shown as +-X
        a, b = key.split('/.')
        m = re.fullmatch(r'\+-([\d.e+-]+)', shown)
        assert m, (key, shown)
        x = float(m.group(1))
        assert lookup(sc, a) == -x and lookup(sc, a.rsplit('.', 1)[0] + '.' + b) == x
        return
    value = lookup(sc, key)
    m = re.fullmatch(r'diag\(([\d.e+-]+)\)', shown)
    if m:
        d = float(m.group(1))
        assert value[1] == value[2] == 0 and round(value[0]) == round(value[3]) == d, (key, value)
        return
    shown = re.sub(r'\s*\(.*\)$', '', shown)             # "0 (= from plant)"
    if isinstance(value, str):
        assert value == shown, (key, value, shown)
    else:
        assert math.isclose(float(value), float(shown), rel_tol=5e-3), (key, value, shown)


@pytest.mark.parametrize('keys_cell,defaults', [(r[0], r[1]) for r in table_rows()])
def test_the_documented_default_matches_the_configuration(keys_cell, defaults):
    sc = load_scenario(None)
    keys = expand(keys_cell)
    shown = [d.strip() for d in defaults.split(',')]
    if len(shown) == 1 and len(keys) > 1:
        shown = shown * len(keys)
    assert len(shown) == len(keys), (keys, shown)
    for k, s in zip(keys, shown):
        check(sc, k, s)


def test_the_table_is_read():
    assert len(table_rows()) >= 15
