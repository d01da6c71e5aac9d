"""The epics_node's PV table without EPICS or ROS 2 (virtual_cavity/epics/pvs.py): the docs' copy
and the shipped Phoebus display are the generated ones, the conversions of a monitor message
give the engineering values computed here independently, the writable PVs' limits are the
parameters' declared ranges, the waveforms keep the last samples in order."""
import math
import struct
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

from virtual_cavity import docblock
from virtual_cavity.epics import display as D
from virtual_cavity.epics import pvs as P
from virtual_cavity.lockstep import topics as T
from virtual_cavity.sim import param_info as PI
from virtual_cavity.sim.config import load_scenario
from virtual_cavity.wire.cdr import decode_float64_array, encode_float64_array

ROOT = Path(__file__).resolve().parents[1]


def test_the_docs_table_is_the_generated_one():
    for copy in P.COPIES:
        text = (ROOT / copy).read_text()
        assert docblock.current(text, P.BEGIN, P.END) == docblock.wrap(
            P.BEGIN, P.markdown(), P.END), (
            f'{copy}: regenerate it: python -m virtual_cavity.epics.pvs --write')


def test_the_shipped_display_is_the_generated_one_and_names_only_pvs_of_the_table():
    assert D.BOB.read_text() == D.text(), 'regenerate: python -m virtual_cavity.epics.display --write'
    names = {p.name for p in P.READBACKS + P.WAVEFORMS}
    names |= {s.name for s in P.SETTINGS} | {s.name + P.MSG for s in P.SETTINGS}
    root = ET.fromstring(D.BOB.read_text())
    used = {e.text.removeprefix('$(P)') for e in root.iter()
            if e.tag in ('pv_name', 'x_pv', 'y_pv')}
    assert used <= names and {p.name for p in P.READBACKS} <= used
    assert {s.name for s in P.SETTINGS} <= used


def test_the_issue_names_are_served():
    names = {p.name for p in P.READBACKS + P.WAVEFORMS} | {s.name for s in P.SETTINGS}
    assert {'CAV:AMPL', 'CAV:PHASE', 'CAV:DETUNING', 'CAV:DETUNING:TRUE', 'CAV:FWD:POWER',
            'CAV:REFL:POWER', 'TUNE:PIEZO', 'RUN:STATUS', 'RUN:TIME', 'LLRF:AMPL_SP',
            'LLRF:PHASE_SP', 'LLRF:KP', 'LLRF:KI', 'LLRF:ADRC_KP', 'TUNE:KP', 'TUNE:KI',
            'TUNE:AFF_GAIN'} <= names
    assert all(len(p.unit) <= P.EGU_MAX for p in P.READBACKS + P.WAVEFORMS + P.SETTINGS)


def test_limits_are_the_declared_ranges_and_conversions_are_exact():
    for s in P.SETTINGS:
        section = 'llrf_node' if s.role == 'llrf' else 'tuner_node'
        info = PI.info(section, s.param)
        assert info is not None and info.live, s
        lo, hi = s.limits()
        assert (lo * s.si, hi * s.si) == pytest.approx((info.lo, info.hi), rel=1e-15)
    sp = next(s for s in P.SETTINGS if s.name == 'LLRF:AMPL_SP')
    assert sp.to_param(8.5) == 8.5e6 and sp.from_param(8.5e6) == 8.5
    assert sp.limits() == (0.1, 100.0)
    kp = next(s for s in P.SETTINGS if s.name == 'LLRF:ADRC_KP')
    assert kp.to_param(1000.0) == [1000.0, 0.0, 0.0, 1000.0]
    assert kp.from_param([6283.2, 0.0, 0.0, 6283.2]) == 6283.2


def test_readings_of_a_monitor_message():
    sc = load_scenario(1)
    ctx = P.Context.of(sc)
    # an independent forward-power factor: P = |V_for|^2 / ((R/Q)_linac Q_ext),
    # 1 / Q_ext = 1 / QL - 1 / Q0 (R/Q 900 Ohm in the linac convention here)
    e = sc.plant.electrical
    assert e.r_over_q_convention == 'linac'
    q_ext = 1.0 / (1.0 / e.ql - 1.0 / e.q0)
    assert ctx.w_per_v2 == pytest.approx(1.0 / (e.r_over_q_ohm * q_ext), rel=1e-12)
    assert ctx.half_bw_hz == pytest.approx(1.3e9 / (2 * e.ql), rel=1e-3)   # 32.5 Hz
    v = 9.0e6 * complex(math.cos(0.01), math.sin(0.01))
    row = dict(k=12345, probe_i_v=v.real, probe_q_v=v.imag, forward_i_v=3e6, forward_q_v=4e6,
               reflected_i_v=0.0, reflected_q_v=-1e6, detuning_estimate_hz=-1.5,
               half_bandwidth_estimate_hz=0.0, detuning_hz=0.25, piezo_v=12.0)
    data = decode_float64_array(encode_float64_array([float(row[f]) for f in T.MONITOR_FIELDS]))
    r = P.readings(data, ctx, 9.0, 0.0)
    assert r['CAV:AMPL'] == pytest.approx(9.0, rel=1e-15)
    assert r['CAV:PHASE'] == pytest.approx(math.degrees(0.01), rel=1e-12)
    assert r['CAV:AMPL:ERR'] == pytest.approx(0.0, abs=1e-12)
    assert r['CAV:PHASE:ERR'] == pytest.approx(math.degrees(0.01), rel=1e-12)
    assert r['CAV:FWD:POWER'] == pytest.approx(25e12 * ctx.w_per_v2 / 1e3, rel=1e-15)
    assert r['CAV:REFL:POWER'] == pytest.approx(1e12 * ctx.w_per_v2 / 1e3, rel=1e-15)
    assert (r['CAV:DETUNING'], r['CAV:DETUNING:TRUE'], r['TUNE:PIEZO']) == (-1.5, 0.25, 12.0)
    assert r['CAV:HALF_BW'] == ctx.half_bw_hz          # no estimate: the nominal one
    assert r['RUN:TIME'] == pytest.approx(0.12345, rel=1e-15)
    # the phase error wraps: set point 359 deg, phase +0.57 deg -> +1.57 deg
    assert P.readings(data, ctx, 9.0, 359.0)['CAV:PHASE:ERR'] == pytest.approx(
        math.degrees(0.01) + 1.0, rel=1e-12)


def test_the_monitor_message_is_float64multiarray_cdr():
    b = encode_float64_array([1.0, -2.5])
    n_dim, offset, n = struct.unpack_from('<III', b, 4)
    assert (n_dim, offset, n, len(b)) == (0, 0, 2, 4 + 16 + 16)
    assert struct.unpack_from('<2d', b, 20) == (1.0, -2.5)


def test_alarm_limits_mean_something():
    sc = load_scenario(1)
    lim = P.alarm_limits(sc)
    half = P.nominal_half_bandwidth_hz(sc)
    assert (lim['detuning'].lolo, lim['detuning'].hihi) == (-half, half)
    assert (lim['piezo'].lolo, lim['piezo'].hihi) == (sc.plant.piezo.v_min, sc.plant.piezo.v_max)
    assert lim['ampl_err'].low < 0 < lim['ampl_err'].high < lim['ampl_err'].hihi
    assert all(p.alarm in lim for p in P.READBACKS if p.alarm)


def test_the_window_keeps_the_last_samples_in_order():
    w = P.Window(3)
    for i in range(5):
        w.append({p.source: float(i) for p in P.WAVEFORMS})
    a = w.arrays()
    assert set(a) == {p.name for p in P.WAVEFORMS}
    assert np.array_equal(a['RUN:TIME:WF'], [2.0, 3.0, 4.0])
    assert P.waveform_points(1e-5, 100) == 100 and P.waveform_points(1e-5, 1) == P.WAVEFORM_MAX


# --- a cryomodule (virtual_cavity/epics/cryomodule_pvs.py) --------------------------------

from virtual_cavity.epics import cryomodule_pvs as CPV  # noqa: E402


def test_the_module_table_is_the_generated_one():
    for copy in CPV.COPIES:
        text = (ROOT / copy).read_text()
        assert docblock.current(text, CPV.BEGIN, CPV.END) == docblock.wrap(
            CPV.BEGIN, CPV.markdown(), CPV.END), (
            f'{copy}: regenerate it: python -m virtual_cavity.epics.cryomodule_pvs --write')


def test_cavity_names_are_the_single_cavity_table_under_cav_i():
    single = CPV.names('')
    names = CPV.names('VCAV:CM1:', 8)
    assert len(names) == len(set(names))        # no PV served twice
    assert 'VCAV:CM1:CAV3:CAV:AMPL' in names and 'VCAV:CM1:CAV7:LLRF:AMPL_SP:MSG' in names
    for i in range(8):
        assert {n for n in names if n.startswith(f'VCAV:CM1:CAV{i}:')} == {
            f'VCAV:CM1:CAV{i}:' + n for n in single}
    assert 'VCAV:CM1:CAV8:CAV:AMPL' not in names
    assert {'VCAV:CM1:N_CAVITIES', 'VCAV:CM1:RUN:STATUS'} <= set(names)
    assert not any('VSUM' in n for n in names)
    vs = CPV.names('P:', 2, 'vector_sum')
    assert {'P:VSUM:AMPL', 'P:VSUM:PHASE', 'P:VSUM:AMPL_SP', 'P:VSUM:AMPL_SP:MSG'} <= set(vs)
    assert not any(':LLRF:' in n and ('_SP' in n or ':K' in n) for n in vs)   # no own RF loop
    assert 'P:CAV1:TUNE:KP' in vs and 'P:CAV1:LLRF:EVENT' in vs


def test_a_prefix_is_refused_for_a_character_or_its_length():
    assert CPV.prefix_problem('VCAV:CM1:', 8) == CPV.prefix_problem('', 8) == ''
    assert "' ' '.' cannot be in an EPICS record name" in CPV.prefix_problem('A B.C')
    assert 'cannot be' in CPV.prefix_problem('VCAV:$(P)')
    # the longest names: 'CAV:DETUNING:TRUE' (17 characters), 'CAV7:' before it in a module
    assert len('CAV:DETUNING:TRUE') == 17 and CPV.PVNAME_MAX == 60
    assert CPV.prefix_problem('V' * 43) == '' and 'too long' in CPV.prefix_problem('V' * 44)
    assert CPV.prefix_problem('V' * 38, 8) == '' and 'too long' in CPV.prefix_problem('V' * 39, 8)
    assert 'too long' in CPV.prefix_problem('V' * 38, 11)        # CAV10: is one more


def test_the_vector_sum_of_monitor_rows_is_sum_c_i_v_i():
    import cmath
    from virtual_cavity.sim import cryomodule as CM
    cms = CM.load_cryomodule('cryomodule', {'cryomodule.n_cavities': 3,
                                            'cryomodule.topology': 'vector_sum',
                                            'cryomodule.drive_split_phase_deg': [0.0, 30.0, -20.0]})
    cal = CM.calibration(cms)
    # each cavity at 9 MV at the phase the loop means it to have: VS = 9 MV at phase 0
    meant = CPV.meant_phase_deg(cal, 0.0, cms.base.llrf.setpoint_phase_deg)
    assert meant == pytest.approx([0.0, 30.0, -20.0], abs=1e-12)
    rows = []
    for deg in meant:
        v = 9e6 * cmath.exp(1j * math.radians(deg))
        row = [0.0] * len(T.MONITOR_FIELDS)
        row[P.FIELD['probe_i_v']], row[P.FIELD['probe_q_v']] = v.real, v.imag
        rows.append(row)
    vs = CPV.vector_sum(rows, cal)
    assert abs(vs - 9e6) < 1e-6
    r = CPV.vector_sum_readings(vs * cmath.exp(1j * math.radians(2.0)) * 0.99, 9.0, 0.0)
    assert r['VSUM:AMPL'] == pytest.approx(8.91, rel=1e-12)
    assert r['VSUM:AMPL:ERR'] == pytest.approx(-1.0, rel=1e-9)
    assert r['VSUM:PHASE:ERR'] == pytest.approx(2.0, rel=1e-9)


def test_the_module_status():
    run, done = 'running', T.finished_text
    assert CPV.module_status(['', 'waiting']) == 'waiting'
    assert CPV.module_status(['running', 'waiting']) == 'running'
    assert CPV.module_status([done('completed'), 'running']) == 'running'
    assert CPV.module_status([done('completed')] * 3) == 'finished completed'
    # the cavity that stopped is named, not the ones it interrupted
    assert CPV.module_status([done('interrupted', 'the run stopped with cavity 1'),
                              done('unstable', '|V| too high'), run][:2]) == (
        'finished unstable: cavity 1: |V| too high')
    assert CPV.module_status([done('completed'), done('interrupted', 'Ctrl-C')]) == (
        'finished interrupted: cavity 1: Ctrl-C')


def test_the_shipped_module_display_is_the_generated_one_and_names_served_pvs():
    """cryomodule.bob: every PV it names is served (module PVs of either topology, each
    cavity's under CAV<i>:), and each cavity's button opens cavity.bob with that prefix."""
    assert D.MODULE_BOB.read_text() == D.text(D.module_display()), (
        'regenerate: python -m virtual_cavity.epics.display --write')
    served = set(CPV.names('$(P)', D.MODULE_CAVITIES)) | set(
        CPV.names('$(P)', D.MODULE_CAVITIES, 'vector_sum'))
    root = ET.fromstring(D.MODULE_BOB.read_text())
    used = {e.text for e in root.iter() if e.tag == 'pv_name'}
    assert used <= served, used - served
    assert {f'$(P)CAV{i}:CAV:AMPL' for i in range(D.MODULE_CAVITIES)} <= used
    opened = [(a.find('file').text, a.find('macros/P').text) for a in root.iter('action')]
    assert opened == [('cavity.bob', f'$(P)CAV{i}:') for i in range(D.MODULE_CAVITIES)]


def test_the_table_command_prints_the_table_and_rewrites_only_a_stale_copy(tmp_path, capsys):
    from virtual_cavity.epics import cryomodule_pvs as CPV  # local: this test alone
    block = CPV.BEGIN + '\n' + CPV.markdown() + '\n' + CPV.END
    assert CPV.main([]) == 0 and capsys.readouterr().out == block + '\n'
    f = tmp_path / 'page.md'
    f.write_text(f'before\n{CPV.BEGIN}\nold\n{CPV.END}\nafter\n')
    assert CPV.main(['--write', str(f)]) == 0
    assert f.read_text() == f'before\n{block}\nafter\n' and 'rewritten' in capsys.readouterr().out
    assert CPV.main(['--write', str(f)]) == 0 and 'unchanged' in capsys.readouterr().out
    bare = tmp_path / 'bare.md'
    bare.write_text('no table here\n')
    with pytest.raises(ValueError, match='no module PV table block'):
        CPV.main(['--write', str(bare)])
