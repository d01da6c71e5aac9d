"""The one tuning rule (virtual_cavity.analysis.tuning): the margins it admits, the interior
optimum it finds on known bowls, and the paper's own tuner PI as the gain-margin floor."""
import math

import pytest

from virtual_cavity.analysis import tuning as tu


def bowl(x0, y0, ok=lambda p: True):
    """A score with its minimum at (x0, y0) in log coordinates; admissible where ``ok``."""
    def evaluate(p):
        s = math.log(p['x'] / x0) ** 2 + math.log(p['y'] / y0) ** 2
        return {'admissible': ok(p), 'score': s}
    return evaluate


def test_admits_both_margins_and_refuses_nan():
    assert tu.admits({'gain_margin_db_scan': 5.65, 'phase_margin_deg': 30.0}) == (True, '')
    ok, why = tu.admits({'gain_margin_db_scan': 5.6, 'phase_margin_deg': 60.0})
    assert not ok and 'gain margin 5.60 dB' in why
    ok, why = tu.admits({'gain_margin_db_scan': 9.0, 'phase_margin_deg': 29.9})
    assert not ok and 'phase margin 29.9' in why
    assert not tu.admits({'gain_margin_db_scan': math.nan, 'phase_margin_deg': 45.0})[0]
    assert not tu.admits({})[0]


def test_an_edge_optimum_extends_the_grid_until_interior():
    r = tu.tune(bowl(7.0, 300.0), {'x': [1, 2, 4], 'y': [10, 20, 40]}, max_extensions=10)
    # geometric steps x 2: x grows to 16 (best 8, nearest 7 in log), y to 640 (best 320)
    assert r.best == {'x': 8.0, 'y': 320.0}
    assert r.interior and r.at_bound == []
    assert r.axes['x'] == [1, 2, 4, 8, 16] and r.axes['y'][-1] == 640
    assert r.extensions == 6


def test_an_interior_optimum_is_not_extended():
    r = tu.tune(bowl(2.0, 20.0), {'x': [1, 2, 4], 'y': [10, 20, 40]})
    assert r.best == {'x': 2.0, 'y': 20.0} and r.extensions == 0 and len(r.rows) == 9


def test_low_edge_extends_downwards_and_a_bound_stops_it():
    r = tu.tune(bowl(0.3, 20.0), {'x': [1, 2, 4], 'y': [10, 20, 40]},
                bounds={'x': (0.5, 100.0)})
    assert r.axes['x'][0] == 0.5 and r.best['x'] == 0.5
    assert r.at_bound == ['x'] and not r.interior


def test_inadmissible_points_are_never_chosen():
    r = tu.tune(bowl(4.0, 20.0, ok=lambda p: p['x'] <= 2), {'x': [1, 2, 4], 'y': [10, 20, 40]})
    assert r.best == {'x': 2.0, 'y': 20.0}
    none = tu.tune(bowl(4.0, 20.0, ok=lambda p: False), {'x': [1, 2], 'y': [1, 2]})
    assert none.best is None and not none.interior


def test_max_extensions_leaves_the_axis_at_its_edge():
    r = tu.tune(bowl(1e6, 20.0), {'x': [1, 2, 4], 'y': [10, 20, 40]}, max_extensions=2)
    assert r.best['x'] == 16.0 and r.at_bound == ['x'] and r.extensions == 2


@pytest.mark.slow
def test_the_paper_tuner_pi_sets_the_gain_margin_floor():
    from virtual_cavity.analysis import loop_analysis as la
    from virtual_cavity.paper.specs import IDEAL_MEASUREMENT
    from virtual_cavity.sim.config import load_scenario
    ideal = la.tuner_loop(load_scenario(1, IDEAL_MEASUREMENT)).margins()
    assert abs(ideal['gain_margin_db_scan'] - tu.MIN_GAIN_MARGIN_DB) < 0.01
    chain = la.tuner_loop(load_scenario(1)).margins()
    assert tu.admits(chain)[0], chain


def test_check_is_called_only_until_the_best_admissible_point():
    seen = []

    def evaluate(p):
        return {'score': abs(p['x'] - 3.0) + abs(p['y'] - 3.0)}

    def check(row):
        seen.append((row['x'], row['y']))
        return {'admissible': row['x'] <= 2}
    r = tu.tune(evaluate, {'x': [1, 2, 3, 4, 5], 'y': [1, 2, 3, 4, 5]}, check=check)
    # the best admissible is (2, 3); only the points that scored better or equal were checked
    assert r.best == {'x': 2.0, 'y': 3.0}
    assert (3.0, 3.0) in seen and (1.0, 1.0) not in seen and len(seen) <= 6


# ---- figures over seeds -----------------------------------------------------------------------

def test_mean_sd_is_the_sample_mean_and_standard_deviation():
    import statistics
    v = [2.1, 1.9, 2.4, 2.0, 1.7]
    m, s = tu.mean_sd(v)
    assert m == pytest.approx(statistics.fmean(v), rel=1e-15)
    assert s == pytest.approx(statistics.stdev(v), rel=1e-12)     # n - 1, not n
    assert math.isnan(tu.mean_sd([1.0])[1]) and all(math.isnan(x) for x in tu.mean_sd([]))


@pytest.mark.parametrize('shift', [0.0, 0.02, 0.3])
def test_paired_difference_is_students_interval_and_the_paired_t_test(shift):
    import numpy as np
    from scipy import stats
    rng = np.random.default_rng(7)
    b = 2.0 + 0.3 * rng.standard_normal(10)             # seed-to-seed spread, shared
    a = b + shift + 0.05 * rng.standard_normal(10)      # the paired difference's own noise
    d = tu.paired_difference(a, b)
    lo, hi = stats.t.interval(0.95, 9, loc=np.mean(a - b), scale=stats.sem(a - b))
    assert d.n == 10 and d.mean == pytest.approx(np.mean(a - b), rel=1e-12)
    assert (d.low, d.high) == (pytest.approx(lo, rel=1e-12), pytest.approx(hi, rel=1e-12))
    # zero outside the interval exactly when the paired t test rejects at 5 %
    assert d.resolved == (stats.ttest_rel(a, b).pvalue < 0.05)
    assert d.resolved == (shift > 0.1)                  # 0.05 / sqrt(10) noise: 0.02 unresolved
    assert d.as_dict()['resolved'] == d.resolved and 'Hz' in d.text()


def test_paired_difference_needs_pairs():
    with pytest.raises(ValueError, match='same seeds'):
        tu.paired_difference([1.0, 2.0, 3.0], [1.0, 2.0])
    with pytest.raises(ValueError, match='at least 2'):
        tu.paired_difference([1.0], [2.0])
