"""The real-time loop's publications, from a thread that never takes the GIL.

One DDS write costs the loop 12-35 us here (``rcl_publish_serialized_message``, more through
rclpy), and the loop publishes 6 messages a millisecond with the tuner at 1 kHz (a tuner
sample, /clock, the four monitor topics) and 15 at 10 kHz: 20-48 us of every 100 us block.
So the loop puts the serialised bytes of the live view into a queue (the ``send`` of
:meth:`PublishQueue.sender`, a compiled copy: 2-4 us), and a thread of its own writes them to
DDS (the tuner's samples, whose latency counts, the loop publishes itself):

* the thread runs one compiled function (:func:`publish_loop`, numba ``nogil``) from its start
  to its end: it never takes the GIL, so the loop never waits for it (a Python thread that
  publishes takes the GIL several times a message, and made the tuner's latency 5x worse);
* it calls ``rcl_publish_serialized_message`` of ``librcl`` itself, through its address;
* it sleeps on an eventfd that the loop signals once per block with messages;
* it runs off the loop's CPU under SCHED_FIFO two priorities below the loop, one below the
  tuner node and the DDS threads beside it.  (On the loop's CPU, publishing while the loop
  slept, it fell behind: with the measurement chain the loop takes 85 us of each 100 us block
  at load 5, and the queue overflowed: 21 101 of 30 000 messages dropped in 5 s.)

The queue holds :data:`SLOTS` messages of at most :data:`SLOT_BYTES` bytes; a message that
finds it full (the thread stalled for seconds) is counted (``dropped``), never waited for.
Where ``librcl`` or the eventfd is not available, :class:`PublishQueue` publishes through
rclpy at once, in the loop (``mode`` says which).
"""
from __future__ import annotations

import ctypes
import os
import threading

import numpy as np
from llvmlite import ir
from numba import carray, cfunc, types
from numba.core import cgutils
from numba.extending import intrinsic

from virtual_cavity.ccall import as_ptr, call3
from virtual_cavity.jit import kernel
from virtual_cavity.threads import realtime_cpu

#: messages the queue holds
SLOTS = 4096
#: the largest message [bytes] (a Vector3Stamped of the contract is about 60)
SLOT_BYTES = 256
#: words of the control array: the next slot to fill, the next to publish, stop, published,
#: failed publications, messages dropped (queue full or too long)
HEAD, TAIL, STOP, SENT, FAILED, DROPPED = range(6)
#: rcl_serialized_message_t: buffer, buffer_length, buffer_capacity, allocator (5 pointers)
MSG_WORDS = 8


@intrinsic
def _call3_ssize(typingctx, fn, a, b, c):
    """``fn(a, b, c)`` as :func:`virtual_cavity.ccall.call3`, with a pointer-sized result
    (``read``)."""
    sig = types.int64(types.int64, types.int64, types.int64, types.int64)

    def codegen(context, builder, signature, args):
        i64 = ir.IntType(64)
        fnty = ir.FunctionType(i64, [i64, i64, i64])
        f = builder.inttoptr(args[0], fnty.as_pointer())
        return builder.call(f, list(args[1:]))
    return sig, codegen


@intrinsic
def _load_acquire(typingctx, arr, i):
    """``arr[i]`` (int64) read with acquire ordering (what the other thread wrote before)."""
    sig = types.int64(arr, i)

    def codegen(context, builder, signature, args):
        aryty = signature.args[0]
        ary = context.make_array(aryty)(context, builder, args[0])
        ptr = cgutils.get_item_pointer(context, builder, aryty, ary, [args[1]])
        return builder.load_atomic(ptr, 'acquire', 8)
    return sig, codegen


@intrinsic
def _store_release(typingctx, arr, i, v):
    """``arr[i] = v`` (int64) written with release ordering (after the writes before it)."""
    sig = types.void(arr, i, v)

    def codegen(context, builder, signature, args):
        aryty = signature.args[0]
        ary = context.make_array(aryty)(context, builder, args[0])
        ptr = cgutils.get_item_pointer(context, builder, aryty, ary, [args[1]])
        builder.store_atomic(args[2], ptr, 'release', 8)
        return context.get_dummy_value()
    return sig, codegen


@kernel
def enqueue(hdr, data, ctl, pub, msg):
    """Put the message ``msg`` (uint8) for publisher ``pub`` (an index of the publishers) into
    the queue; 1, or 0 when it does not fit (counted in ``ctl[DROPPED]``)."""
    head = ctl[HEAD]
    n = msg.shape[0]
    if head - _load_acquire(ctl, TAIL) >= hdr.shape[0] or n > data.shape[1]:
        ctl[DROPPED] += 1
        return 0
    slot = head % hdr.shape[0]
    hdr[slot, 0] = pub
    hdr[slot, 1] = n
    data[slot, :n] = msg
    _store_release(ctl, HEAD, head + 1)
    return 1


@kernel
def publish_loop(hdr, data_addr, ctl, pubs, msg, msg_addr, publish_fn, read_fn, efd,
                 scratch_addr):
    """The publishing thread: publish the queued messages in order (``publish_fn`` =
    ``rcl_publish_serialized_message``, ``pubs``: the rcl publishers' addresses, ``msg``: the
    rcl_serialized_message_t at ``msg_addr``), sleep on the eventfd ``efd`` (``read_fn`` =
    libc ``read``) when the queue is empty, return once ``ctl[STOP]`` is set and the queue
    is empty."""
    slots = hdr.shape[0]
    stride = SLOT_BYTES
    while True:
        tail = ctl[TAIL]
        if tail == _load_acquire(ctl, HEAD):
            if _load_acquire(ctl, STOP) != 0:
                return
            _call3_ssize(read_fn, efd, scratch_addr, 8)
            continue
        slot = tail % slots
        msg[0] = data_addr + slot * stride
        msg[1] = hdr[slot, 1]
        msg[2] = stride
        if call3(publish_fn, pubs[hdr[slot, 0]], msg_addr, 0) == 0:
            ctl[SENT] += 1
        else:
            ctl[FAILED] += 1
        _store_release(ctl, TAIL, tail + 1)


#: words of a C sender's table (:meth:`PublishQueue.c_sender`): the header's, the data's and
#: the control array's addresses, the slots, the publisher's index, the eventfd, the address
#: of libc ``write`` and of a uint64 1 (the eventfd's increment)
C_HDR, C_DATA, C_CTL, C_SLOTS, C_PUB, C_EFD, C_WRITE, C_ONE = range(8)


@cfunc(types.int32(types.int64, types.int64, types.int64), nopython=True, cache=True)
def queue_only(table, msg_addr, _allocation):
    """As :func:`queue_publish`, without waking the thread (the caller wakes it once for what
    it queued: :meth:`PublishQueue.flush`, the live view of a real-time block)."""
    d = carray(as_ptr(table), (8,), np.int64)
    hdr = carray(as_ptr(d[C_HDR]), (d[C_SLOTS], 2), np.int64)
    data = carray(as_ptr(d[C_DATA]), (d[C_SLOTS], SLOT_BYTES), np.uint8)
    ctl = carray(as_ptr(d[C_CTL]), (8,), np.int64)
    m = carray(as_ptr(msg_addr), (2,), np.int64)
    return 1 - enqueue(hdr, data, ctl, d[C_PUB], carray(as_ptr(m[0]), (m[1],), np.uint8))


@cfunc(types.int32(types.int64, types.int64, types.int64), nopython=True, cache=True)
def queue_publish(table, msg_addr, _allocation):
    """``rcl_publish_serialized_message``'s signature, publishing through the queue: the
    ``rcl_serialized_message_t`` at ``msg_addr`` queued for the publisher of the C sender's
    table at ``table`` (:meth:`PublishQueue.c_sender`) and the thread woken; 0, or 1 when the
    queue had no room (counted in its ``dropped``)."""
    d = carray(as_ptr(table), (8,), np.int64)
    hdr = carray(as_ptr(d[C_HDR]), (d[C_SLOTS], 2), np.int64)
    data = carray(as_ptr(d[C_DATA]), (d[C_SLOTS], SLOT_BYTES), np.uint8)
    ctl = carray(as_ptr(d[C_CTL]), (8,), np.int64)
    m = carray(as_ptr(msg_addr), (2,), np.int64)
    if enqueue(hdr, data, ctl, d[C_PUB], carray(as_ptr(m[0]), (m[1],), np.uint8)) == 0:
        return 1
    _call3_ssize(d[C_WRITE], d[C_EFD], d[C_ONE], 8)
    return 0


def rcl_symbols():
    """(address of rcl_publish_serialized_message, address of libc read), or None."""
    try:
        rcl = ctypes.CDLL('librcl.so')
        libc = ctypes.CDLL(None)
        return (ctypes.cast(rcl.rcl_publish_serialized_message, ctypes.c_void_p).value,
                ctypes.cast(libc.read, ctypes.c_void_p).value)
    except (OSError, AttributeError):
        return None


def load_kernels(hdr=None, data=None, pubs=None, msg=None, scratch=None, publish_fn: int = 0,
                 read_fn: int = 0, efd: int = -1) -> None:
    """Both kernels of the thread compiled, or loaded from the cache, now and not at the first
    message: a queue message of no bytes (read only, as the loop's ``np.frombuffer`` of bytes:
    another type would compile again, 12 ms at the run's first block) into a control vector of
    its own, and a loop told to stop (the queue empty: it returns at once, calling neither
    function).  Without arguments: on arrays of the queue's types (a warm-up)."""
    hdr = np.zeros((SLOTS, 2), dtype=np.int64) if hdr is None else hdr
    data = np.zeros((SLOTS, SLOT_BYTES), dtype=np.uint8) if data is None else data
    pubs = np.zeros(1, dtype=np.int64) if pubs is None else pubs
    msg = np.zeros(MSG_WORDS, dtype=np.int64) if msg is None else msg
    scratch = np.zeros(1, dtype=np.int64) if scratch is None else scratch
    ctl = np.zeros(8, dtype=np.int64)
    enqueue(hdr, data, ctl, 0, np.frombuffer(b'', np.uint8))
    ctl[:] = 0
    ctl[STOP] = 1
    publish_loop(hdr, data.ctypes.data, ctl, pubs, msg, msg.ctypes.data, publish_fn, read_fn,
                 efd, scratch.ctypes.data)


class PublishQueue:
    """Publishes the serialised messages the real-time loop hands over, in order, from a
    thread that never takes the GIL (module docstring).

    Parameters
    ----------
    publishers : sequence
        The rclpy publishers (``send`` takes an index of this sequence).
    priority : int
        SCHED_FIFO priority of the thread (two below the loop; 0: not asked).

    Attributes
    ----------
    mode : str
        How it publishes and where it runs (for the run's ``real_time.os``).
    """

    def __init__(self, publishers, priority: int):
        self.publishers = list(publishers)
        self.priority = int(priority)
        self.hdr = np.zeros((SLOTS, 2), dtype=np.int64)
        self.data = np.zeros((SLOTS, SLOT_BYTES), dtype=np.uint8)
        self.ctl = np.zeros(8, dtype=np.int64)
        self.thread = None
        self.efd = -1
        rt = realtime_cpu()              # asked now: the loop's thread is pinned later
        self.cpus = None if rt is None else set(os.sched_getaffinity(0)) - {rt}
        syms = rcl_symbols() if hasattr(os, 'eventfd') else None
        if syms is None:
            self.mode = 'rclpy publish in the loop (librcl or eventfd not available)'
            return
        self.efd = os.eventfd(0, 0)
        self.pubs = np.array([p.handle.pointer for p in self.publishers], dtype=np.int64)
        self.msg = np.zeros(MSG_WORDS, dtype=np.int64)
        self.scratch = np.zeros(1, dtype=np.int64)
        self.mode = 'starting'
        self._started = threading.Event()
        self.thread = threading.Thread(target=self._run, args=syms, name='rt-publish',
                                       daemon=True)
        self.thread.start()
        self._started.wait(30.0)
        self.pin()

    def pin(self) -> str:
        """The thread off the loop's CPU under SCHED_FIFO ``priority`` where Linux allows it
        (again after the loop has set the process's other threads); returns :attr:`mode`."""
        if self.thread is None:
            return self.mode
        where = 'on every CPU (one CPU)'
        if self.cpus is not None:
            try:
                os.sched_setaffinity(self.tid, self.cpus)
                where = f'on cpus {sorted(self.cpus)}'
            except OSError as e:
                where = f'not pinned ({e.strerror})'
        sched = 'SCHED_OTHER'
        if self.priority > 0:
            try:
                os.sched_setscheduler(self.tid, os.SCHED_FIFO, os.sched_param(self.priority))
                sched = f'SCHED_FIFO {self.priority}'
            except OSError as e:
                sched = f'SCHED_OTHER (SCHED_FIFO refused: {e.strerror})'
        self.mode = f'a thread without the GIL, {sched}, {where}'
        return self.mode

    def _run(self, publish_fn: int, read_fn: int) -> None:
        self.tid = threading.get_native_id()
        load_kernels(self.hdr, self.data, self.pubs, self.msg, self.scratch, publish_fn,
                     read_fn, self.efd)
        self._started.set()
        publish_loop(self.hdr, self.data.ctypes.data, self.ctl, self.pubs, self.msg,
                     self.msg.ctypes.data, publish_fn, read_fn, self.efd,
                     self.scratch.ctypes.data)

    def sender(self, index: int):
        """``send(data)``: queue the CDR bytes ``data`` for publisher ``index``."""
        if self.thread is None:
            return self.publishers[index].publish
        hdr, data, ctl = self.hdr, self.data, self.ctl
        frombuffer, u8 = np.frombuffer, np.uint8

        def send(msg: bytes) -> None:
            enqueue(hdr, data, ctl, index, frombuffer(msg, u8))
        return send

    def c_sender(self, index: int) -> tuple[int, int] | None:
        """``(table, function)``: the addresses of a C function with the signature of
        ``rcl_publish_serialized_message`` (:func:`queue_publish`) and of its first argument,
        which queue a serialised message for publisher ``index`` and wake the thread, for
        compiled code that publishes (:meth:`virtual_cavity.sim.rtblock.BlockCall.
        publish_samples`); None without the thread."""
        if self.thread is None:
            return None
        one = np.ones(1, dtype=np.uint64)
        table = np.zeros(8, dtype=np.int64)
        table[C_HDR], table[C_DATA], table[C_CTL] = (self.hdr.ctypes.data, self.data.ctypes.data,
                                                     self.ctl.ctypes.data)
        table[C_SLOTS], table[C_PUB], table[C_EFD] = SLOTS, index, self.efd
        table[C_WRITE] = ctypes.cast(ctypes.CDLL(None).write, ctypes.c_void_p).value
        table[C_ONE] = one.ctypes.data
        self._c_keep = getattr(self, '_c_keep', []) + [(table, one)]
        return table.ctypes.data, queue_publish.address

    def flush(self) -> None:
        """Wake the thread for what was queued (once per block, after its messages)."""
        if self.thread is not None and self.ctl[HEAD] != self.ctl[TAIL]:
            os.eventfd_write(self.efd, 1)

    @property
    def counts(self) -> dict[str, int]:
        """Messages published, failed and dropped so far."""
        c = self.ctl
        return {'published': int(c[SENT]), 'failed': int(c[FAILED]), 'dropped': int(c[DROPPED])}

    def close(self, timeout_s: float = 5.0) -> None:
        """Publish what is queued, then end the thread (before the publishers are destroyed)."""
        if self.thread is None:
            return
        if self.thread.is_alive():
            self.ctl[STOP] = 1
            os.eventfd_write(self.efd, 1)
            self.thread.join(timeout_s)
        if not self.thread.is_alive() and self.efd >= 0:
            os.close(self.efd)
            self.efd = -1
