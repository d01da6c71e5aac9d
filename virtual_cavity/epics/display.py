"""The Phoebus display of the cavity (``cavity.bob`` next to this module, shipped to
``share/virtual_cavity/epics/``), generated from the PV table so that it shows every PV of it:
the read-backs (text updates with their alarm borders), the writable PVs (text entries, each with
its ``:MSG``), the waveforms against their time axis (X/Y plots).  Its macro ``P`` is the prefix
(default ``VCAV:``).

A cryomodule's overview (``cryomodule.bob``, 8 cavities; macro ``P`` the module's prefix,
default ``VCAV:CM1:``): the module's PVs and a row per cavity, whose button opens that cavity's
``cavity.bob`` with ``P`` = the cavity's prefix (:mod:`virtual_cavity.epics.cryomodule_pvs`).

``python -m virtual_cavity.epics.display --write`` rewrites both files (``--cryomodule N``
prints the overview of N cavities); test/test_epics_table.py checks that the shipped files are
the generated ones.
"""
from __future__ import annotations

import argparse
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

from virtual_cavity.epics import cryomodule_pvs as CPV
from virtual_cavity.epics import pvs as P

#: the shipped display
BOB = Path(__file__).with_name('cavity.bob')
#: the prefix macro's default
DEFAULT_PREFIX = 'VCAV:'
ROW, LABEL_W, VALUE_W = 26, 190, 150
#: trace colours (red, green, blue) of the plots
BLUE = ('0', '0', '255')


def _sub(parent, tag: str, text=None, **attrs):
    e = ET.SubElement(parent, tag, attrs)
    if text is not None:
        e.text = str(text)
    return e


def _widget(parent, kind: str, version: str, name: str, x: int, y: int, w: int, h: int,
            **props):
    """A widget of ``kind`` at (x, y), w x h px, with the properties ``props`` (text)."""
    e = _sub(parent, 'widget', type=kind, version=version)
    _sub(e, 'name', name)
    for k, v in (('x', x), ('y', y), ('width', w), ('height', h)):
        _sub(e, k, v)
    for k, v in props.items():
        _sub(e, k, v)
    return e


def _readbacks(root, x: int, y: int) -> int:
    """Label and text update of every scalar read-back; returns the y below them."""
    _widget(root, 'label', '2.0.0', 'read-backs', x, y, LABEL_W + VALUE_W, ROW,
            text='Read-backs')
    for p in P.READBACKS:
        y += ROW
        _widget(root, 'label', '2.0.0', f'label {p.name}', x, y, LABEL_W, ROW - 2,
                text=p.name, tooltip=p.text)
        w = VALUE_W * (3 if p.record == 'longStringIn' else 1)
        _widget(root, 'textupdate', '2.0.0', p.name, x + LABEL_W, y, w, ROW - 2,
                pv_name=f'$(P){p.name}', border_alarm_sensitive='true')
    return y + ROW


def _settings(root, x: int, y: int) -> int:
    """Label, text entry and message of every writable PV; returns the y below them."""
    _widget(root, 'label', '2.0.0', 'settings', x, y, LABEL_W + VALUE_W, ROW,
            text='Settings (writes: parameter sets of the controller nodes)')
    for s in P.SETTINGS:
        y += ROW
        lo, hi = s.limits()
        _widget(root, 'label', '2.0.0', f'label {s.name}', x, y, LABEL_W, ROW - 2,
                text=s.name, tooltip=f'{s.text} [{s.unit}], {lo:g} .. {hi:g}')
        _widget(root, 'textentry', '3.0.0', s.name, x + LABEL_W, y, VALUE_W, ROW - 2,
                pv_name=f'$(P){s.name}', border_alarm_sensitive='true')
        _widget(root, 'textupdate', '2.0.0', s.name + P.MSG, x + LABEL_W + VALUE_W + 6, y,
                3 * VALUE_W, ROW - 2, pv_name=f'$(P){s.name}{P.MSG}')
    return y + ROW


def _plot(root, w: P.ReadPv, axis: P.ReadPv, x: int, y: int) -> None:
    """An X/Y plot of the waveform ``w`` against the time axis ``axis``."""
    e = _widget(root, 'xyplot', '3.0.0', w.name, x, y, 420, 240, title=w.text)
    xa = _sub(e, 'x_axis')
    _sub(xa, 'title', f'{axis.name} [{axis.unit}]')
    _sub(xa, 'autoscale', 'true')
    ya = _sub(_sub(e, 'y_axes'), 'y_axis')
    _sub(ya, 'title', f'[{w.unit}]')
    _sub(ya, 'autoscale', 'true')
    tr = _sub(_sub(e, 'traces'), 'trace')
    for k, v in (('name', w.name), ('x_pv', f'$(P){axis.name}'), ('y_pv', f'$(P){w.name}'),
                 ('axis', 0), ('trace_type', 1), ('line_width', 1), ('point_type', 0)):
        _sub(tr, k, v)
    red, green, blue = BLUE
    _sub(_sub(tr, 'color'), 'color', red=red, green=green, blue=blue)


def display() -> ET.ElementTree:
    """The display (an XML tree)."""
    root = ET.Element('display', version='2.0.0')
    _sub(root, 'name', 'Virtual cavity')
    _sub(_sub(root, 'macros'), 'P', DEFAULT_PREFIX)
    _sub(root, 'width', 1700)
    _sub(root, 'height', 1000)
    _widget(root, 'label', '2.0.0', 'title', 10, 6, 900, 30,
            text='Virtual 9-cell TESLA cavity: $(P)')
    y = _readbacks(root, 10, 44)
    _settings(root, 10, y + 10)
    waves = [w for w in P.WAVEFORMS if w.name != 'RUN:TIME:WF']
    axis = next(w for w in P.WAVEFORMS if w.name == 'RUN:TIME:WF')
    for i, w in enumerate(waves):
        _plot(root, w, axis, 830 + 430 * (i % 2), 44 + 250 * (i // 2))
    ET.indent(root)
    return ET.ElementTree(root)


def text(tree: ET.ElementTree | None = None) -> str:
    """The display ``tree`` (default the cavity's) as the file holds it."""
    tree = display() if tree is None else tree
    return ('<?xml version="1.0" encoding="UTF-8"?>\n'
            + ET.tostring(tree.getroot(), encoding='unicode') + '\n')


# --- a cryomodule's overview -------------------------------------------------------------

#: the shipped overview of a cryomodule (8 cavities: the default n_cavities)
MODULE_BOB = Path(__file__).with_name('cryomodule.bob')
#: the cavities of the shipped overview
MODULE_CAVITIES = 8
#: the columns of a cavity's row: read-backs of the cavity table (then its amplitude set point)
ROW_PVS = ('CAV:AMPL', 'CAV:AMPL:ERR', 'CAV:PHASE', 'CAV:PHASE:ERR', 'CAV:DETUNING',
           'TUNE:PIEZO', 'CAV:QUENCH')
COL_W = 110


def _module_pvs(root, x: int, y: int) -> int:
    """The module's read-backs and the vector sum's set points (empty in per_cavity)."""
    reads, settings = CPV.module_pvs('vector_sum')
    for p in reads:
        _widget(root, 'label', '2.0.0', f'label {p.name}', x, y, LABEL_W, ROW - 2,
                text=p.name, tooltip=p.text)
        w = VALUE_W * (3 if p.record == 'longStringIn' else 1)
        _widget(root, 'textupdate', '2.0.0', p.name, x + LABEL_W, y, w, ROW - 2,
                pv_name=f'$(P){p.name}', border_alarm_sensitive='true')
        y += ROW
    for s in settings[:2]:          # the set points (the gains: in the cavity display's way)
        _widget(root, 'label', '2.0.0', f'label {s.name}', x, y, LABEL_W, ROW - 2,
                text=s.name, tooltip=f'{s.text} [{s.unit}]')
        _widget(root, 'textentry', '3.0.0', s.name, x + LABEL_W, y, VALUE_W, ROW - 2,
                pv_name=f'$(P){s.name}', border_alarm_sensitive='true')
        _widget(root, 'textupdate', '2.0.0', s.name + P.MSG, x + LABEL_W + VALUE_W + 6, y,
                3 * VALUE_W, ROW - 2, pv_name=f'$(P){s.name}{P.MSG}')
        y += ROW
    return y + ROW


def _cavity_row(root, i: int, x: int, y: int) -> None:
    """Cavity i's row: a button opening its cavity display (``cavity.bob``, P = its prefix),
    its read-backs, its amplitude set point."""
    pre = '$(P)' + CPV.CAVITY_PREFIX.format(i=i)
    e = _widget(root, 'action_button', '3.0.0', f'open cavity {i}', x, y, 90, ROW - 2,
                text=f'cavity {i}', tooltip=f'the display of {pre}')
    a = _sub(_sub(e, 'actions'), 'action', type='open_display')
    _sub(a, 'file', BOB.name)
    _sub(_sub(a, 'macros'), 'P', pre)
    _sub(a, 'target', 'tab')
    _sub(a, 'description', f'cavity {i}')
    for j, name in enumerate(ROW_PVS):
        _widget(root, 'textupdate', '2.0.0', f'{name} {i}', x + 100 + j * COL_W, y, COL_W - 4,
                ROW - 2, pv_name=pre + name, border_alarm_sensitive='true')
    _widget(root, 'textentry', '3.0.0', f'LLRF:AMPL_SP {i}', x + 100 + len(ROW_PVS) * COL_W, y,
            COL_W - 4, ROW - 2, pv_name=pre + 'LLRF:AMPL_SP', border_alarm_sensitive='true')


def module_display(n: int = MODULE_CAVITIES) -> ET.ElementTree:
    """The overview of a cryomodule of ``n`` cavities (an XML tree): the module's PVs, a row
    per cavity (each opening that cavity's display)."""
    root = ET.Element('display', version='2.0.0')
    _sub(root, 'name', 'Virtual cryomodule')
    _sub(_sub(root, 'macros'), 'P', 'VCAV:CM1:')
    _sub(root, 'width', 1300)
    _sub(root, 'height', 400 + ROW * n)
    _widget(root, 'label', '2.0.0', 'title', 10, 6, 900, 30,
            text=f'Virtual cryomodule of {n} cavities: $(P)')
    y = _module_pvs(root, 10, 44)
    for j, name in enumerate(ROW_PVS + ('LLRF:AMPL_SP',)):
        _widget(root, 'label', '2.0.0', f'column {name}', 110 + j * COL_W, y, COL_W - 4, ROW - 2,
                text=name)
    for i in range(n):
        _cavity_row(root, i, 10, y + ROW * (i + 1))
    ET.indent(root)
    return ET.ElementTree(root)


def main(argv=None) -> int:
    """``python -m virtual_cavity.epics.display [--write]``: print the display, or rewrite
    :data:`BOB`."""
    ap = argparse.ArgumentParser(prog='python -m virtual_cavity.epics.display',
                                 description='The Phoebus display of the cavity (.bob).')
    ap.add_argument('--write', action='store_true',
                    help=f'rewrite {BOB} and {MODULE_BOB}')
    ap.add_argument('--cryomodule', type=int, default=None, metavar='N',
                    help='print the overview of a cryomodule of N cavities instead')
    args = ap.parse_args(argv)
    if args.cryomodule is not None:
        sys.stdout.write(text(module_display(args.cryomodule)))
        return 0
    if not args.write:
        sys.stdout.write(text())
        return 0
    for path, content in ((BOB, text()), (MODULE_BOB, text(module_display()))):
        changed = not path.is_file() or path.read_text() != content
        path.write_text(content)
        print(f'{path}: {"rewritten" if changed else "unchanged"}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
