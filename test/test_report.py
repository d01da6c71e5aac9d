"""vcav report: from a bag alone, with and without the provenance and status records."""
import json
import os

import pytest

from virtual_cavity.cli import main
from virtual_cavity.lockstep import topics as T
from virtual_cavity.storage.bag import BagWriter, read_raw_messages


def _run(tmp_path):
    out = tmp_path / 'run'
    assert main(['run', '1', '--engine', 'inprocess', '--duration', '0.05', '--out', str(out),
                 '--quiet', '--no-figures', '--no-open-loop']) == 0
    return out


@pytest.mark.slow
def test_report_of_a_run_bag_names_what_it_writes_and_no_nan(tmp_path, capsys):
    out = _run(tmp_path)
    capsys.readouterr()
    rep = tmp_path / 'rep'
    assert main(['report', str(out / 'bag'), '--out', str(rep), '--no-figures']) == 0
    text = capsys.readouterr().out
    assert 'nan s wall' not in text and 'nan x real time' not in text
    assert 'simulated 0.05 s (from the recording)' in text
    assert 'params_from_bag.yaml' in text and 'series.npz' not in text and 'params.yaml,' not in text
    assert (rep / 'params_from_bag.yaml').is_file() and not (rep / 'series.npz').exists()
    doc = json.loads((rep / 'metrics.json').read_text())
    ran = json.loads((out / 'metrics.json').read_text())
    assert doc['wall_time_s'] is None and doc['status'] == 'completed'
    assert doc['metrics']['detuning_rms_hz'] == ran['metrics']['detuning_rms_hz']


@pytest.mark.slow
def test_report_of_a_bag_without_provenance(tmp_path, capsys):
    out = _run(tmp_path)
    ran = json.loads((out / 'metrics.json').read_text())
    bare = tmp_path / 'bare'
    with BagWriter(bare) as w:      # the messages only, as another tool might copy them
        seen = set()
        for topic, typ, t, raw in read_raw_messages(out / 'bag'):
            if topic not in seen:
                w.add_topic(topic, typ)
                seen.add(topic)
            w.write(topic, raw, t)
    assert T.PROBE in seen
    capsys.readouterr()
    rc = main(['report', str(bare), '--out', str(tmp_path / 'rep'), '--no-figures'])
    cap = capsys.readouterr()
    assert rc == 0
    assert 'no run_provenance record' in cap.err and 'no run_status record' in cap.err
    assert 'scenario ? ()' not in cap.out and 'scenario unknown' in cap.out
    doc = json.loads((tmp_path / 'rep' / 'metrics.json').read_text())
    assert doc['status'] == 'unknown'
    # scenario 1 uses the default set point and settle window: the same numbers of the field
    # (its truth is in the bag); the true detuning needs the static detuning of the provenance,
    # so the report says it took the LLRF's estimate instead
    assert doc['metrics']['amplitude_error_rel_rms'] == ran['metrics']['amplitude_error_rel_rms']
    assert 'does not hold the truth of detuning_hz' in cap.err
    assert doc['metrics']['detuning_rms_hz'] != ran['metrics']['detuning_rms_hz']
    assert doc['metrics']['detuning_rms_hz'] == pytest.approx(ran['metrics']['detuning_rms_hz'],
                                                              rel=0.5)


@pytest.mark.slow
def test_long_run_spectrum_figure_uses_the_full_rate_spectrum(tmp_path, monkeypatch):
    """A long run keeps a decimated series; its spectrum figure must come from the streamed
    full-rate spectrum (a Welch of the decimated samples with the full-rate Ts puts the peaks
    at 10x their frequency)."""
    import numpy as np

    from virtual_cavity.analysis import figures, metrics as mx
    from virtual_cavity.cli import run as cli_run
    from virtual_cavity.sim.config import load_scenario
    from virtual_cavity.sim.engine import run_inprocess

    monkeypatch.setattr(cli_run, 'LONG_RUN_SAMPLES', 20_000)       # 0.2 s: this run is "long"
    seen = {}
    real = figures.run_figures

    def spy(ser, sc, out, open_loop=None, spectrum=None, open_loop_spectrum=None):
        seen.update(ser=ser, spectrum=spectrum)
        return real(ser, sc, out, open_loop, spectrum, open_loop_spectrum)
    monkeypatch.setattr(figures, 'run_figures', spy)
    assert main(['run', '1', '--engine', 'inprocess', '--duration', '0.6', '--out',
                 str(tmp_path / 'long'), '--quiet', '--no-open-loop']) == 0
    assert (tmp_path / 'long' / 'detuning_spectrum.png').is_file()
    sc = load_scenario(1)
    full = run_inprocess(sc, 0.6).series
    w = full.t_s >= sc.run.settle_s
    f_ref, a_ref = mx.spectrum(full.detuning_hz[w], full.ts_s)

    def peak(f, a):
        k = (f > 20) & (f <= 1000)
        return f[k][np.argmax(a[k])]
    f_fig, a_fig = figures.spectrum_of(seen['ser'], sc.run.settle_s, seen['spectrum'])
    assert len(seen['ser']) < len(full)                          # the series was decimated
    assert abs(peak(f_fig, a_fig) - peak(f_ref, a_ref)) <= f_ref[1] - f_ref[0]
    # what the figure showed before: the decimated samples taken at the full-rate Ts
    f_bad, a_bad = figures.spectrum_of(seen['ser'], sc.run.settle_s, None)
    assert abs(peak(f_bad, a_bad) - peak(f_ref, a_ref)) > 5 * (f_ref[1] - f_ref[0])


def test_external_roles_are_named_in_the_description():
    from virtual_cavity.cli import external_description

    assert external_description('ADRC / PI + adaptive feedforward', ('llrf',)) == \
        'external RF controller / PI + adaptive feedforward'
    assert external_description('PI / PI', ('tuner',)) == 'PI / external tuner'
    assert external_description('PI / PI', ('llrf', 'tuner')) == \
        'external RF controller / external tuner'
    assert external_description('my run', ('tuner',)) == 'my run; external: tuner'


@pytest.mark.slow
def test_start_up_figure_covers_the_ramp_and_measures_against_the_set_point(tmp_path):
    import numpy as np

    from virtual_cavity.analysis import figures, metrics as mx
    from virtual_cavity.sim.config import load_scenario
    from virtual_cavity.sim.engine import run_inprocess

    sc = load_scenario(5)
    t_end = figures.start_up_window_s(sc, 1.0)
    # the whole ramp (0.1 s), the tuner closing (0.12 s) and the metrics window start (0.3 s)
    assert t_end >= 1.1 * sc.run.settle_s > sc.tuner.enable_s > sc.llrf.setpoint_ramp_s
    assert figures.start_up_window_s(sc, 0.05) == 0.05
    ser = run_inprocess(sc, 0.15).series
    mag, amp, ph = figures.setpoint_errors(ser, sc)
    ramp = (ser.t_s > 0.01) & (ser.t_s < sc.llrf.setpoint_ramp_s)
    # against the set point of the same instant the ADRC follows the ramp closely ...
    assert np.nanmax(np.abs(amp[ramp])) < 5e-3 and np.nanmax(np.abs(ph[ramp])) < 2.0
    # ... against the final set point (what the figure showed before) it is tens of percent off
    amp_final, _ = mx.field_errors(ser, sc.llrf.setpoint_v, sc.llrf.setpoint_phase_deg)
    assert np.max(np.abs(amp_final[ramp])) > 0.5
    assert mag[np.searchsorted(ser.t_s, 0.05)] == pytest.approx(0.5 * sc.llrf.setpoint_v, rel=1e-6)
    path = figures.start_up(ser, sc, tmp_path / 'filling.png')
    assert path.stat().st_size > 10_000


@pytest.mark.slow
def test_peak_forward_power_is_in_the_metrics_of_every_run(tmp_path):
    import numpy as np

    from virtual_cavity.model.cavity import constants, powers_w
    from virtual_cavity.sim.config import load_scenario
    from virtual_cavity.sim.series import Series

    out = _run(tmp_path)
    doc = json.loads((out / 'metrics.json').read_text())
    ser = Series.load(out / 'series.npz')
    sc = load_scenario(1)
    c = constants(sc.plant.electrical)
    p = [powers_w(c, 0j, f, sc.plant.electrical.f_rf_hz)['forward'] for f in ser.forward]
    assert doc['metrics']['forward_power_peak_w'] == pytest.approx(max(p), rel=1e-12)
    assert max(p) > 1e3       # the step to 9 MV of scenario 1's PI (more than the CW 1.1 kW)
    rep = tmp_path / 'rep'    # and from the bag alone
    assert main(['report', str(out / 'bag'), '--out', str(rep), '--no-figures']) == 0
    again = json.loads((rep / 'metrics.json').read_text())['metrics']['forward_power_peak_w']
    assert again == doc['metrics']['forward_power_peak_w'] and np.isfinite(again)


@pytest.mark.slow
def test_progress_is_a_line_every_few_seconds_in_a_log(monkeypatch, caplog, capsys):
    import logging

    from virtual_cavity import logconfig
    from virtual_cavity.sim import progress
    from virtual_cavity.sim.config import load_scenario
    from virtual_cavity.sim.engine import run_inprocess

    monkeypatch.setattr(progress, 'LOG_INTERVAL_S', 0.0)       # every block
    with caplog.at_level(logging.INFO, logger='virtual_cavity.sim.progress'):
        run_inprocess(load_scenario(1), 0.05, progress=True, block_steps=1000)
        lines = [x for x in caplog.messages if x.startswith('scenario 1:')]
        assert len(lines) >= 5 and lines[-1].startswith('scenario 1: 5000/5000 steps (100 %)')
        caplog.clear()
        run_inprocess(load_scenario(1), 0.01, progress=False)         # --quiet: nothing
        assert not any(x.startswith('scenario 1:') for x in caplog.messages)
    # the command line shows them on stderr, one plain line each; --quiet hides them
    capsys.readouterr()
    logconfig.configure()
    run_inprocess(load_scenario(1), 0.01, progress=True, block_steps=1000)
    assert 'scenario 1: 1000/1000 steps (100 %), ' in capsys.readouterr().err.splitlines()[-1]
    logconfig.configure(quiet=True)
    run_inprocess(load_scenario(1), 0.01, progress=True, block_steps=1000)
    assert 'scenario 1:' not in capsys.readouterr().err
    logconfig.configure()               # as any vcav command leaves it


def test_distributed_runs_are_isolated_by_default():
    from virtual_cavity.orchestration.orchestrate import isolation

    dom, rng, note = isolation((), None, env={}, pid=4237)
    assert (dom, rng) == (137, 'LOCALHOST') and 'ROS_DOMAIN_ID=137' in note
    # the environment, --domain and an external node of yours decide otherwise
    assert isolation((), None, env={'ROS_DOMAIN_ID': '7'})[:2] == (None, None)
    assert isolation((), 42, env={'ROS_DOMAIN_ID': '7'})[:2] == (42, None)
    assert isolation(('llrf',), None, env={})[:2] == (None, None)
    assert isolation((), None, env={'ROS_AUTOMATIC_DISCOVERY_RANGE': 'SUBNET'}, pid=1)[:2] == \
        (101, None)


@pytest.mark.slow
@pytest.mark.parametrize('env, domain, want', [
    ({}, None, 'isolated'),                         # own domain id, localhost discovery
    ({'ROS_DOMAIN_ID': '7'}, None, 'environment'),  # the shell's domain
    ({'ROS_DOMAIN_ID': '7'}, 42, 'option'),         # --domain
])
def test_vcav_replay_is_isolated_like_vcav_run(tmp_path, capsys, monkeypatch, env, domain, want):
    import virtual_cavity.cli.replay as R          # where vcav replay calls run_replay
    from virtual_cavity.sim.config import load_scenario
    from virtual_cavity.sim.engine import run_inprocess
    from virtual_cavity.sim.recording import write_series_bag

    for k in ('ROS_DOMAIN_ID', 'ROS_AUTOMATIC_DISCOVERY_RANGE'):
        monkeypatch.delenv(k, raising=False)
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    sc = load_scenario(1)
    bag = write_series_bag(tmp_path / 'bag', sc, run_inprocess(sc, 0.001).series)
    seen = {}

    def fake_run_replay(*a, **kw):
        seen.update(kw)
        raise KeyboardInterrupt
    monkeypatch.setattr(R, 'run_replay', fake_run_replay)
    argv = ['replay', str(bag), '--out', str(tmp_path / 'r'), '--quiet']
    if domain is not None:
        argv += ['--domain', str(domain)]
    assert main(argv) == 130
    err = capsys.readouterr().err
    own = 100 + os.getpid() % 100
    if want == 'isolated':
        assert (seen['domain_id'], seen['discovery_range']) == (own, 'LOCALHOST')
        assert f'isolated run: ROS_DOMAIN_ID={own}, localhost discovery' in err
    elif want == 'environment':
        assert (seen['domain_id'], seen['discovery_range']) == (None, None)
        assert "ROS_DOMAIN_ID=7 (the environment's)" in err
    else:
        assert (seen['domain_id'], seen['discovery_range']) == (42, None)
        assert 'ROS_DOMAIN_ID=42 (--domain)' in err
