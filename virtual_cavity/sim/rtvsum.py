"""The real-time block of the vector_sum topology: every cavity of a cryomodule and the one
vector-sum RF loop in one compiled call, each cavity's tuner answers held (docs/cryomodule.md
"The vector sum in real time").

The step order is :func:`~virtual_cavity.sim.cmblock.vector_sum_block`'s (the in-process
engine's own kernel, called here with ``tuner_external`` 1: no tuner step, cavity c's piezo
command is its held answer, as :func:`~virtual_cavity.sim.blockloop.run_packed` runs a single
cavity's real-time block).  That kernel takes the cavities' arrays stacked, one row per
cavity: :class:`VectorSumStack` stacks the arrays of the cavities' loops
(:class:`~virtual_cavity.sim.realtime.HeldPiezoLoop`) once, points each loop's state at its row
(so its plant's step, piezo counts, quench and check read the stacked state), and holds the
one LLRF controller, amplifier, calibration and drive split of the module
(:func:`~virtual_cavity.sim.cryomodule_engine.vector_sum_parts`, the in-process engine's) and
the vector sum's series (true and measured probe sum, the LLRF drive) of the whole run.

:class:`VectorSumCall` is a :class:`~virtual_cavity.sim.rtmodule.ModuleCall` (the same
interface to the real-time loop, ``ros/rt_blocks.BlockLoop``: holds, done, code, the live view,
the streams of normals drawn ahead) whose compiled call, :func:`rt_vector_sum`, per block:
each cavity's rows of its two streams of normals taken from the cursors of its table
(:func:`~virtual_cavity.sim.rtmodule.take_rows`) into the stacked block of normals; one
``vector_sum_block``; the block's samples copied from the stacked block outputs into each
cavity's own series (the arrays its table names: its series, its bag's when it has one), its
tuner samples published and its live view written as in ``rt_module``
(:func:`~virtual_cavity.sim.rtmodule.cavity_after`).  :func:`reference_block` is the same
block from Python (the kernel called through numba's dispatcher on Python-cut views and
freshly drawn normals), the reference the compiled call is held to bit for bit
(test_rtvsum).
"""
from __future__ import annotations

import ctypes

import numpy as np
from numba import carray, cfunc, types

from virtual_cavity.ccall import as_ptr
from virtual_cavity.jit import kernel
from virtual_cavity.sim.blockloop import HOLD_PIEZO_V
from virtual_cavity.sim.cmblock import vector_sum_block
from virtual_cavity.sim.rtblock import (CODE, DONE, FIXED, K, M, M_CUR, MNOISE, N_CUR, NORMALS,
                                        OUT, OUTPUTS, S_PUB, SLOTS, publish_samples)
from virtual_cavity.sim.rtmodule import (K0, M0, N_CAV, STOPPED, TABLES, ModuleCall,
                                         cavity_after, take_rows)

#: the stacked arrays of the table, in :func:`rt_vector_sum`'s order: (name, dtype: f float64,
#: i int64, c complex128, dimensions); each 4 slots: address and up to 3 lengths
ARRAYS = (('mf', 'f', 2), ('mi', 'i', 2), ('sf', 'f', 2), ('si', 'i', 2), ('rec', 'f', 2),
          ('normals', 'f', 3), ('mm', 'f', 2), ('ms', 'f', 2), ('mnoise', 'f', 3),
          ('inj', 'f', 2), ('offset0', 'f', 1), ('lp', 'f', 1), ('ls', 'f', 1),
          ('cal', 'c', 1), ('split', 'c', 1), ('tp', 'f', 2), ('tst', 'f', 2), ('hold', 'f', 2),
          ('cp', 'f', 2), ('cs', 'f', 2), ('vs_probe', 'c', 1), ('vs_probe_measured', 'c', 1),
          ('vs_drive', 'c', 1), ('af', 'f', 1), ('ai', 'i', 1), ('as', 'f', 1),
          ('codes', 'i', 1), ('out_f', 'f', 3), ('out_c', 'c', 3))
#: the block outputs (rtblock.OUTPUTS' order) that are float64 / complex128: their rows in
#: ``out_f`` / ``out_c``
F_FIELDS = tuple(j for j, (_f, kind) in enumerate(OUTPUTS) if kind == 'f')
C_FIELDS = tuple(j for j, (_f, kind) in enumerate(OUTPUTS) if kind == 'c')
#: the vector-sum part of the module table (after its cavity tables): the run's steps, the one
#: LLRF's kind, the tuners' divider, the stacked blocks' rows, then the arrays (4 slots each)
V_N_TOTAL, V_LLRF_KIND, V_RATE_DIVIDER, V_ROWS, V_ARRAYS = 0, 1, 2, 3, 4
V_SLOTS = V_ARRAYS + 4 * len(ARRAYS)
_DTYPES = {'f': np.float64, 'i': np.int64, 'c': np.complex128}
#: the mutable state of a cavity's loop, stacked (each loop, and its block call's table,
#: pointed at its row)
_STATE = ('sf', 'si', 'ms', 'tst', 'hold', 'cs')


class VectorSumStack:
    """Every cavity's loop stacked for the vector-sum block, the one RF loop and the vector
    sum's series (module docstring).

    Parameters
    ----------
    loops : list of HeldPiezoLoop
        The cavities' loops (cavity order, the same steps; injections given before).
    cms : CryomoduleScenario
        The module (its vector-sum LLRF, amplifier, calibration and split).
    """

    def __init__(self, loops, cms):
        # local: the in-process engine imports the recording and the replay (heavier)
        from virtual_cavity.sim.cryomodule import calibration
        from virtual_cavity.sim.cryomodule_engine import vector_sum_parts
        self.loops = list(loops)
        n = {lp.n_total for lp in self.loops}
        if len(n) != 1:
            raise ValueError(f'rtvsum: the cavities\' loops are of {sorted(n)} steps')
        self.n = n.pop()
        ps = [lp.plant for lp in self.loops]
        a = {'mf': np.stack([p.mf for p in ps]), 'mi': np.stack([p.mi for p in ps]),
             'sf': np.stack([p.sf for p in ps]), 'si': np.stack([p.si for p in ps]),
             'rec': _rows([p.rec for p in ps], self.n), 'mm': np.stack([p.meas.mm for p in ps]),
             'ms': np.stack([p.meas.ms for p in ps]),
             'inj': _rows([lp._inj for lp in self.loops], self.n),
             'offset0': np.array([lp._offset0 for lp in self.loops], dtype=np.float64),
             'tp': np.stack([lp.tuner.prm for lp in self.loops]),
             'tst': np.stack([lp.tuner.st for lp in self.loops]),
             'hold': np.stack([lp._hold for lp in self.loops]),
             'cp': np.stack([lp.check.cp for lp in self.loops]),
             'cs': np.stack([lp.check.cs for lp in self.loops])}
        for c, (lp, p) in enumerate(zip(self.loops, ps)):
            p.sf, p.si, p.meas.ms = a['sf'][c], a['si'][c], a['ms'][c]
            lp.tuner.st, lp._hold, lp.check.cs = a['tst'][c], a['hold'][c], a['cs'][c]
        self.llrf, (af, ai, a_s), split = vector_sum_parts(cms)
        a.update(lp=self.llrf.prm, ls=self.llrf.st, cal=np.ascontiguousarray(calibration(cms)),
                 split=np.ascontiguousarray(split), af=af, ai=ai, **{'as': a_s},
                 codes=np.zeros(len(ps), dtype=np.int64),
                 vs_probe=np.zeros(self.n, complex), vs_probe_measured=np.zeros(self.n, complex),
                 vs_drive=np.full(self.n, complex(np.nan, np.nan)))
        self.a = a
        self.div = self.loops[0].sc.tuner.rate_divider

    def state(self, c: int) -> dict:
        """Cavity ``c``'s rows of the stacked state (what its block call's table should name)."""
        return {name: self.a[name][c] for name in _STATE}

    @property
    def vector_sum(self) -> dict:
        """The vector sum's series of the whole run: ``probe``, ``probe_measured`` [V] (VS =
        sum_c cal[c] V_c) and ``drive`` (the vector-sum LLRF's, NaN where not computed)."""
        a = self.a
        return {'probe': a['vs_probe'], 'probe_measured': a['vs_probe_measured'],
                'drive': a['vs_drive']}


def _rows(arrays, n: int) -> np.ndarray:
    """Per-cavity arrays of ``n`` values or none, as rows (cavities, n) (zero rows for none:
    a zero injection is the offset unchanged, a replay row is read only where it replays),
    or (cavities, 0) when none has any."""
    if not any(len(x) for x in arrays):
        return np.zeros((len(arrays), 0))
    out = np.zeros((len(arrays), n))
    for c, x in enumerate(arrays):
        if len(x):
            out[c] = x[:n]
    return out


def reference_block(stack: VectorSumStack, sers, k: int, m: int) -> int:
    """Steps ``k .. k + m - 1`` of the vector-sum block from Python (the reference of
    :class:`VectorSumCall`): each cavity's normals drawn from its loop's streams (as its
    ``advance`` takes them, padded to one block as the in-process engine pads them), the block
    outputs views of the cavities' series ``sers``; the piezo commands are the stack's holds.
    Returns the samples done; ``stack.a['codes']``: each cavity's code."""
    # local: the in-process engine's padding of the cavities' normals
    from virtual_cavity.sim.cryomodule_engine import _stack_padded
    a, lps = stack.a, stack.loops
    normals = _stack_padded([lp._normals(m) for lp in lps])
    mnoise = np.stack([lp._meas_normals(m) for lp in lps])
    arrays = tuple(np.stack([s.data[f][k:k + m] for s in sers]) for f, _kind in OUTPUTS)
    llrf = stack.llrf
    done = int(vector_sum_block(
        a['mf'], a['mi'], a['sf'], a['si'], a['rec'], normals, a['mm'], a['ms'], mnoise,
        a['inj'], 0, stack.n, a['offset0'], (llrf.kind, a['lp'], a['ls']), (a['cal'], a['split']),
        (a['tp'], a['tst']), stack.div, 1, a['hold'], a['cp'], a['cs'], arrays,
        (a['vs_probe'][k:k + m], a['vs_probe_measured'][k:k + m], a['vs_drive'][k:k + m]),
        (a['af'], a['ai'], a['as']), a['codes'], m))
    for c, s in enumerate(sers):
        for j, (f, _kind) in enumerate(OUTPUTS):
            s.data[f][k:k + done] = arrays[j][c, :done]
    return done


@kernel
def _f1(t, j):
    """The float64 vector of slots ``t[j:j + 2]``."""
    return carray(as_ptr(t[j]), (t[j + 1],), np.float64)


@kernel
def _i1(t, j):
    """The int64 vector of slots ``t[j:j + 2]``."""
    return carray(as_ptr(t[j]), (t[j + 1],), np.int64)


@kernel
def _c1(t, j):
    """The complex128 vector of slots ``t[j:j + 2]``."""
    return carray(as_ptr(t[j]), (t[j + 1],), np.complex128)


@kernel
def _f2(t, j):
    """The float64 matrix of slots ``t[j:j + 3]``."""
    return carray(as_ptr(t[j]), (t[j + 1], t[j + 2]), np.float64)


@kernel
def _i2(t, j):
    """The int64 matrix of slots ``t[j:j + 3]``."""
    return carray(as_ptr(t[j]), (t[j + 1], t[j + 2]), np.int64)


@kernel
def _f3(t, j):
    """The float64 3-D array of slots ``t[j:j + 4]``."""
    return carray(as_ptr(t[j]), (t[j + 1], t[j + 2], t[j + 3]), np.float64)


@kernel
def _c3(t, j):
    """The complex128 3-D array of slots ``t[j:j + 4]``."""
    return carray(as_ptr(t[j]), (t[j + 1], t[j + 2], t[j + 3]), np.complex128)


@kernel
def _normals_in(d, cur, slot, m, dst, c):
    """Cavity ``c``'s next ``m`` rows of the stream whose cursor is at ``d[cur]`` (its table
    ``d``) copied into ``dst[c]`` (:func:`take_rows`; a fixed block: its rows); the rows."""
    take_rows(d, cur, slot, m)
    rows, cols = d[slot + 1], d[slot + 2]
    src = carray(as_ptr(d[slot]), (rows, cols), np.float64)
    r = min(rows, dst.shape[1])
    dst[c, :r, :cols] = src[:r]
    return r


@kernel
def _outputs_out(d, c, k, done, out_f, out_c):
    """Cavity ``c``'s samples of the block (``done`` from step ``k``) copied from the stacked
    block outputs into its series (the arrays its table ``d`` names)."""
    for q in range(len(F_FIELDS)):
        dst = carray(as_ptr(d[OUT + F_FIELDS[q]] + 8 * k), (done,), np.float64)
        dst[:] = out_f[q, c, :done]
    for q in range(len(C_FIELDS)):
        dst = carray(as_ptr(d[OUT + C_FIELDS[q]] + 16 * k), (done,), np.complex128)
        dst[:] = out_c[q, c, :done]


@kernel
def vector_sum_of(t, n_cav):
    """The block of the module table ``t`` (:func:`rt_vector_sum`)."""
    k, m = t[K0], t[M0]
    b = TABLES + n_cav
    j = b + V_ARRAYS
    mf, mi, sf, si, rec = _f2(t, j), _i2(t, j + 4), _f2(t, j + 8), _i2(t, j + 12), _f2(t, j + 16)
    normals, mm, ms, mnoise = _f3(t, j + 20), _f2(t, j + 24), _f2(t, j + 28), _f3(t, j + 32)
    inj, offset0, lp, ls = _f2(t, j + 36), _f1(t, j + 40), _f1(t, j + 44), _f1(t, j + 48)
    cal, split, tp, tst, hold = _c1(t, j + 52), _c1(t, j + 56), _f2(t, j + 60), _f2(t, j + 64), \
        _f2(t, j + 68)
    cp, cs, vs_t, vs_m, vs_d = _f2(t, j + 72), _f2(t, j + 76), _c1(t, j + 80), _c1(t, j + 84), \
        _c1(t, j + 88)
    af, ai, a_s, codes = _f1(t, j + 92), _i1(t, j + 96), _f1(t, j + 100), _i1(t, j + 104)
    out_f, out_c = _f3(t, j + 108), _c3(t, j + 112)
    r_m = 1
    for c in range(n_cav):
        d = carray(as_ptr(t[TABLES + c]), (SLOTS,), np.int64)
        _normals_in(d, N_CUR, NORMALS, m, normals, c)
        r_m = _normals_in(d, M_CUR, MNOISE, m, mnoise, c)
        codes[c] = 0
    done = vector_sum_block(
        mf, mi, sf, si, rec, normals, mm, ms, mnoise[:, :r_m], inj, 0, t[b + V_N_TOTAL],
        offset0, (t[b + V_LLRF_KIND], lp, ls), (cal, split), (tp, tst), t[b + V_RATE_DIVIDER], 1,
        hold, cp, cs,
        (out_f[0, :, :m], out_c[0, :, :m], out_c[1, :, :m], out_c[2, :, :m], out_c[3, :, :m],
         out_f[1, :, :m], out_f[2, :, :m], out_f[3, :, :m], out_f[4, :, :m], out_f[5, :, :m],
         out_c[4, :, :m], out_c[5, :, :m], out_c[6, :, :m], out_f[6, :, :m], out_f[7, :, :m]),
        (vs_t[k:k + m], vs_m[k:k + m], vs_d[k:k + m]), (af, ai, a_s), codes, m)
    t[STOPPED] = -1
    for c in range(n_cav):
        d = carray(as_ptr(t[TABLES + c]), (SLOTS,), np.int64)
        _outputs_out(d, c, k, done, out_f, out_c)
        d[K], d[M], d[DONE], d[CODE] = k, m, done, codes[c]
        if d[S_PUB] != 0:
            publish_samples(d, k, done)
        cavity_after(t, c, d, k)


@cfunc(types.void(types.voidptr), nopython=True, cache=True, error_model='numpy')
def rt_vector_sum(tab_ptr):
    """The vector-sum block of the module table at ``tab_ptr``: steps ``t[K0] .. t[K0] +
    t[M0] - 1`` of every cavity and of the vector sum (module docstring); ``t[STOPPED]``: the
    first cavity whose plant stopped (-1: none)."""
    head = carray(tab_ptr, (TABLES,), np.int64)
    n_cav = head[N_CAV]
    vector_sum_of(carray(tab_ptr, (TABLES + n_cav + V_SLOTS,), np.int64), n_cav)


class VectorSumCall(ModuleCall):
    """``call(k, m) -> stopped``: the vector-sum block of steps ``k .. k + m - 1`` of every
    cavity (its :class:`~virtual_cavity.sim.rtblock.BlockCall`'s table: its series, tuner
    samples, live view, streams of normals) and of the one RF loop, in one call of
    :func:`rt_vector_sum`; the holds, results and streams as :class:`ModuleCall`'s.

    Parameters
    ----------
    calls : sequence of BlockCall
        The cavities' block calls (cavity order), of the loops of ``stack``.
    stack : VectorSumStack
        The cavities' loops stacked, the one RF loop, the vector sum's series.
    rows : int
        The stacked blocks' rows allocated now (the longest block expected: a longer one
        allocates them again, in its call).
    """

    def __init__(self, calls, stack: VectorSumStack, rows: int = 64):
        super().__init__(calls)
        if len(self.calls) != len(stack.loops) or self.n != stack.n:
            raise ValueError('rtvsum: the block calls are not those of the stacked loops')
        self.stack = stack
        n_cav = len(self.calls)
        t = np.zeros(TABLES + n_cav + V_SLOTS, dtype=np.int64)
        t[:TABLES + n_cav] = self.t
        b = TABLES + n_cav
        t[b + V_N_TOTAL], t[b + V_LLRF_KIND] = stack.n, stack.llrf.kind
        t[b + V_RATE_DIVIDER] = stack.div
        self.t, self._b = t, b
        for c, call in enumerate(self.calls):
            self._point(c, call)
        self._rows = 0
        self._scratch(max(1, int(rows)))
        self._fn = ctypes.CFUNCTYPE(None, ctypes.c_void_p)(rt_vector_sum.address)
        self._addr = t.ctypes.data

    def _point(self, c: int, call) -> None:
        """Cavity ``c``'s block call pointed at its rows of the stacked state (its table's
        addresses and its hold)."""
        rows = self.stack.state(c)
        for i, name in enumerate(FIXED):
            if name in rows:
                call.d[2 * i], call.d[2 * i + 1] = rows[name].ctypes.data, len(rows[name])
        call.hold = rows['hold']

    def _scratch(self, m: int) -> None:
        """The stacked blocks (normals, receivers' noise, outputs) of at least ``m`` rows, and
        every array's slots written."""
        if m <= self._rows:
            return
        st, n_cav = self.stack, len(self.calls)
        cols = max(c.normals.buf.shape[1] for c in self.calls)
        m_cols = max(c.mnoise.buf.shape[1] for c in self.calls)
        st.a.update(normals=np.zeros((n_cav, m, cols)), mnoise=np.zeros((n_cav, m, m_cols)),
                    out_f=np.zeros((len(F_FIELDS), n_cav, m)),
                    out_c=np.zeros((len(C_FIELDS), n_cav, m), complex))
        t, j = self.t, self._b + V_ARRAYS
        for name, kind, ndim in ARRAYS:
            a = st.a[name]
            if a.dtype != _DTYPES[kind] or a.ndim != ndim or not a.flags.c_contiguous:
                raise ValueError(f'rtvsum: {name} is {a.dtype} {a.shape}, not contiguous '
                                 f'{np.dtype(_DTYPES[kind])} of {ndim} dimensions')
            t[j] = a.ctypes.data
            t[j + 1:j + 1 + ndim] = a.shape
            j += 4
        self.t[self._b + V_ROWS] = m
        self._rows = m

    def hold(self, i: int, piezo_v: float) -> None:
        """Cavity ``i``'s piezo command [V] from its next block on."""
        self.stack.a['hold'][i, HOLD_PIEZO_V] = piezo_v

    def __call__(self, k: int, m: int) -> int:
        self._scratch(m)
        return super().__call__(k, m)
