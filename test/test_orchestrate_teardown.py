"""The teardown watchdog's dump told from other ends of a node's log
(orchestrate.teardown_watchdog_fired): a cryomodule run whose node's DDS teardown livelocked
after every cavity's run is not failed for it (orchestration/cryomodule.py), nor a single
cavity's whose cavity_node's did (orchestrate._failure_of)."""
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


class _Log:
    """A process of which _failure_of reads the pid and the log."""

    def __init__(self, path):
        self.pid, self.log_path = 4242, path

    def tail(self, n: int = 12) -> str:
        return '\n'.join(self.log_path.read_text().splitlines()[-n:])


def test_a_single_cavitys_run_is_failed_by_its_cavity_node_unless_the_watchdog_ended_it(tmp_path):
    from virtual_cavity.orchestration.orchestrate import _failure_of
    log = tmp_path / 'cavity_node.log'
    log.write_text(FIRED)
    assert _failure_of({'cavity': _Log(log)}, 1, None, 0.0) == ''
    # a crash (exit code 1, a traceback), another exit code with the dump: the run failed
    log.write_text('error: boom\nTraceback (most recent call last):\n  File "x"\n')
    assert 'exited with code 1' in _failure_of({'cavity': _Log(log)}, 1, None, 0.0)
    log.write_text(FIRED)
    assert 'exited with code 2' in _failure_of({'cavity': _Log(log)}, 2, None, 0.0)
