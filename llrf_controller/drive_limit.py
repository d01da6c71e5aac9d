"""Drive magnitude limit shared by the RF controllers: clip |u|, keep the phase (compiled)."""
from __future__ import annotations

import math

from virtual_cavity.jit import kernel



@kernel
def limit_magnitude(u_i: float, u_q: float, limit: float) -> tuple:
    """``(u_i, u_q, clipped)``: the drive scaled to magnitude ``limit`` when it is above it.

    ``limit`` <= 0 means no limit.  The phase of the drive is kept.

    Parameters
    ----------
    u_i, u_q : float
        I and Q of the drive [drive units].
    limit : float
        Magnitude limit [drive units]; <= 0: none.

    Returns
    -------
    u_i, u_q : float
        The limited drive [drive units].
    clipped : bool
        The drive was above the limit.
    """
    if limit > 0.0:
        m2 = u_i * u_i + u_q * u_q
        if m2 > limit * limit:
            scale = limit / math.sqrt(m2)
            return u_i * scale, u_q * scale, True
    return u_i, u_q, False
