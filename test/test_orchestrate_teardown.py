"""The teardown watchdog's dump told from other ends of a node's log
(orchestrate.teardown_watchdog_fired): a cryomodule run whose node's DDS teardown livelocked
after every cavity's run is not failed for it (orchestration/cryomodule.py)."""
from virtual_cavity.orchestration.orchestrate import teardown_watchdog_fired

#: the end of cryomodule_node's log in a suite run (2026-12-24), both cavities completed
FIRED = """[INFO] [1798100006.607565756] [cm1.cav1.cavity_node]: completed: 30000/30000 steps
Timeout (0:00:05)!
Thread 0x00007f578c7c94c0 (most recent call first):
  File "/work/main/.venv/lib/python3.11/site-packages/rclpy/node.py", line 1965 in destroy_node
  File "/work/main/virtual_cavity/ros/node_process.py", line 84 in run_main
  File "/work/main/virtual_cavity/ros/cryomodule_node.py", line 39 in main
  File "<frozen runpy>", line 198 in _run_module_as_main
"""


def test_the_watchdogs_dump_in_the_teardown_is_told_from_a_crash_and_a_hang_elsewhere():
    assert teardown_watchdog_fired(FIRED)
    # a crash (a traceback after the dump), a watchdog stack outside the teardown, no dump
    assert not teardown_watchdog_fired(FIRED + 'Traceback (most recent call last):\n  x\n')
    assert not teardown_watchdog_fired(FIRED.replace('in destroy_node', 'in spin_once'))
    assert not teardown_watchdog_fired(FIRED.replace('in run_main', 'in _body'))
    assert not teardown_watchdog_fired(FIRED.split('Timeout')[0])
    assert not teardown_watchdog_fired('')
