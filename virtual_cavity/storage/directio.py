"""A write-only file written around the page cache: O_DIRECT writes from aligned buffers, by a
thread of their own, with a fallback to ordinary writes where the file system refuses them.

A recorded in-process run writes its bag at hundreds of MB/s.  Through the page cache every
byte is copied into a cache page that the kernel then allocates, dirties, writes back and
frees: about 0.3 us of the writer's CPU per step of a 100 kHz run (700 bytes), a third of
its budget.  Here the bytes are gathered in page-aligned buffers (:data:`STAGE_BYTES`) that
the device reads directly; a thread writes one buffer while the caller fills the other, so
the writes overlap the encoding as the kernel's write-back does for ordinary writes.

The interface is :class:`virtual_cavity.storage.mcap_writer._UnbufferedFile`'s (``write``,
``writev``, ``tell``, ``flush``, ``close``).  What a killed process leaves differs: the bytes
still in the two buffers (at most ``2 * STAGE_BYTES``) are lost, where an ordinary write
keeps every byte written; :meth:`DirectFile.flush` writes them out (the tail that is not a
whole block through the page cache).  Part of the bag I/O (:mod:`virtual_cavity.storage.bag`).
"""
from __future__ import annotations

import errno
import mmap
import os
import threading
from pathlib import Path

#: bytes gathered before a buffer is written (a multiple of BLOCK_BYTES)
STAGE_BYTES = 4 << 20
#: the alignment O_DIRECT asks of offsets, lengths and buffer addresses (a page: enough for
#: every logical block size up to 4 KiB)
BLOCK_BYTES = 4096


def open_direct(path: Path):
    """A :class:`DirectFile` at ``path`` (created, must not exist), or None where the system
    has no O_DIRECT or the file system refuses it at open (then nothing is created)."""
    flag = getattr(os, 'O_DIRECT', 0)
    if not flag:
        return None
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
    try:
        dfd = os.open(path, os.O_WRONLY | flag)
    except OSError:
        os.close(fd)
        os.unlink(path)
        return None
    return DirectFile(fd, dfd)


class DirectFile:
    """Write-only sink: writes gathered into aligned buffers, written with O_DIRECT by a thread.

    ``fd``: the file opened for ordinary writes (the unaligned tail at :meth:`flush` and
    :meth:`close`, fsync); ``dfd``: the same file opened with O_DIRECT.  A write the file
    system refuses with EINVAL (no O_DIRECT for this file after all) is done through ``fd``
    and so is every later one.  An error of the writing thread is raised by every call after
    it (:meth:`close` still closes the file).
    """

    def __init__(self, fd: int, dfd: int):
        self._fd, self._dfd = fd, dfd
        self._bufs = [mmap.mmap(-1, STAGE_BYTES), mmap.mmap(-1, STAGE_BYTES)]
        self._cur = 0                   # the buffer being filled
        self._fill = 0                  # its bytes
        self._base = 0                  # the file offset of its first byte (block-aligned)
        self._pos = 0                   # bytes written by the caller
        self.direct = True              # False after the file system refused O_DIRECT
        self._error: BaseException | None = None
        self._free = [threading.Semaphore(1), threading.Semaphore(1)]   # buffer not in flight
        self._todo: list = []
        self._wake = threading.Condition()
        self._thread = threading.Thread(target=self._run, name='bag-direct-io', daemon=True)
        self._thread.start()

    # -- the caller's side --------------------------------------------------------------------
    def write(self, data) -> int:
        return self.writev((data,))

    def writev(self, parts) -> int:
        """Append the buffers ``parts``; a full buffer goes to the writing thread."""
        self._check()
        total = 0
        for part in parts:
            view = memoryview(part).cast('B')
            total += len(view)
            while len(view):
                n = min(len(view), STAGE_BYTES - self._fill)
                self._bufs[self._cur][self._fill:self._fill + n] = view[:n]
                self._fill += n
                view = view[n:]
                if self._fill == STAGE_BYTES:
                    self._hand_over(STAGE_BYTES)
        self._pos += total
        return total

    def tell(self) -> int:
        return self._pos

    def flush(self) -> None:
        """Put every byte written so far into the file (a killed process then keeps them)."""
        self._check()
        whole = self._fill - self._fill % BLOCK_BYTES
        if whole:
            self._hand_over(whole)
        self._wait_idle()
        if self._fill:                  # the tail, less than a block: through the page cache
            _pwrite_all(self._fd, memoryview(self._bufs[self._cur])[:self._fill], self._base)
        self._check()

    def close(self, sync: bool = True) -> None:
        if self._fd < 0:
            return
        try:
            if self._error is None:
                self.flush()
                if sync:
                    os.fsync(self._fd)
        finally:
            with self._wake:
                self._todo.append(None)
                self._wake.notify()
            self._thread.join()
            os.close(self._dfd)
            os.close(self._fd)
            self._fd = self._dfd = -1
            self._bufs = []         # freed with the last view of them (an error's traceback)
        self._check()

    def _hand_over(self, n: int) -> None:
        """Queue the first ``n`` bytes (block-aligned) of the current buffer; continue in the
        other buffer with the rest (the tail that is not a whole block)."""
        cur, other = self._cur, 1 - self._cur
        self._free[other].acquire()     # the other buffer's last write has completed
        self._free[other].release()
        rest = self._fill - n
        if rest:
            self._bufs[other][:rest] = self._bufs[cur][n:self._fill]
        self._free[cur].acquire()
        with self._wake:
            self._todo.append((cur, n, self._base))
            self._wake.notify()
        self._cur, self._fill, self._base = other, rest, self._base + n

    def _wait_idle(self) -> None:
        for sem in self._free:
            sem.acquire()
            sem.release()

    def _check(self) -> None:
        """Raise the error of the writing thread (every call after it: bytes were lost)."""
        if self._error is not None:
            raise self._error

    # -- the writing thread -------------------------------------------------------------------
    def _run(self) -> None:
        while True:
            with self._wake:
                while not self._todo:
                    self._wake.wait()
                item = self._todo.pop(0)
            if item is None:
                return
            i, n, offset = item
            try:
                if self._error is None:
                    self._write(memoryview(self._bufs[i])[:n], offset)
            except BaseException as e:          # raised in the caller's thread
                self._error = e
            finally:
                self._free[i].release()

    def _write(self, view, offset: int) -> None:
        if self.direct:
            try:
                _pwrite_all(self._dfd, view, offset)
                return
            except OSError as e:
                if e.errno != errno.EINVAL:
                    raise
                self.direct = False     # refused after all: ordinary writes from here on
        _pwrite_all(self._fd, view, offset)


def _pwrite_all(fd: int, view, offset: int) -> None:
    """``os.pwrite`` of every byte of ``view`` at ``offset``."""
    while len(view):
        n = os.pwrite(fd, view, offset)
        view, offset = view[n:], offset + n
