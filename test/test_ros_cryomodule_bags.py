"""The bags of a cryomodule run over ROS 2 against those of the same run in-process
(per_cavity topology): the same topics, the same messages, byte for byte, where the run is
bit-identical (docs/cryomodule.md "Recording").  The vector_sum topology's:
test/test_ros_cryomodule_vector_sum_bags.py.

The module's own ROS_DOMAIN_ID (21), discovery on LOCALHOST, every wait bounded
(run_timeout_s), every process stopped by pid and checked gone.
"""
import numpy as np
import pytest

#: the tier (pytest.ini): these tests start ROS 2 node processes
pytestmark = pytest.mark.ros

pytest.importorskip('rclpy')

from virtual_cavity.orchestration.cryomodule import run_cryomodule_distributed  # noqa: E402
from virtual_cavity.orchestration.orchestrate import leftover_processes  # noqa: E402
from virtual_cavity.sim import cryomodule as CM  # noqa: E402
from virtual_cavity.sim.cryomodule_engine import run_cryomodule  # noqa: E402
from virtual_cavity.sim.cryomodule_recording import CryomoduleBags, cavity_bag  # noqa: E402
from virtual_cavity.sim.recording import series_from_bag  # noqa: E402
from virtual_cavity.storage.bag import bag_info, read_raw_messages  # noqa: E402

import ros_helpers as H  # noqa: E402

DOMAIN = 21


def run_both(cms, tmp_path, domain: int):
    """The distributed run (recorded, ``tmp_path/d``) and the in-process one (its bags in
    ``tmp_path/i/bag``); returns (distributed result, in-process result)."""
    pids = {}
    try:
        res = run_cryomodule_distributed(cms, None, tmp_path / 'd', domain_id=domain,
                                         env=H.env(domain), run_timeout_s=180.0,
                                         on_started=pids.update, record=True)
    finally:
        assert leftover_processes(pids.values()) == [], f'processes left: {pids}'
    bags = CryomoduleBags(tmp_path / 'i' / 'bag', cms)
    ref = run_cryomodule(cms, None, record=bags)
    bags.close(ref)
    return res, ref


def same_bags(a, b) -> None:
    """Bags ``a`` and ``b`` hold the same topics (names, types, counts) and the same messages
    (topic, log time, CDR bytes, in order); their provenance differs in the engine only."""
    ia, ib = bag_info(a), bag_info(b)
    assert {t: (v['type'], v['count']) for t, v in ia['topics'].items()} == \
        {t: (v['type'], v['count']) for t, v in ib['topics'].items()}, (a, b)
    topics = list(ia['topics'])
    ma, mb = list(read_raw_messages(a, topics)), list(read_raw_messages(b, topics))
    assert len(ma) == len(mb) and ma == mb, (a, b)
    pa, pb = ia['metadata']['run_provenance'], ib['metadata']['run_provenance']
    assert {k for k in set(pa) | set(pb) if pa.get(k) != pb.get(k)} == {'engine'}
    sa, sb = ia['metadata']['run_status'], ib['metadata']['run_status']
    for key in ('status', 'reason', 'message_counts', 'steps_recorded'):
        assert sa[key] == sb[key], key


def test_inprocess_bags_are_the_distributed_runs_message_for_message(tmp_path):
    cms = CM.load_cryomodule('cryomodule', {'cryomodule.n_cavities': 2, 'run.duration_s': 0.01})
    res, ref = run_both(cms, tmp_path, DOMAIN)
    assert res.status == ref.status == 'completed'
    for c in range(2):
        d, i = cavity_bag(tmp_path / 'd' / 'bag', c), cavity_bag(tmp_path / 'i' / 'bag', c)
        same_bags(i, d)
        # and the in-process bag gives the in-process series (the distributed: equal to it)
        ser, want = series_from_bag(i), ref.cavities[c].series
        assert [f for f in want.data if not np.array_equal(ser.data[f], want.data[f])] \
            in ([], ['t_s']), f'cavity {c}'
    assert np.any(ref.shared_hz != 0.0)
