"""The real-time mode's loop without ROS: the plant and the RF loop with the piezo command held
from outside (virtual_cavity.sim.realtime)."""
import numpy as np
import pytest

from virtual_cavity.sim.config import load_scenario
from virtual_cavity.sim.engine import run_inprocess
from virtual_cavity.sim.realtime import HeldPiezoLoop, replay_schedule
from virtual_cavity.sim.series import Series


def test_the_tuners_own_answers_as_a_schedule_give_the_inprocess_run_bit_for_bit():
    # in-process, the tuner's answer of sample k acts from step k on: that schedule, replayed
    # through the held-piezo loop, must be the same run
    sc = load_scenario(5)
    n = 15000                      # past the tuner's enable time (0.12 s)
    ref = run_inprocess(sc, n * sc.plant.ts_s).series
    assert np.any(ref.piezo_v != 0)
    div = sc.tuner.rate_divider
    steps = np.arange(0, n, div)
    ser, _ = replay_schedule(sc, n, steps, ref.piezo_v[steps])
    assert ser.equal(ref)
    # one step later: a different run (the schedule matters)
    late, _ = replay_schedule(sc, n, steps + 1, ref.piezo_v[steps])
    assert not np.array_equal(late.probe, ref.probe)


def test_block_lengths_do_not_change_the_arithmetic():
    # the live loop: blocks of 7 steps, the newest command applied at a block's start; the
    # replay of that effective schedule in one pass is the same run, bit for bit
    sc = load_scenario(1)
    n = 1000
    rng = np.random.default_rng(3)
    steps = np.sort(rng.choice(np.arange(1, n), 40, replace=False))
    vals = rng.normal(size=40) * 5.0
    loop = HeldPiezoLoop(sc, n)
    ser = Series.empty(n, sc.plant.ts_s)
    starts, applied = [], []
    k, v, i = 0, 0.0, 0
    while k < n:
        m = min(7, n - k)
        while i < len(steps) and steps[i] <= k:
            v, i = vals[i], i + 1
        starts.append(k)
        applied.append(v)
        view = Series(ser.ts_s, {f: a[k:k + m] for f, a in ser.data.items()})
        done, _ = loop.advance(view, m, v)
        assert done == m
        k += done
    again, _ = replay_schedule(sc, n, starts, applied)
    assert ser.equal(again)
    assert len(set(applied)) > 30 and np.any(ser.piezo_v != 0)


def test_bad_schedules_are_refused():
    sc = load_scenario(5)
    with pytest.raises(ValueError, match='increase'):
        replay_schedule(sc, 100, [5, 3], [1.0, 2.0])
    with pytest.raises(ValueError, match='increase'):
        replay_schedule(sc, 100, [5], [1.0, 2.0])
