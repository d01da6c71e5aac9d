"""One BLAS thread for the small matrices of this package; the CPUs and the scheduling of a
real-time run.

The linear algebra here works on small matrices (2x2 to about 90x90: the discretisation, the
loop analysis, the per-step algebra of the nodes).  A multi-threaded BLAS only adds thread
hand-offs there and competes with the other processes of a run for the cores: on a loaded
2-core machine the latency analysis took 9x longer with two BLAS threads, the paper's linear
predictions up to 100x.
"""
from __future__ import annotations

import os
import threading

from threadpoolctl import threadpool_limits


def single_thread_blas() -> threadpool_limits:
    """Limit BLAS to one thread from now on.

    Returns
    -------
    threadpoolctl.threadpool_limits
        Used as a context manager (``with single_thread_blas(): ...``), it restores the previous
        limits at the end of the block; otherwise the limit stays for the process.
    """
    return threadpool_limits(limits=1, user_api='blas')


#: SCHED_FIFO priority of the real-time loop (cavity_node ``rt_priority``); the threads that
#: serve it (its process's DDS threads, the tuner node) run at one below it
RT_PRIORITY = 10


def realtime_cpu() -> int | None:
    """The CPU the real-time loop of a run owns: the highest of this process's affinity, or None
    on a single CPU (nothing to pin).

    Every process of a real-time run asks the same question and gets the same answer (they
    start with the same affinity), so the cavity node's loop pins itself there and the other
    processes and threads of the run keep off it (:func:`keep_off_realtime_cpu`).
    """
    cpus = sorted(os.sched_getaffinity(0))
    return cpus[-1] if len(cpus) > 1 else None


def _task_ids() -> list[int]:
    """The thread ids of this process (Linux /proc/self/task)."""
    try:
        return [int(t) for t in os.listdir('/proc/self/task')]
    except OSError:
        return [threading.get_native_id()]


def keep_off_realtime_cpu(also_threads: bool = True) -> str:
    """This process (every thread of it with ``also_threads``) on every CPU but
    :func:`realtime_cpu`; returns what was done ('cpus [0]', or why not)."""
    rt = realtime_cpu()
    if rt is None:
        return 'off (one CPU)'
    rest = set(os.sched_getaffinity(0)) - {rt}
    refused = []
    for tid in (_task_ids() if also_threads else [0]):
        try:
            os.sched_setaffinity(tid, rest)
        except OSError as e:
            refused.append(f'{tid}: {e.strerror}')
    return f'cpus {sorted(rest)}' + (f' (refused: {"; ".join(refused)})' if refused else '')


def pin_realtime_thread() -> str:
    """The calling thread alone on :func:`realtime_cpu`, every other thread of the process
    (DDS, the bag writer, the executor's) on the other CPUs; returns what is in force
    ('loop on cpu 1, 9 other threads on cpus [0]', or why not).  Threads started later
    inherit the affinity of the thread that starts them."""
    rt = realtime_cpu()
    if rt is None:
        return 'off (one CPU)'
    me = threading.get_native_id()
    rest = set(os.sched_getaffinity(0)) - {rt}
    try:
        os.sched_setaffinity(0, {rt})
    except OSError as e:
        return f'off ({e.strerror})'
    others, refused = 0, []
    for tid in _task_ids():
        if tid == me:
            continue
        try:
            os.sched_setaffinity(tid, rest)
            others += 1
        except OSError as e:
            refused.append(f'{tid}: {e.strerror}')
    return (f'loop on cpu {rt}, {others} other threads on cpus {sorted(rest)}'
            + (f' (refused: {"; ".join(refused)})' if refused else ''))


def unpin_thread(cpus) -> None:
    """The calling thread back on ``cpus`` (its affinity before :func:`pin_realtime_thread`)."""
    try:
        os.sched_setaffinity(0, cpus)
    except OSError:
        pass


def fifo_threads(priority: int, skip_self: bool = True) -> str:
    """Every thread of this process (but the calling one with ``skip_self``) under SCHED_FIFO
    ``priority``, so that no ordinary process on their CPU delays them (DDS's receive and event
    threads, a node's sample loop); returns what is in force ('8 threads SCHED_FIFO 9', or why
    not).  Threads started later inherit the policy of the thread that starts them."""
    if priority <= 0:
        return 'off (priority 0)'
    me = threading.get_native_id()
    done, refused = 0, []
    for tid in _task_ids():
        if skip_self and tid == me:
            continue
        try:
            os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))
            done += 1
        except OSError as e:
            refused.append(f'{tid}: {e.strerror}')
    return (f'{done} threads SCHED_FIFO {priority}'
            + (f' (refused: {"; ".join(refused[:3])})' if refused else ''))


#: Linux capability CAP_SYS_NICE (linux/capability.h) and the capability ABI version 3
_CAP_SYS_NICE, _CAP_V3 = 23, 0x20080522


def give_up_realtime_scheduling() -> str:
    """Drop CAP_SYS_NICE from this process (effective and permitted, Linux ``capset``), so that
    no thread of it can be made SCHED_FIFO later (EPICS base makes its threads so whenever it
    may); returns 'on' or why not.  A process without the capability: nothing to do."""
    import ctypes  # local: only the processes that give it up load libc for it

    class Header(ctypes.Structure):
        _fields_ = [('version', ctypes.c_uint32), ('pid', ctypes.c_int)]

    class Data(ctypes.Structure):
        _fields_ = [('effective', ctypes.c_uint32), ('permitted', ctypes.c_uint32),
                    ('inheritable', ctypes.c_uint32)]
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        hdr, data = Header(_CAP_V3, 0), (Data * 2)()
        if libc.capget(ctypes.byref(hdr), data) != 0:
            raise OSError(ctypes.get_errno(), os.strerror(ctypes.get_errno()))
        bit = 1 << _CAP_SYS_NICE
        if not data[0].permitted & bit:
            return 'on (not held)'
        data[0].effective &= ~bit
        data[0].permitted &= ~bit
        if libc.capset(ctypes.byref(hdr), data) != 0:
            raise OSError(ctypes.get_errno(), os.strerror(ctypes.get_errno()))
        return 'on'
    except (OSError, AttributeError) as e:
        return f'off ({e})'


def realtime_threads() -> int:
    """How many threads of this process are under SCHED_FIFO or SCHED_RR."""
    n = 0
    for tid in _task_ids():
        try:
            n += os.sched_getscheduler(tid) in (os.SCHED_FIFO, os.SCHED_RR)
        except OSError:          # the thread has just ended
            pass
    return n


def realtime_threads_normal() -> int:
    """Every thread of this process under SCHED_FIFO or SCHED_RR back under SCHED_OTHER;
    returns how many were.  EPICS base gives its threads (the IOC's scan, callback and
    Channel Access server threads, up to priority 70) SCHED_FIFO whenever the process may
    (root): above a real-time run's loop (priority 10) and its tuner node.  Needs
    CAP_SYS_NICE (do it before :func:`give_up_realtime_scheduling`)."""
    moved = 0
    for tid in _task_ids():
        try:
            if os.sched_getscheduler(tid) in (os.SCHED_FIFO, os.SCHED_RR):
                os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
                moved += 1
        except OSError:          # the thread has just ended
            pass
    return moved


def other_threads_normal() -> None:
    """The threads of this process other than the calling one back under SCHED_OTHER (after
    :func:`fifo_threads`)."""
    me = threading.get_native_id()
    for tid in _task_ids():
        if tid != me:
            try:
                os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
            except OSError:
                pass
