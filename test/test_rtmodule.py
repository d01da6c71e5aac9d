"""A cryomodule's real-time block in one compiled call (virtual_cavity.sim.rtmodule) against
each cavity's own block call."""
import numpy as np
import pytest

from virtual_cavity.model.stepcore import HEALTHY
from virtual_cavity.sim import cryomodule as CM
from virtual_cavity.sim.realtime import NORMALS_CHUNK, HeldPiezoLoop
from virtual_cavity.sim.rtblock import BlockCall
from virtual_cavity.sim.rtmodule import ModuleCall
from virtual_cavity.sim.series import Series


def _cavities(n_steps, overrides=None):
    """Three cavities of the cryomodule (their own QL, offsets, modes, seeds), each twice: a
    loop and series for the module call, another for its own block call."""
    cms = CM.load_cryomodule('cryomodule', {'cryomodule.n_cavities': 3, **(overrides or {})})
    scs = CM.cavity_scenarios(cms)
    ts = scs[0].plant.ts_s

    def one(sc):
        loop = HeldPiezoLoop(sc, n_steps)
        ser = Series.empty(n_steps, ts)
        return loop, ser, BlockCall(loop, ser)
    return [one(sc) for sc in scs], [one(sc) for sc in scs]


@pytest.mark.parametrize('overrides', [{}, {'measurement.ideal': True}])
def test_every_cavity_in_one_call_equals_its_own_block_calls_bit_for_bit(overrides):
    # blocks of 1-119 steps past two refills of both streams of normals (the receivers' noise
    # on, or the ideal chain's fixed block); each cavity its own piezo command, changed at
    # other blocks than the others'
    n = 2 * NORMALS_CHUNK + 537
    mod, own = _cavities(n, overrides)
    call = ModuleCall([c for _l, _s, c in mod])
    rng = np.random.default_rng(3)
    k = 0
    while k < n:
        m = min(int(rng.integers(1, 120)), n - k)
        holds = [0.01 * ((k + 37 * i) // 150) for i in range(3)]
        for i, v in enumerate(holds):
            call.hold(i, v)
        assert call(k, m) == -1
        for i, (_l, _s, c) in enumerate(own):
            assert c(k, m, holds[i]) == (call.done(i), call.code(i)) == (m, HEALTHY)
        k += m
    for (_la, sa, _ca), (_lb, sb, _cb) in zip(mod, own):
        assert sa.equal(sb)
    assert not np.array_equal(mod[0][1].probe, mod[1][1].probe)   # the cavities differ
    with pytest.raises(ValueError, match='outside'):
        call(n - 5, 10)


def test_the_first_cavity_whose_plant_stops_is_named_and_the_others_still_run_the_block():
    n = 400
    mod, own = _cavities(n)
    call = ModuleCall([c for _l, _s, c in mod])
    assert call(0, 100) == -1
    call.hold(1, float('nan'))        # a non-finite piezo command: cavity 1's plant stops
    call.hold(2, float('nan'))
    k = 100
    while call(k, 100) == -1:
        k += 100
        assert k < n, 'the non-finite command was never caught'
    assert call.code(1) != HEALTHY and call.code(0) == HEALTHY
    assert call.done(0) == 100 and call.done(1) < 100
    # the same block of cavity 0 by its own call: the module ran it to its end
    for j in range(0, k + 100, 100):
        assert own[0][2](j, 100, 0.0) == (100, HEALTHY)
    assert np.array_equal(mod[0][1].probe[:k + 100], own[0][1].probe[:k + 100])


def test_cavities_of_other_lengths_are_refused():
    a, _ = _cavities(100)
    b, _ = _cavities(200)
    with pytest.raises(ValueError, match='same steps'):
        ModuleCall([a[0][2], b[0][2]])
