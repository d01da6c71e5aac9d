"""A cryomodule's real-time block: every cavity's block in one compiled call.

The real-time loop of one cavity calls its block (:class:`~virtual_cavity.sim.rtblock.BlockCall`)
once per 100 us; called so for eight cavities, the Python around eight calls (the streams of
normals cut, the table written, the call, the results read) cost about 4 us a cavity, as much as
the arithmetic of its block (8 cavities, 10 s at 1 kHz: the loop 78 us of each 100 us).
:class:`ModuleCall` gives the cavities' tables (each a :class:`~virtual_cavity.sim.rtblock.
BlockCall`'s, unchanged) to one ``cfunc``, :func:`rt_module`, which runs each cavity's block in
cavity order by the single cavity's code (:func:`~virtual_cavity.sim.rtblock.block_of`: the
same series bit for bit, test_rtmodule), its tuner samples published as there.  The rows of
each cavity's two streams of normals are taken by the call from cursors in the cavity's table
(:data:`~virtual_cavity.sim.rtblock.N_CUR`, :data:`~virtual_cavity.sim.rtblock.M_CUR`); Python
draws more rows (:meth:`virtual_cavity.sim.realtime._Ahead.reserve`) only when a stream would
run out, every ``NORMALS_CHUNK`` steps.  The piezo command of cavity i is its table's hold
(:meth:`ModuleCall.hold`), written when an answer is applied, not at every block.
"""
from __future__ import annotations

import ctypes

import numpy as np
from numba import carray, cfunc, types

from virtual_cavity.ccall import as_ptr
from virtual_cavity.jit import kernel
from virtual_cavity.sim.blockloop import HOLD_PIEZO_V
from virtual_cavity.sim.rtblock import (CODE, DONE, K, LIVE, LIVE_LOST, LIVE_N, M, M_CUR, MNOISE,
                                        N_CUR, NORMALS, SLOTS, block_of)
from virtual_cavity.sim.rtlive import live_view

#: a stream with fewer rows left than this is drawn ahead (one stream a call)
TOP_UP_ROWS = 500
#: the module table: the cavities, the block's first step and steps, the first cavity whose
#: plant stopped in it (-1: none), then each cavity's table address
N_CAV, K0, M0, STOPPED, TABLES = 0, 1, 2, 3, 4


@kernel
def take_rows(d, cur, slot, m):
    """Point slot ``slot`` of the table ``d`` (address, rows, columns of a block of normals)
    at the next ``m`` rows of the stream whose cursor is at ``d[cur]``, and advance it."""
    if d[cur + 4] != 0:
        d[slot] = d[cur] + d[cur + 3] * d[cur + 4]
        d[slot + 1] = m
        d[cur + 3] += m
    else:                             # a fixed block (the stream is off)
        d[slot] = d[cur]
        d[slot + 1] = d[cur + 1]
    d[slot + 2] = d[cur + 2]


@kernel
def cavity_after(t, i, d, k):
    """After cavity ``i``'s block from step ``k`` (its table ``d``): its live view written
    (when it has one) and ``t[STOPPED]`` = i if its plant stopped and none before it did."""
    if d[LIVE] != 0:
        d[LIVE_LOST] += live_view(carray(as_ptr(d[LIVE]), (d[LIVE_N],), np.int64), k,
                                  d[DONE])
    if d[CODE] != 0 and t[STOPPED] < 0:
        t[STOPPED] = i


@cfunc(types.void(types.voidptr), nopython=True, cache=True, error_model='numpy')
def rt_module(tab_ptr):
    """The block of every cavity of the module table at ``tab_ptr``, in cavity order: steps
    ``t[K0] .. t[K0] + t[M0] - 1`` of each; ``t[STOPPED]``: the first cavity whose plant
    stopped (-1: none)."""
    head = carray(tab_ptr, (TABLES,), np.int64)
    t = carray(tab_ptr, (TABLES + head[N_CAV],), np.int64)
    k, m = t[K0], t[M0]
    t[STOPPED] = -1
    for i in range(t[N_CAV]):
        d = carray(as_ptr(t[TABLES + i]), (SLOTS,), np.int64)
        take_rows(d, N_CUR, NORMALS, m)
        take_rows(d, M_CUR, MNOISE, m)
        d[K] = k
        d[M] = m
        block_of(d)
        cavity_after(t, i, d, k)


class ModuleCall:
    """``call(k, m) -> stopped``: the blocks of steps ``k .. k + m - 1`` of every cavity's
    :class:`~virtual_cavity.sim.rtblock.BlockCall` in one call of :func:`rt_module`; returns
    the first cavity whose plant stopped in it, or -1 (module docstring).

    Parameters
    ----------
    calls : sequence of BlockCall
        The cavities' block calls, in cavity order, over series of the same steps.
    """

    def __init__(self, calls):
        self.calls = list(calls)
        if len({c.n for c in self.calls}) != 1:
            raise ValueError('rt_module: the cavities\' series are not of the same steps')
        self.n = self.calls[0].n
        t = np.zeros(TABLES + len(self.calls), dtype=np.int64)
        t[N_CAV] = len(self.calls)
        t[TABLES:] = [c._addr for c in self.calls]
        self.t = t
        #: every stream's rows that the calls may take before one must be drawn
        self.room = 0
        self._synced = False
        self._fn = ctypes.CFUNCTYPE(None, ctypes.c_void_p)(rt_module.address)
        self._addr = t.ctypes.data

    def _streams(self):
        """(table, stream, cursor slot) of every stream of normals."""
        return [(c.d, stream, cur) for c in self.calls
                for stream, cur in ((c.normals, N_CUR), (c.mnoise, M_CUR))]

    def _reserve(self, m: int, streams=None) -> None:
        """Room for ``m`` rows in ``streams`` (default: every one; rows drawn where they lack);
        :attr:`room`, the least room of every stream, updated."""
        for d, stream, cur in streams or self._streams():
            if self._synced and d[cur + 4]:
                stream.pos = int(d[cur + 3])       # the rows the calls took
            d[cur:cur + 5] = stream.reserve(m)
        self._synced = True
        rooms = [d[cur + 1] - d[cur + 3] for d, _s, cur in self._streams() if d[cur + 4]]
        self.room = int(min(rooms)) if rooms else np.iinfo(np.int64).max

    def _top_up(self) -> None:
        """The stream with the least room drawn ahead (one a call: the 16 draws of a
        cryomodule's eight cavities in one block, every ``NORMALS_CHUNK`` steps, made that
        block about 0.7 ms late)."""
        d, stream, cur = min((x for x in self._streams() if x[0][x[2] + 4]),
                             key=lambda x: x[0][x[2] + 1] - x[0][x[2] + 3])
        self._reserve(int(d[cur + 1] - d[cur + 3]) + 1, [(d, stream, cur)])

    def prime(self) -> None:
        """Every stream's first rows drawn now (before the run's clock starts: drawn in the
        first block they made it about 1.5 ms late)."""
        self._reserve(2 * TOP_UP_ROWS)

    def hold(self, i: int, piezo_v: float) -> None:
        """Cavity ``i``'s piezo command [V] from its next block on."""
        self.calls[i].hold[HOLD_PIEZO_V] = piezo_v

    def live(self, i: int, table) -> None:
        """Cavity ``i``'s live view written by the calls from now on (``table``: a
        :class:`~virtual_cavity.sim.rtlive.LiveTable`, kept while the calls run)."""
        d = self.calls[i].d
        self._live = getattr(self, '_live', []) + [table]
        d[LIVE], d[LIVE_N] = table.address, len(table.lv)

    def live_lost(self, i: int) -> int:
        """Cavity ``i``'s live-view messages that did not fit in the queue so far."""
        return int(self.calls[i].d[LIVE_LOST])

    def done(self, i: int) -> int:
        """The steps cavity ``i``'s plant did in the last call."""
        return int(self.calls[i].d[DONE])

    def code(self, i: int) -> int:
        """Cavity ``i``'s plant's code after the last call (:func:`run_block`'s)."""
        return int(self.calls[i].d[CODE])

    def __call__(self, k: int, m: int) -> int:
        if k < 0 or k + m > self.n:
            raise ValueError(f'rt_module: steps {k} .. {k + m - 1} outside the series')
        if m > self.room:
            self._reserve(m)
        elif self.room < TOP_UP_ROWS:
            self._top_up()
        self.room -= m
        t = self.t
        t[K0], t[M0] = k, m
        self._fn(self._addr)
        return int(t[STOPPED])
