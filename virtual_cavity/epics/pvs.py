"""The PV table of the epics_node, as data: every PV's name (after the prefix), record type, unit,
meaning, where its value comes from, its alarm limits and, for a writable PV, the ROS 2
parameter it sets with the range that parameter declares.

Nothing here imports EPICS or ROS 2: :mod:`virtual_cavity.epics.ioc` makes the records from
these tables, ``virtual_cavity.ros.epics_node`` feeds them, and the table of docs/epics.md is
:func:`markdown` (``python -m virtual_cavity.epics.pvs --write``; test/test_epics_table.py checks
that the copy is the generated one).

The read-backs come from the thinned live view ``/cavity/monitor`` (one message every
``monitor_every`` steps, :data:`virtual_cavity.lockstep.topics.MONITOR_FIELDS`), converted by
:func:`readings` into engineering units (MV, deg, Hz, kW, V, s).  The amplitude and the phase
are the measured probe's (what the LLRF's front end gives, as a real system's read-back), the
powers the measured forward and reflected waves' with the forward-power factor of the plant
(:func:`virtual_cavity.analysis.metrics.forward_w_per_v2`, the factor of the run's metrics).
"""
from __future__ import annotations

import cmath
import math
import sys
from dataclasses import dataclass

import numpy as np

from virtual_cavity import docblock
from virtual_cavity.analysis.metrics import forward_w_per_v2
from virtual_cavity.lockstep import topics as T
from virtual_cavity.model.cavity import constants
from virtual_cavity.sim import param_info as PI
from virtual_cavity.sim.config import load_scenario

#: the window of the waveforms [s of simulated time]
WAVEFORM_S = 0.1
#: the longest waveform [points] (a monitor_every of 1 would give 10 000 points in 0.1 s)
WAVEFORM_MAX = 10_000
#: the length of the long-string records [characters] (statuses exceed 40)
LONG_STRING = 512


@dataclass(frozen=True)
class ReadPv:
    """A read-back PV: ``name`` after the prefix, ``record`` (``ai``, ``bi``, ``longStringIn``,
    ``waveform``), ``unit``, ``text``, ``source`` (what feeds it), ``prec`` (digits shown) and
    ``alarm`` (the name of its alarm limits in :func:`alarm_limits`, '' = none)."""
    name: str
    record: str
    unit: str
    text: str
    source: str
    prec: int = 4
    alarm: str = ''


@dataclass(frozen=True)
class WritePv:
    """A writable PV (an ``ao`` record, with the long string ``name:MSG`` beside it): it sets
    the ROS 2 parameter ``param`` of the node of ``role`` ('llrf' or 'tuner'), ``si`` SI units
    of the parameter per PV unit (MV: 1e6 V; a multiplication one way and a division the
    other, so that 8.5 MV is 8.5e6 V and back exactly); ``diagonal``: the parameter is a 2 x 2
    matrix, row-major, and the PV sets both diagonal entries (off-diagonal 0).  The LLRF's
    gains are in drive units (line-side current, A) per V: unit ``A/V``."""
    name: str
    unit: str
    text: str
    role: str
    param: str
    si: float = 1.0
    prec: int = 4
    diagonal: bool = False

    def info(self) -> PI.ParamInfo:
        """The declaration of the parameter it sets (unit, range, liveness)."""
        section = 'llrf_node' if self.role == 'llrf' else 'tuner_node'
        return PI.info(section, self.param)

    def limits(self) -> tuple[float, float]:
        """The range of the PV [its unit]: the parameter's range, scaled."""
        i = self.info()
        return i.lo / self.si, i.hi / self.si

    def to_param(self, value: float):
        """The parameter value of the PV value ``value`` (SI; the matrix for ``diagonal``)."""
        v = float(value) * self.si
        return [v, 0.0, 0.0, v] if self.diagonal else v

    def from_param(self, value) -> float:
        """The PV value of the parameter value ``value``."""
        if self.diagonal:
            value = value[0]
        return float(value) / self.si


READBACKS = (
    ReadPv('CAV:AMPL', 'ai', 'MV', 'cavity field amplitude (measured probe)', 'probe', 4),
    ReadPv('CAV:AMPL:ERR', 'ai', '%', 'amplitude error against the set point LLRF:AMPL_SP',
           'probe, LLRF:AMPL_SP', 5, 'ampl_err'),
    ReadPv('CAV:PHASE', 'ai', 'deg', 'cavity field phase (measured probe)', 'probe', 4),
    ReadPv('CAV:PHASE:ERR', 'ai', 'deg', 'phase error against the set point LLRF:PHASE_SP',
           'probe, LLRF:PHASE_SP', 4, 'phase_err'),
    ReadPv('CAV:DETUNING', 'ai', 'Hz', "detuning, the LLRF's estimate (the tuner's input)",
           'detuning_estimate_hz', 3, 'detuning'),
    ReadPv('CAV:DETUNING:TRUE', 'ai', 'Hz', "detuning, the plant's truth", 'detuning_hz', 3,
           'detuning'),
    ReadPv('CAV:HALF_BW', 'ai', 'Hz', "half bandwidth, the LLRF's estimate (the plant's "
           'nominal one with an ideal chain)', 'half_bandwidth_estimate_hz', 3),
    ReadPv('CAV:FWD:POWER', 'ai', 'kW', 'forward power (measured)', 'forward', 3),
    ReadPv('CAV:REFL:POWER', 'ai', 'kW', 'reflected power (measured)', 'reflected', 3),
    ReadPv('TUNE:PIEZO', 'ai', 'V', 'piezo command in force', 'piezo_v', 3, 'piezo'),
    ReadPv('CAV:QUENCH', 'bi', '-', "quench detected (the LLRF's detector or the run's "
           'status)', '/llrf/events, /cavity/status', 0, 'quench'),
    ReadPv('RUN:TIME', 'ai', 's', 'simulated time of the newest sample', 'k', 5),
    ReadPv('RUN:STATUS', 'longStringIn', '-', 'the run status: waiting, running, finished '
           '<status>[: <reason>]', '/cavity/status', 0),
    ReadPv('LLRF:EVENT', 'longStringIn', '-', "the RF controller's last event (a quench, an "
           'applied parameter set)', '/llrf/events', 0),
    ReadPv('TUNE:EVENT', 'longStringIn', '-', "the tuner controller's last event",
           '/tuner/events', 0),
)

#: the waveforms of the last WAVEFORM_S: (name, unit, text, the scalar read-back they follow)
WAVEFORMS = (
    ReadPv('CAV:AMPL:WF', 'waveform', 'MV', 'amplitude, the last 0.1 s', 'CAV:AMPL', 4),
    ReadPv('CAV:PHASE:WF', 'waveform', 'deg', 'phase, the last 0.1 s', 'CAV:PHASE', 4),
    ReadPv('CAV:DETUNING:WF', 'waveform', 'Hz', "detuning (LLRF's estimate), the last 0.1 s",
           'CAV:DETUNING', 3),
    ReadPv('CAV:FWD:POWER:WF', 'waveform', 'kW', 'forward power, the last 0.1 s',
           'CAV:FWD:POWER', 3),
    ReadPv('RUN:TIME:WF', 'waveform', 's', 'the time axis of the waveforms (simulated time)',
           'RUN:TIME', 5),
)

SETTINGS = (
    WritePv('LLRF:AMPL_SP', 'MV', 'field set point (amplitude)', 'llrf', 'setpoint_v', 1e6, 4),
    WritePv('LLRF:PHASE_SP', 'deg', 'field set point (phase)', 'llrf', 'setpoint_phase_deg',
            1.0, 4),
    WritePv('LLRF:KP', 'A/V', 'RF PI proportional gain (Eq. 1)', 'llrf', 'kp', 1.0, 9),
    WritePv('LLRF:KI', 'A/(V s)', 'RF PI integral gain (Eq. 1)', 'llrf', 'ki', 1.0, 6),
    WritePv('LLRF:ADRC_KP', 'rad/s', 'RF ADRC gain, both diagonal entries of Kp (off-diagonal '
            '0)', 'llrf', 'adrc_kp_rad_s', 1.0, 2, diagonal=True),
    WritePv('TUNE:KP', 'V/Hz', 'tuner PI proportional gain', 'tuner', 'kp', 1.0, 4),
    WritePv('TUNE:KI', 'V/(Hz s)', 'tuner PI integral gain', 'tuner', 'ki', 1.0, 4),
    WritePv('TUNE:AFF_GAIN', '1', 'adaptation gain of the LMS feedforward', 'tuner',
            'aff_gain', 1.0, 4),
)

#: the longest unit (EGU) and description (DESC) of a record [characters]
EGU_MAX, DESC_MAX = 15, 40

#: the suffix of the message PV of a writable PV
MSG = ':MSG'


@dataclass(frozen=True)
class Limits:
    """Alarm limits [the PV's unit]: MINOR outside low .. high, MAJOR outside lolo .. hihi;
    ``why``: where they come from (the docs' table)."""
    lolo: float
    low: float
    high: float
    hihi: float
    why: str


def alarm_limits(sc) -> dict[str, Limits]:
    """The alarm limits of the scenario ``sc`` by the ``alarm`` name of the read-backs: the
    amplitude error (0.01 % = the 1e-4 of the settling rule, 1 %), the phase error (0.01 deg =
    the paper's ADRC figure, 1 deg), the detuning beyond the half bandwidth (MINOR at half of
    it), the piezo command on a rail (MAJOR at ``piezo.v_min``/``v_max``, MINOR at 90 %)."""
    half = nominal_half_bandwidth_hz(sc)
    v_lo, v_hi = sc.plant.piezo.v_min, sc.plant.piezo.v_max
    return {
        'ampl_err': Limits(-1.0, -0.01, 0.01, 1.0, 'MINOR beyond 0.01 % (1e-4), MAJOR beyond 1 %'),
        'phase_err': Limits(-1.0, -0.01, 0.01, 1.0, 'MINOR beyond 0.01 deg, MAJOR beyond 1 deg'),
        'detuning': Limits(-half, -half / 2, half / 2, half,
                           f'MAJOR beyond the half bandwidth ({half:.4g} Hz), MINOR beyond half '
                           'of it'),
        'piezo': Limits(v_lo, 0.9 * v_lo, 0.9 * v_hi, v_hi,
                        f'MAJOR on a rail ({v_lo:g} / {v_hi:g} V), MINOR beyond 90 % of it'),
        'quench': Limits(0, 0, 0, 1, 'MAJOR when 1'),
    }


def nominal_half_bandwidth_hz(sc) -> float:
    """The plant's half bandwidth f0 / (2 QL) [Hz]."""
    return constants(sc.plant.electrical).w_half_rad_s / (2 * math.pi)


@dataclass(frozen=True)
class Context:
    """What the conversions need of the run: the sample time [s], the forward-power factor
    [W/V^2] and the nominal half bandwidth [Hz]."""
    ts_s: float
    w_per_v2: float
    half_bw_hz: float

    @classmethod
    def of(cls, sc) -> Context:
        return cls(sc.plant.ts_s, forward_w_per_v2(sc.plant), nominal_half_bandwidth_hz(sc))


#: the index of each field of a /cavity/monitor message
FIELD = {name: i for i, name in enumerate(T.MONITOR_FIELDS)}


def readings(row, ctx: Context, setpoint_mv: float, setpoint_deg: float) -> dict[str, float]:
    """The scalar read-backs of one ``/cavity/monitor`` message ``row`` (its data, SI) in the
    PVs' units, with the set point in force (``setpoint_mv`` [MV], ``setpoint_deg`` [deg]) for
    the errors."""
    f = FIELD
    v = complex(row[f['probe_i_v']], row[f['probe_q_v']])
    fwd = complex(row[f['forward_i_v']], row[f['forward_q_v']])
    ref = complex(row[f['reflected_i_v']], row[f['reflected_q_v']])
    ampl = abs(v) * 1e-6
    phase = math.degrees(cmath.phase(v))
    half = row[f['half_bandwidth_estimate_hz']]
    return {
        'CAV:AMPL': ampl,
        'CAV:AMPL:ERR': (ampl - setpoint_mv) / setpoint_mv * 100.0 if setpoint_mv else 0.0,
        'CAV:PHASE': phase,
        'CAV:PHASE:ERR': (phase - setpoint_deg + 180.0) % 360.0 - 180.0,
        'CAV:DETUNING': row[f['detuning_estimate_hz']],
        'CAV:DETUNING:TRUE': row[f['detuning_hz']],
        'CAV:HALF_BW': half if half else ctx.half_bw_hz,
        'CAV:FWD:POWER': abs(fwd) ** 2 * ctx.w_per_v2 * 1e-3,
        'CAV:REFL:POWER': abs(ref) ** 2 * ctx.w_per_v2 * 1e-3,
        'TUNE:PIEZO': row[f['piezo_v']],
        'RUN:TIME': row[f['k']] * ctx.ts_s,
    }


def waveform_points(ts_s: float, monitor_every: int) -> int:
    """Points of a waveform: the monitor samples of WAVEFORM_S (at most WAVEFORM_MAX)."""
    return max(2, min(WAVEFORM_MAX, math.ceil(WAVEFORM_S / (ts_s * max(1, monitor_every)))))


class Window:
    """The last ``n`` values of each waveform's read-back, oldest first (:meth:`arrays`)."""

    def __init__(self, n: int):
        self.n = n
        self.buf = np.full((len(WAVEFORMS), n), np.nan)
        self.count = 0

    def append(self, values: dict[str, float]) -> None:
        """One sample: the scalar read-backs of :func:`readings`."""
        i = self.count % self.n
        for j, w in enumerate(WAVEFORMS):
            self.buf[j, i] = values[w.source]
        self.count += 1

    def arrays(self) -> dict[str, np.ndarray]:
        """{waveform name: its values, oldest first} (as many as came, up to ``n``)."""
        m = min(self.count, self.n)
        start = self.count - m
        idx = np.arange(start, start + m) % self.n
        return {w.name: self.buf[j, idx] for j, w in enumerate(WAVEFORMS)}


# --- the documentation's table -----------------------------------------------------------

BEGIN = '<!-- PV table: generated from virtual_cavity/epics/pvs.py; do not edit -->'
END = '<!-- end of the PV table -->'
#: the files holding a copy of the table (relative to the repository root)
COPIES = ('docs/epics.md',)


def markdown(sc=None) -> str:
    """The PV table (markdown) for the scenario ``sc`` (default: scenario 1's limits)."""
    if sc is None:
        sc = load_scenario(1)
    limits = alarm_limits(sc)
    lines = ['| PV (after the prefix) | record | unit | what | from | alarm limits |',
             '|---|---|---|---|---|---|']
    for p in READBACKS + WAVEFORMS:
        lim = limits[p.alarm].why if p.alarm else '-'
        lines.append(f'| `{p.name}` | {p.record} | {p.unit} | {p.text} | {p.source} | {lim} |')
    for p in SETTINGS:
        lo, hi = p.limits()
        section = 'llrf_node' if p.role == 'llrf' else 'tuner_node'
        lines.append(f'| `{p.name}` | ao (writable) | {p.unit} | {p.text} | sets `{section}` '
                     f'`{p.param}` | refused outside {lo:g} .. {hi:g} |')
        lines.append(f'| `{p.name}{MSG}` | longStringIn | - | what became of the last write of '
                     f'`{p.name}` (accepted, or why refused) | the node\'s answer | - |')
    return '\n'.join(lines)


def main(argv=None) -> int:
    """``python -m virtual_cavity.epics.pvs [--write [FILE ...]]``: print the PV table, or
    rewrite it in its copies (default :data:`COPIES`)."""
    return docblock.table_command(argv, 'python -m virtual_cavity.epics.pvs',
                                  'The PV table of the epics_node (markdown).',
                                  docblock.wrap(BEGIN, markdown(), END), COPIES, 'PV table')


if __name__ == '__main__':
    sys.exit(main())
