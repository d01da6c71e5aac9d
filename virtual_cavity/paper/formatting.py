"""Number formatting shared by the verdicts and the report."""
from __future__ import annotations

import math
from collections.abc import Callable, Mapping


def fmt(x, spec='{:.3g}', none='n/a') -> str:
    """``spec.format(x)``; ``none`` for None or NaN, ``'inf'`` for an infinite float."""
    if x is None:
        return none
    try:
        if isinstance(x, float) and math.isnan(x):
            return none
    except TypeError:
        pass
    if isinstance(x, float) and math.isinf(x):
        return 'inf'
    return spec.format(x)


def mean_sd(stat: Mapping, number: Callable[[object], str],
            sd_number: Callable[[object], str] | None = None) -> str:
    """A figure over seeds (``{'mean': .., 'sd': ..}``) as ``mean +- sd``, the mean formatted by
    ``number``, the sd by ``sd_number`` (default: ``number``); the verdicts' texts and the
    report's tables both write it so."""
    return f"{number(stat['mean'])} +- {(sd_number or number)(stat['sd'])}"


def db(x: float) -> float:
    """An amplitude ratio in dB (-inf for x <= 0)."""
    return 20 * math.log10(x) if x > 0 else -math.inf
