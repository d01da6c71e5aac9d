"""The compiled block of a cryomodule: every cavity's closed loop in one call (numba, no
fastmath, cached), the step core extended, not copied.

The arrays of the single-cavity block (:func:`virtual_cavity.sim.blockloop.run_block`) are
stacked, one row per cavity (``mf[c]`` is cavity c's model, ``probe[c]`` its block of probe
samples; the normals are (cavities, steps, columns)).

- :func:`per_cavity_block` (one amplifier and one LLRF loop per cavity): for each cavity in
  turn :func:`~virtual_cavity.sim.blockloop.run_packed` on its rows, the very arithmetic of a
  single-cavity run, so a cavity's series is the single-cavity run's bit for bit when nothing
  is injected; the shared disturbance enters as run_packed's detuning injection (the static
  offset, from sample 1 on).
- :func:`vector_sum_block` (one amplifier and one LLRF loop on the vector sum): steps outer,
  cavities inner.  At step k every cavity's sample and measurement
  (:func:`~virtual_cavity.model.stepcore.sample_into`,
  :func:`~virtual_cavity.model.measurement.measure_into`); the vector sum VS = sum_c cal[c]
  probe_measured[c] (cavity order); one :func:`~llrf_controller.kernels.llrf_step` on VS; one
  amplifier (:func:`~virtual_cavity.model.amplifier.amplifier_push`, the cavities' own
  amplifiers are ideal); cavity c's drive split[c] u; every ``rate_divider`` steps each
  cavity's :func:`~tuner_controller.kernels.tuner_step`; the divergence check of every cavity;
  the injection; :func:`~virtual_cavity.model.stepcore.advance` of every cavity.
- :func:`shared_block`: the shared disturbance of a block of steps (the modal microphonics of
  :func:`~virtual_cavity.model.stepcore.step_microphonics` on the shared tables, plus
  :func:`~virtual_cavity.model.stepcore.line_hz`).
"""
from __future__ import annotations

import numpy as np

from llrf_controller.kernels import llrf_step
from tuner_controller.kernels import tuner_step

from virtual_cavity.jit import kernel
from virtual_cavity.model import measurement as meas
from virtual_cavity.model import stepcore as core
from virtual_cavity.model.amplifier import amplifier_push
from virtual_cavity.sim.blockloop import HOLD_PIEZO_V, run_packed

#: the vector-sum loop's amplifier (af: its floats): pole, saturation [drive units], Rapp p
AF_ALPHA, AF_SAT, AF_RAPP = 0, 1, 2
#: (ai: its integers) latency [samples], FIFO head
AI_LAT, AI_HEAD = 0, 1
#: its state (as): low-pass output re/im, then the FIFO's (re, im) pairs
AS_FIFO = 2


@kernel
def shared_block(mf, mi, sf, rec, normals, k_first, out):
    """``out[j]`` = the shared disturbance of step k_first + j [Hz]: the modal part after that
    many steps (one :func:`stepcore.step_microphonics` per step with ``normals[j]``, the k-th
    step's normals at row j) plus the line at that step.  ``sf`` holds the modal state."""
    for j in range(out.shape[0]):
        modal = core.step_microphonics(mf, mi, sf, normals, j) if mi[core.RANDOM_ON] else 0.0
        out[j] = modal + core.line_hz(mf, mi, rec, k_first + j)


@kernel
def per_cavity_block(mf, mi, sf, si, rec, normals, mm, ms, mnoise, inj, inj_k0, n_total,
                     offset0, llrf_kind, lp, ls, tp, tst, rate_divider, hold, cp, cs, arrays,
                     done, codes, n):
    """``n`` steps of every cavity (rows), each by run_packed; ``done[c]``, ``codes[c]``: its
    samples written and its divergence code (negative: the plant refused a step).  ``inj``
    (cavities, 0) for none, else (cavities, n): cavity c's injection of step inj_k0 + j."""
    (t_a, probe, fwd, refl, drive, det_a, lor_a, mic_a, pz_a, pv_a,
     probe_m, fwd_m, refl_m, det_est, hb_est) = arrays
    for c in range(mf.shape[0]):
        done[c], codes[c] = run_packed(
            mf[c], mi[c], sf[c], si[c], rec[c], normals[c], mm[c], ms[c], mnoise[c],
            (inj[c], inj_k0), n_total, offset0[c], (llrf_kind, lp[c], ls[c]), (tp[c], tst[c]),
            rate_divider, 0, hold[c], cp[c], cs[c],
            (t_a[c], probe[c], fwd[c], refl[c], drive[c], det_a[c], lor_a[c], mic_a[c],
             pz_a[c], pv_a[c], probe_m[c], fwd_m[c], refl_m[c], det_est[c], hb_est[c]), n)


@kernel
def _record(arrays, c, i, t, out, mo, d_re, d_im, piezo_v):
    """Sample i of cavity c into the block arrays (run_packed's order and conversions)."""
    (t_a, probe, fwd, refl, drive, det_a, lor_a, mic_a, pz_a, pv_a,
     probe_m, fwd_m, refl_m, det_est, hb_est) = arrays
    t_a[c, i] = t
    probe[c, i] = complex(out[0], out[1])
    fwd[c, i] = complex(out[2], out[3])
    refl[c, i] = complex(out[4], out[5])
    drive[c, i] = complex(d_re, d_im)
    det_a[c, i] = out[6]
    lor_a[c, i] = out[7]
    mic_a[c, i] = out[8]
    pz_a[c, i] = out[9]
    pv_a[c, i] = piezo_v
    probe_m[c, i] = complex(mo[0], mo[1])
    fwd_m[c, i] = complex(mo[2], mo[3])
    refl_m[c, i] = complex(mo[4], mo[5])
    det_est[c, i] = mo[6]
    hb_est[c, i] = mo[7]


@kernel
def _sense(mf, sf, mm, ms, mnoise, row, k, cal, out, mo):
    """Every cavity's sample and measurement at step k into ``out``, ``mo`` (rows); returns the
    vector sums sum_c cal[c] V_c of the measured and of the true probes (cavity order)."""
    vs_m = 0j
    vs_t = 0j
    for c in range(mf.shape[0]):
        core.sample_into(mf[c], sf[c], out[c])
        meas.measure_into(mm[c], ms[c], k, out[c], mnoise[c], row, mo[c])
        vs_m += cal[c] * complex(mo[c, 0], mo[c, 1])
        vs_t += cal[c] * complex(out[c, 0], out[c, 1])
    return vs_m, vs_t


@kernel
def vector_sum_block(mf, mi, sf, si, rec, normals, mm, ms, mnoise, inj, inj_k0, n_total,
                     offset0, llrf, vs, tuner, rate_divider, tuner_external, hold, cp, cs,
                     arrays, vs_arrays, amp, codes, n):
    """``n`` steps of the vector-sum loop (module docstring).  ``llrf`` = (kind, parameters,
    state) of the one LLRF controller; ``vs`` = (cal, split): complex (cavities,) coefficients
    of the sum and of the drive split; ``tuner`` = (parameters, states) rows;
    ``tuner_external`` 1: no tuner step, each cavity's piezo command is its ``hold`` row as
    given (the real-time block: :mod:`virtual_cavity.sim.rtvsum`), as in run_packed; ``vs_arrays`` =
    (true VS, measured VS, LLRF drive) (n,); ``amp`` = (af, ai, as) of the one amplifier.
    Returns the samples written; ``codes[c]`` each cavity's divergence code (a non-zero one
    ends the block after that sample; negative: the plant refused a step)."""
    llrf_kind, lp, ls = llrf
    cal, split = vs
    tp, tst = tuner
    vs_t_a, vs_m_a, vs_d_a = vs_arrays
    af, ai, a_s = amp
    n_cav = mf.shape[0]
    out = np.empty((n_cav, 10))
    mo = np.empty((n_cav, meas.OUT_SIZE))
    m_row = 0 if mnoise.shape[1] == 1 else 1
    ts = mf[0, core.TS]
    check_every = int(cp[0, core.CP_EVERY])
    has_inj = inj.shape[1] > 0
    c_div = si[0, core.K] % rate_divider
    c_chk = si[0, core.K] % check_every
    for i in range(n):
        k = si[0, core.K]
        t = k * ts
        vs_m, vs_t = _sense(mf, sf, mm, ms, mnoise, i * m_row, k, cal, out, mo)
        d_i, d_q = llrf_step(llrf_kind, lp, ls, t, vs_m.real, vs_m.imag)
        u_re, u_im, ai[AI_HEAD] = amplifier_push(a_s, AS_FIFO, ai[AI_LAT], ai[AI_HEAD], 0,
                                                 af[AF_ALPHA], af[AF_SAT], af[AF_RAPP], d_i, d_q)
        u = complex(u_re, u_im)
        tuning = c_div == 0
        c_div = 0 if c_div + 1 == rate_divider else c_div + 1
        checking = c_chk == 0
        c_chk = 0 if c_chk + 1 == check_every else c_chk + 1
        vs_t_a[i] = vs_t
        vs_m_a[i] = vs_m
        vs_d_a[i] = complex(d_i, d_q)
        stop = False
        for c in range(n_cav):
            if tuning and tuner_external == 0:
                hold[c, HOLD_PIEZO_V] = tuner_step(tp[c], tst[c], t, mo[c, 6])
            dc = split[c] * u
            _record(arrays, c, i, t, out[c], mo[c], dc.real, dc.imag, hold[c, HOLD_PIEZO_V])
            if checking:
                codes[c] = core.divergence_code(cp[c], cs[c], out[c, 0], out[c, 1], out[c, 6],
                                                dc.real, dc.imag, si[c, core.AT_LIMIT],
                                                sf[c, core.DRIVE_OFF_T])
                stop = stop or codes[c] != core.HEALTHY
        if stop:
            return i + 1
        for c in range(n_cav):
            if has_inj and k + 1 < n_total:
                sf[c, core.OFFSET] = offset0[c] + inj[c, k + 1 - inj_k0]
            dc = split[c] * u
            code = core.advance(mf[c], mi[c], sf[c], si[c], rec[c], normals[c], i, dc.real,
                                dc.imag, hold[c, HOLD_PIEZO_V])
            if code != core.OK:
                codes[c] = -code
                return i + 1
    return n
