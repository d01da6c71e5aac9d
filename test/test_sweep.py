"""vcav sweep (virtual_cavity/sim/sweep.py): the spec's checks, the points, the rows against an
independent computation from the engine's series, and the same bits from one process, a pool
of two and a Dask LocalCluster of two workers; resume after an interruption."""
import json
import math

import numpy as np
import pytest
import yaml

from virtual_cavity import cli
from virtual_cavity.sim import sweep as S
from virtual_cavity.sim.config import ConfigError, load_scenario
from virtual_cavity.sim.engine import run_inprocess

BASE = {'scenario': 1, 'set': {'tuner_node.enable_s': 0.0}, 'duration_s': 0.04,
        'settle_s': 0.01}


def spec(parameters, **kw):
    return S.spec_from_mapping(BASE | kw | {'parameters': parameters}, '<test spec>')


GRID = {'tuner_node.kp': {'values': [0.3, 60.0]}, 'tuner_node.ki': {'range': [5.0, 500.0], 'num': 2,
                                                                     'scale': 'log'}}


@pytest.mark.slow
@pytest.mark.parametrize('raw,key', [
    (BASE | {'parameters': {'tuner_node.kp': {'values': [1]}}, 'bogus': 1}, 'bogus'),
    (BASE | {'parameters': {'tuner_node.kq': {'values': [1.0]}}}, 'parameters.tuner_node.kq'),
    (BASE | {'parameters': {'tuner_node.kp': {'values': []}}}, 'parameters.tuner_node.kp.values'),
    (BASE | {'parameters': {'tuner_node.kp': {'range': [2.0, 1.0], 'num': 3}}},
     'parameters.tuner_node.kp.range'),
    (BASE | {'parameters': {'tuner_node.kp': {'range': [1.0, 2.0]}}}, 'parameters.tuner_node.kp.num'),
    (BASE | {'parameters': {'tuner_node.kp': {'values': [-1.0]}}}, 'parameters.tuner_node.kp'),
    (BASE | {'parameters': {'tuner_node.algorithm': {'values': ['lqr']}}},
     'parameters.tuner_node.algorithm'),
    (BASE | {'parameters': {}}, 'parameters'),
    (BASE | {'mode': 'sobol', 'parameters': {'tuner_node.kp': {'values': [1.0]}}}, 'mode'),
    (BASE | {'parameters': {'tuner_node.kp': {'values': [1.0]}}, 'maps': [['tuner_node.kp', 'x']]},
     'maps[0]'),
])
def test_bad_specs_are_refused_naming_the_key(raw, key):
    with pytest.raises(ConfigError) as e:
        S.spec_from_mapping(raw, 'my_spec.yaml')
    assert e.value.source == 'my_spec.yaml' and e.value.key == key


@pytest.mark.slow
@pytest.mark.parametrize('extra,line', [
    ({'duration_s': -1}, 'my_spec.yaml: duration_s = -1: expected seconds in 1e-6 .. 1e6'),
    ({'duration_s': 0}, 'my_spec.yaml: duration_s = 0: expected seconds in 1e-6 .. 1e6'),
    ({'duration_s': float('nan')}, 'my_spec.yaml: duration_s = nan: expected seconds in 1e-6 .. '
                                   '1e6'),
    ({'duration_s': 2e-6}, 'my_spec.yaml: duration_s = 2e-6: shorter than one sample (ts_s = '
                           '1e-05 s)'),
    ({'mode': 'random', 'samples': 1, 'seed': -5}, 'my_spec.yaml: seed = -5: expected a whole '
                                                   'number in 0 .. 4294967295'),
    ({'set': {'piezo.delay_s': 114}}, 'my_spec.yaml: set: /**.piezo.delay_s = 114: expected '
                                      'seconds in 0 .. 0.01'),
    ({'set': {'llrf_node.setpoint_v': 9}}, 'my_spec.yaml: set: llrf_node.setpoint_v = 9: expected '
                                           'volts in 1e5 .. 1e8'),
    ({'parameters': {'piezo.delay_s': {'range': [0.0, 114.0], 'num': 2}}},
     'my_spec.yaml: parameters.piezo.delay_s = 114: expected seconds in 0 .. 0.01'),
])
def test_the_spec_numbers_are_a_runs_unit_and_range_in_one_line(extra, line):
    """The issue's bad numbers in a sweep spec: the declared unit and range of the scenario
    parameter they stand for (the spec's duration_s is a run's run.duration_s)."""
    raw = BASE | {'parameters': {'tuner_node.kp': {'values': [0.25]}}} | extra
    with pytest.raises(ConfigError) as e:
        S.spec_from_mapping(raw, 'my_spec.yaml')
    assert str(e.value) == line


@pytest.mark.slow
def test_vcav_sweep_refuses_a_bad_spec_with_exit_2_and_one_line(tmp_path):
    import subprocess
    import sys

    p = tmp_path / 's.yaml'
    p.write_text('scenario: 1\nmode: random\nsamples: 1\nseed: -5\n'
                 'parameters:\n  tuner_node.kp: {values: [0.25]}\n')
    r = subprocess.run([sys.executable, '-m', 'virtual_cavity.cli', 'sweep', str(p), '--out',
                        str(tmp_path / 'out')], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    assert r.stderr.splitlines() == [f'vcav: error: {p}: seed = -5: expected a whole number in '
                                     '0 .. 4294967295']
    assert not (tmp_path / 'out').exists()


@pytest.mark.slow
def test_grid_and_random_points():
    s = spec(GRID)
    assert S.points(s) == [{'tuner_node.kp': kp, 'tuner_node.ki': ki}
                           for kp in (0.3, 60.0) for ki in (5.0, 500.0)]
    r = spec({'tuner_node.kp': {'range': [0.1, 10.0], 'scale': 'log'},
              '/**.run.seed': {'values': [1, 2, 3]}}, mode='random', samples=50, seed=4)
    pts = S.points(r)
    assert pts == S.points(r) and len(pts) == 50                      # reproducible
    kp = np.array([p['tuner_node.kp'] for p in pts])
    assert kp.min() >= 0.1 and kp.max() <= 10.0 and (kp < 1.0).sum() > 10   # log: half below 1
    assert {p['/**.run.seed'] for p in pts} == {1, 2, 3}
    assert all(type(p['/**.run.seed']) is int for p in pts)


@pytest.mark.slow
def test_rows_against_the_engine_series_and_the_unstable_point_is_a_row():
    s = spec(GRID)
    rows = [S.run_point(s.raw, s.source, i, p) for i, p in enumerate(S.points(s))]
    stable = [r for r in rows if r['status'] == 'completed']
    assert len(stable) == 2 and all(r['stable'] for r in stable)
    bad = [r for r in rows if r['tuner_node.kp'] == 60.0]
    assert all(r['status'] == 'unstable' and not r['stable'] and r['reason'] for r in bad)
    # independent: the same scenario run with its whole series kept, metrics by numpy here
    r0 = rows[0]
    sc = load_scenario(1, {'tuner_node.enable_s': 0.0, 'tuner_node.kp': 0.3, 'tuner_node.ki': 5.0})
    ser = run_inprocess(sc, duration_s=0.04).series
    t, det = ser.data['t_s'], ser.data['detuning_hz']
    w = t >= 0.01 - 1e-12
    assert r0['steps'] == 4000
    assert r0['detuning_rms_hz'] == pytest.approx(math.sqrt(np.mean(det[w] ** 2)), rel=1e-12)
    assert r0['detuning_peak_hz'] == np.max(np.abs(det[w]))
    line = 2 * abs(np.mean(det[w] * np.exp(-2j * np.pi * 80.0 * t[w])))
    assert r0['line_amplitude_hz'] == pytest.approx(line, rel=1e-9)
    assert r0['piezo_peak_v'] == np.max(np.abs(ser.data['piezo_v'][w]))


def _rows(out):
    return S.read_table(out / 'results.csv')


@pytest.mark.slow
def test_pool_and_dask_local_cluster_give_the_same_bits(tmp_path):
    pytest.importorskip('dask.distributed')
    s = spec(GRID)
    S.run_sweep(s, tmp_path / 'one', workers=1)
    S.run_sweep(s, tmp_path / 'pool', workers=2)
    S.run_sweep(s, tmp_path / 'dask', workers=2, scheduler='local')
    one = (tmp_path / 'one' / 'results.csv').read_bytes()
    assert (tmp_path / 'pool' / 'results.csv').read_bytes() == one
    assert (tmp_path / 'dask' / 'results.csv').read_bytes() == one
    rows = _rows(tmp_path / 'one')
    assert [r['point'] for r in rows] == [0, 1, 2, 3]
    assert json.loads((tmp_path / 'dask' / 'sweep.json').read_text())['finished'] is True


@pytest.mark.slow
def test_an_interrupted_sweep_resumes_where_it_stopped(tmp_path):
    s = spec(GRID)
    out = tmp_path / 's'
    with pytest.raises(S.SweepInterrupted):
        raise_after = S.run_sweep(s, out, workers=1, todo_limit=2)
        assert raise_after['finished'] is False
        raise S.SweepInterrupted('stopped')
    assert len(_rows(out)) == 2
    # a line cut by a kill is ignored
    with open(out / 'points.jsonl', 'a') as fh:
        fh.write('{"point": 3, "tuner_n')
    summary = S.run_sweep(s, out, workers=1, resume=True)
    assert summary['resumed_points'] == 2 and summary['new_points'] == 2 and summary['finished']
    S.run_sweep(s, tmp_path / 'fresh', workers=1)
    assert (out / 'results.csv').read_bytes() == (tmp_path / 'fresh' / 'results.csv').read_bytes()
    other = spec({'tuner_node.kp': {'values': [0.4]}})
    with pytest.raises(ConfigError, match='another spec'):
        S.run_sweep(other, out, workers=1, resume=True)


@pytest.mark.slow
def test_cli_sweep(tmp_path, capsys):
    bad = tmp_path / 'bad.yaml'
    bad.write_text(yaml.safe_dump(BASE | {'parameters': {'tuner_node.nope': {'values': [1]}}}))
    assert cli.main(['sweep', str(bad), '--out', str(tmp_path / 'b')]) == 2
    assert 'parameters.tuner_node.nope' in capsys.readouterr().err
    good = tmp_path / 'good.yaml'
    good.write_text(yaml.safe_dump(BASE | {'parameters': GRID}, sort_keys=False))
    assert cli.main(['sweep', str(good), '--out', str(tmp_path / 'g'), '--workers', '1']) == 0
    assert 'M run-steps/s' in capsys.readouterr().out
    assert (tmp_path / 'g' / 'map_tuner_node.kp__tuner_node.ki.png').stat().st_size > 1000
    assert (tmp_path / 'g' / 'distribution.png').is_file()
    rows = _rows(tmp_path / 'g')
    assert {r['status'] for r in rows} == {'completed', 'unstable'}


@pytest.mark.slow
def test_a_failing_point_is_a_row(monkeypatch, tmp_path):
    from virtual_cavity.sim import engine

    real = engine.run_inprocess

    def flaky(sc, **kw):
        if sc.tuner.kp == 60.0:
            raise FloatingPointError('boom')
        return real(sc, **kw)

    monkeypatch.setattr(engine, 'run_inprocess', flaky)
    s = spec(GRID)
    summary = S.run_sweep(s, tmp_path / 'f', workers=1)
    rows = _rows(tmp_path / 'f')
    assert summary['counts'] == {'completed': 2, 'failed': 2} and summary['finished']
    bad = [r for r in rows if r['status'] == 'failed']
    assert all(r['reason'] == 'FloatingPointError: boom' and not r['stable'] for r in bad)


@pytest.mark.slow
def test_a_dead_worker_keeps_the_finished_points(monkeypatch, tmp_path):
    import os

    real = S.run_point

    def dying(raw, src, index, values):
        if index == 3:
            os._exit(1)                     # the worker process dies (as SIGKILL would)
        return real(raw, src, index, values)

    s = spec(GRID)
    S.run_sweep(s, tmp_path / 'fresh', workers=1)
    monkeypatch.setattr(S, 'run_point', dying)      # the forked workers inherit it
    with pytest.raises(S.SweepInterrupted, match='worker process died'):
        S.run_sweep(s, tmp_path / 'd', workers=2)
    kept = _rows(tmp_path / 'd')
    fresh = {r['point']: r for r in _rows(tmp_path / 'fresh')}
    assert len(kept) < 4 and all(r == fresh[r['point']] for r in kept)
    monkeypatch.setattr(S, 'run_point', real)
    S.run_sweep(s, tmp_path / 'd', workers=2, resume=True)
    assert (tmp_path / 'd' / 'results.csv').read_bytes() == \
        (tmp_path / 'fresh' / 'results.csv').read_bytes()


@pytest.mark.slow
def test_ctrl_c_keeps_the_finished_points_and_resume_completes(tmp_path):
    import signal
    import subprocess
    import sys
    import time

    spec_file = tmp_path / 'long.yaml'
    spec_file.write_text(yaml.safe_dump(BASE | {'duration_s': 0.2, 'parameters': {
        'tuner_node.kp': {'range': [0.2, 1.0], 'num': 40}}}, sort_keys=False))
    out = tmp_path / 'c'
    cmd = [sys.executable, '-m', 'virtual_cavity.cli', 'sweep', str(spec_file), '--out', str(out),
           '--no-figures']
    # SIGINT as in a terminal's foreground job: a suite started from a script in the
    # background inherits SIGINT ignored, and Python then keeps it ignored (no Ctrl-C at all)
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        t0 = time.time()
        while time.time() - t0 < 60:
            if (out / 'points.jsonl').exists() and (out / 'points.jsonl').read_text().count('\n') >= 2:
                break
            time.sleep(0.05)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    assert '--resume' in err
    kept = _rows(out)
    assert 2 <= len(kept) < 40
    assert cli.main(['sweep', str(spec_file), '--out', str(out), '--resume', '--no-figures']) == 0
    rows = _rows(out)
    assert [r['point'] for r in rows] == list(range(40))
    assert all(rows[r['point']] == r for r in kept)


@pytest.mark.slow
def test_parquet_table_is_the_csv_table(tmp_path):
    pq = pytest.importorskip('pyarrow.parquet')
    s = spec(GRID)
    S.run_sweep(s, tmp_path / 'p', workers=1)
    csv_rows = _rows(tmp_path / 'p')
    table = pq.read_table(tmp_path / 'p' / 'results.parquet').to_pylist()
    assert len(table) == len(csv_rows) == 4
    for a, b in zip(table, csv_rows):
        assert a.keys() == b.keys()
        for k in a:
            if isinstance(a[k], float) and math.isnan(a[k]):
                assert math.isnan(b[k])
            else:
                assert a[k] == b[k] or (a[k] is None and b[k] == ''), (k, a[k], b[k])
