"""The cryomodule over ROS 2 without ROS: the contract in a cavity's namespace (generated from
topics.py), the cavity files, and the shared disturbance injected step by step (the cavity
node's per-step functions) against the compiled block of the in-process cryomodule."""
import numpy as np
import pytest
import yaml

from virtual_cavity.lockstep import topics as T
from virtual_cavity.sim import cryomodule as CM
from virtual_cavity.sim.cryomodule_engine import run_cryomodule
from virtual_cavity.sim.cryomodule_lockstep import (VectorSumLoop, cavity_file,
                                                    served_controllers, vector_sum_namespace,
                                                    vector_sum_scenario, write_cavity_file,
                                                    write_vector_sum_file)
from virtual_cavity.sim.cryomodule_shared import SharedInjection, cavity_offsets
from virtual_cavity.sim.engine import make_objects


def test_namespaced_contract_is_the_namespace_and_the_name():
    v = T.in_namespace(T.cavity_namespace(3))
    assert v.namespace == '/cm1/cav3'
    assert v.PROBE == '/cm1/cav3/cavity/probe' and v.DRIVE == '/cm1/cav3/llrf/drive'
    # every topic of the contract, but the global ones, is moved; nothing else changes
    assert set(v.TYPES) == {t if t in T.GLOBAL_TOPICS else '/cm1/cav3' + t for t in T.TYPES}
    assert v.CLOCK == '/clock' and v.PARAMETER_EVENTS == '/parameter_events'
    assert v.ROLES['tuner'] == ('/cm1/cav3/cavity/detuning', '/cm1/cav3/tuner/piezo',
                                'tuner_node')
    assert v.FRAME_IDS[v.PROBE] == 'probe' and v.QOS_DEPTH == T.QOS_DEPTH
    assert T.in_namespace('/') is T and T.in_namespace('') is T
    # the relative name a controller uses is the same topic in the root namespace
    assert T.relative(T.PROBE) == 'cavity/probe' and T.relative(T.CLOCK) == '/clock'
    assert T.cavity_namespace(0, 'cm7/') == '/cm7/cav0'


def test_namespace_arguments_remap_absolute_names():
    args = T.namespace_arguments('/cm1/cav2')
    assert args[:2] == ['-r', '__ns:=/cm1/cav2']
    rules = dict(a.split(':=') for a in args[3::2])
    assert rules['/cavity/probe'] == '/cm1/cav2/cavity/probe'
    assert '/clock' not in rules and len(rules) == len(T.TYPES) - len(T.GLOBAL_TOPICS)


def test_cavity_file_sections_in_the_namespace(tmp_path):
    cms = CM.load_cryomodule('cryomodule', {'cryomodule.n_cavities': 2})
    sc = CM.cavity_scenarios(cms)[1]
    f = write_cavity_file(cavity_file(tmp_path, 1), sc, '/cm1/cav1', {'out_dir': 'x'},
                          {'idle_timeout_s': 5.0})
    doc = yaml.safe_load(f.read_text())
    assert list(doc) == ['/**', '/cm1/cav1/cavity_node', '/cm1/cav1/llrf_node',
                         '/cm1/cav1/tuner_node']
    # the drawn QL written as the same float64
    assert doc['/**']['ros__parameters']['electrical']['ql'] == sc.plant.electrical.ql
    assert doc['/cm1/cav1/tuner_node']['ros__parameters']['idle_timeout_s'] == 5.0


def test_step_functions_with_the_injection_equal_the_compiled_block():
    """What the cavity node does per step (sample, answers, piezo command, mechanics, the
    injection, RF half) gives the in-process cryomodule's series bit for bit, the shared
    disturbance on (as the file has it)."""
    cms = CM.load_cryomodule('cryomodule', {'cryomodule.n_cavities': 2})
    ref = run_cryomodule(cms, 0.005)
    alone = run_cryomodule(cms, 0.005, shared=False)
    n = len(ref.cavities[0].series)
    sh = SharedInjection(cms, n)
    assert sh.on and np.array_equal(sh.shared_hz, ref.shared_hz)
    assert np.std(ref.shared_hz) > 0.01
    for c, sc in enumerate(CM.cavity_scenarios(cms)):
        plant, llrf, tuner = make_objects(sc)
        inject = sh.injector(c, plant)
        pv = 0.0
        det, piezo = np.empty(n), np.empty(n)
        for k in range(n):
            mo = plant.measured()
            s = plant.sample()
            d = llrf.step(k * sc.plant.ts_s, float(mo[0]), float(mo[1]))
            if k % sc.tuner.rate_divider == 0:
                pv = float(tuner.step(k * sc.plant.ts_s, s.detuning_estimate_hz))
            det[k], piezo[k] = s.detuning_hz, pv
            plant.command_piezo(pv)
            plant.step_mechanics()
            inject(k)
            plant.step_rf(complex(*d))
        r = ref.cavities[c].series
        assert np.array_equal(det, r.detuning_hz) and np.array_equal(piezo, r.piezo_v)
        # the injection is what makes the series differ from a run without it
        assert not np.array_equal(det, alone.cavities[c].series.detuning_hz)


#: the vector_sum settings that complete in-process (docs/cryomodule.md "Two topologies")
VECTOR_SUM = CM.VECTOR_SUM_SETTINGS
#: a real amplifier for the module (plant.yaml's SSA: 1 MHz, 3.8 kW, one sample of latency),
#: so that the one amplifier's state and FIFO are exercised (the file's is ideal)
AMPLIFIER = {'amplifier.bandwidth_hz': 1.0e6, 'amplifier.saturation_power_w': 3800.0,
             'amplifier.latency_samples': 1}


def test_vector_sum_file_sections_in_its_namespace(tmp_path):
    cms = CM.load_cryomodule('cryomodule', {'cryomodule.n_cavities': 2, **VECTOR_SUM})
    ns = vector_sum_namespace('cm7/')
    assert ns == '/cm7/vector_sum'
    f = write_vector_sum_file(tmp_path / 'vector_sum.yaml', cms, ns, {'out_dir': 'x'},
                              {'idle_timeout_s': 5.0})
    doc = yaml.safe_load(f.read_text())
    assert list(doc) == ['/**', '/cm7/vector_sum/vector_sum_node', '/cm7/vector_sum/llrf_node']
    llrf = doc['/cm7/vector_sum/llrf_node']['ros__parameters']
    # the in-process loop's LLRF: the base's, without its quench detector; the nominal plant
    assert llrf['quench_detector'] is False and llrf['idle_timeout_s'] == 5.0
    assert cms.base.llrf.quench_detector is True
    assert doc['/**']['ros__parameters']['electrical']['ql'] == cms.base.plant.electrical.ql


def test_vector_sum_step_functions_equal_the_compiled_block():
    """What the cryomodule node does per step in the vector_sum topology (every cavity's sample,
    VectorSumLoop.sum, the controller's step on the measured sum, VectorSumLoop.amplify, each
    cavity's tuner, piezo command, mechanics, injection and RF half with its split drive) gives
    the in-process vector_sum cryomodule bit for bit: every field of every cavity and the
    vector-sum arrays (split phases 0, 25, -40 deg; a real amplifier; the shared disturbance on)."""
    cms = CM.load_cryomodule('cryomodule', {'cryomodule.n_cavities': 3, **VECTOR_SUM, **AMPLIFIER,
                                            'cryomodule.drive_split_phase_deg': [0, 25, -40]})
    ref = run_cryomodule(cms, 0.005)
    n = len(ref.cavities[0].series)
    sh = SharedInjection(cms, n)
    scs = CM.cavity_scenarios(cms)
    objs = [make_objects(sc) for sc in scs]
    injects = [sh.injector(c, o[0]) for c, o in enumerate(objs)]
    llrf = make_objects(vector_sum_scenario(cms))[1]
    loop = VectorSumLoop(cms, n)
    ts, div = cms.base.plant.ts_s, cms.base.tuner.rate_divider
    pv = [0.0] * 3
    got = {f: np.empty((3, n), complex) for f in ('probe', 'drive')}
    det = np.empty((3, n))
    for k in range(n):
        samples = [(o[0].measured(), o[0].sample()) for o in objs]
        vs = loop.sum(k, [s.probe for _, s in samples], [s.probe_measured for _, s in samples])
        d = llrf.step(k * ts, vs.real, vs.imag)
        drives = loop.amplify(k, complex(float(d[0]), float(d[1])))
        for c, ((plant, _llrf, tuner), (_mo, s)) in enumerate(zip(objs, samples)):
            if k % div == 0:
                pv[c] = float(tuner.step(k * ts, s.detuning_estimate_hz))
            got['probe'][c, k], got['drive'][c, k], det[c, k] = s.probe, drives[c], s.detuning_hz
            plant.command_piezo(pv[c])
            plant.step_mechanics()
            injects[c](k)
            plant.step_rf(drives[c])
    for c in range(3):
        r = ref.cavities[c].series
        assert np.array_equal(got['probe'][c], r.probe) and np.array_equal(got['drive'][c], r.drive)
        assert np.array_equal(det[c], r.detuning_hz)
    for key in ('probe', 'probe_measured', 'drive'):
        assert np.array_equal(getattr(loop, key), ref.vector_sum[key]), key
    # one drive split three ways: not the same drive thrice; the amplifier is not a wire (its
    # sample of latency: cavity 0's drive of step k is the controller's of step k - 1, filtered)
    assert not np.array_equal(got['drive'][0], got['drive'][1])
    assert not np.allclose(got['drive'][0], loop.drive, rtol=1e-3)


def test_no_injection_without_the_shared_disturbance():
    cms = CM.load_cryomodule('cryomodule', {'cryomodule.n_cavities': 2,
                                            'cryomodule.shared_rms_hz': 0.0})
    sh = SharedInjection(cms, 10)
    plant = make_objects(CM.cavity_scenarios(cms)[0])[0]
    assert sh.injector(0, plant) is None and not np.any(sh.shared_hz)


def test_cavity_offsets_are_the_injected_offsets(tmp_path):
    """A recording's offsets (recomputed from the cryomodule file's text, as a cavity's bag
    holds it in its provenance) are what the injector put into the plant: offset0 at sample 0,
    offset0 + w_c x shared[k] after."""
    cms = CM.load_cryomodule('cryomodule', {'cryomodule.n_cavities': 3})
    text = CM.write_params_file(cms, tmp_path / 'params.yaml').read_text()
    n = 300
    plant = make_objects(CM.cavity_scenarios(cms)[2])[0]
    offset0 = plant.offset_hz
    inject = SharedInjection(cms, n).injector(2, plant)
    want = [offset0]
    for k in range(n - 1):
        inject(k)
        want.append(plant.offset_hz)
    got = cavity_offsets(text, 2, offset0, n)
    assert np.array_equal(got, np.array(want)) and np.any(got != offset0)


def _files(cms, d, **plan):
    """``d`` with the run's files of ``cms`` (orchestration.cryomodule.plan_files)."""
    from virtual_cavity.orchestration.cryomodule import plan_files
    plan_files(cms, d, '/cm1', reply_timeout_s=1.0, discovery_timeout_s=1.0, **plan)
    return d


def test_served_controllers_are_what_each_time_master_awaits(tmp_path):
    """The one node's controllers are read from the run's files (each time master's
    ``controllers``): both roles per cavity in lockstep, the tuners only in real time, the
    vector-sum LLRF and the cavities' tuners in the vector_sum topology; the external ones
    left out, an unknown one refused with the module's controllers."""
    cms = CM.load_cryomodule('cryomodule', {'cryomodule.n_cavities': 2})
    d = _files(cms, tmp_path / 'lockstep')
    got = served_controllers(d, 2)
    assert [s.label for s in got] == ['cav0.llrf', 'cav0.tuner', 'cav1.llrf', 'cav1.tuner']
    assert [(s.role, s.ns, s.path.name) for s in got[2:]] == [
        ('llrf', '/cm1/cav1', 'cav1.yaml'), ('tuner', '/cm1/cav1', 'cav1.yaml')]
    assert [s.label for s in served_controllers(d, 2, external=['cav1.tuner'])] == [
        'cav0.llrf', 'cav0.tuner', 'cav1.llrf']
    with pytest.raises(ValueError, match="external 'cav2.tuner': not a controller of this "
                       r'cryomodule \(its controllers: cav0.llrf, cav0.tuner, cav1.llrf'):
        served_controllers(d, 2, external=['cav2.tuner'])
    d = _files(CM.load_cryomodule('cryomodule_realtime', {'cryomodule.n_cavities': 2}),
                tmp_path / 'rt', real_time=True)
    assert [s.label for s in served_controllers(d, 2)] == ['cav0.tuner', 'cav1.tuner']
    vs = CM.load_cryomodule('cryomodule', {'cryomodule.n_cavities': 2,
                                           'cryomodule.topology': 'vector_sum'})
    d = _files(vs, tmp_path / 'vs')
    got = served_controllers(d, 2, vector_sum=True)
    assert [s.label for s in got] == ['vector_sum.llrf', 'cav0.tuner', 'cav1.tuner']
    assert (got[0].ns, got[0].path.name) == ('/cm1/vector_sum', 'vector_sum.yaml')
