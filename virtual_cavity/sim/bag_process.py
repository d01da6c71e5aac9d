"""A run's bag written by a process of its own, from the run's series in shared memory.

The real-time loop (:mod:`virtual_cavity.ros.realtime_loop`) must get the GIL at once whenever
a block is due.  A bag writer *thread* in its process takes the GIL between its compiled parts,
and on a loaded machine it is descheduled while it holds it: the loop then waits for the GIL
until that thread runs again (10 s runs at load 5-6 here: 0.83 x real time, blocks up to 2 s
late with the writer thread; 1.0000 x, 14 us median lateness without the bag).  So in the
real-time mode the :class:`~virtual_cavity.sim.recording.BagSink` lives in a child process
(:class:`BagProcess`):

* the run's :class:`~virtual_cavity.sim.series.Series` is allocated in one shared memory file
  (:func:`shared_series`); the loop writes its samples there as before, and the child maps the
  same file and encodes the steps the loop says are final (``write_block_view``: a range);
* the loop's other messages (the tuner's answers as they came, the applications, parameter
  events) go over a pipe, pickled, without ever blocking the loop: a write that does not fit
  into the pipe is kept and written at the next call (the pipe holds 1 MiB where Linux allows);
* :meth:`BagProcess.close` hands over the status, waits for the child to finalise the bag and
  returns its message counts; a failure of the child comes back as :class:`BagError` (the bag
  finalised first, as by BagSink), a dead child as one naming its exit code.

The child ignores SIGINT and SIGTERM (a Ctrl-C reaches every process of the terminal: the
parent closes the bag with the status 'interrupted'); if the parent dies without closing it,
the child writes what it was given and leaves the bag unfinalised, as a killed writer would
(``vcav bag recover``).  The child runs off the real-time loop's CPU, at a nice value of
:data:`WRITER_NICE` where Linux allows it (:func:`_child_setup`).
"""
from __future__ import annotations

import fcntl
import os
import pickle
import signal
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from virtual_cavity.sim.recording import BagSink
from virtual_cavity.sim.series import COMPLEX_FIELDS, FIELDS, Series
from virtual_cavity.storage.bag import BagError
from virtual_cavity.threads import keep_off_realtime_cpu, single_thread_blas

#: Linux fcntl F_SETPIPE_SZ
_F_SETPIPE_SZ = 1031
#: the pipe size asked for [bytes] (Linux's default limit, /proc/sys/fs/pipe-max-size)
PIPE_BYTES = 1 << 20
#: alignment of the fields in the shared file [bytes]
_ALIGN = 64


def _layout(n: int) -> tuple[list[tuple[str, np.dtype, int]], int]:
    """(field, dtype, byte offset) of each series field of ``n`` steps, and the file size."""
    out, off = [], 0
    for f in FIELDS:
        dt = np.dtype(complex if f in COMPLEX_FIELDS else float)
        out.append((f, dt, off))
        off += -(-(n * dt.itemsize) // _ALIGN) * _ALIGN
    return out, max(off, _ALIGN)


def _shm_dir() -> str | None:
    """Where the shared file goes: /dev/shm (memory) where it exists, else the temp dir."""
    return '/dev/shm' if os.path.isdir('/dev/shm') else None


def shared_series(n: int, ts_s: float, path=None) -> tuple[Series, str, np.memmap]:
    """A zeroed :class:`Series` of ``n`` steps in a shared memory file (a new one, or the one at
    ``path``, made by another process with the same ``n``); returns ``(series, path, map)``."""
    fields, size = _layout(int(n))
    if path is None:
        fd, path = tempfile.mkstemp(prefix='vcav-series-', dir=_shm_dir())
        try:
            os.ftruncate(fd, size)
        finally:
            os.close(fd)
    mm = np.memmap(path, dtype=np.uint8, mode='r+', shape=(size,))
    data = {f: np.ndarray((n,), dt, mm, off) for f, dt, off in fields}
    return Series(ts_s, data), str(path), mm


class _WriterState:
    """``closed`` and ``path`` as the BagSink's ``writer`` (its users ask these)."""

    def __init__(self, path):
        self.path = Path(path)
        self.closed = False


class BagProcess:
    """The interface of :class:`~virtual_cavity.sim.recording.BagSink` that the real-time loop
    uses, with the sink in a child process (module docstring).

    Parameters
    ----------
    n_steps : int
        Steps of the run (the size of :attr:`series`).
    bag_dir : path
        The bag directory (as BagSink's).
    sc : Scenario
        The run's scenario (as BagSink's; pickled to the child).
    sink_kwargs
        The other arguments of BagSink (``engine``, ``clock_every``, ``compression``,
        ``topics``, ``rate_divider``, ``provenance_record``, ``extra_topics``).

    Attributes
    ----------
    series : Series
        The run's series, in shared memory: the loop writes it, the child reads the steps
        handed over.
    counts : dict
        Messages written by topic (after :meth:`close`; empty before).
    """

    def __init__(self, n_steps: int, bag_dir, sc, **sink_kwargs):
        self.n = int(n_steps)
        self.series, self._path, self._map = shared_series(self.n, sc.plant.ts_s)
        self.writer = _WriterState(bag_dir)
        self.counts: dict[str, int] = {}
        self._backlog = bytearray()
        cmd = [sys.executable, '-c', 'import pickle, sys; sys.path[:] = pickle.load('
               'sys.stdin.buffer); from virtual_cavity.sim.bag_process import child_main; '
               'child_main()']
        self.proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     close_fds=True, start_new_session=False)
        self._fd = self.proc.stdin.fileno()
        self._ready = False
        self.pipe_bytes = 0
        #: how the child runs ('a process of its own, nice -5, on cpus [0]'), once ready
        self.where = ''

        try:
            self._send_now(list(sys.path))
            self._send_now((self._path, self.n, sc.plant.ts_s, str(bag_dir), sc, sink_kwargs))
        except OSError:
            pass                       # the child is gone: wait_ready says so

    def wait_ready(self) -> None:
        """Wait until the child has opened the bag (it starts in the background: its imports
        take a second or more); BagError when it could not."""
        if self._ready:
            return
        try:
            reply = self._reply()
        finally:
            if os.path.exists(self._path):
                os.unlink(self._path)  # mapped by both: freed when both unmap it
        if reply[0] != 'ready':
            self.writer.closed = True
            self.proc.wait(10)
            raise BagError(reply[1])
        self._ready = True
        self.where = reply[1]
        self.pipe_bytes = _grow_pipe(self._fd)
        os.set_blocking(self._fd, False)

    # --- the pipe --------------------------------------------------------------------------

    def _send_now(self, obj) -> None:
        """Pickle ``obj`` into the pipe, waiting while it is full (start and close only)."""
        pickle.dump(obj, self.proc.stdin, protocol=pickle.HIGHEST_PROTOCOL)
        self.proc.stdin.flush()

    def _reply(self):
        """The child's next reply, or ``('error', why)`` when it ended without one."""
        try:
            return pickle.load(self.proc.stdout)
        except (EOFError, pickle.UnpicklingError, OSError):
            code = self.proc.wait(10)
            return ('error', f'{self.writer.path}: the bag writer process ended (exit code '
                             f'{code}) without a reply')

    def _send(self, obj) -> None:
        """Queue ``obj`` for the child and write what fits into the pipe (never waits once
        the child is ready)."""
        self.wait_ready()
        if self.proc.poll() is not None:
            raise BagError(f'{self.writer.path}: the bag writer process ended (exit code '
                           f'{self.proc.returncode}) during the run')
        self._backlog += pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
        self._flush()

    def _flush(self) -> None:
        """Write as much of the backlog as the pipe takes now."""
        b = self._backlog
        while b:
            try:
                done = os.write(self._fd, b)
            except BlockingIOError:
                return
            del b[:done]

    # --- BagSink's interface ---------------------------------------------------------------

    def write_block_view(self, ser: Series, k0: int) -> None:
        """Steps ``k0 .. k0 + len(ser) - 1`` of :attr:`series` are final: the child writes
        them (``ser`` is a view of :attr:`series`; only the range is sent)."""
        n = len(ser)
        if n:
            self._send(('block', int(k0), int(k0) + n))

    write_block = write_block_view

    def write_messages(self, topics, payloads, log_times_ns) -> None:
        """Serialised messages to write as they are (as BagSink's)."""
        if payloads:
            self._send(('messages', list(topics), [bytes(p) for p in payloads],
                        [int(t) for t in log_times_ns]))

    def write_message(self, topic: str, cdr: bytes, log_time_ns: int) -> None:
        """One message of an extra topic (as BagSink's)."""
        self._send(('message', topic, bytes(cdr), int(log_time_ns)))

    def close(self, status: str, reason: str = '', stopped_at_s: float | None = None,
              extra: dict[str, str] | None = None) -> None:
        """Hand over the status, wait for the child to write everything and finalise the bag;
        BagError when it failed (the bag finalised first) or died."""
        if self.writer.closed:
            return
        self.wait_ready()
        self.writer.closed = True
        os.set_blocking(self._fd, True)
        try:
            self._flush()
            self._send_now(('close', status, reason, stopped_at_s, dict(extra or {})))
            self.proc.stdin.close()
        except OSError:
            pass                          # the child is gone: its exit code says more
        reply = self._reply()           # the child exits after it (not waited for here)
        self._map = None
        if reply[0] == 'closed':
            self.counts = reply[1]
            if reply[2]:
                raise BagError(reply[2])
        else:
            raise BagError(reply[1])


def _grow_pipe(fd: int) -> int:
    """Ask for a pipe of :data:`PIPE_BYTES`; returns its size [bytes] (0: unknown)."""
    try:
        return fcntl.fcntl(fd, _F_SETPIPE_SZ, PIPE_BYTES)
    except OSError:
        try:
            return fcntl.fcntl(fd, 1032)           # F_GETPIPE_SZ
        except OSError:
            return 0


#: the child's nice value where Linux allows it (a share of the CPU above ordinary processes')
WRITER_NICE = -5


def _child_setup() -> str:
    """The child's signals and CPU: SIGINT/SIGTERM ignored, off the loop's CPU, nice
    :data:`WRITER_NICE` where allowed.  The writer needs about 0.3 s of CPU per second of a run
    at 100 kHz here: beside other processes at the normal priority it fell behind the run (36 000
    steps/s at load 7) and held up its end; the tuner node and the DDS threads beside it run
    under SCHED_FIFO, which no nice value reaches."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    try:
        os.setpriority(os.PRIO_PROCESS, 0, WRITER_NICE)
        nice = f'nice {WRITER_NICE}'
    except OSError as e:
        nice = f'nice {os.getpriority(os.PRIO_PROCESS, 0)} ({WRITER_NICE} refused: {e.strerror})'
    return f'a process of its own, {nice}, on {keep_off_realtime_cpu()}'
    single_thread_blas()


def child_main() -> None:
    """The child: open the sink, write what comes over stdin, reply on stdout; it exits
    (``os._exit``) right after its last reply."""
    where = _child_setup()
    inp, out = sys.stdin.buffer, sys.stdout.buffer

    def reply(obj) -> None:
        pickle.dump(obj, out, protocol=pickle.HIGHEST_PROTOCOL)
        out.flush()

    path, n, ts_s, bag_dir, sc, kwargs = pickle.load(inp)
    try:
        ser, _path, _mm = shared_series(n, ts_s, path)
        sink = BagSink(bag_dir, sc, background=False, **kwargs)
    except (BagError, OSError, ValueError) as e:
        reply(('error', str(e)))
        return
    _warm_up(sc, kwargs)
    reply(('ready', where))
    error = ''
    while True:
        try:
            cmd = pickle.load(inp)
        except EOFError:             # the parent died without closing: leave the bag as is
            return
        if cmd[0] == 'close':
            break
        if error:
            continue
        try:
            _apply(sink, ser, cmd)
        except (BagError, OSError) as e:
            error = str(e)
    _status, reason, stopped, extra = cmd[1:]
    status = _status
    if error:
        status, reason = 'failed', f'the bag writer failed: {error}'
    try:
        sink.close(status, reason, stopped, extra)
    except (BagError, OSError) as e:
        error = error or str(e)
    reply(('closed', dict(sink.counts),
           f'{bag_dir}: the bag writer failed: {error}' if error else ''))
    os._exit(0)          # everything is written and closed: no interpreter teardown to wait for


def _warm_up(sc, kwargs) -> None:
    """Load the compiled chunk writer now (a bag of two steps in a scratch directory), not
    at the run's first block: it takes a second here, by which the writer would be behind."""
    with tempfile.TemporaryDirectory(prefix='vcav-warm-') as tmp:
        scratch = BagSink(Path(tmp) / 'bag', sc, background=False, **kwargs)
        scratch.write_block(Series.empty(2, sc.plant.ts_s), 0)
        scratch.close('completed')


def _apply(sink, ser: Series, cmd) -> None:
    """One command of the parent written into ``sink``."""
    kind = cmd[0]
    if kind == 'block':
        k0, k1 = cmd[1], cmd[2]
        sink.write_block(Series(ser.ts_s, {f: a[k0:k1] for f, a in ser.data.items()}), k0)
    elif kind == 'messages':
        sink.write_messages(*cmd[1:])
    elif kind == 'message':
        sink.write_message(*cmd[1:])
    else:
        raise BagError(f'bag writer process: unknown command {kind!r}')
