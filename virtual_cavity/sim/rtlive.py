"""The real-time block's live view written by its compiled call: the clock and the monitor
samples encoded into templates of their messages and queued for the publishing thread.

Encoded in Python (:class:`virtual_cavity.ros.realtime_loop.LiveView`) a monitor sample of a
cavity (four ``Vector3Stamped`` and a ``Float64MultiArray``) cost the loop about 3 us a
message: 12.6 of each 100 us block for 8 cavities at 1 kHz.  :class:`LiveTable` gives the
call (:func:`live_view`, from :func:`virtual_cavity.sim.rtmodule.rt_module`) each message as
a template of its CDR bytes with the offsets of its stamp and float64 fields and where each
field's value is in the run's series; at the steps where Python would have published them the
call writes the stamp and the values (the same bytes: test_rtlive) and queues the message
through a C function of ``rcl_publish_serialized_message``'s signature that does not wake the
publishing thread (:func:`virtual_cavity.ros.rt_publish.queue_only`); the loop wakes it once.
"""
from __future__ import annotations

import numpy as np
from numba import carray

from virtual_cavity.ccall import as_ptr, call3
from virtual_cavity.jit import kernel

#: the fields a message can have
MAX_FIELDS = 11
#: a message's spec: its CDR buffer, bytes, the byte offsets of its stamp's sec and nanosec
#: (-1: no stamp), its fields, the target (the first argument of the C function), the
#: address of its rcl_serialized_message_t, then per field: its byte offset, the address of
#: its series array (0: the step itself), the array's element bytes and the byte offset in
#: an element (8: the imaginary part of a complex)
SP_BUF, SP_BYTES, SP_SEC, SP_NSEC, SP_NF, SP_TARGET, SP_MSG, SP_FIELDS = range(8)
SPEC = SP_FIELDS + 4 * MAX_FIELDS
#: the live table: the C function, Ts [ns], the clock's period [steps] (0: none), the monitor
#: period [steps] (0: none), its phase [steps], the monitor's messages, then the clock's spec
#: and the monitor messages' specs
LV_FN, LV_TS_NS, LV_CLOCK, LV_MON, LV_PHASE, LV_N = range(6)
LV_SPECS = 6


@kernel
def _send(lv, s, j):
    """Message spec ``s`` (its first slot in ``lv``) of step ``j``: stamp, fields, queued."""
    if lv[s + SP_SEC] >= 0:
        t_ns = j * lv[LV_TS_NS]
        carray(as_ptr(lv[s + SP_BUF] + lv[s + SP_SEC]), (1,), np.int32)[0] = t_ns // 1_000_000_000
        carray(as_ptr(lv[s + SP_BUF] + lv[s + SP_NSEC]), (1,), np.uint32)[0] = \
            t_ns % 1_000_000_000
    for f in range(lv[s + SP_NF]):
        q = s + SP_FIELDS + 4 * f
        v = float(j)
        if lv[q + 1] != 0:
            v = carray(as_ptr(lv[q + 1] + j * lv[q + 2] + lv[q + 3]), (1,), np.float64)[0]
        carray(as_ptr(lv[s + SP_BUF] + lv[q]), (1,), np.float64)[0] = v
    return call3(lv[LV_FN], lv[s + SP_TARGET], lv[s + SP_MSG], 0)


@kernel
def live_view(lv, k, m):
    """The live view of steps ``k .. k + m - 1`` (the live table ``lv``): the clock at every
    multiple of its period, the monitor messages of the block's last step when the block
    crosses a monitor sample (``(j + 1 + phase) % period == 0``); returns the messages that
    did not fit in the queue."""
    lost = 0
    every = lv[LV_CLOCK]
    if every > 0:
        j = k + (every - k % every) % every
        while j < k + m:
            lost += _send(lv, LV_SPECS, j)
            j += every
    mon, ph = lv[LV_MON], lv[LV_PHASE]
    if mon > 0 and (k + m + ph) // mon > (k + ph) // mon:
        for i in range(lv[LV_N]):
            lost += _send(lv, LV_SPECS + SPEC * (1 + i), k + m - 1)
    return lost


class LiveTable:
    """The live table of one cavity's run (module docstring).

    Parameters
    ----------
    fn : int
        The address of the C function that queues a message (``queue_only``).
    ts_ns : int
        Sample time [ns].
    clock : tuple or None
        ``(target, layout)`` of ``/clock`` (a :class:`~virtual_cavity.wire.cdr.StampedLayout`)
        and its period ``clock_every`` [steps] as a third item; None: no clock.
    monitors : sequence
        ``(target, template, sec_offset, nanosec_offset, fields)`` of each monitor message,
        ``fields`` a sequence of ``(byte offset, array or None, part)``: the field's value is
        ``array[j]`` (``part`` 'real' / 'imag' of a complex array, None of a real one), or
        the step ``j`` itself (None); sec_offset -1: no stamp.
    monitor_every, phase : int
        The monitor's period and phase [steps] (:class:`~virtual_cavity.ros.realtime_loop.
        LiveView`'s).
    """

    def __init__(self, fn: int, ts_ns: int, clock, monitors, monitor_every: int, phase: int):
        self._keep = []
        lv = np.zeros(LV_SPECS + SPEC * (1 + len(monitors)), dtype=np.int64)
        lv[LV_FN], lv[LV_TS_NS], lv[LV_N] = fn, ts_ns, len(monitors)
        lv[LV_MON], lv[LV_PHASE] = monitor_every, phase
        if clock is not None:
            target, layout, every = clock
            lv[LV_CLOCK] = every
            self._spec(lv, LV_SPECS, target, layout.template, layout.sec_offset,
                       layout.nanosec_offset, ())
        for i, (target, template, sec, nsec, fields) in enumerate(monitors):
            self._spec(lv, LV_SPECS + SPEC * (1 + i), target, template, sec, nsec, fields)
        self.lv = lv

    def _spec(self, lv, s, target, template: bytes, sec: int, nsec: int, fields) -> None:
        """One message's spec at slot ``s``: its buffer placed so that its float64 fields are
        8-byte aligned."""
        if len(fields) > MAX_FIELDS:
            raise ValueError(f'rtlive: {len(fields)} fields, at most {MAX_FIELDS}')
        n = len(template)
        first = fields[0][0] if fields else 0
        raw = np.zeros(n + 16, dtype=np.uint8)
        off = (-(raw.ctypes.data + first)) % 8
        raw[off:off + n] = np.frombuffer(template, np.uint8)
        base = raw.ctypes.data + off
        msg = np.zeros(8, dtype=np.int64)          # rcl_serialized_message_t
        msg[0], msg[1], msg[2] = base, n, n
        self._keep += [raw, msg]
        lv[s + SP_BUF], lv[s + SP_BYTES], lv[s + SP_SEC], lv[s + SP_NSEC] = base, n, sec, nsec
        lv[s + SP_NF], lv[s + SP_TARGET], lv[s + SP_MSG] = len(fields), target, msg.ctypes.data
        for f, (byte, arr, part) in enumerate(fields):
            q = s + SP_FIELDS + 4 * f
            if arr is not None and (arr.ndim != 1 or not arr.flags.c_contiguous):
                raise ValueError('rtlive: a field\'s array is not a contiguous 1-D array')
            lv[q] = byte
            lv[q + 1] = 0 if arr is None else arr.ctypes.data
            lv[q + 2] = 0 if arr is None else arr.itemsize
            lv[q + 3] = 8 if part == 'imag' else 0
            if arr is not None:
                self._keep.append(arr)

    @property
    def address(self) -> int:
        """The table's address (for the block's table, :data:`~virtual_cavity.sim.rtblock.
        LIVE`)."""
        return int(self.lv.ctypes.data)
