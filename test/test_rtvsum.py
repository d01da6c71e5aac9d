"""The vector_sum topology's real-time block (virtual_cavity.sim.rtvsum): the compiled call held
to its Python reference bit for bit, and, with the in-process tuners' own answers as the
schedule of held answers, the in-process vector-sum run bit for bit (no ROS)."""
import numpy as np
import pytest

from virtual_cavity.model.stepcore import HEALTHY
from virtual_cavity.sim import cryomodule as CM
from virtual_cavity.sim.cryomodule_engine import run_cryomodule
from virtual_cavity.sim.cryomodule_replay import shared_injection
from virtual_cavity.sim.realtime import NORMALS_CHUNK, HeldPiezoLoop
from virtual_cavity.sim.rtblock import BlockCall
from virtual_cavity.sim.rtvsum import VectorSumCall, VectorSumStack, reference_block
from virtual_cavity.sim.series import Series

#: the real-time module's vector_sum settings that complete in-process (docs/cryomodule.md
#: "The vector sum in real time": at 9 MV its 1 kHz tuners do not hold the cavities)
VECTOR_SUM = CM.VECTOR_SUM_REALTIME_SETTINGS
#: a real amplifier (plant.yaml's SSA: 1 MHz, 3.8 kW, one sample of latency): the one
#: amplifier's state and FIFO exercised (the file's is ideal)
AMPLIFIER = {'amplifier.bandwidth_hz': 1.0e6, 'amplifier.saturation_power_w': 3800.0,
             'amplifier.latency_samples': 1}


def _module(n_cav=3, overrides=None):
    return CM.load_cryomodule('cryomodule_realtime', {'cryomodule.n_cavities': n_cav,
                                                      **VECTOR_SUM, **(overrides or {})})


def _stacked(cms, n):
    """The cavities' loops (the shared disturbance injected at each one's weight), their series
    and block calls, stacked for the vector-sum block (as the real-time loop builds them)."""
    shared = shared_injection(cms, n)
    loops, sers = [], []
    for w, sc in zip(shared.weights, CM.cavity_scenarios(cms)):
        loop = HeldPiezoLoop(sc, n)
        if shared.on:
            loop.inject(float(w) * shared.shared_hz)
        loops.append(loop)
        sers.append(Series.empty(n, sc.plant.ts_s))
    calls = [BlockCall(lp, s) for lp, s in zip(loops, sers)]
    stack = VectorSumStack(loops, cms)
    return stack, sers, calls


@pytest.mark.parametrize('overrides', [AMPLIFIER, {'measurement.ideal': True}])
def test_the_compiled_call_equals_its_python_reference_bit_for_bit(overrides):
    # blocks of 1-119 steps past two refills of both streams of normals (the receivers' noise
    # on, or the ideal chain's fixed block), the shared disturbance injected; each cavity its
    # own held piezo command, changed at other blocks than the others'
    n = 2 * NORMALS_CHUNK + 537
    cms = _module(3, overrides)
    st_a, sers_a, calls_a = _stacked(cms, n)
    st_b, sers_b, _calls_b = _stacked(cms, n)
    call = VectorSumCall(calls_a, st_a)
    call.prime()
    rng = np.random.default_rng(5)
    k = 0
    while k < n:
        m = min(int(rng.integers(1, 120)), n - k)
        for i in range(3):
            v = 2.0 * ((k + 37 * i) // 150 % 5) - 4.0
            call.hold(i, v)
            st_b.a['hold'][i, 0] = v
        assert call(k, m) == -1
        assert reference_block(st_b, sers_b, k, m) == m
        assert all(call.done(i) == m and call.code(i) == HEALTHY for i in range(3))
        k += m
    for sa, sb in zip(sers_a, sers_b):
        assert sa.equal(sb)
    for key, va in st_a.vector_sum.items():
        assert np.array_equal(va, st_b.vector_sum[key]), key
    assert not np.array_equal(sers_a[0].probe, sers_a[1].probe)      # the cavities differ
    assert len(set(sers_a[2].piezo_v)) == 5                           # the holds applied
    with pytest.raises(ValueError, match='outside'):
        call(n - 5, 10)


def test_the_inprocess_tuners_answers_as_a_schedule_give_the_inprocess_run_bit_for_bit():
    # in-process, cavity c's tuner answer of sample k acts from step k on: that schedule,
    # held from the real-time block at step k (blocks of 10 steps, as the real-time loop's),
    # must be the in-process vector-sum run, every field of every cavity and the vector sum
    cms = _module(2, AMPLIFIER)
    n = 6000
    assert CM.shared_on(cms.cm)
    ref = run_cryomodule(cms, n * cms.base.plant.ts_s)
    assert ref.status == 'completed', ref.reason
    div = cms.base.tuner.rate_divider
    stack, sers, calls = _stacked(cms, n)
    call = VectorSumCall(calls, stack)
    call.prime()
    for k in range(0, n, 10):
        if k % div == 0:
            for i, r in enumerate(ref.cavities):
                call.hold(i, r.series.piezo_v[k])
        assert call(k, 10) == -1
    for i, r in enumerate(ref.cavities):
        assert np.any(r.series.piezo_v != 0)
        assert sers[i].equal(r.series), i
    for key in ('probe', 'probe_measured', 'drive'):
        assert np.array_equal(stack.vector_sum[key], ref.vector_sum[key]), key
    # one sample later: a different run (the schedule matters)
    stack, sers, calls = _stacked(cms, n)
    call = VectorSumCall(calls, stack)
    for k in range(0, n, 10):
        if k % div == 10:
            for i, r in enumerate(ref.cavities):
                call.hold(i, r.series.piezo_v[k - 10])
        call(k, 10)
    assert not np.array_equal(sers[0].probe, ref.cavities[0].series.probe)


def test_the_first_cavity_stopped_is_named_and_every_cavity_cut_at_that_sample():
    n = 400
    cms = _module(3)
    stack, sers, calls = _stacked(cms, n)
    call = VectorSumCall(calls, stack)
    assert call(0, 100) == -1
    call.hold(1, float('nan'))        # a non-finite piezo command: cavity 1's field goes NaN,
    k = 100                           # the vector sum and the one drive of every cavity with it
    while (stopped := call(k, 100)) == -1:
        k += 100
        assert k < n, 'the non-finite command was never caught'
    codes = [call.code(i) for i in range(3)]
    assert codes[1] != HEALTHY and stopped == min(i for i, c in enumerate(codes) if c != HEALTHY)
    # one loop: every cavity stopped at the same sample (a check's), cavity 0's drive NaN there
    done = call.done(0)
    assert call.done(1) == call.done(2) == done < 100
    assert np.isnan(sers[0].drive[k + done - 1]) and np.isfinite(sers[0].drive[99])


def test_loops_of_other_lengths_are_refused():
    cms = _module(2)
    a, _s, _c = _stacked(cms, 100)
    b, _s2, _c2 = _stacked(cms, 200)
    with pytest.raises(ValueError, match='steps'):
        VectorSumStack([a.loops[0], b.loops[1]], cms)
