"""Replayed microphonics in a cryomodule, in-process: a recording as the module's shared
disturbance s(k) (``cryomodule.shared_source: bag``, each cavity w_i x s), each cavity's own
recording (``cryomodule.microphonics_bag_paths``), the refusals (a missing file, a list of the
wrong length, a recording too short or of another sample time: the key and the file named, as
a single cavity's ``microphonics.source: bag``), and ``vcav run cryomodule`` with them from
``--set`` and from a file.

The recordings are traces written by :func:`virtual_cavity.sim.recording.write_trace_bag` (a
measured trace's way in), seeded in the test; the runs are short (20 ms, 2-3 cavities) but the
correlation check (3 s, 4 cavities)."""
import json

import numpy as np
import pytest
import yaml
from scipy.signal import lfilter

from virtual_cavity.analysis import cryomodule as acm
from virtual_cavity.cli import main
from virtual_cavity.model.microphonics import DisturbanceExhausted
from virtual_cavity.sim import cryomodule as CM
from virtual_cavity.sim.config import ConfigError, scenario_path
from virtual_cavity.sim.cryomodule_engine import open_loop_cryomodule, run_cryomodule
from virtual_cavity.sim.cryomodule_replay import check_recordings, shared_injection
from virtual_cavity.sim.engine import make_plant, run_inprocess
from virtual_cavity.sim.recording import recorded_microphonics, write_trace_bag
from virtual_cavity.sim.series import FIELDS
from virtual_cavity.storage.bag import BagError

TS = 1e-5


def _load(**over):
    return CM.load_cryomodule('cryomodule', {f'cryomodule.{k}' if '.' not in k else k: v
                                             for k, v in over.items()})


def _trace(n: int, seed: int, hz: float = 15.0, rms: float = 2.0) -> np.ndarray:
    """A narrowband 'measured' vibration: white noise through a resonance at ``hz`` (Q 20),
    scaled to ``rms`` [Hz]: not the cavity model's modes."""
    r = np.exp(-np.pi * hz / 20.0 * TS)
    a = [1.0, -2.0 * r * np.cos(2 * np.pi * hz * TS), r * r]
    x = lfilter([1.0], a, np.random.default_rng(seed).normal(size=n))
    return rms * x / np.std(x)


@pytest.fixture(scope='module')
def bags(tmp_path_factory):
    """Two 30 ms traces (3000 samples) and a 10 ms trace of Ts = 2e-5 s, as recordings."""
    d = tmp_path_factory.mktemp('traces')
    out = {}
    for name, seed in (('a', 1), ('b', 2)):
        tr = _trace(3000, seed)
        out[name] = (str(write_trace_bag(d / name, tr, TS)), tr)
    out['slow'] = (str(write_trace_bag(d / 'slow', _trace(500, 3), 2 * TS)), None)
    return out


def _fields_equal(a, b):
    return [f for f in FIELDS if not np.array_equal(a.data[f], b.data[f])]


def test_a_trace_bag_reads_back_bit_for_bit(bags):
    path, tr = bags['a']
    assert np.array_equal(recorded_microphonics(path, TS), tr)


def test_the_replayed_shared_part_of_each_detuning_is_exactly_its_weight_times_the_recording(bags):
    path, tr = bags['a']
    w = [1.0, 0.25, 0.0]
    cms = _load(n_cavities=3, shared_source='bag', shared_bag_path=path, shared_weights=w)
    res = run_cryomodule(cms, 0.02, block_steps=700)
    assert res.status == 'completed'
    # s(k) is the recording from sample 1 on (sample 0: the plant's initial state, as modelled)
    assert res.shared_hz[0] == 0.0 and np.array_equal(res.shared_hz[1:], tr[1:2000])
    for c, r in enumerate(res.cavities):
        s = r.series
        off = np.full(len(s), make_plant(r.scenario).offset_hz)
        off[1:] = off[1:] + w[c] * tr[1:2000]             # as the plant's static offset
        assert np.array_equal(((off + s.lorentz_hz) + s.microphonics_hz) + s.piezo_hz,
                              s.detuning_hz), c
    # each cavity's own microphonics is still its seeded model: cavity 2 (weight 0) is its
    # single-cavity run bit for bit
    assert _fields_equal(run_inprocess(res.cavities[2].scenario, 0.02).series,
                         res.cavities[2].series) == []
    # the distributed engine's injection (SharedInjection) holds the same values
    assert np.array_equal(shared_injection(cms, 2000).shared_hz, res.shared_hz)


def test_each_cavitys_own_recording_is_its_single_cavity_replay_bit_for_bit(bags):
    (pa, ta), (pb, tb) = bags['a'], bags['b']
    cms = _load(n_cavities=3, microphonics_bag_paths=[pa, '', pb], shared_rms_hz=0.0)
    res = run_cryomodule(cms, 0.02, block_steps=700)
    assert res.status == 'completed'
    own = [ta[:2000], None, tb[:2000]]
    for c, (sc, r) in enumerate(zip(CM.cavity_scenarios(cms), res.cavities)):
        mic = sc.plant.microphonics
        assert (mic.source, mic.bag_path) == (('bag', [pa, '', pb][c]) if c != 1
                                              else ('model', ''))
        if own[c] is not None:
            assert np.array_equal(r.series.microphonics_hz, own[c]), c
        # a single cavity's run with its parameters (microphonics.source: bag for 0 and 2)
        assert _fields_equal(run_inprocess(sc, 0.02).series, r.series) == [], c
    assert np.std(res.cavities[1].series.microphonics_hz) > 0.1     # cavity 1's model


def test_the_vector_sum_topology_replays_both(bags):
    """One LLRF loop on the vector sum (the settings that complete, test_cryomodule): the
    shared recording in s, cavity 1's own recording as its microphonics."""
    (pa, ta), (pb, tb) = bags['a'], bags['b']
    cms = _load(n_cavities=3, topology='vector_sum', shared_source='bag', shared_bag_path=pa,
                microphonics_bag_paths=['', pb, ''], **{
                    'electrical.ql': 4.6e6, 'electrical.pretune_field_v': 0.0,
                    'tuner_node.enable_s': 0.0, 'tuner_node.feedforward': 'none'})
    res = run_cryomodule(cms, 0.02)
    assert res.status == 'completed'
    assert np.array_equal(res.shared_hz[1:], ta[1:2000])
    assert np.array_equal(res.cavities[1].series.microphonics_hz, tb[:2000])
    assert not np.array_equal(res.cavities[0].series.microphonics_hz, tb[:2000])


def test_the_open_loop_correlation_with_a_replayed_shared_disturbance_follows_the_weights(
        tmp_path):
    """The issue's physics check (test_cryomodule's, the shared model replaced by a recording
    of a 15 Hz resonance, 3 Hz RMS): every pair within 5 standard errors of w_i w_j var(s) /
    (sd_i sd_j); equal weights rejected."""
    w = np.array([1.0, 0.8, 0.5, 0.2])
    tr = _trace(300_000, 7, rms=3.0)
    path = str(write_trace_bag(tmp_path / 'shared', tr, TS))
    cms = _load(n_cavities=4, shared_source='bag', shared_bag_path=path,
                shared_weights=w.tolist(), **{'microphonics.line_amplitude_hz': 0.0})
    res = run_cryomodule(open_loop_cryomodule(cms), 3.0)
    assert np.array_equal(res.shared_hz[1:], tr[1:])
    k0 = int(round(cms.base.run.settle_s / TS))
    x = np.array([r.series.detuning_hz[k0:] for r in res.cavities])
    sh = res.shared_hz[k0:]
    measured = acm.correlation(x)

    def z_scores(weights):
        own = x - weights[:, None] * sh
        pred = acm.shared_disturbance_correlation(weights, np.var(sh), np.var(own, axis=1))
        return [abs(measured[i, j] - pred[i, j]) / acm.correlation_tolerance(
                    pred[i, j], acm.effective_samples(own[i], own[j]), k=1.0)
                for i in range(4) for j in range(i + 1, 4)]
    good, equal = z_scores(w), z_scores(np.ones(4))
    print('z with the weights', np.round(good, 2), 'with equal weights', np.round(equal, 2))
    assert max(good) < 5.0
    assert max(equal) > 5.0


def test_bad_recordings_are_refused_naming_the_key_and_the_file(bags, tmp_path):
    path, _tr = bags['a']
    missing = str(tmp_path / 'nothing')
    for over, key, text in [
            (dict(shared_source='bag'), 'shared_bag_path', "needed when cryomodule.shared_source"),
            (dict(shared_source='bag', shared_bag_path=missing), 'shared_bag_path',
             f'no such bag: {missing}'),
            (dict(microphonics_bag_paths=['', missing, '']), 'microphonics_bag_paths[1]',
             f'no such bag: {missing}'),
            (dict(microphonics_bag_paths=[path]), 'microphonics_bag_paths', 'expected 3 values'),
            ({'microphonics.source': 'bag', 'microphonics.bag_path': path},
             'microphonics.source', 'cryomodule.shared_source: bag')]:
        with pytest.raises(ConfigError) as e:
            _load(n_cavities=3, **over)
        assert e.value.key.endswith(key) and text in str(e.value), str(e.value)
    # too short for the run (3000 samples, the run 5000): before the run, as a single cavity
    short = _load(n_cavities=2, shared_source='bag', shared_bag_path=path)
    for run in (lambda: check_recordings(short, 5000), lambda: run_cryomodule(short, 0.05)):
        with pytest.raises(DisturbanceExhausted) as e:
            run()
        assert str(e.value).startswith(f'/**.cryomodule.shared_bag_path {path}: the recording '
                                       'has 3000 samples (0.03 s), the run needs 5000')
    own = _load(n_cavities=2, microphonics_bag_paths=['', path])
    with pytest.raises(DisturbanceExhausted, match=r'microphonics_bag_paths\[1\] .*needs 5000'):
        run_cryomodule(own, 0.05)
    # recorded at another sample time
    slow = bags['slow'][0]
    for cms in (_load(n_cavities=2, shared_source='bag', shared_bag_path=slow),
                _load(n_cavities=2, microphonics_bag_paths=[slow, ''])):
        with pytest.raises(BagError, match=r'cryomodule\.(shared_bag_path|microphonics_bag_paths'
                                           r'\[0\]) .*recorded with Ts = 2e-05 s, this run '
                                           r'uses 1e-05 s'):
            run_cryomodule(cms, 0.001)


def test_vcav_run_cryomodule_replays_from_set_and_from_a_file(bags, tmp_path, capsys):
    (pa, ta), (pb, tb) = bags['a'], bags['b']
    out = tmp_path / 'set'
    rc = main(['run', 'cryomodule', '--engine', 'inprocess', '--duration', '0.02', '--no-bag',
               '--quiet', '--no-figures', '--out', str(out), '--set', 'cryomodule.n_cavities=2',
               '--set', 'cryomodule.shared_source=bag', '--set',
               f'cryomodule.shared_bag_path={pa}', '--set',
               f'cryomodule.microphonics_bag_paths=["", "{pb}"]'])
    assert rc == 0
    with np.load(out / 'series.npz') as z:
        assert np.array_equal(z['vector_sum_shared_microphonics_hz'][1:], ta[1:2000])
        assert np.array_equal(z['microphonics_hz'][1], tb[:2000])
    resolved = CM.load_cryomodule(out / 'params.yaml').cm
    assert (resolved.shared_source, resolved.shared_bag_path) == ('bag', pa)
    assert resolved.microphonics_bag_paths == ['', pb]
    # the same from a file of your own: config/cryomodule.yaml with the keys added
    doc = yaml.safe_load(scenario_path('cryomodule').read_text())
    doc['/**']['ros__parameters']['cryomodule'].update(
        n_cavities=2, shared_source='bag', shared_bag_path=pa, microphonics_bag_paths=['', pb])
    mine = tmp_path / 'my_cryomodule.yaml'
    mine.write_text(yaml.safe_dump(doc))
    out2 = tmp_path / 'file'
    assert main(['run', str(mine), '--engine', 'inprocess', '--duration', '0.02', '--no-bag',
                 '--quiet', '--no-figures', '--out', str(out2)]) == 0
    with np.load(out / 'series.npz') as a, np.load(out2 / 'series.npz') as b:
        assert [k for k in a.files if not np.array_equal(a[k], b[k], equal_nan=True)] == []
    assert json.loads((out2 / 'metrics.json').read_text())['status'] == 'completed'
    capsys.readouterr()
    # refused before anything runs, exit 2, the key and the file named
    assert main(['run', 'cryomodule', '--engine', 'inprocess', '--duration', '0.05', '--no-bag',
                 '--out', str(tmp_path / 'short'), '--set', 'cryomodule.n_cavities=2', '--set',
                 'cryomodule.shared_source=bag', '--set',
                 f'cryomodule.shared_bag_path={pa}']) == 2
    err = capsys.readouterr().err
    assert err.startswith(f'vcav: error: /**.cryomodule.shared_bag_path {pa}: the recording has '
                          '3000 samples'), err
    assert not (tmp_path / 'short' / 'metrics.json').exists()


def test_each_recording_is_read_once_per_process(bags, monkeypatch):
    """The check before the run, the run and its open-loop twin share one read of each
    recording (sim/engine.read_recorded); beyond the cache's bound the oldest is read again."""
    from virtual_cavity.sim import engine
    reads = []
    real = engine.recorded_microphonics

    def counted(path, ts_s):
        reads.append(path)
        return real(path, ts_s)
    monkeypatch.setattr(engine, 'recorded_microphonics', counted)
    monkeypatch.setattr(engine, '_RECORDED', engine.OrderedDict())
    (pa, _ta), (pb, _tb) = bags['a'], bags['b']
    cms = _load(n_cavities=3, shared_source='bag', shared_bag_path=pa,
                microphonics_bag_paths=[pb, pb, ''])
    check_recordings(cms, 1000)
    res = run_cryomodule(cms, 0.01)
    twin = run_cryomodule(open_loop_cryomodule(cms), 0.01)
    assert res.status == twin.status == 'completed'
    assert sorted(reads) == sorted([pa, pb])
    # a bound below two recordings (3000 samples each): reading b drops a, read again after
    monkeypatch.setattr(engine, 'RECORDED_CACHE_SAMPLES', 4000)
    engine._RECORDED.clear()
    del reads[:]
    for path in (pa, pa, pb, pb, pa):
        engine.read_recorded(path, TS)
    assert reads == [pa, pb, pa] and [k[0] for k in engine._RECORDED] == [pa]
