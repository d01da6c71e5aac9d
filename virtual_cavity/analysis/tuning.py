"""One tuning rule for every controller of the reproduction and the studies.

A point of a controller's gain grid is *admissible* when its linearised loop is stable with a
gain margin of at least :data:`MIN_GAIN_MARGIN_DB` and a phase margin of at least
:data:`MIN_PHASE_MARGIN_DEG` (:func:`admits`); the tuned point is the admissible point of least
score (a predicted or measured detuning RMS [Hz]), and it must be *interior*: a best point on
the edge of an axis extends that axis by one geometric step and the search goes on
(:func:`tune`), until the best point is interior or the axis reaches a bound of its parameter
(said in the result: ``at_bound``).

The gain margin is that of the paper's own tuner PI (scenario 1, 5.65 dB without and 5.73 dB
with the measurement chain; ``test_tuning`` computes it), so the paper's PI is admissible and
no controller is held to more than it; 30 deg of phase margin is the usual floor of a loop that
must not ring.  The margins are those of :meth:`TunerLoop.margins
<virtual_cavity.analysis.loop_analysis.tuner.TunerLoop.margins>`: the gain margin from the
critical gain factor (bisection on the closed loop's spectral radius, no phase crossover to
find on a grid), the phase margin from the exact frequency response (python-control).

A tuned point is scored on seeds other than those it was tuned on; :func:`mean_sd` gives a
figure over the scoring seeds (mean and standard deviation), :func:`paired_difference` the
difference of two controllers on the same seeds with its confidence interval (Student's t of
the per-seed differences), and says whether that interval holds zero (a ranking that rests on
it is not resolved by these seeds).
"""
from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy import stats

#: least gain margin of a tuned loop [dB]: the paper's tuner PI's own (scenario 1)
MIN_GAIN_MARGIN_DB = 5.65
#: least phase margin of a tuned loop [deg]
MIN_PHASE_MARGIN_DEG = 30.0
#: at most this many extensions of one axis before the search gives up on an interior point
MAX_EXTENSIONS = 6
#: the confidence of the interval of a compared difference
CONFIDENCE = 0.95


def admits(margins: Mapping[str, float], min_gain_margin_db: float = MIN_GAIN_MARGIN_DB,
           min_phase_margin_deg: float = MIN_PHASE_MARGIN_DEG) -> tuple[bool, str]:
    """Whether a loop with ``margins`` (keys ``gain_margin_db_scan`` [dB], ``phase_margin_deg``
    [deg], as :meth:`TunerLoop.margins` gives them) passes the rule; and why not ('' when it
    does).  A NaN margin fails."""
    gm = float(margins.get('gain_margin_db_scan', math.nan))
    pm = float(margins.get('phase_margin_deg', math.nan))
    if not gm >= min_gain_margin_db:
        return False, f'gain margin {gm:.2f} dB < {min_gain_margin_db:g} dB'
    if not pm >= min_phase_margin_deg:
        return False, f'phase margin {pm:.1f} deg < {min_phase_margin_deg:g} deg'
    return True, ''


@dataclass
class TuningResult:
    """The outcome of :func:`tune`: the best admissible point (None when none is), its row,
    every evaluated row, the final axes and the axes whose best value sits on a bound."""
    best: dict[str, float] | None
    best_row: dict[str, object] | None
    rows: list[dict[str, object]]
    axes: dict[str, list[float]]
    at_bound: list[str] = field(default_factory=list)
    extensions: int = 0

    @property
    def interior(self) -> bool:
        """The best point is inside its grid on every axis."""
        return self.best is not None and not self.at_bound


def _extend(values: list[float], side: int, bound: tuple[float, float]) -> float | None:
    """One geometric step beyond the low (``side`` 0) or high (-1) end of ``values`` (the
    ratio of the two end values), clipped to ``bound``; None when that end is the bound."""
    lo, hi = bound
    if side == 0:
        v = values[0] * values[0] / values[1] if values[0] > 0 else values[0] - (values[1] - values[0])
        v = max(v, lo)
        return None if v >= values[0] else v
    v = values[-1] * values[-1] / values[-2] if values[-2] > 0 else values[-1] + (values[-1] - values[-2])
    v = min(v, hi)
    return None if v <= values[-1] else v


def tune(evaluate: Callable[[dict[str, float]], dict[str, object]],
         axes: Mapping[str, Sequence[float]],
         bounds: Mapping[str, tuple[float, float]] | None = None,
         max_extensions: int = MAX_EXTENSIONS,
         check: Callable[[dict[str, object]], dict[str, object]] | None = None) -> TuningResult:
    """The interior optimum of ``evaluate`` over the grid ``axes``.

    Parameters
    ----------
    evaluate : callable
        ``evaluate(point) -> row``: ``point`` maps each axis name to a value; ``row`` holds at
        least ``score`` (lower is better; NaN: unusable) and ``admissible`` (bool), or leaves
        ``admissible`` to ``check``.
    axes : mapping
        Axis name -> increasing grid values (at least two).
    bounds : mapping, optional
        Axis name -> (low, high): an axis is never extended beyond them (default: (0, inf)).
    max_extensions : int
        Most extensions in all (each adds one value at one end of one axis).
    check : callable, optional
        ``check(row) -> extra``: the costly part of a row (margins), called only on rows without
        ``admissible``, in the order of their score, until the best admissible one is found;
        ``extra`` holds ``admissible`` and is merged into the row.

    Returns
    -------
    TuningResult
        ``best`` None when no point is admissible; ``at_bound`` lists the axes whose best value
        is an end of its grid that could not be extended.
    """
    ax = {k: sorted(float(v) for v in vs) for k, vs in axes.items()}
    if any(len(v) < 2 for v in ax.values()):
        raise ValueError('tune: every axis needs at least two values')
    bd = {k: (bounds or {}).get(k, (0.0, math.inf)) for k in ax}
    names = list(ax)
    done: dict[tuple[float, ...], dict[str, object]] = {}
    ext = 0
    while True:
        for key in _points(ax, names):
            if key not in done:
                point = dict(zip(names, key))
                done[key] = {**point, **evaluate(point)}
        best = _best(done.values(), ax, names, check)
        if best is None:
            return TuningResult(None, None, list(done.values()), ax, [], ext)
        edges = [(n, 0 if best[n] == ax[n][0] else -1) for n in names
                 if best[n] in (ax[n][0], ax[n][-1])]
        grown, stuck = False, []
        for n, side in edges:
            v = _extend(ax[n], side, bd[n]) if ext < max_extensions else None
            if v is None:
                stuck.append(n)
                continue
            ax[n] = sorted(ax[n] + [v])
            ext += 1
            grown = True
        if not grown:
            return TuningResult({n: float(best[n]) for n in names}, best, list(done.values()),
                                ax, stuck, ext)


def _best(rows, ax, names, check):
    """The admissible row of least score on the grid ``ax`` (None when there is none),
    completing rows with ``check`` in the order of their score."""
    on = [r for r in rows if all(r[n] in ax[n] for n in names)
          and not math.isnan(float(r.get('score', math.nan)))]
    for r in sorted(on, key=lambda r: r['score']):
        if 'admissible' not in r:
            if check is None:
                raise ValueError('tune: a row without admissible and no check')
            r.update(check(r))
        if r['admissible']:
            return r
    return None


def _points(ax: Mapping[str, list[float]], names: list[str]):
    """Every grid point of ``ax`` as a tuple in the order of ``names``."""
    keys: list[tuple[float, ...]] = [()]
    for n in names:
        keys = [k + (v,) for k in keys for v in ax[n]]
    return keys


# --------------------------------------------------------------------------------------------
# figures over seeds


def mean_sd(values: Sequence[float]) -> tuple[float, float]:
    """Mean and sample standard deviation (n - 1) of ``values``; (NaN, NaN) for none, the sd
    NaN for one value."""
    v = np.asarray(values, float)
    if v.size == 0:
        return math.nan, math.nan
    return float(v.mean()), float(v.std(ddof=1)) if v.size > 1 else math.nan


@dataclass(frozen=True)
class PairedDifference:
    """``a - b`` over the same seeds: the mean of the per-seed differences, their sd, and the
    interval ``mean +- t(1 - (1 - confidence) / 2, n - 1) sd / sqrt(n)``."""
    n: int
    mean: float
    sd: float
    half_width: float
    confidence: float = CONFIDENCE

    @property
    def low(self) -> float:
        return self.mean - self.half_width

    @property
    def high(self) -> float:
        return self.mean + self.half_width

    @property
    def resolved(self) -> bool:
        """The interval excludes zero (the sign of the difference is resolved)."""
        return bool(self.low > 0.0 or self.high < 0.0)

    def text(self, unit: str = 'Hz', digits: int = 3) -> str:
        """``'+0.123 +- 0.045 Hz'`` (the half width of the interval)."""
        return f'{self.mean:+.{digits}f} +- {self.half_width:.{digits}f} {unit}'

    def as_dict(self) -> dict[str, float]:
        return {'n': self.n, 'mean': self.mean, 'sd': self.sd, 'half_width': self.half_width,
                'low': self.low, 'high': self.high, 'confidence': self.confidence,
                'resolved': self.resolved}


def paired_difference(a: Sequence[float], b: Sequence[float],
                      confidence: float = CONFIDENCE) -> PairedDifference:
    """``a - b`` seed by seed (``a[i]`` and ``b[i]`` of the same seed) with its confidence
    interval (Student's t, ``n - 1`` degrees of freedom; at least two seeds)."""
    if len(a) != len(b) or len(a) < 2:
        raise ValueError(f'paired_difference: two sequences of the same seeds, at least 2 '
                         f'(got {len(a)} and {len(b)})')
    d = np.asarray(a, float) - np.asarray(b, float)
    return PairedDifference(int(d.size), float(d.mean()), float(d.std(ddof=1)),
                            t_half_width(d, confidence), confidence)


def t_half_width(values: Sequence[float], confidence: float = CONFIDENCE) -> float:
    """The half width of the ``confidence`` interval of the mean of ``values`` (at least
    two): ``t(1 - (1 - confidence) / 2, n - 1) sd / sqrt(n)``, Student's t, sd with n - 1."""
    v = np.asarray(values, float)
    t = float(stats.t.ppf(0.5 + confidence / 2.0, v.size - 1))
    return t * float(v.std(ddof=1)) / math.sqrt(v.size)
