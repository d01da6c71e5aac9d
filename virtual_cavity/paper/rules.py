"""The rule of every verdict on the paper's claims: a function of the verdict's named figures
alone (:data:`RULES`), so that anyone can recompute a verdict from ``reproduction.json``
(``test_paper_verdicts`` does, for every claim, and on figures built to flip it).

A figure is a number, a bool, a string, a dict ``{'mean', 'sd', 'n'}`` (over seeds) or a dict
``{'mean', 'lo', 'hi', 'n'}`` (a mean with its 95 % confidence interval, of a difference when
the name says so); non-finite numbers may arrive as the strings ``'nan'`` / ``'inf'`` of the
JSON summary.  A comparison that rests on an interval containing its threshold is
``inconclusive`` where the rule says so, and is named in the verdict's text otherwise.
"""
from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass

#: the verdicts, with what each means (the report's legend)
TAXONOMY = {
    'reproduced': 'the figures meet the rule under the reading of the model',
    'partly': 'the figures meet a weaker form of the rule, said in the rule',
    'not reproduced': 'the figures refute the claim under every reading tried',
    'depends on assumptions': 'one reading of the paper\'s open points gives the claim, another '
                              'does not: both are shown',
    'inconclusive': 'the compared difference is inside its 95 % confidence interval',
    'used for calibration': 'the figure fixed a parameter, so it cannot be a result',
    'stability only': 'the runs are stable, the evidence for "works" is missing',
}
#: a field error is small below this; the paper's "negligible" [1]
AMP_LIMIT = 1e-3
#: P1c's limit [deg]
PHASE_LIMIT_DEG = 0.01
#: P2: closing the tuner changes the filling's phase error by less than this share of it [%]
FILL_CHANGE_PCT = 20.0
#: P3a: the PI-tuner scenarios "overlap" within this spread [% of scenario 2]
OVERLAP_PCT = 10.0
#: P3b: the paper's 5x within +- 30 %
SUPPRESSION_BAND_X = (3.5, 6.5)
#: P4 [dB]: reproduced at 20 dB of line reduction, partly at 6 dB
LINE_DB = (20.0, 6.0)
#: P5a: "limited" = the tuner ADRC's response more than this x the PI tuner's
LIMITED_X = 1.5
#: P5b: removing the delay gains more than this [%], and the no-delay ADRC within this of the
#: PI [%]
DELAY_GAIN_PCT, NEAR_PI_PCT = 20.0, 10.0
#: P7: "works" = both tuner controllers suppress at least this [x]
WORKS_X = 2.0


def num(x) -> float:
    """A figure as a float: the mean of a dict figure; NaN for None."""
    if isinstance(x, Mapping):
        x = x.get('mean')
    return math.nan if x is None else float(x)


def side(ci: Mapping, threshold: float = 0.0) -> str:
    """Where the interval ``ci`` ({'lo', 'hi'}) lies against ``threshold``: 'above', 'below' or
    'inside' (also for a NaN interval)."""
    lo, hi = num(ci.get('lo')), num(ci.get('hi'))
    if lo > threshold:
        return 'above'
    if hi < threshold:
        return 'below'
    return 'inside'


def faster(a_s, b_s) -> bool:
    """Time ``a_s`` is earlier than ``b_s`` [s]; NaN = never (so a finite time beats NaN)."""
    a, b = num(a_s), num(b_s)
    return not math.isnan(a) and (math.isnan(b) or a < b)


def by_readings(held: list[bool]) -> str:
    """reproduced (every reading holds), depends on assumptions (some), not reproduced (none)."""
    if all(held):
        return 'reproduced'
    return 'depends on assumptions' if any(held) else 'not reproduced'


@dataclass(frozen=True)
class Rule:
    """A verdict's rule: its statement (``text``) and the function of the figures that applies
    it (``decide``)."""
    text: str
    decide: Callable[[Mapping], str]


def _p1a(f) -> str:
    ideal = num(f['step_amp_rms_pi']) < AMP_LIMIT and num(f['step_amp_rms_adrc']) < AMP_LIMIT
    real = num(f['start_amp_rms_pi']) < AMP_LIMIT and num(f['start_amp_rms_adrc']) < AMP_LIMIT
    return by_readings([ideal, real])


def _p1b(f) -> str:
    return by_readings([
        faster(f['step_amp_settle_s_adrc'], f['step_amp_settle_s_pi'])
        and faster(f['step_phase_settle_s_adrc'], f['step_phase_settle_s_pi']),
        faster(f['step_amp_settle_s_adrc_xo'], f['step_amp_settle_s_pi'])
        and faster(f['step_phase_settle_s_adrc_xo'], f['step_phase_settle_s_pi']),
        faster(f['start_amp_settle_s_adrc'], f['start_amp_settle_s_pi'])
        and faster(f['start_amp_settle_s_adrc_xo'], f['start_amp_settle_s_pi'])])


def _p1c(f) -> str:
    if num(f['step_final_phase_adrc_deg']) < PHASE_LIMIT_DEG:
        return 'reproduced'
    others = (num(f['start_final_phase_adrc_deg']), num(f['cw_phase_rms_adrc_deg']))
    return 'depends on assumptions' if min(others) < PHASE_LIMIT_DEG else 'not reproduced'


def _p2(f) -> str:
    return by_readings([num(f[k]) < FILL_CHANGE_PCT for k in (
        'pretune_tuner_pi_pct', 'pretune_tuner_adrc_pct', 'zero_tuner_pi_pct',
        'zero_tuner_adrc_pct')])


def _p3a(f) -> str:
    where = side(f['gap_adrc_minus_pi_hz'])
    if where == 'below':
        return 'not reproduced'
    if where == 'inside':
        return 'inconclusive'
    tuned_beats = side(f['gap_tuned_minus_pi_hz']) == 'below'
    if num(f['spread_pct']) < OVERLAP_PCT and not tuned_beats:
        return 'reproduced'
    if num(f['noline_spread_pct']) < OVERLAP_PCT or tuned_beats:
        return 'depends on assumptions'
    return 'partly'


def _p3b(f) -> str:
    lo, hi = SUPPRESSION_BAND_X
    if lo <= num(f['suppression_x']) <= hi:
        return 'reproduced'
    return 'depends on assumptions' if int(num(f['alt_in_band'])) > 0 else 'not reproduced'


def _p3c(f) -> str:
    return 'used for calibration'


def _p4(f) -> str:
    red = num(f['line_reduction_db'])
    return 'reproduced' if red >= LINE_DB[0] else 'partly' if red >= LINE_DB[1] else 'not reproduced'


def _p5a(f) -> str:
    return {'above': 'reproduced', 'inside': 'inconclusive',
            'below': 'not reproduced'}[side(f['excess_over_limit_hz'])]


def _p5b(f) -> str:
    paper = num(f['gain_paper_pct']) > DELAY_GAIN_PCT and num(f['nd_vs_pi_paper_pct']) <= NEAR_PI_PCT
    tuned = num(f['gain_tuned_pct']) > DELAY_GAIN_PCT and num(f['nd_vs_pi_tuned_pct']) <= NEAR_PI_PCT
    if paper:
        return 'reproduced'
    return 'depends on assumptions' if tuned else 'not reproduced'


def _p6(f) -> str:
    unstable = (num(f['s4_spectral_radius']) >= 1.0 or num(f['s3_spectral_radius']) >= 1.0
                or not f['s3_all_completed'] or not f['s4_all_completed'])
    return 'reproduced' if unstable else 'not reproduced'


def _p7(f) -> str:
    if not f['all_stable']:
        return 'not reproduced'
    works = num(f['suppression_pi_x']) >= WORKS_X and num(f['suppression_adrc_tuned_x']) >= WORKS_X
    return 'reproduced' if works else 'stability only'


RULES: dict[str, Rule] = {
    'P1a': Rule(f'the amplitude error RMS after the filling below {AMP_LIMIT:g} for PI and ADRC: '
                'the step filling with the ideal amplifier (3-10 ms) and the real start-up '
                '(last half of its 0.3 s); reproduced for both readings, "depends on '
                'assumptions" for one, not reproduced for none', _p1a),
    'P1b': Rule('the ADRC reaches 1e-3 in amplitude (and 1 deg in phase, for the steps) before '
                'the PI: step at the paper\'s gains, step at matched crossover, real start-up '
                '(both ADRC gains); reproduced for all three readings, "depends on '
                'assumptions" for some, not reproduced for none', _p1b),
    'P1c': Rule(f'reproduced when the ADRC\'s phase error at the end of the filling (RMS of its '
                f'last 2 ms) is below {PHASE_LIMIT_DEG:g} deg; "depends on assumptions" when only '
                'another reading of "final" (the end of the real start-up, the CW flat top: '
                'mean over seeds) is; not reproduced when none is', _p1c),
    'P2': Rule(f'closing the tuner loop changes the filling\'s phase-error trace by less than '
               f'{FILL_CHANGE_PCT:g} % of its RMS, for the PI and the ADRC tuner, with the '
               'motor pre-tune and without it; reproduced under every reading, "depends on '
               'assumptions" under some, not reproduced under none', _p2),
    'P3a': Rule('the PI-tuner scenarios (1, 2, 5) have lower responses than the ADRC-tuner ones '
                '(3, 4): the 95 % interval of the paired gap min(3, 4) - max(1, 2, 5) above 0 '
                '(inside: inconclusive; below: not reproduced); reproduced when they also lie '
                f'within {OVERLAP_PCT:g} % of each other and the tuned ADRC is not below them; '
                '"depends on assumptions" when they overlap only without the line or the tuned '
                'ADRC is below them; partly when lowest but never overlapping', _p3a),
    'P3b': Rule(f'reproduced when the PI tuner\'s suppression (mean over seeds) is within 5x '
                f'+- 30 % ({SUPPRESSION_BAND_X[0]:g}-{SUPPRESSION_BAND_X[1]:g}x); "depends on '
                'assumptions" when only another reading of the microphonics distribution or of '
                'the piezo gain (linear model) is; not reproduced when none is', _p3b),
    'P3c': Rule('a figure used to fix a parameter is never "reproduced"', _p3c),
    'P4': Rule(f'reproduced for a line reduction against the PI alone of at least '
               f'{LINE_DB[0]:g} dB (mean over seeds); partly for at least {LINE_DB[1]:g} dB', _p4),
    'P5a': Rule(f'"limited" = the tuner ADRC\'s response more than {LIMITED_X:g}x the PI '
                f'tuner\'s (scenario 2): reproduced when the 95 % interval of the paired excess '
                f's3 - {LIMITED_X:g} s2 lies above 0, inconclusive when it contains 0', _p5a),
    'P5b': Rule(f'reproduced when removing the delay gains more than {DELAY_GAIN_PCT:g} % and '
                f'the no-delay ADRC comes within {NEAR_PI_PCT:g} % of the PI (scenario 2), at '
                'the paper\'s tuning (the causal claim needs both); "depends on assumptions" '
                'when both hold only for the tuned ADRC', _p5b),
    'P6': Rule('reproduced only for an unstable linear loop or run with the paper\'s parameters '
               '(scenario 3 or 4, any seed)', _p6),
    'P7': Rule(f'"works" needs every scenario stable on every seed and the PI and the tuned ADRC '
               f'tuner each suppressing at least {WORKS_X:g}x; "stability only" when they are '
               'stable but one suppresses less; not reproduced when one is unstable', _p7),
}


def decide(claim: str, figures: Mapping) -> str:
    """The verdict on ``claim`` from its ``figures`` by its rule."""
    return RULES[claim].decide(figures)
