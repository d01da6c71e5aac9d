"""The bags of an in-process cryomodule run (sim/cryomodule_recording.py, docs/cryomodule.md
"Recording"): a bag per cavity and the vector sum's, read back equal to the run's series; the
command line's bags; a run that stops or fails still leaves readable recordings.  (Against a
distributed run's bags: test/test_ros_cryomodule_bags.py.)"""
import json

import numpy as np
import pytest

from virtual_cavity.cli import main
from virtual_cavity.lockstep import topics as T
from virtual_cavity.sim import cryomodule as CM
from virtual_cavity.sim.cryomodule_engine import run_cryomodule
from virtual_cavity.sim.cryomodule_recording import (VECTOR_SUM_BAG, CryomoduleBags, cavity_bag,
                                                     vector_sum_from_bag)
from virtual_cavity.sim.recording import series_from_bag
from virtual_cavity.storage.bag import bag_info, read_raw_messages
from virtual_cavity.wire.cdr import decode_string


def _differ(a, b) -> list:
    """The fields of series ``b`` that ``a`` does not hold bit for bit (NaN equal to NaN)."""
    return [f for f in b.data if not np.array_equal(a.data[f], b.data[f], equal_nan=True)]


def _status(bag) -> str:
    """The last /cavity/status text of a bag."""
    return [decode_string(raw) for _t, _y, _l, raw in read_raw_messages(bag, [T.STATUS])][-1]


def _check_read_back(bag_dir, res, n: int) -> None:
    """Every cavity's bag gives its series, every field bit for bit, the time from the
    stamps (integer ns / 1e9: k x 1e-5 may differ from it in the last bit)."""
    for c, r in enumerate(res.cavities):
        ser = series_from_bag(cavity_bag(bag_dir, c))
        assert _differ(ser, r.series) in ([], ['t_s']), f'cavity {c}'
        assert np.array_equal(ser.t_s, np.arange(n) * 10_000 / 1e9)
        assert np.allclose(ser.t_s, r.series.t_s, rtol=1e-15, atol=0.0)


@pytest.mark.parametrize('topology', ['per_cavity', 'vector_sum'])
def test_every_cavity_and_the_vector_sum_read_back_bit_for_bit(tmp_path, topology):
    over = {'cryomodule.n_cavities': 3, 'cryomodule.topology': topology}
    if topology == 'vector_sum':        # the drive split with phases of its own
        over['cryomodule.drive_split_phase_deg'] = [0.0, 10.0, -20.0]
    cms = CM.load_cryomodule('cryomodule', over)
    bags = CryomoduleBags(tmp_path / 'bag', cms)
    # blocks of 333 steps: the bags are written block by block, not once at the end
    res = run_cryomodule(cms, 0.01, record=bags, block_steps=333)
    bags.close(res)
    assert res.status == 'completed' and np.any(res.shared_hz != 0.0)   # the shared part on
    _check_read_back(tmp_path / 'bag', res, 1000)
    # a cavity's bag is a single-cavity recording: the contract's names, the drive the plant
    # used in either topology, /clock in cavity 0's only (one simulated clock)
    for c in range(3):
        topics = bag_info(cavity_bag(tmp_path / 'bag', c))['topics']
        assert (T.CLOCK in topics) == (c == 0) and topics[T.DRIVE]['count'] == 1000
        assert all(not t.startswith('/cm1') for t in topics)
        assert _status(cavity_bag(tmp_path / 'bag', c)) == 'finished completed'
    vs_bag = tmp_path / 'bag' / VECTOR_SUM_BAG
    if topology == 'per_cavity':
        assert not vs_bag.exists()
        return
    vs = vector_sum_from_bag(vs_bag)
    for key in ('probe', 'probe_measured', 'drive'):
        assert np.array_equal(vs[key], res.vector_sum[key]), key
    # cavity 1's drive is the one drive turned by its split phase (not the controller's)
    assert not np.array_equal(res.cavities[1].series.drive, res.vector_sum['drive'])
    assert sorted(bag_info(vs_bag)['topics']) == sorted(
        [T.PROBE, T.TRUTH_PROBE, T.DRIVE, T.STATUS])


def test_vcav_run_cryomodule_inprocess_records_and_vcav_report_reads_a_cavity(tmp_path, capsys):
    out = tmp_path / 'cm'
    assert main(['run', 'cryomodule', '--engine', 'inprocess', '--duration', '0.02', '--quiet',
                 '--no-figures', '--out', str(out), '--set', 'cryomodule.n_cavities=2']) == 0
    assert f'recorded: a bag per cavity in {out / "bag"}/ (cav0 .. cav1)\n' in \
        capsys.readouterr().out
    doc = json.loads((out / 'metrics.json').read_text())
    assert doc['bag'] == [str(out / 'bag' / 'cav0'), str(out / 'bag' / 'cav1')]
    assert doc['vector_sum_bag'] is None
    with np.load(out / 'series.npz') as z:
        for c in range(2):
            ser = series_from_bag(out / 'bag' / f'cav{c}')
            assert np.array_equal(ser.probe, z['probe'][c])
            assert np.array_equal(ser.detuning_hz, z['detuning_hz'][c])
    rep = tmp_path / 'rep'
    assert main(['report', str(out / 'bag' / 'cav1'), '--out', str(rep), '--no-figures']) == 0
    m = json.loads((rep / 'metrics.json').read_text())['metrics']
    for key in ('amplitude_error_rel_rms', 'detuning_rms_hz', 'forward_power_peak_w'):
        assert m[key] == doc['cavities'][1][key], key


def test_a_stopped_run_leaves_every_bag_readable_with_its_cavitys_status(tmp_path):
    """Cavity 1 diverges (only it gets a 5 kHz line): a non-zero exit, every bag finalised,
    cavity 1's 'unstable', the others 'interrupted' naming it, each read back to the cut."""
    out = tmp_path / 'cm'
    sets = ['cryomodule.n_cavities=3', 'cryomodule.shared_rms_hz=0', 'run.divergence_detuning_hz=2000',
            'cryomodule.shared_line_amplitude_hz=1000', 'cryomodule.shared_weights=[0,5,0]']
    rc = main(['run', 'cryomodule', '--engine', 'inprocess', '--duration', '0.01', '--quiet',
               '--no-figures', '--no-open-loop', '--out', str(out),
               *[x for s in sets for x in ('--set', s)]])
    assert rc != 0
    doc = json.loads((out / 'metrics.json').read_text())
    assert doc['status'] == 'unstable' and len(doc['bag']) == 3
    with np.load(out / 'series.npz') as z:
        k = z['probe'].shape[1]
        assert 1 < k < 1000
        for c in range(3):
            assert np.array_equal(series_from_bag(out / 'bag' / f'cav{c}').probe, z['probe'][c])
    assert _status(out / 'bag' / 'cav1').startswith('finished unstable: |detuning| = ')
    assert _status(out / 'bag' / 'cav0') == ('finished interrupted: the run stopped with '
                                             'cavity 1 (unstable)')


def test_a_run_that_raises_leaves_its_bags_finalised_failed(tmp_path, monkeypatch, capsys):
    """An error in the run (here raised after the first block of 300 steps) finalises every
    bag as 'failed' with it, the blocks written before it kept, and vcav exits 4 (failed)."""
    from virtual_cavity.sim import cryomodule_engine
    real = cryomodule_engine.run_cryomodule

    def run(cms, duration=None, **kw):
        if kw.get('record') is None:          # the warm-up and the twin: as they are
            return real(cms, duration, **kw)

        def stop():
            raise RuntimeError('the plant refused a step')
        return real(cms, duration, **{**kw, 'block_steps': 300, 'stop': stop})
    monkeypatch.setattr(cryomodule_engine, 'run_cryomodule', run)
    out = tmp_path / 'cm'
    rc = main(['run', 'cryomodule', '--engine', 'inprocess', '--duration', '0.01', '--quiet',
               '--no-figures', '--no-open-loop', '--out', str(out), '--set',
               'cryomodule.n_cavities=2', '--set', 'cryomodule.topology=vector_sum'])
    assert rc == 4
    err = capsys.readouterr().err
    assert ('vcav: error: the inprocess run failed: the plant refused a step; the recordings in '
            f'{out / "bag"} are finalised (status failed)') in err, err
    for bag in ('cav0', 'cav1', VECTOR_SUM_BAG):
        assert _status(out / 'bag' / bag) == \
            'finished failed: RuntimeError: the plant refused a step'
        info = bag_info(out / 'bag' / bag)
        assert info['topics'][T.PROBE]['count'] == 300
        assert info['metadata']['run_status']['status'] == 'failed'
