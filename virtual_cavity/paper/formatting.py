"""Number formatting shared by the verdicts and the report."""
from __future__ import annotations

import math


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


def db(x: float) -> float:
    """An amplitude ratio in dB (-inf for x <= 0)."""
    return 20 * math.log10(x) if x > 0 else -math.inf
