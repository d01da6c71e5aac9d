"""The non-collocated study (virtual_cavity.analysis.noncollocated): its patterns, the zeros of
the model's own pattern, the controllers it takes from the comparison study, its linearised
loops under the tuning rule and its paired differences to the model's pattern."""
import json
from pathlib import Path

import numpy as np
import pytest

from virtual_cavity.analysis import seeded as SD
from virtual_cavity.analysis import noncollocated as NC
from virtual_cavity.analysis import tuner_study as TS
from virtual_cavity.analysis import tuning as tu
from virtual_cavity.analysis.loop_analysis import tuner_loop
from virtual_cavity.sim.config import load_scenario


@pytest.fixture(scope='module')
def pats():
    return NC.patterns(list(load_scenario(1).plant.mechanics.piezo_hz_per_v))


def test_the_patterns_and_the_ones_that_are_run(pats):
    assert len(pats) == 16 * len(NC.SCALES) + len(NC.REACH)
    base = load_scenario(1).plant.mechanics.piezo_hz_per_v
    own = ''.join('+' if x > 0 else '-' for x in base[:NC.MODES])
    assert NC.own_label(pats) == own == '-+-+'
    labels = [pats[i][0] for i in NC.run_patterns(pats)]
    assert labels == [own, '++++', '----', f'{own}, mode 3 x 0']
    model = dict(pats)[own]
    assert model == pytest.approx(list(base))                   # the model's own couplings
    assert dict(pats)[f'{own}, mode 3 x 0'][2] == 0.0


def test_the_models_pattern_has_a_non_minimum_phase_zero_next_to_mode_3(pats):
    sc = load_scenario(1)
    z = NC.describe_zeros(NC.path_zeros(sc, dict(pats)['-+-+']), sc)
    assert z['rhp_zeros'] >= 1 and not z['interlaced']
    near = [f for f, d in zip(z['zeros_hz'], z['zero_damping']) if d < 0]
    assert any(abs(f - 171.7) < 3.0 for f in near)               # docs/model.md: 170.6 Hz
    col = NC.describe_zeros(NC.path_zeros(sc, dict(pats)['++++']), sc)
    assert col['interlaced'] and col['rhp_zeros'] == 0


def test_the_controllers_are_the_papers_pi_and_the_tuned_families(tmp_path):
    study = {'results': {'adrc': {'by_delay': {'114': {'tuning': {'best': {
        'tuner_node.observer_pole_hz': 300.0, 'tuner_node.adrc_kc_rad_s': 942.0}}}}}}}
    path = tmp_path / 'tuner_study.json'
    path.write_text(json.dumps(study))
    c = NC.controllers(path)
    assert list(c) == ['pi_paper', 'adrc']
    assert c['adrc']['set'] == {**TS.FAMILIES['adrc'][1], 'tuner_node.observer_pole_hz': 300.0,
                                'tuner_node.adrc_kc_rad_s': 942.0}
    assert list(NC.controllers(tmp_path / 'missing.json')) == ['pi_paper']


@pytest.mark.slow
def test_a_linear_cell_is_the_rule_on_that_patterns_loop(pats):
    """The paper's PI on the model's own pattern: the loop of scenario 1 itself (5.73 dB,
    32.3 deg: admissible); on '---- x 3' the loop the study reports unstable."""
    ctrls = NC.controllers(Path('/nonexistent'))
    i = [p[0] for p in pats].index('-+-+')
    cell = NC.linear_task(i, pats[i][1], ctrls)['cells']['pi_paper']
    m = tuner_loop(load_scenario(1)).margins()
    assert cell['stable'] and cell['admissible'] == tu.admits(m)[0] is True
    assert cell['gain_margin_db'] == pytest.approx(m['gain_margin_db_scan'], rel=1e-9)
    j = [p[0] for p in pats].index('---- x 3')
    bad = NC.linear_task(j, pats[j][1], ctrls)['cells']['pi_paper']
    sc = NC.scenario_of(load_scenario(1), ctrls['pi_paper']['set'], pats[j][1])
    assert bad['stable'] == tuner_loop(sc).stable
    assert bad['admissible'] == (bad['stable'] and tu.admits(tuner_loop(sc).margins())[0])


def test_differences_to_the_models_pattern_are_paired_by_seed(pats):
    own = [p[0] for p in pats].index('-+-+')
    other = [p[0] for p in pats].index('++++')
    rng = np.random.default_rng(5)
    a = 2.0 + 0.1 * rng.standard_normal(10)
    b = a - 0.05 + 0.01 * rng.standard_normal(10)

    def runs(v):
        rows = [{'seed': s, 'stable': True, 'status': 'completed', 'detuning_sd_hz': x,
                 'detuning_rms_hz': float(np.hypot(x, 1.72))} for s, x in zip(range(1, 11), v)]
        return rows[::-1]                                         # any order: paired by seed
    d = NC.differences(pats, {'pi': {own: runs(a), other: runs(b)}})['pi'][other]
    assert d == tu.paired_difference(b, a) and d.resolved and d.mean < 0
    s = NC.summary(runs(a))
    assert s[SD.SCORE] == pytest.approx(tu.mean_sd(a))
    assert s['detuning_rms_hz'] == pytest.approx(tu.mean_sd(np.hypot(a, 1.72)))
