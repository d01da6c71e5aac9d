"""The tuner comparison (virtual_cavity.analysis.tuner_study) under the tuning rule: the grid
that moves down until a point is admissible, the interior optimum it then finds, a real tuning
whose chosen point the linearised loop admits, and the ranking with its confidence intervals."""
import math

import numpy as np
import pytest

from virtual_cavity.analysis import seeded as SD
from virtual_cavity.analysis import tuner_study as TS
from virtual_cavity.analysis import tuning as tu
from virtual_cavity.analysis.loop_analysis import tuner_loop


def test_a_grid_without_an_admissible_point_moves_down_then_finds_the_interior_optimum():
    calls = []

    def evaluate(p):
        calls.append(dict(p))
        s = math.log(p['x'] / 0.1) ** 2 + math.log(p['y'] / 20.0) ** 2
        return {'admissible': p['x'] <= 0.3, 'score': s}

    res, retreats, rows = TS.tune_family(evaluate, {'x': [1.0, 2.0, 4.0], 'y': [10.0, 20.0, 40.0]},
                                         {'x': (1e-3, 1e3), 'y': (1.0, 1e3)})
    # one span down: x 0.25, 0.5, 1 (0.25 admissible, on the low edge: extended to 0.125 and
    # 0.0625), y 2.5, 5, 10 (10 on the high edge: extended to 20 and 40)
    assert retreats == 1 and res.best == pytest.approx({'x': 0.125, 'y': 20.0})
    assert res.interior and res.best['x'] <= 0.3
    assert len(rows) == len(calls)                           # no point evaluated twice
    assert len({tuple(sorted(c.items())) for c in calls}) == len(calls)


def test_an_axis_at_its_bound_stays_while_the_others_move_down():
    res, retreats, _ = TS.tune_family(
        lambda p: {'admissible': p['x'] <= 0.3, 'score': p['x'] + p['y']},
        {'x': [1.0, 2.0, 4.0], 'y': [1.0, 2.0, 4.0]}, {'x': (1e-3, 1e3), 'y': (1.0, 1e3)})
    # y one span down would leave its bound (1): it keeps its grid, x moves (0.25, 0.5, 1)
    assert retreats == 1 and res.axes['y'] == [1.0, 2.0, 4.0] and res.axes['x'][-1] == 1.0
    assert res.best['y'] == 1.0 and 'y' in res.at_bound and res.best['x'] <= 0.3


@pytest.mark.slow
def test_a_real_tuning_chooses_an_admissible_interior_point(tmp_path):
    """PI at 114 us on short runs: the chosen point passes the rule on an independent
    linearised loop and is inside its final grid (or the result names the bound); the scored
    figure is the mean of the scoring runs."""
    cfg = {'training_seeds': [101], 'scoring_seeds': [1, 2], 'duration_s': 0.25,
           'settle_s': 0.15, 'open_loop': {}}
    r = TS.family_task('pi', 114, cfg)
    t = r['tuning']
    assert t['best'] is not None
    sc = SD.with_overrides(TS.base_scenario(114), {**TS.FAMILIES['pi'][1], **t['best']})
    ok, why = tu.admits(tuner_loop(sc).margins())
    assert ok, why
    for k, v in t['best'].items():
        inside = min(t['axes'][k]) < v < max(t['axes'][k])
        assert inside or k in t['at_bound'], (k, v, t['axes'][k])
    best_rows = [x for x in t['rows'] if x['admissible']]
    assert t['best_row']['score'] == min(x['score'] for x in best_rows)
    s = TS.summary(r['tuned'])
    for k in (SD.SCORE, 'detuning_rms_hz'):
        assert s[k][0] == pytest.approx(np.mean([x[k] for x in r['tuned']]), rel=1e-15)
    assert SD.SCORE == 'detuning_sd_hz' and s[SD.SCORE][0] < s['detuning_rms_hz'][0]
    assert [x['seed'] for x in r['tuned']] == [1, 2]
    assert r['paper']['margins']['admissible']              # the paper's PI: 5.73 dB


def _row(seed, sd):
    # the study scores the standard deviation; the RMS about zero holds the 1.72 Hz mean too
    return {'seed': seed, 'stable': True, 'status': 'completed', 'detuning_sd_hz': sd,
            'detuning_rms_hz': float(np.hypot(sd, 1.72)), 'detuning_peak_hz': 3 * sd,
            'line_amplitude_hz': 0.1, 'detuning_mean_hz': 1.72}


def _task(name, delay, sd, paper=None):
    runs = [_row(s + 1, v) for s, v in enumerate(sd)]
    prow = None if paper is None else {
        'point': {}, 'margins': {'admissible': True, 'gain_margin_db': 5.7,
                                 'phase_margin_deg': 32.0, 'reason': ''},
        'runs': [_row(x['seed'], v) for x, v in zip(runs, paper)]}
    return {'name': name, 'delay_us': delay, 'wall_s': 1.0, 'tuned': runs, 'paper': prow,
            'tuning': {'best': {'tuner_node.kp': 0.5}, 'interior': True, 'at_bound': [],
                       'extensions': 0, 'retreats': 0, 'axes': {}, 'points': 9, 'rows': [],
                       'best_row': {'gain_margin_db': 6.0, 'phase_margin_deg': 40.0}}}


def test_the_ranking_and_its_intervals():
    rng = np.random.default_rng(3)
    base = 2.0 + 0.05 * rng.standard_normal(10)
    pi = base + 0.002 * rng.standard_normal(10)            # PI and ADRC: 0.001 Hz apart, noisy
    adrc = base + 0.001 + 0.01 * rng.standard_normal(10)
    kal = base - 0.2 + 0.01 * rng.standard_normal(10)      # clearly the best
    res = TS.collect([_task('pi', 114, pi, paper=pi + 0.1), _task('adrc', 114, adrc),
                      _task('pi_kalman', 114, kal)])
    comp = TS.compare(res, [114])[114]
    order = sorted([('pi', pi.mean()), ('adrc', adrc.mean()), ('pi_kalman', kal.mean())],
                   key=lambda x: x[1])
    assert comp['ranking'] == [n for n, _ in order] and comp['ranking'][0] == 'pi_kalman'
    nxt = {'pi': pi, 'adrc': adrc}[comp['ranking'][1]]
    want = tu.paired_difference(nxt, kal)
    assert comp['next_minus_best'] == want and want.resolved
    assert comp['paper_pi_minus_best'] == tu.paired_difference(pi + 0.1, kal)
    assert comp['paper_minus_tuned']['pi'].mean == pytest.approx(0.1, abs=1e-12)
    pi_adrc = tu.paired_difference(adrc, pi)
    assert not pi_adrc.resolved                             # the pair the report must flag
    meta = {'training_seeds': [101, 102], 'scoring_seeds': list(range(1, 11)), 'duration_s': 10.0,
            'settle_s': 0.3, 'wall_s': 600.0, 'workers': 2, 'runs': 100, 'margins': 20,
            'reused': 0, 'tasks': 3, 'task_wall_s': 900.0, 'open_loop_rms_hz': (2.9, 0.1),
            'open_loop_sd_hz': (2.2, 0.1),
            'mean_range_hz': [1.71, 1.73]}
    text = '\n'.join(TS.report_lines(res, TS.compare(res, [114]), [114], meta))
    assert 'a run from scratch about 8 min on 2 worker processes' in text and 'this run took 10.0 min' in text
    assert f'PI + Kalman canceller ({kal.mean():.3f} +- {kal.std(ddof=1):.3f})' in text
    assert want.text() in text
    # a ranking that rests on a difference inside its interval says so
    two = TS.collect([_task('pi', 114, pi), _task('adrc', 114, adrc)])
    c2 = TS.compare(two, [114])[114]
    assert not c2['next_minus_best'].resolved
    assert '**inside the interval**' in '\n'.join(TS.report_lines(two, {114: c2}, [114], meta))


def test_an_unstable_scoring_run_leaves_the_controller_out_of_the_ranking():
    t = _task('adrc', 114, [1.0] * 10)
    t['tuned'][3] = dict(t['tuned'][3], stable=False, status='limit_cycle')
    res = TS.collect([_task('pi', 114, [2.0] * 10), t])
    assert TS.compare(res, [114])[114]['ranking'] == ['pi']
    assert TS._cell(res['adrc'][114]['summary']) == '9 of 10 stable (limit_cycle)'


def test_tuned_point_reads_the_studys_json():
    study = {'results': {'pi': {'by_delay': {'114': {'tuning': {'best': {'tuner_node.kp': 0.4}}}}}}}
    assert TS.tuned_point(study, 'pi', 114) == {'tuner_node.kp': 0.4}
    assert TS.tuned_point(study, 'pi', 254) is None and TS.tuned_point({}, 'adrc', 114) is None
