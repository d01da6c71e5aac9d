"""The verdicts of the reproduction as data: every verdict of the committed
docs/reproduction/reproduction.json follows from its own figures by its rule, its text is
rendered from them, and each rule flips on figures built to fail it."""
import json
import math
from pathlib import Path

import pytest

from virtual_cavity.paper import rules as RL
from virtual_cavity.paper.rules import side
from virtual_cavity.paper.stats import mean_interval, over_seeds, paired_difference
from virtual_cavity.paper.verdicts import CLAIMS, render

DOC = Path(__file__).resolve().parent.parent / 'docs' / 'reproduction'


@pytest.fixture(scope='module')
def committed():
    return json.loads((DOC / 'reproduction.json').read_text())


def test_every_committed_verdict_follows_from_its_figures(committed):
    V = committed['verdicts']
    assert list(V) == list(CLAIMS)
    for claim, v in V.items():
        for field in ('verdict', 'rule', 'assumptions', 'figures', 'would_change_it', 'why'):
            assert v[field] not in ('', None, {}), (claim, field)
        assert v['verdict'] in RL.TAXONOMY, (claim, v['verdict'])
        assert RL.decide(claim, v['figures']) == v['verdict'], claim
        assert v['rule'] == RL.RULES[claim].text, claim


def test_the_report_shows_the_verdicts_of_the_json(committed):
    text = (DOC / 'reproduction.md').read_text()
    for claim, v in committed['verdicts'].items():
        row = next(ln for ln in text.splitlines() if ln.startswith(f'| {claim} |'))
        assert f"**{v['verdict']}**" in row and v['why'] in row, claim


def test_the_reproduction_lists_its_seeds_and_keeps_the_timing_per_run(committed):
    assert len(committed['seeds']) >= 10
    per = committed['timing']['per_run']
    for n in range(1, 6):
        assert f's{n}_seed1' in per
    assert 'ol_pi_seed1' in per and all(len(x) == 2 for x in per.values())
    assert min(s for k, (w, s) in per.items() if k.startswith('s1_seed')) >= 10.0


def test_render_formats_figures_of_every_kind():
    f = {'a': over_seeds([1.0, 2.0, 3.0]), 'b': mean_interval([1.0, 2.0, 3.0]), 'c': math.nan,
         'd': True, 'e': 'nan', 'g': 0.123456}
    out = render('{a:.2f}|{b:.1f}|{c:.2f}|{d}|{e:.1f}|{g:.3f}', f)
    t = 4.302652729911275 * 1.0 / math.sqrt(3)            # t(0.975, 2) sd / sqrt(n)
    assert out == f'2.00 +- 1.00|2.0 [{2 - t:.1f}, {2 + t:.1f}]|n/a|yes|n/a|0.123'


def test_paired_interval_against_the_t_formula_and_its_side():
    a, b = [1.0, 1.2, 0.9, 1.1], [0.5, 0.6, 0.55, 0.45]
    ci = paired_difference(a, b)
    d = [x - y for x, y in zip(a, b)]
    m = sum(d) / 4
    sd = math.sqrt(sum((x - m) ** 2 for x in d) / 3)
    h = 3.182446305284263 * sd / 2                          # t(0.975, 3)
    assert ci['mean'] == pytest.approx(m) and ci['lo'] == pytest.approx(m - h)
    assert side(ci) == 'above' and side(paired_difference(b, a)) == 'below'
    assert side(paired_difference([1.0, -1.0, 0.5], [0.0, 0.0, 0.0])) == 'inside'
    with pytest.raises(ValueError):
        paired_difference([1.0], [1.0, 2.0])


def _ci(lo, hi):
    return {'mean': (lo + hi) / 2, 'lo': lo, 'hi': hi, 'n': 10}


def test_rules_flip_on_figures_built_to_fail_them():
    # P1a: both readings, one, none
    f = {'step_amp_rms_pi': 1e-4, 'step_amp_rms_adrc': 1e-4, 'start_amp_rms_pi': 1e-4,
         'start_amp_rms_adrc': 1e-4}
    assert RL.decide('P1a', f) == 'reproduced'
    assert RL.decide('P1a', {**f, 'start_amp_rms_adrc': 2e-3}) == 'depends on assumptions'
    assert RL.decide('P1a', {**f, 'start_amp_rms_adrc': 'nan', 'step_amp_rms_pi': 0.1}) == \
        'not reproduced'
    # P1c: the filling, another reading, none
    g = {'step_final_phase_adrc_deg': 0.5, 'start_final_phase_adrc_deg': 0.02,
         'cw_phase_rms_adrc_deg': {'mean': 0.008, 'sd': 0.001, 'n': 10}}
    assert RL.decide('P1c', g) == 'depends on assumptions'
    assert RL.decide('P1c', {**g, 'step_final_phase_adrc_deg': 0.005}) == 'reproduced'
    assert RL.decide('P1c', {**g, 'cw_phase_rms_adrc_deg': 0.02}) == 'not reproduced'
    # P3a: the ranking's interval decides first
    h = {'gap_adrc_minus_pi_hz': _ci(0.5, 0.9), 'gap_tuned_minus_pi_hz': _ci(0.1, 0.3),
         'spread_pct': 5.0, 'noline_spread_pct': 3.0}
    assert RL.decide('P3a', h) == 'reproduced'
    assert RL.decide('P3a', {**h, 'gap_adrc_minus_pi_hz': _ci(-0.1, 0.2)}) == 'inconclusive'
    assert RL.decide('P3a', {**h, 'gap_adrc_minus_pi_hz': _ci(-0.5, -0.2)}) == 'not reproduced'
    assert RL.decide('P3a', {**h, 'spread_pct': 15.0}) == 'depends on assumptions'
    assert RL.decide('P3a', {**h, 'gap_tuned_minus_pi_hz': _ci(-0.3, -0.1)}) == \
        'depends on assumptions'
    assert RL.decide('P3a', {**h, 'spread_pct': 15.0, 'noline_spread_pct': 12.0}) == 'partly'
    # P3b: in the band, another reading in it, none (the old dead 'partly' branch is gone)
    k = {'suppression_x': {'mean': 4.44, 'sd': 0.2, 'n': 10}, 'alt_in_band': 0}
    assert RL.decide('P3b', k) == 'reproduced'
    assert RL.decide('P3b', {**k, 'suppression_x': 2.0, 'alt_in_band': 1}) == \
        'depends on assumptions'
    assert RL.decide('P3b', {**k, 'suppression_x': 2.0}) == 'not reproduced'
    # P4, P5a, P5b, P6, P7
    assert [RL.decide('P4', {'line_reduction_db': x}) for x in (25, 10, 3)] == [
        'reproduced', 'partly', 'not reproduced']
    assert [RL.decide('P5a', {'excess_over_limit_hz': c}) for c in (
        _ci(0.1, 0.3), _ci(-0.1, 0.3), _ci(-0.3, -0.1))] == [
        'reproduced', 'inconclusive', 'not reproduced']
    p = {'gain_paper_pct': 30, 'nd_vs_pi_paper_pct': 5, 'gain_tuned_pct': 30,
         'nd_vs_pi_tuned_pct': 5}
    assert RL.decide('P5b', p) == 'reproduced'
    assert RL.decide('P5b', {**p, 'gain_paper_pct': 1}) == 'depends on assumptions'
    assert RL.decide('P5b', {**p, 'gain_paper_pct': 1, 'nd_vs_pi_tuned_pct': 30}) == \
        'not reproduced'
    q = {'s3_spectral_radius': 0.99, 's4_spectral_radius': 0.99, 's3_all_completed': True,
         's4_all_completed': True}
    assert RL.decide('P6', q) == 'not reproduced'
    assert RL.decide('P6', {**q, 's4_spectral_radius': 1.0001}) == 'reproduced'
    assert RL.decide('P6', {**q, 's3_all_completed': False}) == 'reproduced'
    r = {'all_stable': True, 'suppression_pi_x': 2.1, 'suppression_adrc_tuned_x': 2.05}
    assert RL.decide('P7', r) == 'reproduced'
    assert RL.decide('P7', {**r, 'suppression_adrc_tuned_x': 1.7}) == 'stability only'
    assert RL.decide('P7', {**r, 'all_stable': False}) == 'not reproduced'
    assert RL.decide('P3c', {}) == 'used for calibration'


def test_the_readme_table_is_the_generated_one():
    from virtual_cavity.paper import summary_table as ST
    assert ST.current(ST.COPY.read_text()) == ST.block(), (
        'README.md: the verdicts table differs from docs/reproduction/reproduction.json; '
        'regenerate it: python -m virtual_cavity.paper.summary_table --write')


def test_p1b_and_p2_rules_count_their_readings():
    f = {'step_amp_settle_s_pi': 2e-3, 'step_phase_settle_s_pi': 'nan',
         'step_amp_settle_s_adrc': 1e-3, 'step_phase_settle_s_adrc': 5e-3,
         'step_amp_settle_s_adrc_xo': 1e-3, 'step_phase_settle_s_adrc_xo': 2e-3,
         'start_amp_settle_s_pi': 0.2, 'start_amp_settle_s_adrc': 0.15,
         'start_amp_settle_s_adrc_xo': 0.16}
    assert RL.decide('P1b', f) == 'reproduced'          # a finite time beats 'never'
    assert RL.decide('P1b', {**f, 'start_amp_settle_s_adrc_xo': 0.25}) == 'depends on assumptions'
    slow = {**f, 'step_amp_settle_s_adrc': 3e-3, 'step_amp_settle_s_adrc_xo': 'nan',
            'start_amp_settle_s_adrc': 'nan'}
    assert RL.decide('P1b', slow) == 'not reproduced'
    g = {'pretune_tuner_pi_pct': 5, 'pretune_tuner_adrc_pct': 4, 'zero_tuner_pi_pct': 10,
         'zero_tuner_adrc_pct': 19.9}
    assert RL.decide('P2', g) == 'reproduced'
    assert RL.decide('P2', {**g, 'pretune_tuner_pi_pct': 56}) == 'depends on assumptions'
    assert RL.decide('P2', {k: 50 for k in g}) == 'not reproduced'
