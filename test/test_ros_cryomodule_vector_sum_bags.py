"""The vector_sum topology's bags over ROS 2 (docs/cryomodule.md "Recording"): each cavity's
bag with the drive its plant used (the vector-sum lane's, split), the vector-sum namespace's
bag (measured and true vector sum, the controller's drive), read back equal to the in-process
run bit for bit and equal to its bags message for message; a run that stops leaves every bag
readable and a non-zero exit.

The module's own ROS_DOMAIN_ID (22), discovery on LOCALHOST, every wait bounded
(run_timeout_s, subprocess timeouts), every process stopped by pid and checked gone.
"""
import json
import subprocess
import sys

import numpy as np
import pytest

#: the tier (pytest.ini): these tests start ROS 2 node processes
pytestmark = pytest.mark.ros

pytest.importorskip('rclpy')

from virtual_cavity.lockstep import topics as T  # noqa: E402
from virtual_cavity.sim import cryomodule as CM  # noqa: E402
from virtual_cavity.sim.cryomodule_recording import (VECTOR_SUM_BAG, cavity_bag,  # noqa: E402
                                                     vector_sum_from_bag)
from virtual_cavity.sim.recording import series_from_bag  # noqa: E402
from virtual_cavity.storage.bag import bag_info, read_raw_messages  # noqa: E402
from virtual_cavity.wire.cdr import decode_string  # noqa: E402

import ros_helpers as H  # noqa: E402
from test_ros_cryomodule_bags import run_both, same_bags  # noqa: E402
from test_ros_cryomodule_vector_sum import AMPLIFIER, VECTOR_SUM  # noqa: E402

DOMAIN = 22


def test_vector_sum_bags_read_back_bit_for_bit_and_equal_the_inprocess_ones(tmp_path):
    cms = CM.load_cryomodule('cryomodule', {'cryomodule.n_cavities': 3, **VECTOR_SUM, **AMPLIFIER,
                                            'cryomodule.drive_split_phase_deg': [0, 10, -20],
                                            'run.duration_s': 0.01})
    res, ref = run_both(cms, tmp_path, DOMAIN)
    assert res.status == ref.status == 'completed'
    for c in range(3):
        d = cavity_bag(tmp_path / 'd' / 'bag', c)
        ser, want = series_from_bag(d), ref.cavities[c].series
        # every field bit for bit, the drive the plant used among them; t_s from the stamps
        assert [f for f in want.data if not np.array_equal(ser.data[f], want.data[f])] \
            in ([], ['t_s']), f'cavity {c}'
        assert bag_info(d)['topics'][T.DRIVE]['count'] == 1000
        same_bags(cavity_bag(tmp_path / 'i' / 'bag', c), d)
    d = tmp_path / 'd' / 'bag' / VECTOR_SUM_BAG
    vs = vector_sum_from_bag(d)
    for key in ('probe', 'probe_measured', 'drive'):
        assert np.array_equal(vs[key], ref.vector_sum[key]), key
    assert np.array_equal(vs['t_s'], np.arange(1000) * 10_000 / 1e9)
    same_bags(tmp_path / 'i' / 'bag' / VECTOR_SUM_BAG, d)
    # the controller's drive is not a cavity's (the amplifier, the split phase between)
    assert not np.allclose(vs['drive'], ref.cavities[1].series.drive, rtol=1e-3)


def _status(bag) -> str:
    return [decode_string(raw) for _t, _y, _l, raw in read_raw_messages(bag, [T.STATUS])][-1]


def test_vcav_run_of_a_diverging_vector_sum_module_leaves_every_bag_readable(tmp_path):
    """Cavity 1 diverges (only it gets a 5 kHz line): vcav exits non-zero, and every bag is
    finalised and read back: cavity 1's 'unstable', the others and the vector sum's
    'interrupted' naming it; each bag holds its cavity node's series whole (an interrupted
    lane takes the tuner answers on their way first: without, cavity 2's bag ended 4 steps
    before its series, its last tuner commands not given)."""
    out = tmp_path / 'cm'
    sets = ['cryomodule.n_cavities=3', 'cryomodule.topology=vector_sum',
            'cryomodule.shared_rms_hz=0', 'run.divergence_detuning_hz=2000',
            'cryomodule.shared_line_amplitude_hz=1000', 'cryomodule.shared_weights=[0,5,0]']
    cmd = [sys.executable, '-m', 'virtual_cavity.cli', 'run', 'cryomodule', '--engine',
           'distributed', '--duration', '0.01', '--quiet', '--no-figures', '--no-open-loop',
           '--domain', str(DOMAIN), '--out', str(out), *[x for s in sets for x in ('--set', s)]]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=H.env(DOMAIN))
    assert p.returncode not in (0, 2), p.stdout + p.stderr     # the run's status, not an error
    doc = json.loads((out / 'metrics.json').read_text())
    assert doc['status'] == 'unstable' and len(doc['bag']) == 3, doc['reason']
    assert doc['vector_sum_bag'] == str(out / 'bag' / VECTOR_SUM_BAG)
    with np.load(out / 'series.npz') as z:
        k = z['probe'].shape[1]
        assert 1 < k < 1000
        for c in range(3):
            ser = series_from_bag(out / 'bag' / f'cav{c}')
            with np.load(out / 'distributed' / f'cav{c}' / 'series.npz') as node:
                assert [f for f in ser.data if f != 't_s' and not np.array_equal(
                    ser.data[f], node[f], equal_nan=True)] == [], f'cavity {c}'
            assert len(ser) >= k and np.array_equal(ser.drive[:k], z['drive'][c])
        vs = vector_sum_from_bag(out / 'bag' / VECTOR_SUM_BAG)
        assert len(vs['drive']) >= k
        assert np.array_equal(vs['drive'][:k], z['vector_sum_drive'])
    assert _status(out / 'bag' / 'cav1').startswith('finished unstable: |detuning| = ')
    for bag in ('cav0', 'cav2', VECTOR_SUM_BAG):
        assert _status(out / 'bag' / bag).startswith(
            'finished interrupted: the run stopped with cavity 1'), bag
