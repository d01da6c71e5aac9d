"""The real-time loop's answers taken without the GIL: every cavity's tuner subscription read by
one compiled call a block.

A cryomodule's loop took each tuner's answers at every block through rclpy
(``take_message``, about 1.1 us a cavity when nothing has come: 8.6 us of each 100 us block for
8 cavities, 10 s at 1 kHz).  :func:`rt_take` calls ``rcl_take_serialized_message`` through its
address for every subscription of its table until none has more (or the cavity's
:class:`Inbox` is full: the rest stays queued for the next block), copying each serialised
message (the CDR bytes rclpy's ``raw`` take gives) into the cavity's inbox; Python then reads
only the inboxes that hold something (:meth:`Inbox.take`, the ``take`` of
:class:`~virtual_cavity.ros.realtime_loop.TunerLink`).  The answers are taken at the start of
each block as before, in the order they came.
"""
from __future__ import annotations

import ctypes

import numpy as np
from numba import carray, cfunc, types

from virtual_cavity.ccall import as_ptr, call4

#: an inbox's table: the rcl_subscription_t, rcl_take_serialized_message, the
#: rcl_serialized_message_t (buffer, length, capacity, allocator), the rmw_message_info_t, the
#: records' address, their number and bytes each, the records held, their lengths' address,
#: the takes that failed (neither a message nor "none")
TK_SUB, TK_FN, TK_MSG, TK_INFO, TK_REC, TK_CAP, TK_BYTES, TK_COUNT, TK_LENS, TK_FAILED = range(10)
TK_SLOTS = 10
#: rcl's "no message" (RCL_RET_SUBSCRIPTION_TAKE_FAILED)
TAKE_NONE = 401
#: the module's table: inboxes, messages held in all, then each inbox's table address
T_N, T_HELD, T_INBOXES = 0, 1, 2


@cfunc(types.void(types.voidptr), nopython=True, cache=True, error_model='numpy')
def rt_take(tab_ptr):
    """Take every message that has come on each inbox's subscription (until its inbox is
    full) into its records; ``t[T_HELD]``: the messages the inboxes hold now."""
    head = carray(tab_ptr, (T_INBOXES,), np.int64)
    t = carray(tab_ptr, (T_INBOXES + head[T_N],), np.int64)
    held = 0
    for i in range(t[T_N]):
        d = carray(as_ptr(t[T_INBOXES + i]), (TK_SLOTS,), np.int64)
        msg = carray(as_ptr(d[TK_MSG]), (3,), np.int64)
        cap, nbytes = d[TK_CAP], d[TK_BYTES]
        lens = carray(as_ptr(d[TK_LENS]), (cap,), np.int64)
        rec = carray(as_ptr(d[TK_REC]), (cap * nbytes,), np.uint8)
        while d[TK_COUNT] < cap:
            r = call4(d[TK_FN], d[TK_SUB], d[TK_MSG], d[TK_INFO], 0)
            if r != 0:
                if r != TAKE_NONE:
                    d[TK_FAILED] += 1
                break
            c, n = d[TK_COUNT], msg[1]
            src = carray(as_ptr(msg[0]), (n,), np.uint8)
            for b in range(min(n, nbytes)):
                rec[c * nbytes + b] = src[b]
            lens[c] = n
            d[TK_COUNT] = c + 1
        held += d[TK_COUNT]
    t[T_HELD] = held


def take_symbols():
    """(address of rcl_take_serialized_message, librcutils), or None without them."""
    try:
        rcl, rcutils = ctypes.CDLL('librcl.so'), ctypes.CDLL('librcutils.so')
        return ctypes.cast(rcl.rcl_take_serialized_message, ctypes.c_void_p).value, rcutils
    except (OSError, AttributeError):
        return None


class _Allocator(ctypes.Structure):
    _fields_ = [('allocate', ctypes.c_void_p), ('deallocate', ctypes.c_void_p),
                ('reallocate', ctypes.c_void_p), ('zero_allocate', ctypes.c_void_p),
                ('state', ctypes.c_void_p)]


class Inbox:
    """The messages of one raw rclpy subscription ``sub``, taken by :func:`rt_take` into
    ``capacity`` records of ``record_bytes``; :meth:`take` hands them out in order.

    Parameters
    ----------
    sub : rclpy.subscription.Subscription
        A subscription created with ``raw=True``; nothing else takes from it meanwhile.
    symbols : tuple
        :func:`take_symbols`.
    capacity : int
        The records (the messages one block may take).
    record_bytes : int
        The bytes of a record: a longer message is refused by :meth:`take` (ValueError).
    """

    def __init__(self, sub, symbols, capacity: int = 32, record_bytes: int = 256):
        take_fn, rcutils = symbols
        self.sub = sub
        self.handle = sub.handle
        self.handle.__enter__()                # kept alive while the inbox is
        rcutils.rcutils_get_default_allocator.restype = _Allocator
        self._alloc = rcutils.rcutils_get_default_allocator()
        self.msg = np.zeros(8, dtype=np.int64)  # rcutils_uint8_array_t
        if rcutils.rcutils_uint8_array_init(ctypes.c_void_p(self.msg.ctypes.data),
                                            ctypes.c_size_t(1024), ctypes.byref(self._alloc)):
            raise RuntimeError('rcutils_uint8_array_init failed')
        self._fini = rcutils.rcutils_uint8_array_fini
        self.info = np.zeros(64, dtype=np.int64)   # rmw_message_info_t (room to spare)
        self.rec = np.zeros((capacity, record_bytes), dtype=np.uint8)
        self.lens = np.zeros(capacity, dtype=np.int64)
        d = np.zeros(TK_SLOTS, dtype=np.int64)
        d[TK_SUB], d[TK_FN], d[TK_MSG] = self.handle.pointer, take_fn, self.msg.ctypes.data
        d[TK_INFO], d[TK_REC], d[TK_CAP] = self.info.ctypes.data, self.rec.ctypes.data, capacity
        d[TK_BYTES], d[TK_LENS] = record_bytes, self.lens.ctypes.data
        self.d = d
        self.pos = 0

    def take(self, _index: int = 0):
        """The next message taken (its CDR bytes), or None (the records then emptied)."""
        d = self.d
        if self.pos < d[TK_COUNT]:
            i = self.pos
            self.pos += 1
            n = int(self.lens[i])
            if n > self.rec.shape[1]:
                raise ValueError(f'{self.sub.topic_name}: a message of {n} bytes, longer than '
                                 f'the inbox\'s records ({self.rec.shape[1]})')
            return self.rec[i, :n].tobytes()
        d[TK_COUNT] = 0
        self.pos = 0
        return None

    @property
    def failed(self) -> int:
        """Takes that failed so far (rcl returned neither a message nor "none")."""
        return int(self.d[TK_FAILED])

    def close(self) -> None:
        """The serialised message's buffer freed, the subscription's handle released."""
        if self.handle is not None:
            self._fini(ctypes.c_void_p(self.msg.ctypes.data))
            self.handle.__exit__(None, None, None)
            self.handle = None


class Inboxes:
    """``call() -> held``: :func:`rt_take` over ``inboxes`` (one call of one argument); returns
    the messages they hold."""

    def __init__(self, inboxes):
        self.inboxes = list(inboxes)
        t = np.zeros(T_INBOXES + len(self.inboxes), dtype=np.int64)
        t[T_N] = len(self.inboxes)
        t[T_INBOXES:] = [b.d.ctypes.data for b in self.inboxes]
        self.t = t
        self._fn = ctypes.CFUNCTYPE(None, ctypes.c_void_p)(rt_take.address)
        self._addr = t.ctypes.data

    def __call__(self) -> int:
        self._fn(self._addr)
        return int(self.t[T_HELD])
