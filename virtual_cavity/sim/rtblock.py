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

With :meth:`BlockCall.publish_samples` the same call also publishes the block's tuner samples
(``/cavity/detuning``) right after computing them: their stamp and values written into one
serialised message, ``rcl_publish_serialized_message`` called through its address, the send
time taken with ``clock_gettime`` (time.monotonic's clock), all without the GIL.  Through
rclpy from Python the loop paid about 15 us a sample (the encoding, the call, the time and the
bookkeeping): at 10 kHz, 21 of the loop's 36 us a block (quiet machine, 10 s run).  The
samples stay on the loop's thread and in order: handed to the publishing thread, they waited
behind the tuner node on the other CPU (latency p50 0.63 s), and a later sample published by
one thread before an earlier one by another would reach the tuner out of order.
"""
from __future__ import annotations

import ctypes

import numpy as np
from numba import carray, cfunc, types

from virtual_cavity.ccall import as_ptr, call3
from virtual_cavity.jit import kernel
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
#: the tuner's samples published from the call (:meth:`BlockCall.publish_samples`; 0 at
#: S_PUB: not): the publisher's and the two C functions' addresses, the message, its stamp's
#: and x's addresses, the divider, Ts [ns], the samples' send times [ns] by sample and their
#: number, a timespec, then what was done: samples published, failed publications, the time
#: spent publishing them [ns]
S_PUB = CODE + 1
S_PUBLISH_FN, S_CLOCK_FN, S_MSG, S_STAMP, S_X = S_PUB + 1, S_PUB + 2, S_PUB + 3, S_PUB + 4, \
    S_PUB + 5
S_DIV, S_TS_NS, S_SENT, S_N_SENT, S_TIMESPEC = S_PUB + 6, S_PUB + 7, S_PUB + 8, S_PUB + 9, \
    S_PUB + 10
S_PUBLISHED, S_FAILED, S_SPENT_NS = S_PUB + 11, S_PUB + 12, S_PUB + 13
#: the cursors of the two streams of normals when compiled code takes their rows
#: (:class:`virtual_cavity.sim.rtmodule.ModuleCall`): buffer address, rows, columns, the next
#: row, row stride [bytes] (0: a fixed block, not advancing), of the plant's normals, then of
#: the receivers' noise
N_CUR = S_PUB + 14
M_CUR = N_CUR + 5
#: the live view written by the module's call (:mod:`virtual_cavity.sim.rtlive`; 0: none):
#: the live table's address and length, the messages that did not fit in the queue
LIVE, LIVE_N, LIVE_LOST = M_CUR + 5, M_CUR + 6, M_CUR + 7
SLOTS = M_CUR + 8
#: CLOCK_MONOTONIC of Linux (time.monotonic's clock)
CLOCK_MONOTONIC = 1


@kernel
def publish_samples(d, k, m):
    """The tuner's samples among steps ``k .. k + m - 1`` (every ``d[S_DIV]``-th step; x = the
    detuning estimate [Hz], y = the half-bandwidth estimate [Hz], z = 0, stamped with the
    step's time) written into the message of the table ``d`` and published, each one's send
    time (CLOCK_MONOTONIC [ns]) noted by sample (module docstring of rtblock)."""
    div, ts_ns = d[S_DIV], d[S_TS_NS]
    x_est = carray(as_ptr(d[OUT + 13] + 8 * k), (m,), np.float64)
    y_est = carray(as_ptr(d[OUT + 14] + 8 * k), (m,), np.float64)
    stamp = carray(as_ptr(d[S_STAMP]), (2,), np.int32)
    xyz = carray(as_ptr(d[S_X]), (3,), np.float64)
    sent = carray(as_ptr(d[S_SENT]), (d[S_N_SENT],), np.int64)
    tspec = carray(as_ptr(d[S_TIMESPEC]), (2,), np.int64)
    j = k + (div - k % div) % div
    if j >= k + m:
        return
    call3(d[S_CLOCK_FN], CLOCK_MONOTONIC, d[S_TIMESPEC], 0)
    t0 = tspec[0] * 1_000_000_000 + tspec[1]
    t = t0
    while j < k + m:
        t_ns = j * ts_ns
        stamp[0] = t_ns // 1_000_000_000
        stamp[1] = t_ns % 1_000_000_000
        xyz[0] = x_est[j - k]
        xyz[1] = y_est[j - k]
        xyz[2] = 0.0
        if call3(d[S_PUBLISH_FN], d[S_PUB], d[S_MSG], 0) == 0:
            d[S_PUBLISHED] += 1
        else:
            d[S_FAILED] += 1
        call3(d[S_CLOCK_FN], CLOCK_MONOTONIC, d[S_TIMESPEC], 0)
        t = tspec[0] * 1_000_000_000 + tspec[1]
        i = j // div
        if i < sent.shape[0]:
            sent[i] = t
        j += div
    d[S_SPENT_NS] += t - t0


@kernel
def block_of(d):
    """The block of the table ``d``: ``run_block`` of its arrays for steps
    ``d[K] .. d[K] + d[M] - 1`` of the run's series, then its tuner samples published (when
    :meth:`BlockCall.publish_samples` set it); writes ``d[DONE]`` and ``d[CODE]``."""
    f8, i8, c16 = np.float64, np.int64, np.complex128
    mf = carray(as_ptr(d[0]), (d[1],), f8)
    mi = carray(as_ptr(d[2]), (d[3],), i8)
    sf = carray(as_ptr(d[4]), (d[5],), f8)
    si = carray(as_ptr(d[6]), (d[7],), i8)
    rec = carray(as_ptr(d[8]), (d[9],), f8)
    mm = carray(as_ptr(d[10]), (d[11],), f8)
    ms = carray(as_ptr(d[12]), (d[13],), f8)
    inj = carray(as_ptr(d[14]), (d[15],), f8)
    lp = carray(as_ptr(d[16]), (d[17],), f8)
    ls = carray(as_ptr(d[18]), (d[19],), f8)
    tp = carray(as_ptr(d[20]), (d[21],), f8)
    tst = carray(as_ptr(d[22]), (d[23],), f8)
    hold = carray(as_ptr(d[24]), (d[25],), f8)
    cp = carray(as_ptr(d[26]), (d[27],), f8)
    cs = carray(as_ptr(d[28]), (d[29],), f8)
    normals = carray(as_ptr(d[NORMALS]), (d[NORMALS + 1], d[NORMALS + 2]), f8)
    mnoise = carray(as_ptr(d[MNOISE]), (d[MNOISE + 1], d[MNOISE + 2]), f8)
    n_total = d[N_TOTAL]
    k = d[K]
    m = d[M]
    o = OUT
    done, code = run_packed(
        mf, mi, sf, si, rec, normals, mm, ms, mnoise, (inj, 0), n_total,
        carray(as_ptr(d[OFFSET0]), (1,), f8)[0], (d[LLRF_KIND], lp, ls), (tp, tst),
        d[RATE_DIVIDER], 1, hold, cp, cs,
        (carray(as_ptr(d[o] + 8 * k), (m,), f8), carray(as_ptr(d[o + 1] + 16 * k), (m,), c16),
         carray(as_ptr(d[o + 2] + 16 * k), (m,), c16), carray(as_ptr(d[o + 3] + 16 * k), (m,), c16),
         carray(as_ptr(d[o + 4] + 16 * k), (m,), c16), carray(as_ptr(d[o + 5] + 8 * k), (m,), f8),
         carray(as_ptr(d[o + 6] + 8 * k), (m,), f8), carray(as_ptr(d[o + 7] + 8 * k), (m,), f8),
         carray(as_ptr(d[o + 8] + 8 * k), (m,), f8), carray(as_ptr(d[o + 9] + 8 * k), (m,), f8),
         carray(as_ptr(d[o + 10] + 16 * k), (m,), c16),
         carray(as_ptr(d[o + 11] + 16 * k), (m,), c16),
         carray(as_ptr(d[o + 12] + 16 * k), (m,), c16),
         carray(as_ptr(d[o + 13] + 8 * k), (m,), f8), carray(as_ptr(d[o + 14] + 8 * k), (m,), f8)),
        m)
    d[DONE] = done
    d[CODE] = code
    if d[S_PUB] != 0:
        publish_samples(d, k, done)


@cfunc(types.void(types.voidptr), nopython=True, cache=True, error_model='numpy')
def rt_block(desc_ptr):
    """The block of the table at ``desc_ptr`` (:func:`block_of`)."""
    block_of(carray(desc_ptr, (SLOTS,), np.int64))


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

    def publish_samples(self, publisher: int, publish_fn: int, template: bytes, div: int,
                        ts_ns: int, n_samples: int) -> np.ndarray:
        """From now on each call also publishes the tuner's samples among its steps, right
        after computing them and without the GIL (:func:`publish_samples`).

        Parameters
        ----------
        publisher : int
            The address of the ``rcl_publisher_t`` (``/cavity/detuning``).
        publish_fn : int
            The address of ``rcl_publish_serialized_message`` (or of any C function of its
            signature: the tests give one that keeps the bytes).
        template : bytes
            The CDR ``Vector3Stamped`` of the topic with stamp 0 and x = y = z = 0: the
            stamp is written at bytes 4-11, x, y, z in the last 24.
        div : int
            The tuner's rate divider [steps].
        ts_ns : int
            Sample time [ns].
        n_samples : int
            The samples of the run (the length of the send times).

        Returns
        -------
        numpy.ndarray
            The send time of each sample (index: step // div) [ns, CLOCK_MONOTONIC], -1 until
            it went out; the counts are :attr:`published` and :attr:`failed`.
        """
        n = len(template)
        if n < 36 or (n - 24 - 4) % 8:
            raise ValueError(f'rt_block: {n} bytes are not a CDR Vector3Stamped')
        # the bytes placed so that x, y, z are 8-byte and the stamp 4-byte aligned
        raw = np.zeros(n + 16, dtype=np.uint8)
        off = (-(raw.ctypes.data + n - 24)) % 8
        raw[off:off + n] = np.frombuffer(template, np.uint8)
        base = raw.ctypes.data + off
        msg = np.zeros(8, dtype=np.int64)      # rcl_serialized_message_t: buffer, length,
        msg[0], msg[1], msg[2] = base, n, n    # capacity, allocator (unused: zeros)
        sent = np.full(max(1, int(n_samples)), -1, dtype=np.int64)
        tspec = np.zeros(2, dtype=np.int64)
        clock = ctypes.cast(ctypes.CDLL(None).clock_gettime, ctypes.c_void_p).value
        self._sample_keep = (raw, msg, sent, tspec)
        d = self.d
        d[S_PUBLISH_FN], d[S_CLOCK_FN], d[S_MSG] = publish_fn, clock, msg.ctypes.data
        d[S_STAMP], d[S_X] = base + 4, base + n - 24
        d[S_DIV], d[S_TS_NS], d[S_SENT], d[S_N_SENT] = div, ts_ns, sent.ctypes.data, len(sent)
        d[S_TIMESPEC] = tspec.ctypes.data
        d[S_PUB] = publisher
        return sent

    @property
    def published(self) -> int:
        """Tuner samples published by the calls so far."""
        return int(self.d[S_PUBLISHED])

    @property
    def spent_s(self) -> float:
        """Wall time the calls spent publishing tuner samples so far [s]."""
        return 1e-9 * int(self.d[S_SPENT_NS])

    @property
    def failed(self) -> int:
        """Failed publications of tuner samples so far."""
        return int(self.d[S_FAILED])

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
