"""The real-time loop's block: :func:`~virtual_cavity.sim.blockloop.run_block` in one compiled
call that takes one argument.

``run_block`` takes 41 arguments.  Called from Python it costs about 20-25 us here besides its
arithmetic (the unboxing of 30 arrays, the dispatch, the block's views cut in Python): as much
as ten steps of the plant with the measurement chain.  :class:`BlockCall` gives it the same
arrays through a table of their addresses and lengths (``desc``, int64), built once for the run:
a block is then a ctypes call of the compiled :func:`rt_block` (a numba ``cfunc``) with the
table's address, which rebuilds the arrays (``numba.carray``, no copy), cuts the block's views
of the run's series at step k and calls ``run_block`` (as ``blockloop.run_packed``, its
arguments in tuples: a call of 41 cannot be inlined).  The arithmetic is
``run_block``'s, so the series are the same bit for bit (test_realtime).  The arrays must stay
where they are for the run (none of them is replaced during one).
"""
from __future__ import annotations

import ctypes

import numpy as np
from llvmlite import ir
from numba import carray, cfunc, types
from numba.extending import intrinsic

from virtual_cavity.sim.blockloop import HOLD_PIEZO_V, run_packed

#: the 1-D arrays of run_block before its block outputs, in its order (address, length each)
FIXED = ('mf', 'mi', 'sf', 'si', 'rec', 'mm', 'ms', 'inj', 'lp', 'ls', 'tp', 'tst', 'hold',
         'cp', 'cs')
#: int64 arrays among them
INT_ARRAYS = ('mi', 'si')
#: the block outputs (run_block's, in its order): their dtype (f float64, c complex128)
OUTPUTS = (('t_s', 'f'), ('probe', 'c'), ('forward', 'c'), ('reflected', 'c'), ('drive', 'c'),
           ('detuning_hz', 'f'), ('lorentz_hz', 'f'), ('microphonics_hz', 'f'),
           ('piezo_hz', 'f'), ('piezo_v', 'f'), ('probe_measured', 'c'),
           ('forward_measured', 'c'), ('reflected_measured', 'c'),
           ('detuning_estimate_hz', 'f'), ('half_bandwidth_estimate_hz', 'f'))
#: slots of the table after the fixed arrays' 2 x 15
NORMALS = 2 * len(FIXED)              # address, rows, columns of the microphonics normals
MNOISE = NORMALS + 3                  # the same of the receivers' noise
OUT = MNOISE + 3                      # the outputs' base addresses (15)
N_TOTAL = OUT + len(OUTPUTS)
LLRF_KIND = N_TOTAL + 1
RATE_DIVIDER = LLRF_KIND + 1
OFFSET0 = RATE_DIVIDER + 1            # the address of a float64 holding offset0 [Hz]
K = OFFSET0 + 1                       # the block: its first step, its steps
M = K + 1
DONE = M + 1                          # the results: steps done, code
CODE = DONE + 1
SLOTS = CODE + 1


@intrinsic
def _ptr(typingctx, addr):
    """The address ``addr`` (int64) as a ``void *``."""
    sig = types.voidptr(types.int64)

    def codegen(context, builder, signature, args):
        return builder.inttoptr(args[0], ir.IntType(8).as_pointer())
    return sig, codegen


@cfunc(types.void(types.voidptr), nopython=True, cache=True, error_model='numpy')
def rt_block(desc_ptr):
    """The block of the table at ``desc_ptr``: ``run_block`` of its arrays for steps
    ``d[K] .. d[K] + d[M] - 1`` of the run's series; writes ``d[DONE]`` and ``d[CODE]``."""
    d = carray(desc_ptr, (SLOTS,), np.int64)
    f8, i8, c16 = np.float64, np.int64, np.complex128
    mf = carray(_ptr(d[0]), (d[1],), f8)
    mi = carray(_ptr(d[2]), (d[3],), i8)
    sf = carray(_ptr(d[4]), (d[5],), f8)
    si = carray(_ptr(d[6]), (d[7],), i8)
    rec = carray(_ptr(d[8]), (d[9],), f8)
    mm = carray(_ptr(d[10]), (d[11],), f8)
    ms = carray(_ptr(d[12]), (d[13],), f8)
    inj = carray(_ptr(d[14]), (d[15],), f8)
    lp = carray(_ptr(d[16]), (d[17],), f8)
    ls = carray(_ptr(d[18]), (d[19],), f8)
    tp = carray(_ptr(d[20]), (d[21],), f8)
    tst = carray(_ptr(d[22]), (d[23],), f8)
    hold = carray(_ptr(d[24]), (d[25],), f8)
    cp = carray(_ptr(d[26]), (d[27],), f8)
    cs = carray(_ptr(d[28]), (d[29],), f8)
    normals = carray(_ptr(d[NORMALS]), (d[NORMALS + 1], d[NORMALS + 2]), f8)
    mnoise = carray(_ptr(d[MNOISE]), (d[MNOISE + 1], d[MNOISE + 2]), f8)
    n_total = d[N_TOTAL]
    k = d[K]
    m = d[M]
    o = OUT
    done, code = run_packed(
        mf, mi, sf, si, rec, normals, mm, ms, mnoise, inj, n_total,
        carray(_ptr(d[OFFSET0]), (1,), f8)[0], (d[LLRF_KIND], lp, ls), (tp, tst),
        d[RATE_DIVIDER], 1, hold, cp, cs,
        (carray(_ptr(d[o] + 8 * k), (m,), f8), carray(_ptr(d[o + 1] + 16 * k), (m,), c16),
         carray(_ptr(d[o + 2] + 16 * k), (m,), c16), carray(_ptr(d[o + 3] + 16 * k), (m,), c16),
         carray(_ptr(d[o + 4] + 16 * k), (m,), c16), carray(_ptr(d[o + 5] + 8 * k), (m,), f8),
         carray(_ptr(d[o + 6] + 8 * k), (m,), f8), carray(_ptr(d[o + 7] + 8 * k), (m,), f8),
         carray(_ptr(d[o + 8] + 8 * k), (m,), f8), carray(_ptr(d[o + 9] + 8 * k), (m,), f8),
         carray(_ptr(d[o + 10] + 16 * k), (m,), c16),
         carray(_ptr(d[o + 11] + 16 * k), (m,), c16),
         carray(_ptr(d[o + 12] + 16 * k), (m,), c16),
         carray(_ptr(d[o + 13] + 8 * k), (m,), f8), carray(_ptr(d[o + 14] + 8 * k), (m,), f8)),
        m)
    d[DONE] = done
    d[CODE] = code


class BlockCall:
    """``call(k, m, piezo_v) -> (done, code)``: ``run_block`` of ``loop`` (a
    :class:`~virtual_cavity.sim.realtime.HeldPiezoLoop`) for steps ``k .. k + m - 1`` of the
    run's series ``ser`` with the piezo command ``piezo_v`` [V], through :func:`rt_block`
    (module docstring); the loop's streams of normals are taken as by its ``advance``.

    Parameters
    ----------
    loop : HeldPiezoLoop
        The plant, the controllers, the check and the hold of the run.
    ser : Series
        The run's series (all its steps; the block outputs are its arrays).
    """

    def __init__(self, loop, ser):
        p, lc, tc, me = loop.plant, loop.llrf, loop.tuner, loop.plant.meas
        arrays = {'mf': p.mf, 'mi': p.mi, 'sf': p.sf, 'si': p.si, 'rec': p.rec, 'mm': me.mm,
                  'ms': me.ms, 'inj': loop._inj, 'lp': lc.prm, 'ls': lc.st, 'tp': tc.prm,
                  'tst': tc.st, 'hold': loop._hold, 'cp': loop.check.cp, 'cs': loop.check.cs}
        d = np.zeros(SLOTS, dtype=np.int64)
        for i, name in enumerate(FIXED):
            a = arrays[name]
            want = np.int64 if name in INT_ARRAYS else np.float64
            if a.dtype != want or a.ndim != 1 or not a.flags.c_contiguous:
                raise ValueError(f'rt_block: {name} is {a.dtype} {a.shape}, not contiguous {want}')
            d[2 * i], d[2 * i + 1] = a.ctypes.data, len(a)
        for j, (field, kind) in enumerate(OUTPUTS):
            a = ser.data[field]
            if a.dtype != (np.complex128 if kind == 'c' else np.float64) or \
                    not a.flags.c_contiguous:
                raise ValueError(f'rt_block: series field {field} is {a.dtype}')
            d[OUT + j] = a.ctypes.data
        self.offset0 = np.array([loop._offset0], dtype=np.float64)
        d[N_TOTAL], d[LLRF_KIND] = loop.n_total, lc.kind
        d[RATE_DIVIDER], d[OFFSET0] = loop.sc.tuner.rate_divider, self.offset0.ctypes.data
        self.n = len(ser)
        self.d = d
        self._keep = (arrays, ser)               # the arrays the table points into
        self.hold = loop._hold
        self.normals, self.mnoise = loop._normals, loop._meas_normals   # their streams (_Ahead)
        self._fn = ctypes.CFUNCTYPE(None, ctypes.c_void_p)(rt_block.address)
        self._addr = d.ctypes.data

    def __call__(self, k: int, m: int, piezo_v: float) -> tuple[int, int]:
        """Steps ``k .. k + m - 1`` with the piezo command ``piezo_v`` [V]; ``(done, code)``
        as :func:`run_block`."""
        if k < 0 or k + m > self.n:
            raise ValueError(f'rt_block: steps {k} .. {k + m - 1} outside the series')
        d = self.d
        self.hold[HOLD_PIEZO_V] = piezo_v
        d[NORMALS], d[NORMALS + 1], d[NORMALS + 2] = self.normals.take(m)
        d[MNOISE], d[MNOISE + 1], d[MNOISE + 2] = self.mnoise.take(m)
        d[K], d[M] = k, m
        self._fn(self._addr)
        return int(d[DONE]), int(d[CODE])
