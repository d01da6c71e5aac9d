"""What the studies tune and score with (virtual_cavity.analysis.seeded): a run's row against the
whole series of the same run, the pairing of controllers on a seed, the margins under the rule,
the evaluator of a grid point and the pool."""
import math

import numpy as np
import pytest

from virtual_cavity.analysis import seeded as SD
from virtual_cavity.analysis import tuning as tu
from virtual_cavity.analysis.loop_analysis import tuner_loop
from virtual_cavity.sim.config import load_scenario
from virtual_cavity.sim.engine import run_inprocess

DURATION_S, SETTLE_S = 0.25, 0.15


def test_the_seeds_and_the_runs_follow_the_rules_of_the_studies():
    assert not set(SD.TRAINING_SEEDS) & set(SD.SCORING_SEEDS)
    assert len(SD.SCORING_SEEDS) >= 10 and SD.DURATION_S >= 10.0


@pytest.mark.slow
def test_a_runs_row_is_its_series_over_the_window():
    sc = load_scenario(1)
    row = SD.run_seed(sc, 7, DURATION_S, SETTLE_S)
    ser = run_inprocess(SD.with_overrides(sc, {SD.SEED: 7}), duration_s=DURATION_S).series
    w = ser.t_s >= SETTLE_S - 1e-12
    det = ser.detuning_hz[w]
    assert row['status'] == 'completed' and row['stable'] and row['seed'] == 7
    assert row['detuning_rms_hz'] == pytest.approx(math.sqrt(np.mean(det ** 2)), rel=1e-9)
    assert row['detuning_mean_hz'] == pytest.approx(np.mean(det), rel=1e-9)
    assert row[SD.SCORE] == pytest.approx(np.std(det), rel=1e-7)     # the score: sd, not RMS
    assert abs(np.mean(det)) > 0.2 * np.std(det)                   # and here they differ
    assert row['detuning_peak_hz'] == pytest.approx(np.max(np.abs(det)), rel=1e-12)
    again = SD.run_seed(sc, 7, DURATION_S, SETTLE_S)
    other = SD.run_seed(sc, 8, DURATION_S, SETTLE_S)
    assert again['detuning_rms_hz'] == row['detuning_rms_hz']           # bit for bit
    assert other['detuning_rms_hz'] != row['detuning_rms_hz']


@pytest.mark.slow
def test_controllers_on_the_same_seed_face_the_same_microphonics():
    """The pairing of the studies' differences: a seed's microphonics part does not depend on
    the controller (the piezo and the Lorentz force act on the modes by superposition)."""
    parts = {}
    for alg in ('pi', 'adrc', 'none'):
        sc = load_scenario(1, {SD.SEED: 3, 'tuner_node.algorithm': alg})
        parts[alg] = run_inprocess(sc, duration_s=DURATION_S).series
    m = parts['pi'].microphonics_hz
    assert np.std(m) > 0.5                                     # the part is there
    assert np.array_equal(m, parts['adrc'].microphonics_hz)
    assert np.array_equal(m, parts['none'].microphonics_hz)
    assert not np.array_equal(parts['pi'].detuning_hz, parts['adrc'].detuning_hz)


@pytest.mark.slow
def test_margins_under_the_rule():
    paper = load_scenario(1)
    full = tuner_loop(paper).margins()
    a = SD.admissibility(paper)             # the paper's PI: 5.73 dB, 32.3 deg on the chain
    assert a['admissible'] and a['reason'] == ''
    assert a['gain_margin_db'] == pytest.approx(full['gain_margin_db_scan'], rel=1e-12)
    assert a['phase_margin_deg'] == pytest.approx(full['phase_margin_deg'], rel=1e-12)
    hot = SD.with_overrides(paper, {'tuner_node.kp': 0.8})
    b = SD.admissibility(hot)               # a failing gain margin: the phase margin not computed
    gm = tuner_loop(hot).margins()['gain_margin_db_scan']
    assert not b['admissible'] and gm < tu.MIN_GAIN_MARGIN_DB
    assert b['gain_margin_db'] == pytest.approx(gm, rel=1e-12) and math.isnan(b['phase_margin_deg'])
    assert b['reason'].startswith('gain margin')


@pytest.mark.slow
def test_the_evaluator_runs_only_admissible_points_and_scores_their_mean():
    base = load_scenario(1)
    ev = SD.evaluator(base, {'tuner_node.algorithm': 'pi'}, (101, 102), DURATION_S, SETTLE_S)
    bad = ev({'tuner_node.kp': 0.8, 'tuner_node.ki': 20.0})
    assert not bad['admissible'] and 'train_rms_hz' not in bad and math.isnan(bad['score'])
    good = ev({'tuner_node.kp': 0.55, 'tuner_node.ki': 20.0})
    rows = [SD.run_seed(base, s, DURATION_S, SETTLE_S) for s in (101, 102)]
    rms = [r['detuning_rms_hz'] for r in rows]
    sds = [r[SD.SCORE] for r in rows]
    assert good['admissible'] and good['train_rms_hz'] == rms and good['train_sd_hz'] == sds
    assert good['score'] == pytest.approx(np.mean(sds), rel=1e-15)
    assert abs(good['score'] - np.mean(rms)) > 0.01             # the RMS would score otherwise
    invalid = ev({'tuner_node.kp': -1.0, 'tuner_node.ki': 20.0})
    assert not invalid['admissible'] and 'kp' in invalid['reason']


def test_parallel_keeps_the_order_and_reports_each_result():
    items = [(float(i), 2.0) for i in range(7)]
    seen = []
    out = SD.parallel(math.pow, items, workers=2, report=seen.append)
    assert out == [i * i for i in range(7)] and sorted(seen) == sorted(out)
    assert SD.parallel(math.pow, items, workers=1) == out
