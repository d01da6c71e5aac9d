"""The cryomodule in-process (issue 28): its parameters and their spreads, the compiled block over
every cavity against single-cavity runs bit for bit, the shared disturbance as exactly w_i x
shared, the vector-sum loop, and `vcav run cryomodule`.

The runs are short (20 ms, 2-3 cavities): the first call of each block kernel compiles it."""
import json
from pathlib import Path

import numpy as np
import pytest

from virtual_cavity.cli import main
from virtual_cavity.sim import cryomodule as CM
from virtual_cavity.sim.config import ConfigError, load_scenario
from virtual_cavity.analysis import cryomodule as acm
from virtual_cavity.sim.cryomodule_engine import open_loop_cryomodule, run_cryomodule
from virtual_cavity.sim.cryomodule_series import vector_sum
from virtual_cavity.sim.engine import make_plant, run_inprocess
from virtual_cavity.sim.series import FIELDS

HERE = str(Path(__file__).resolve().parent)
#: no shared disturbance
QUIET = {'cryomodule.shared_rms_hz': 0.0, 'cryomodule.shared_line_amplitude_hz': 0.0}


def _load(**over):
    return CM.load_cryomodule('cryomodule', {f'cryomodule.{k}' if '.' not in k and '_node' not in k
                                             else k: v for k, v in over.items()})


def test_the_spreads_stay_within_their_bounds_and_are_seeded():
    cms = _load(n_cavities=16)
    base = cms.base.plant
    scs = CM.cavity_scenarios(cms)
    ql = np.array([s.plant.electrical.ql for s in scs]) / base.electrical.ql - 1.0
    off = np.array([s.plant.electrical.detuning_offset_hz for s in scs])
    om = np.array([s.plant.mechanics.omega_n_rad_s for s in scs]) / np.array(
        base.mechanics.omega_n_rad_s) - 1.0
    assert np.all(np.abs(ql) <= 0.1) and np.all(np.abs(off) <= 10.0) and np.all(np.abs(om) <= 0.02)
    # the spread is used (16 uniform draws: the largest beyond half the bound)
    assert np.abs(ql).max() > 0.05 and np.abs(off).max() > 5.0 and np.abs(om).max() > 0.01
    seeds = [s.run.seed for s in scs]
    assert len(set(seeds)) == 16 and seeds[3] == CM.cavity_seed(cms.base.run.seed, 3)
    again = CM.cavity_scenarios(_load(n_cavities=4))      # cavity i does not depend on n
    assert [s.plant for s in again] == [s.plant for s in scs[:4]]
    other = CM.cavity_scenarios(_load(n_cavities=4, **{'run.seed': 2}))
    assert other[0].plant.electrical.ql != scs[0].plant.electrical.ql


def test_the_shipped_file_loads_without_a_warning_and_its_resolved_file_reads_back(tmp_path):
    warnings = []
    cms = CM.load_cryomodule('cryomodule', warn=warnings.append, strict=True)
    assert warnings == [] and cms.n == 8 and cms.cm.topology == 'per_cavity'
    back = CM.load_cryomodule(CM.write_params_file(cms, tmp_path / 'params.yaml'))
    assert back.cm == cms.cm and back.base.plant == cms.base.plant
    assert back.base.llrf == cms.base.llrf and back.base.tuner == cms.base.tuner


def test_the_default_weights_and_the_checks_of_the_section():
    assert CM.weights(_load(n_cavities=5).cm).tolist() == [1.0, 0.875, 0.75, 0.625, 0.5]
    assert CM.weights(_load(n_cavities=1).cm).tolist() == [1.0]
    scs = CM.cavity_scenarios(_load(n_cavities=2, beam_phase_deg=[170.0, -150.0]))
    assert [s.plant.beam.phase_deg for s in scs] == [170.0, -150.0]
    with pytest.raises(ConfigError) as e:
        _load(n_cavities=3, shared_weights=[1.0, 0.5])
    assert e.value.key == '/**.cryomodule.shared_weights' and 'expected 3 values' in str(e.value)
    with pytest.raises(ConfigError) as e:
        _load(n_cavities=0)
    assert e.value.key == '/**.cryomodule.n_cavities'
    with pytest.raises(ConfigError) as e:
        load_scenario('cryomodule')                      # a single-cavity load of the file
    assert 'cryomodule' in e.value.key and 'multi-cavity' in e.value.message


def _fields_equal(a, b):
    return [f for f in FIELDS if not np.array_equal(a.data[f], b.data[f])]


def test_without_the_shared_disturbance_each_cavity_is_its_single_cavity_run_bit_for_bit():
    cms = _load(n_cavities=3, **QUIET)
    assert not CM.shared_on(cms.cm)
    res = run_cryomodule(cms, 0.02, block_steps=700)     # blocks unlike run_inprocess's
    assert res.status == 'completed' and len(res.cavities) == 3
    for sc, r in zip(CM.cavity_scenarios(cms), res.cavities):
        single = run_inprocess(sc, 0.02)
        assert len(single.series) == len(r.series) == 2000
        assert _fields_equal(single.series, r.series) == []
    # the cavities differ (their own seeds and spreads)
    assert not np.array_equal(res.cavities[0].series.detuning_hz, res.cavities[1].series.detuning_hz)


def test_the_shared_part_of_each_detuning_is_exactly_its_weight_times_the_shared_disturbance():
    cms = _load(n_cavities=3, shared_line_amplitude_hz=2.0, shared_weights=[1.0, 0.25, 0.0])
    res = run_cryomodule(cms, 0.02, block_steps=700)
    sh = res.shared_hz
    assert sh[0] == 0.0 and np.std(sh) > 0.5
    for c, (w, r) in enumerate(zip([1.0, 0.25, 0.0], res.cavities)):
        s = r.series
        off = np.full(len(s), make_plant(r.scenario).offset_hz)
        off[1:] = off[1:] + w * sh[1:]                   # as the plant's static offset
        assert np.array_equal(((off + s.lorentz_hz) + s.microphonics_hz) + s.piezo_hz,
                              s.detuning_hz), c
    # cavity 2 (weight 0) is its single-cavity run
    assert _fields_equal(run_inprocess(res.cavities[2].scenario, 0.02).series,
                         res.cavities[2].series) == []
    # the shared line alone is the line (rms 0): 2 Hz sin(2 pi 30 Hz t) from sample 1 on
    line = run_cryomodule(_load(n_cavities=2, shared_rms_hz=0.0, shared_line_amplitude_hz=2.0),
                          0.01)
    t = np.arange(1000) * 1e-5
    assert np.allclose(line.shared_hz[1:], 2.0 * np.sin(2 * np.pi * 30.0 * t[1:]), atol=1e-12)


def test_the_open_loop_detuning_correlation_follows_the_configured_weights():
    # tuner loops open, no 80 Hz line (a second shared process), a 3 Hz shared disturbance
    w = np.array([1.0, 0.8, 0.5, 0.2])
    cms = _load(n_cavities=4, shared_rms_hz=3.0, shared_weights=w.tolist(),
                **{'microphonics.line_amplitude_hz': 0.0})
    res = run_cryomodule(open_loop_cryomodule(cms), 3.0)
    k0 = int(round(cms.base.run.settle_s / cms.base.plant.ts_s))
    x = np.array([r.series.detuning_hz[k0:] for r in res.cavities])
    sh = res.shared_hz[k0:]
    measured = acm.correlation(x)

    def z_scores(weights):
        """|measured - predicted| in standard errors (Bartlett's effective samples of the
        cavities' own parts), every pair."""
        own = x - weights[:, None] * sh
        pred = acm.shared_disturbance_correlation(weights, np.var(sh), np.var(own, axis=1))
        return [abs(measured[i, j] - pred[i, j]) / acm.correlation_tolerance(
                    pred[i, j], acm.effective_samples(own[i], own[j]), k=1.0)
                for i in range(4) for j in range(i + 1, 4)]
    # within 5 standard errors with the configured weights (measured: 0.08 to 1.6); equal
    # weights are rejected (pairs up to 8.5 standard errors off)
    assert max(z_scores(w)) < 5.0
    assert max(z_scores(np.ones(4))) > 5.0


def test_a_vector_sum_of_identical_cavities_is_the_single_cavity_loop_bit_for_bit():
    # no spread, no noise: every cavity is the nominal one, the vector sum (V + V) / 2 = V
    same = dict(n_cavities=2, topology='vector_sum', ql_rel_spread=0.0,
                pretune_offset_spread_hz=0.0, mode_frequency_rel_spread=0.0, **{
                    'microphonics.enabled': False, 'measurement.ideal': True,
                    'llrf_node.quench_detector': False}, **QUIET)
    cms = _load(**same)
    res = run_cryomodule(cms, 0.02, block_steps=700)
    single = run_inprocess(CM.cavity_scenarios(cms)[0], 0.02)
    for r in res.cavities:
        assert _fields_equal(single.series, r.series) == []
    assert np.array_equal(res.vector_sum['probe'], single.series.probe)


def test_the_vector_sum_loop_holds_the_sum_at_its_set_point_while_the_cavities_spread():
    # the start-up of the vector sum (docs/cryomodule.md): the piezo loops closed from t = 0
    cms = _load(n_cavities=3, topology='vector_sum', **{'electrical.pretune_field_v': 0.0,
                                                         'tuner_node.enable_s': 0.0,
                                                         'tuner_node.feedforward': 'none'})
    res = run_cryomodule(cms, 0.25)
    assert res.status == 'completed', res.reason
    w = res.vector_sum['t_s'] >= 0.15
    sp = cms.base.llrf.setpoint_v
    err = np.abs(res.vector_sum['probe'][w]) / sp - 1.0
    vs_rms, vs_peak = np.sqrt(np.mean(err ** 2)), np.abs(err).max()
    cav_rms = min(np.sqrt(np.mean((np.abs(r.series.probe[w]) / sp - 1.0) ** 2))
                  for r in res.cavities)
    # the sum within the amplitude stability a vector-sum LLRF is built for (0.01 % RMS, the
    # European XFEL's goal; measured 5e-5 RMS, 2e-4 peak), while each cavity, not regulated on
    # its own, is off by percents (the QL and detuning spreads; measured 1.1-2.8 % RMS): the
    # loop acts on the sum, not on the cavities
    assert vs_rms < 1e-4 and vs_peak < 1e-3 and cav_rms > 100 * vs_rms, (vs_rms, vs_peak,
                                                                           cav_rms)
    # the compiled loop's sum is the analysis's, bit for bit (the same order of operations)
    for f in ('probe', 'probe_measured'):
        assert np.array_equal(res.vector_sum[f], vector_sum(
            [getattr(r.series, f) for r in res.cavities], res.vector_sum['calibration']))


@pytest.mark.parametrize('topology', ['per_cavity', 'vector_sum'])
def test_a_cavity_that_diverges_stops_every_cavity_there_and_names_itself(topology):
    # only cavity 1 gets the shared line, 5 x 1 kHz: its detuning passes 2 kHz within 2 ms
    cms = _load(n_cavities=3, topology=topology, shared_rms_hz=0.0, shared_line_amplitude_hz=1e3,
                shared_weights=[0.0, 5.0, 0.0], **{'run.divergence_detuning_hz': 2000.0})
    res = run_cryomodule(cms, 0.01)
    assert res.status == 'unstable' and res.reason.startswith('cavity 1: |detuning| = '), res.reason
    assert [r.status for r in res.cavities] == ['interrupted', 'unstable', 'interrupted']
    k = len(res.cavities[1].series)
    assert 1 < k < 1000 and all(len(r.series) == k for r in res.cavities)
    assert res.stopped_at_s == (k - 1) * 1e-5 and (k - 1) % 100 == 0     # at a check
    assert abs(res.cavities[1].series.detuning_hz[-1]) > 2000.0
    assert np.abs(res.cavities[0].series.detuning_hz).max() < 2000.0


def test_vcav_run_cryomodule_writes_per_cavity_metrics_and_a_cavity_axis(tmp_path):
    out = tmp_path / 'cm'
    rc = main(['run', 'cryomodule', '--engine', 'inprocess', '--duration', '0.02', '--no-bag',
               '--quiet', '--no-figures', '--out', str(out), '--set', 'cryomodule.n_cavities=2'])
    doc = json.loads((out / 'metrics.json').read_text())
    assert rc == 0 and doc['status'] == 'completed' and doc['n_cavities'] == 2
    assert [c['cavity'] for c in doc['cavities']] == [0, 1]
    assert all(c['status'] == 'completed' for c in doc['cavities'])
    with np.load(out / 'series.npz') as z:
        assert z['probe'].shape == (2, 2000) and z['t_s'].shape == (2000,)



@pytest.mark.parametrize('options,why', [
    (['--engine', 'inprocess', '--no-bag', '--external', 'cav1.tuner'],
     'the controllers of a distributed run'),
    (['--no-bag', '--external', 'cav8.tuner'], 'N from 0 to 7'),
    (['--no-bag', '--external', 'llrf'], 'cavN.tuner or cavN.llrf'),
    (['--no-bag', '--external', 'vector_sum.llrf'], 'cavN.tuner or cavN.llrf'),
    (['--real-time', '--no-bag', '--external', 'cav0.llrf'], 'no --external cavN.llrf'),
    (['--engine', 'inprocess', '--no-bag', '--controllers', 'one_node'],
     'the controllers of a run over ROS 2'),
    (['--real-time', '--no-bag', '--engine', 'inprocess'], 'no --engine inprocess'),
    (['--engine', 'inprocess', '--no-bag', '--set', 'cryomodule.topology=ring'], 'not allowed'),
    (['--engine', 'inprocess', '--no-bag', '--epics', 'VCAV:CM1:'],
     '--epics PREFIX serves a distributed run'),
    (['--engine', 'distributed', '--no-bag', '--epics', 'VCAV CM1.'],
     "--epics VCAV CM1.: 'VCAV CM1.' is not a PV prefix: ' ' '.' cannot be"),
    (['--engine', 'distributed', '--no-bag', '--epics', 'V' * 39],
     'is too long a PV prefix: ' + 'V' * 39 + 'CAV0:CAV:DETUNING:TRUE has 61 characters'),
    (['--engine', 'distributed', '--no-bag', '--record-extra', '/x'], 'a single-cavity option'),
    (['--engine', 'inprocess', '--no-bag', '--set', 'microphonics.source=bag', '--set',
      f'microphonics.bag_path={HERE}'], 'cryomodule.microphonics_bag_paths (one per cavity)'),
])
def test_vcav_run_cryomodule_refuses_what_it_cannot_do_with_the_reason(tmp_path, capsys, options,
                                                                        why):
    assert main(['run', 'cryomodule', '--duration', '0.02', '--out', str(tmp_path), *options]) == 2
    err = capsys.readouterr().err
    assert err.startswith('vcav: error: ') and why in err, err


def test_the_beam_induced_voltage_of_each_cavity_is_its_r_l_i_b():
    """The single-cavity beam check (test_rf_effects) for every cavity of a module: empty
    cavities, no drive (PI gains 0), no Lorentz force, microphonics or tuner, a 0.1 mA beam on at
    t0 with a phase of its own per cavity: V_i(t) = V_b,i (1 - e^{a_i t}), V_b,i = R_L,i I_b,i
    w_half,i / (w_half,i - i 2 pi df_i), with each cavity's own QL and static detuning (the
    spreads), to 1e-9."""
    import cmath
    import dataclasses
    import math
    phases = [180.0, 150.0, -160.0]
    cms = _load(n_cavities=3, beam_phase_deg=phases, **QUIET, **{
        'llrf_node.algorithm': 'pi', 'llrf_node.kp': 0.0, 'llrf_node.ki': 0.0,
        'llrf_node.setpoint_ramp_s': 0.0, 'tuner_node.algorithm': 'none',
        'tuner_node.feedforward': 'none'})
    p = cms.base.plant
    n_modes = len(p.mechanics.omega_n_rad_s)
    plant = dataclasses.replace(
        p, mechanics=dataclasses.replace(p.mechanics, lorentz_hz_per_mv_m2=[0.0] * n_modes),
        electrical=dataclasses.replace(p.electrical, pretune_field_v=0.0),
        microphonics=dataclasses.replace(p.microphonics, enabled=False),
        beam=dataclasses.replace(p.beam, current_a=1e-4, on_s=1e-3, off_s=0.0))
    cms = dataclasses.replace(cms, base=dataclasses.replace(cms.base, plant=plant))
    res = run_cryomodule(cms, 0.04)
    assert res.status == 'completed'
    k_on = round(1e-3 / plant.ts_s)
    qls = []
    for sc, r, ph in zip(CM.cavity_scenarios(cms), res.cavities, phases):
        cav = make_plant(sc)
        c = cav.consts
        qls.append(sc.plant.electrical.ql)
        a = complex(-c.w_half_rad_s, 2 * math.pi * cav.offset_hz)
        v_b = c.r_l_ohm * 2e-4 * cmath.exp(1j * math.radians(ph)) * c.w_half_rad_s / -a
        k = np.arange(len(r.series))
        t = (k - k_on) * plant.ts_s
        want = np.where(k > k_on, v_b * (1 - np.exp(a * t)), 0j)
        assert np.max(np.abs(r.series.probe - want)) <= 1e-9 * abs(v_b), sc.name
        assert np.max(np.abs(r.series.drive)) == 0.0
    assert len(set(qls)) == 3          # three cavities, three QLs: the check is per cavity


def test_external_roles_of_a_cryomodule():
    from virtual_cavity.cli.cryomodule_run import external_roles
    assert external_roles(['cav0.llrf', 'cav3.tuner'], 4, False) == [(0, 'llrf'), (3, 'tuner')]
    assert external_roles(['vector_sum.llrf', 'cav1.tuner'], 2, True) == [(-1, 'llrf'),
                                                                           (1, 'tuner')]
    for bad, vs in (('cav4.llrf', False), ('cav1.llrf', True), ('cavx.tuner', False),
                    ('cav1', False), ('vector_sum.llrf', False), ('tuner', False)):
        with pytest.raises(ValueError, match=f'--external {bad}'):
            external_roles([bad], 4, vs)


def test_a_single_cavity_run_refuses_a_cryomodule_role(capsys):
    assert main(['run', '1', '--engine', 'distributed', '--external', 'cav1.llrf',
                 '--duration', '0.001']) == 2
    assert "--external cav1.llrf: a cavity's controller is llrf or tuner" in capsys.readouterr().err
    assert main(['run', '1', '--engine', 'distributed', '--controllers', 'one_node',
                 '--duration', '0.001']) == 2
    assert "--controllers one_node: the controllers of a cryomodule's cavities in one process" \
        in capsys.readouterr().err


def test_run_cryomodule_distributed_refuses_what_is_not_built_before_it_starts(tmp_path):
    """The refusals of the distributed run (orchestration.cryomodule._refuse), raised
    before any file is written or process started."""
    from virtual_cavity.orchestration.cryomodule import run_cryomodule_distributed
    pc = _load(n_cavities=2)
    for cms, kw, why in ((pc, {'real_time': True, 'external': [(0, 'llrf')]},
                          'real_time: the RF loops run in the cryomodule node'),
                         (pc, {'controllers': 'many'}, "controllers 'many': one of")):
        with pytest.raises(ValueError, match=why):
            run_cryomodule_distributed(cms, 0.01, tmp_path / 'x', **kw)
    assert not (tmp_path / 'x').exists()
