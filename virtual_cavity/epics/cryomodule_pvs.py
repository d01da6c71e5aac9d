"""The PV names of a cryomodule served by one epics_node (docs/epics.md "A cryomodule"), as
data and pure functions: the prefix rule, the module-level PVs, the vector sum from the
cavities' live views, the module's run status.

Naming (``--epics VCAV:CM1:``): cavity i's PVs are the single cavity's table
(:mod:`virtual_cavity.epics.pvs`) under ``VCAV:CM1:CAV<i>:`` (``VCAV:CM1:CAV3:CAV:AMPL``), i the
0-based index of its namespace ``/cm1/cav<i>``, of its row in ``series.npz`` and of its entry in
``metrics.json``; the module's own PVs are under the prefix itself (``VCAV:CM1:RUN:STATUS``,
``VCAV:CM1:VSUM:AMPL``).  In the vector_sum topology a cavity has no RF controller of its own:
its ``LLRF:*`` set points are not served (the vector sum's are ``VSUM:AMPL_SP``, ...), its
``LLRF:EVENT`` is the vector-sum controller's, and its amplitude and phase errors are against
the field the vector-sum loop means it to have (the vector sum's set point, the cavity's
calibration phase).

Nothing here imports EPICS or ROS 2; the table of docs/epics.md is :func:`markdown` (``python
-m virtual_cavity.epics.cryomodule_pvs --write``; test/test_epics_table.py checks the copy).
"""
from __future__ import annotations

import cmath
import dataclasses
import math
import re
import sys

from virtual_cavity import docblock
from virtual_cavity.epics import pvs as P
from virtual_cavity.lockstep import topics as T

#: cavity i's prefix after the module's (``CAV3:``); i is the 0-based index of ``/cm1/cav<i>``
CAVITY_PREFIX = 'CAV{i}:'

#: the characters of an EPICS record name (Application Developer's Guide, "Record Names"):
#: letters, digits and ``_ - + : [ ] < > ;``; the ``.`` separates a field name (``CAV:AMPL.SEVR``)
PREFIX_CHARS = re.compile(r'[A-Za-z0-9_\-+:\[\]<>;]*')
#: the longest record name EPICS base takes (PVNAME_SZ of dbDefs.h, without the nil) [characters]
PVNAME_MAX = 60

#: the module's read-backs (every topology)
MODULE_READBACKS = (
    P.ReadPv('N_CAVITIES', 'longin', '-', 'number of cavities of the module',
             'cryomodule.n_cavities', 0),
    P.ReadPv('TOPOLOGY', 'longStringIn', '-', 'per_cavity (an RF loop per cavity) or vector_sum '
             '(one RF loop on the vector sum)', 'cryomodule.topology', 0),
    P.ReadPv('RUN:STATUS', 'longStringIn', '-', "the module's run status: waiting, running, "
             'finished <status>[: cavity <i>: <reason>]', "every cavity's /cavity/status", 0),
    P.ReadPv('RUN:TIME', 'ai', 's', 'simulated time of the newest sample every cavity has sent',
             "every cavity's /cavity/monitor", 5),
)
#: the vector_sum topology's read-backs (VS = sum_i c_i x measured probe_i, the controller's input)
VECTOR_SUM_READBACKS = (
    P.ReadPv('VSUM:AMPL', 'ai', 'MV', 'vector-sum amplitude (measured probes)',
             "every cavity's probe, the calibration c_i", 4),
    P.ReadPv('VSUM:AMPL:ERR', 'ai', '%', 'vector-sum amplitude error against VSUM:AMPL_SP',
             'VSUM:AMPL, VSUM:AMPL_SP', 5, 'ampl_err'),
    P.ReadPv('VSUM:PHASE', 'ai', 'deg', 'vector-sum phase (measured probes)',
             "every cavity's probe, the calibration c_i", 4),
    P.ReadPv('VSUM:PHASE:ERR', 'ai', 'deg', 'vector-sum phase error against VSUM:PHASE_SP',
             'VSUM:PHASE, VSUM:PHASE_SP', 4, 'phase_err'),
    P.ReadPv('VSUM:EVENT', 'longStringIn', '-', "the vector-sum controller's last event",
             '/cm1/vector_sum/llrf/events', 0),
)


def _vector_sum_setting(s: P.WritePv) -> P.WritePv:
    return dataclasses.replace(s, name='VSUM:' + s.name.split(':', 1)[1],
                               text='vector sum: ' + s.text)


#: the vector_sum topology's writable PVs: the RF controller's (``LLRF:AMPL_SP`` ->
#: ``VSUM:AMPL_SP``), set on the vector-sum llrf_node
VECTOR_SUM_SETTINGS = tuple(_vector_sum_setting(s) for s in P.SETTINGS if s.role == 'llrf')


def cavity_prefix(prefix: str, i: int) -> str:
    """The prefix of cavity ``i``'s PVs under the module's ``prefix`` (``VCAV:CM1:CAV3:``)."""
    return prefix + CAVITY_PREFIX.format(i=int(i))


def cavity_settings(topology: str) -> tuple[P.WritePv, ...]:
    """A cavity's writable PVs: the single cavity's, without the RF controller's in the
    vector_sum topology (the cavity has none of its own)."""
    if topology == 'vector_sum':
        return tuple(s for s in P.SETTINGS if s.role != 'llrf')
    return P.SETTINGS


def module_pvs(topology: str) -> tuple[tuple[P.ReadPv, ...], tuple[P.WritePv, ...]]:
    """(the module's read-backs, its writable PVs) of ``topology``."""
    if topology == 'vector_sum':
        return MODULE_READBACKS + VECTOR_SUM_READBACKS, VECTOR_SUM_SETTINGS
    return MODULE_READBACKS, ()


def names(prefix: str, n_cavities: int | None = None, topology: str = 'per_cavity') -> list[str]:
    """Every record name served: a single cavity's (``n_cavities`` None) or a module's."""
    def table(pre, reads, settings):
        return ([pre + p.name for p in reads] + [pre + s.name for s in settings]
                + [pre + s.name + P.MSG for s in settings])
    cav = P.READBACKS + P.WAVEFORMS
    if n_cavities is None:
        return table(prefix, cav, P.SETTINGS)
    out = table(prefix, *module_pvs(topology))
    for i in range(n_cavities):
        out += table(cavity_prefix(prefix, i), cav, cavity_settings(topology))
    return out


def prefix_problem(prefix: str, n_cavities: int | None = None,
                   topology: str = 'per_cavity') -> str:
    """Why ``prefix`` is not a valid PV prefix of this run ('' when it is): a character that
    is not one of a record name's, or a record name longer than :data:`PVNAME_MAX`."""
    if not PREFIX_CHARS.fullmatch(prefix):
        bad = sorted({c for c in prefix if not PREFIX_CHARS.fullmatch(c)})
        return (f'{prefix!r} is not a PV prefix: {" ".join(repr(c) for c in bad)} cannot be in '
                'an EPICS record name (letters, digits and _ - + : [ ] < > ; only)')
    longest = max(names(prefix, n_cavities, topology), key=len)
    if len(longest) > PVNAME_MAX:
        return (f'{prefix!r} is too long a PV prefix: {longest} has {len(longest)} characters, '
                f'EPICS takes at most {PVNAME_MAX}')
    return ''


def vector_sum(rows, cal) -> complex:
    """VS = sum_i cal[i] x measured probe of ``rows[i]`` (cavity i's ``/cavity/monitor`` row of
    one step), added from 0j in cavity order as the vector-sum loop adds it [V]."""
    f = P.FIELD
    vs = 0j
    for row, c in zip(rows, cal):
        vs += complex(c) * complex(row[f['probe_i_v']], row[f['probe_q_v']])
    return vs


def vector_sum_readings(vs: complex, setpoint_mv: float, setpoint_deg: float) -> dict:
    """The VSUM read-backs of the vector sum ``vs`` [V] against its set point."""
    ampl, phase = abs(vs) * 1e-6, math.degrees(cmath.phase(vs))
    return {'VSUM:AMPL': ampl,
            'VSUM:AMPL:ERR': (ampl - setpoint_mv) / setpoint_mv * 100.0 if setpoint_mv else 0.0,
            'VSUM:PHASE': phase,
            'VSUM:PHASE:ERR': (phase - setpoint_deg + 180.0) % 360.0 - 180.0}


def meant_phase_deg(cal, setpoint_deg: float, base_setpoint_deg: float) -> list[float]:
    """The phase each cavity's field is meant to have under the vector-sum loop [deg]: its
    calibration phase (-arg c_i: the set point phase plus its split phase) moved by the vector
    sum's set point's change from the file's (``setpoint_deg`` - ``base_setpoint_deg``)."""
    return [-math.degrees(cmath.phase(c)) + setpoint_deg - base_setpoint_deg for c in cal]


def module_status(statuses) -> str:
    """The module's run status from its cavities' ``/cavity/status`` texts (cavity order):
    'finished <status>[: cavity <i>: <reason>]' once every cavity has finished (the first
    cavity that did not complete and was not merely interrupted by another's end, else the
    first interrupted one), 'running' once one runs, else 'waiting'."""
    statuses = list(statuses)
    if statuses and all(s.startswith(T.STATUS_FINISHED_PREFIX) for s in statuses):
        parsed = [T.parse_finished(s) for s in statuses]
        for skip in (('completed', 'interrupted'), ('completed',)):
            for i, (st, why) in enumerate(parsed):
                if st not in skip:
                    return T.finished_text(st, f'cavity {i}' + (f': {why}' if why else ''))
        return T.finished_text('completed')
    if any(s == T.STATUS_RUNNING or s.startswith(T.STATUS_FINISHED_PREFIX) for s in statuses):
        return T.STATUS_RUNNING
    return T.STATUS_WAITING


# --- the documentation's table -----------------------------------------------------------

BEGIN = '<!-- module PV table: generated from virtual_cavity/epics/cryomodule_pvs.py; do not edit -->'
END = '<!-- end of the module PV table -->'
#: the files holding a copy of the table (relative to the repository root)
COPIES = ('docs/epics.md',)


def markdown() -> str:
    """The module's PV table (markdown): the module's PVs, then what changes for a cavity."""
    lines = ['| PV (after the prefix) | record | unit | what | from | topology |',
             '|---|---|---|---|---|---|']
    for p in MODULE_READBACKS:
        lines.append(f'| `{p.name}` | {p.record} | {p.unit} | {p.text} | {p.source} | both |')
    for p in VECTOR_SUM_READBACKS:
        lines.append(f'| `{p.name}` | {p.record} | {p.unit} | {p.text} | {p.source} | '
                     'vector_sum |')
    for s in VECTOR_SUM_SETTINGS:
        lo, hi = s.limits()
        lines.append(f'| `{s.name}` (and `{s.name}{P.MSG}`) | ao (writable) | {s.unit} | '
                     f'{s.text}, refused outside {lo:g} .. {hi:g} | sets `llrf_node` `{s.param}` '
                     'in /cm1/vector_sum | vector_sum |')
    cav = CAVITY_PREFIX.format(i='<i>')
    every = ', '.join(f'`{s.name}`' for s in P.SETTINGS if s.role == 'llrf')
    lines.append(f'| `{cav}` + every PV of the cavity table | | | cavity i (its namespace '
                 '/cm1/cav<i>), its set points on its own controllers | /cm1/cav<i>/... | both |')
    lines.append(f'| `{cav}` + {every} | | | not served: no RF controller of its own (the '
                 'VSUM ones) | | vector_sum |')
    return '\n'.join(lines)


def main(argv=None) -> int:
    """``python -m virtual_cavity.epics.cryomodule_pvs [--write [FILE ...]]``: print the
    module's PV table, or rewrite it in its copies (default :data:`COPIES`)."""
    return docblock.table_command(argv, 'python -m virtual_cavity.epics.cryomodule_pvs',
                                  "The PV table of a cryomodule's module PVs.",
                                  docblock.wrap(BEGIN, markdown(), END), COPIES, 'module PV table')


if __name__ == '__main__':
    sys.exit(main())
