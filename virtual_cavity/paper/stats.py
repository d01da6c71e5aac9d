"""The statistics of the reproduction: a figure over seeds as mean +- standard deviation, and a
paired difference with its 95 % confidence interval (Student's t over the seeds).

A figure over seeds is a dict ``{'mean', 'sd', 'n'}`` (:func:`over_seeds`); a difference is
``{'mean', 'lo', 'hi', 'n'}`` (:func:`paired_difference`), the interval of the mean of the
per-seed differences ``a_i - b_i`` (same seed: the same microphonics and noise, so the pairing
removes the realisation's share of the spread).  The half width is
:func:`virtual_cavity.analysis.tuning.t_half_width`, the studies' formula; where an interval
lies against a threshold is :func:`virtual_cavity.paper.rules.side`.
"""
from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from virtual_cavity.analysis.tuning import CONFIDENCE, t_half_width

#: the confidence level of every interval (the tuning rule's: analysis.tuning.CONFIDENCE)
LEVEL = CONFIDENCE


def over_seeds(xs: Sequence[float]) -> dict[str, float]:
    """Mean and sample standard deviation (ddof 1; 0 for one value) of ``xs``; NaN when
    empty."""
    a = np.asarray(list(xs), float)
    if a.size == 0:
        return {'mean': math.nan, 'sd': math.nan, 'n': 0}
    return {'mean': float(np.mean(a)), 'sd': float(np.std(a, ddof=1)) if a.size > 1 else 0.0,
            'n': int(a.size)}


def mean_interval(xs: Sequence[float], level: float = LEVEL) -> dict[str, float]:
    """The mean of ``xs`` and its ``level`` confidence interval, ``mean +- t(1 - (1 - level)
    / 2, n - 1) sd / sqrt(n)``; the interval is NaN for fewer than two values."""
    a = np.asarray(list(xs), float)
    n = int(a.size)
    m = float(np.mean(a)) if n else math.nan
    if n < 2:
        return {'mean': m, 'lo': math.nan, 'hi': math.nan, 'n': n}
    h = t_half_width(a, level)
    return {'mean': m, 'lo': m - h, 'hi': m + h, 'n': n}


def paired_difference(a: Sequence[float], b: Sequence[float],
                      level: float = LEVEL) -> dict[str, float]:
    """The mean of the per-seed differences ``a_i - b_i`` and its confidence interval."""
    a, b = np.asarray(list(a), float), np.asarray(list(b), float)
    if a.shape != b.shape:
        raise ValueError(f'paired_difference: {a.size} values against {b.size}')
    return mean_interval(a - b, level)

