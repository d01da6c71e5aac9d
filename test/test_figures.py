"""The figures read as a control engineer reads them: every axis with its quantity and unit, a
title naming the scenario and its controllers, legends, no curve outside its axes (nothing
clipped), spectra on log axes, set points drawn.  Each figure function is called on a short run
and the figures are inspected as they are saved."""
import dataclasses
import re
from pathlib import Path

import numpy as np
import pytest
from matplotlib.figure import Figure

UNIT = re.compile(r'\[[^\]]+\]|relative|dB|^points$|^answers$')   # counts: no unit


@pytest.fixture
def saved(monkeypatch):
    """{file name: Figure} of every figure saved while the test runs."""
    figs = {}
    real = Figure.savefig

    def spy(self, fname, *a, **k):
        figs[Path(str(fname)).name] = self
        return real(self, fname, *a, **k)
    monkeypatch.setattr(Figure, 'savefig', spy)
    return figs


def _texts(fig) -> str:
    parts = [fig._suptitle.get_text() if fig._suptitle else '']
    for ax in fig.axes:
        parts.append(ax.get_title())
        leg = ax.get_legend()
        if leg is not None:
            parts += [t.get_text() for t in leg.get_texts()]
    return '\n'.join(parts)


def _check(fig, name: str, scenario_words=()):
    """Units on every axis that carries data, legends where several curves share one, and every
    curve inside its axes."""
    data_axes = [ax for ax in fig.axes if ax.get_lines() or ax.collections or ax.patches]
    assert data_axes, name
    assert any(UNIT.search(ax.get_xlabel()) for ax in data_axes), f'{name}: no x unit'
    for ax in data_axes:
        if not ax.get_ylabel():        # a colour bar's axes
            continue
        assert UNIT.search(ax.get_ylabel()), f'{name}: y label {ax.get_ylabel()!r} has no unit'
        lines = [ln for ln in ax.get_lines() if ln.get_transform() is ax.transData]
        if len(lines) > 1:
            assert ax.get_legend() is not None or any(
                a.get_legend() is not None for a in fig.axes), f'{name}: curves without a legend'
        lo, hi = ax.get_ylim()
        for ln in lines:
            y = np.asarray(ln.get_ydata(), dtype=float)
            y = y[np.isfinite(y)]
            if len(y):
                tol = 1e-9 * max(abs(lo), abs(hi), 1e-300)
                assert lo - tol <= y.min() and y.max() <= hi + tol, \
                    f'{name}: curve {ln.get_label()!r} clipped ({y.min():g}..{y.max():g} ' \
                    f'outside {lo:g}..{hi:g})'
    text = _texts(fig)
    for w in scenario_words:
        assert w in text, f'{name}: {w!r} not in its titles or legends'


@pytest.mark.slow
def test_run_figures(tmp_path, saved):
    from virtual_cavity.analysis.figures import run_figures
    from virtual_cavity.sim.config import load_scenario
    from virtual_cavity.sim.engine import open_loop_variant, run_inprocess

    sc = load_scenario(5)
    ser = run_inprocess(sc, 0.4).series
    ol = run_inprocess(open_loop_variant(sc), 0.4).series
    run_figures(ser, sc, tmp_path, ol)
    assert set(saved) == {'filling.png', 'detuning_time.png', 'detuning_spectrum.png'}
    for name, fig in saved.items():
        _check(fig, name, ('scenario 5', 'ADRC', 'PI + adaptive feedforward'))
    # the start-up: set point drawn, metrics window and tuner closing in the legend, the
    # forward power's peak marked
    text = _texts(saved['filling.png'])
    assert 'set point (9 MV' in text and 'metrics window (t >= 0.3 s)' in text
    assert 'tuner loop closes (0.12 s)' in text
    assert any(t.get_text().startswith('peak ') for t in saved['filling.png'].axes[3].texts)
    # the detuning in time: the RMS of each run over the window, as the metrics compute it
    w = ser.t_s >= sc.run.settle_s
    rms = float(np.sqrt(np.mean(ser.detuning_hz[w] ** 2)))
    assert f'RMS {rms:.3g} Hz' in _texts(saved['detuning_time.png'])
    # the spectrum: log-log, and the closed / open ratio in dB
    spec, ratio = saved['detuning_spectrum.png'].axes
    assert spec.get_xscale() == spec.get_yscale() == 'log' and ratio.get_xscale() == 'log'
    assert '80 Hz microphonics line' in _texts(saved['detuning_spectrum.png'])


@pytest.mark.slow
def test_rf_effects_figures(tmp_path, saved):
    from virtual_cavity.analysis import rf_effects as R

    R.fig_beam(R.beam_runs(0.75), tmp_path / 'beam_loading.png')
    R.fig_quench(R.quench_run(), tmp_path / 'quench.png')
    _check(saved['beam_loading.png'], 'beam_loading.png', ('scenario beam', 'RF PI', 'RF ADRC'))
    _check(saved['quench.png'], 'quench.png',
           ('scenario quench', 'quench onset', 'detector trips', 'set point 9 MV'))
    for ax in saved['beam_loading.png'].axes:      # the legends stay inside their axes
        leg = ax.get_legend()
        if leg is not None:
            fig = saved['beam_loading.png']
            fig.canvas.draw()
            box, frame = leg.get_window_extent(), ax.get_window_extent()
            assert frame.x0 - 1 <= box.x0 and box.x1 <= frame.x1 + 1


@pytest.mark.slow
def test_sweep_figures_name_the_units_and_the_scenario(tmp_path, saved):
    from virtual_cavity.analysis.sweep_figures import axis_label, write_figures
    from virtual_cavity.sim import sweep as S

    assert axis_label('/**.piezo.delay_s') == 'piezo.delay_s [s]'
    assert axis_label('tuner_node.kp') == 'tuner_node.kp [V/Hz]'
    assert axis_label('/**.microphonics.line_hz') == 'microphonics.line_hz [Hz]'
    assert axis_label('llrf_node.algorithm') == 'llrf_node.algorithm'
    spec_file = tmp_path / 'spec.yaml'
    spec_file.write_text('scenario: 1\nduration_s: 0.2\nsettle_s: 0.1\nmode: grid\n'
                         'parameters:\n  tuner_node.kp: {values: [0.3, 1.0]}\n'
                         '  /**.piezo.delay_s: {values: [0.0, 0.000114]}\n'
                         'maps: [[tuner_node.kp, /**.piezo.delay_s]]\n')
    spec = S.load_spec(spec_file)
    S.run_sweep(spec, tmp_path / 'out', workers=1)
    rows = S.read_table(tmp_path / 'out' / 'results.csv')
    write_figures(spec, rows, tmp_path / 'out')
    fig = saved['map_tuner_node.kp__piezo.delay_s.png']
    ax = fig.axes[0]
    assert ax.get_xlabel() == 'tuner_node.kp [V/Hz]' and ax.get_ylabel() == 'piezo.delay_s [s]'
    assert 'scenario 1 (PI / PI)' in ax.get_title() and 't >= 0.1 s' in ax.get_title()
    _check(saved['distribution.png'], 'distribution.png', ('scenario 1 (PI / PI)',))


@pytest.mark.slow
def test_paper_filling_figure_shows_the_whole_phase_error(tmp_path, saved):
    from virtual_cavity.paper.figures import fig_filling
    from virtual_cavity.paper.runs import run_all
    from virtual_cavity.paper.specs import build_specs

    specs = [s for s in build_specs(0.05, (200.0, 2000.0), (200.0, 2000.0),
                                    rf_matched_kp_rad_s=1941.0)
             if s.key in ('fill_s1', 'fill_s2', 'fill_s3', 'fill_ol_pi', 'fill_ol_adrc',
                          'start_s1', 'start_s2')]
    specs = [dataclasses.replace(s, duration_s=0.03) if s.kind == 'start' else s for s in specs]
    R = run_all(specs, 1)
    fig_filling(R, tmp_path / 'filling.png')
    fig = saved['filling.png']
    _check(fig, 'paper filling.png', ('scenario 1', 'scenario 2', 'scenario 3', 'set point 9 MV',
                                      'real start-up'))
    # linear phase axes (a symmetric log axis hid the tuner's effect); the whole-run panel
    # holds the first millisecond's error (tens of degrees), the tail panel starts after it
    fills = [R[k]['fill'] for k in R if k.startswith('fill')]
    peak = max(np.nanmax(np.abs(f['ph'])) for f in fills)
    whole, tail = fig.axes[2], fig.axes[4]
    assert whole.get_yscale() == tail.get_yscale() == 'linear'
    assert peak > 10 and whole.get_ylim()[1] >= np.nanmax([np.max(f['ph']) for f in fills])
    late = max(np.nanmax(np.abs(f['ph'][f['t_s'] >= 0.1 * f['t_s'][-1]])) for f in fills)
    assert max(abs(x) for x in tail.get_ylim()) < 2 * late + 1e-9


@pytest.mark.slow
def test_latency_histogram_shows_every_answer_on_log_axes(tmp_path, saved):
    from virtual_cavity.analysis.figures import latency_histogram

    rng = np.random.default_rng(1)
    lat = np.concatenate([rng.lognormal(np.log(250e-6), 0.5, 2000), [0.12]])   # one 120 ms
    latency_histogram(lat, tmp_path / 'tuner_latency.png', 1000.0, 'scenario realtime (PI / PI)')
    fig = saved['tuner_latency.png']
    ax = fig.axes[0]
    assert ax.get_xscale() == ax.get_yscale() == 'log'
    lo, hi = ax.get_xlim()
    assert lo <= 1e6 * lat.min() and 1e6 * lat.max() <= hi          # nothing clipped
    counts = sum(p.get_height() for p in ax.patches)
    assert counts == len(lat)
    late = int(np.count_nonzero(lat > 1e-3))
    assert f'{len(lat)} answers applied, {late} later than the period' in ax.get_title()
    _check(fig, 'tuner_latency.png', ('scenario realtime', 'p50', 'tuner period 1000 us'))
    latency_histogram([], tmp_path / 'none.png', 1000.0, 'scenario realtime')
    assert 'no tuner answer was applied' in saved['none.png'].axes[0].get_title()


def _docs_json(name):
    import json
    return json.loads((Path(__file__).resolve().parent.parent / 'docs' / name).read_text())


@pytest.mark.slow
def test_tuner_study_figure_from_its_results(tmp_path, saved):
    from virtual_cavity.analysis.tuner_study import figure, results_from_json

    d = _docs_json('tuner_study/tuner_study.json')
    res = results_from_json(d)
    ol = d['meta']['open_loop_sd_hz']
    figure(res, d['meta']['delays_us'], tmp_path / 'rms_vs_delay.png', ol,
           d['meta']['duration_s'], len(d['meta']['scoring_seeds']))
    fig = saved['rms_vs_delay.png']
    _check(fig, 'rms_vs_delay.png', ('scenario 1', f'tuner open loop {ol[0]:.2f} Hz', '114 us',
                                     f"{len(d['meta']['scoring_seeds'])} scoring seeds"))
    assert 'mean +- sd over the scoring seeds' in fig.axes[0].get_ylabel()
    ax = fig.axes[0]
    fig.canvas.draw()         # the legend beside the axes, not over the curves
    assert ax.get_legend().get_window_extent().x0 >= ax.get_window_extent().x1
    assert ax.get_ylim()[1] > ol[0]


@pytest.mark.slow
def test_noncollocated_figure_keeps_its_tick_labels(tmp_path):
    from PIL import Image

    from virtual_cavity.analysis.noncollocated import figure

    d = _docs_json('noncollocated/noncollocated.json')
    c = d['controllers']
    path = tmp_path / 'noncollocated.png'
    figure([p['label'] for p in d['patterns']], [c[n]['label'] for n in c],
           [c[n]['cells'] for n in c], path)
    # the x label is drawn near the bottom and the last rows are the white padding: no text is
    # cut by the image's edge (the rotated tick labels were)
    img = np.asarray(Image.open(path).convert('L'))
    assert (img[-25:] < 128).any() and (img[-3:] > 250).all()
