"""Helpers of the tests that start ROS 2 node processes, in one place.

Every such test uses its own ROS_DOMAIN_ID with ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
(:func:`env`, :data:`RUN`), bounds every wait, and stops every process it started
(:func:`stop`, by pid).
"""
import contextlib
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from virtual_cavity.orchestration.orchestrate import leftover_processes, ros_env

#: run_distributed keyword arguments of the tests: local discovery and bounded waits
RUN = dict(discovery_range='LOCALHOST', run_timeout_s=120.0, discovery_timeout_s=30.0)
#: node name -> the module its process runs (``python -m <module>``)
MODULES = {'cavity_node': 'virtual_cavity.ros.cavity_node', 'llrf_node': 'llrf_controller.node',
           'tuner_node': 'tuner_controller.node', 'recorder_node': 'virtual_cavity.ros.recorder_node'}
#: the nodes of a recorded vcav run (the cavity node writes the bag itself)
RUN_NODES = ('cavity_node', 'llrf_node', 'tuner_node')


#: examples/external_llrf_controller.py: a node coded to the single-cavity contract (absolute names)
EXTERNAL_LLRF = Path(__file__).resolve().parents[1] / 'examples' / 'external_llrf_controller.py'


@contextlib.contextmanager
def external_llrf(ns: str, domain: int, log, setpoint_v: float = 3.0e6):
    """The external LLRF example started in namespace ``ns`` (``topics.namespace_arguments``),
    its output into ``log``; yields its process.  On leaving it is given 30 s to exit by itself
    (it does on its run's 'finished'), and killed if it has not (or the body raised)."""
    from virtual_cavity.lockstep import topics as T
    with open(log, 'wb') as f:
        ext = subprocess.Popen([sys.executable, str(EXTERNAL_LLRF), '--ros-args',
                                *T.namespace_arguments(ns), '-p', f'setpoint_v:={setpoint_v}'],
                               env=env(domain), stdout=f, stderr=subprocess.STDOUT)
        try:
            yield ext
            ext.wait(30)
        finally:
            if ext.poll() is None:
                ext.kill()
                ext.wait(10)


def env(domain: int) -> dict:
    """Environment of a test's processes: its own domain, discovery on this host only."""
    return ros_env(domain, 'LOCALHOST')


def epics_ports(ca_port: int, pva_port: int, pva_udp_port: int) -> tuple[dict, dict]:
    """``(client environment, epics_node server parameters)`` of an EPICS test with its own
    ports on 127.0.0.1, every automatic address list off (no other IOC and no other test is
    seen): CA (TCP and UDP), PVA (TCP), PVA search (UDP)."""
    client = {'EPICS_CA_ADDR_LIST': '127.0.0.1', 'EPICS_CA_AUTO_ADDR_LIST': 'NO',
              'EPICS_CA_SERVER_PORT': str(ca_port),
              'EPICS_PVA_ADDR_LIST': '127.0.0.1', 'EPICS_PVA_AUTO_ADDR_LIST': 'NO',
              'EPICS_PVA_SERVER_PORT': str(pva_port),
              'EPICS_PVA_BROADCAST_PORT': str(pva_udp_port)}
    server = {'interfaces': '127.0.0.1', 'ca_port': ca_port, 'pva_port': pva_port,
              'pva_udp_port': pva_udp_port}
    return client, server


def wait_until(what, pred, timeout_s: float, every_s: float = 0.1):
    """The last value of ``what()`` once ``pred`` holds (AssertionError after ``timeout_s``)."""
    t_end = time.monotonic() + timeout_s
    v = None
    while time.monotonic() < t_end:
        v = what()
        if v is not None and pred(v):
            return v
        time.sleep(every_s)
    raise AssertionError(f'not within {timeout_s} s: last value {v!r}')


def env_with_repo(base=None) -> dict:
    """``base`` (default os.environ) with the repository root on PYTHONPATH, so that node
    processes find ``benchmarks.pingpong_node``."""
    root = str(Path(__file__).resolve().parents[1])
    out = dict(os.environ if base is None else base)
    out['PYTHONPATH'] = os.pathsep.join([root] + [p for p in out.get('PYTHONPATH', '')
                                                  .split(os.pathsep) if p])
    return out


def read(path) -> str:
    try:
        return Path(path).read_text(errors='replace')
    except OSError:
        return ''


def cavity_log(run_dir) -> Path:
    """The cavity node's log of a run_distributed run in ``run_dir``."""
    return Path(run_dir) / 'distributed' / 'logs' / 'cavity_node.log'


def kill_once_logged(log, text: str, name: str, killed: list, timeout: float = 90.0):
    """An ``on_started`` callback of a run: SIGKILL its process ``name`` once ``text`` is in
    the log file ``log`` (waited for on a thread, up to ``timeout`` s), its pid then appended
    to ``killed``."""
    def on_started(pids):
        def later():
            if wait_for_text(log, text, timeout):
                os.kill(pids[name], signal.SIGKILL)
                killed.append(pids[name])
        threading.Thread(target=later, daemon=True).start()
    return on_started


def wait_for_text(path, text: str, timeout: float = 90.0, proc=None) -> bool:
    """True once ``text`` is in the file ``path``; False after ``timeout`` s or when ``proc``
    (a Popen) has ended."""
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if text in read(path):
            return True
        if proc is not None and proc.poll() is not None:
            return False
        time.sleep(0.05)
    return False


def finish(p, timeout):
    """``p.communicate(timeout)`` of a run started in its own session; kills its process group
    when it is still running after that (the run and every node it started)."""
    try:
        return p.communicate(timeout=timeout)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait(10)


def terminate(p, grace_s: float = 15.0) -> None:
    """Stop the process ``p`` (a Popen) if it still runs: SIGTERM, SIGKILL after ``grace_s``;
    wait for it."""
    if p.poll() is None:
        p.send_signal(signal.SIGTERM)
        try:
            p.wait(grace_s)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(10)


def kill(p) -> None:
    """SIGKILL the process ``p`` (a Popen) if it still runs, and wait for it (a test's
    clean-up after its own checks)."""
    if p.poll() is None:
        p.kill()
        p.wait(10)


def wait_for_bag_bytes(bag_dir, n_bytes: int, timeout: float = 90.0, proc=None) -> bool:
    """True once the .mcap file of ``bag_dir`` holds ``n_bytes`` (chunks on disk); False after
    ``timeout`` s or when ``proc`` has ended."""
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        files = list(Path(bag_dir).glob('*.mcap'))
        if files and files[0].stat().st_size >= n_bytes:
            return True
        if proc is not None and proc.poll() is not None:
            return False
        time.sleep(0.05)
    return False


def signal_when_running(run_dir, node: str, sig: int, delay_s: float, started: dict,
                        fired: list = None):
    """An ``on_started`` callback for run_distributed: it records the pids in ``started`` and,
    once the cavity node has logged 'discovery done', waits ``delay_s`` and sends ``sig`` to
    ``node``; the wall time of the signal (time.time()) is appended to ``fired``."""
    def on_started(pids):
        started.update(pids)

        def send():
            if wait_for_text(cavity_log(run_dir), 'discovery done', 60):
                time.sleep(delay_s)
                if fired is not None:
                    fired.append(time.time())
                try:
                    os.kill(pids[node], sig)
                except ProcessLookupError:    # it has already exited: the test sees why
                    pass
        threading.Thread(target=send, daemon=True).start()
    return on_started


def children(out) -> dict:
    """{node name: pid} of the processes whose command line mentions ``out`` (a run's nodes)."""
    found = {}
    for d in Path('/proc').iterdir():
        if not d.name.isdigit():
            continue
        try:
            cmd = (d / 'cmdline').read_bytes().split(b'\0')
        except OSError:
            continue
        text = ' '.join(c.decode(errors='replace') for c in cmd)
        if str(out) not in text:
            continue
        for name, module in MODULES.items():
            if module.encode() in cmd[:4]:
                found[name] = int(d.name)
    return found


def stop(pids) -> None:
    """SIGKILL what is left of ``pids`` (after a test's own checks; SIGCONT first, for the
    processes a test stopped)."""
    for pid in leftover_processes(pids):
        try:
            os.kill(pid, signal.SIGCONT)
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass


def ros_log_time(log, pattern: str):
    """Wall time (s since the epoch) of the first ROS log line of ``log`` matching ``pattern``."""
    for line in read(log).splitlines():
        m = re.match(r'\[\w+\] \[(\d+\.\d+)\] \[[^\]]*\]: (.*)', line)
        if m and re.search(pattern, m.group(2)):
            return float(m.group(1))
    return None


class ParamClient:
    """Parameter services of other nodes, called from the test process (as ``ros2 param``
    does): one rclpy context and node of its own in ``domain``, each call bounded by a timeout;
    ``close()`` at the end."""

    def __init__(self, domain: int):
        import rclpy
        from rclpy.context import Context
        os.environ['ROS_DOMAIN_ID'] = str(domain)
        os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
        self.context = Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node(f'test_param_client_{os.getpid()}', context=self.context)
        from rclpy.executors import SingleThreadedExecutor
        self.ex = SingleThreadedExecutor(context=self.context)
        self.ex.add_node(self.node)
        self.clients = {}

    def client(self, target: str):
        from rclpy.parameter_client import AsyncParameterClient
        if target not in self.clients:
            self.clients[target] = AsyncParameterClient(self.node, target)
        return self.clients[target]

    def wait_ready(self, target: str, timeout: float = 30.0) -> bool:
        c = self.client(target)
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            if c.services_are_ready():
                return True
            self.ex.spin_once(timeout_sec=0.05)
        return False

    def call(self, target: str, what: str, *args, timeout: float = 10.0):
        """(result, seconds) of ``what`` ('list_parameters', 'get_parameters', ...) on node
        ``target``; result None after ``timeout``."""
        c = self.client(target)
        t0 = time.monotonic()
        fut = getattr(c, what)(*args)
        self.ex.spin_until_future_complete(fut, timeout_sec=timeout)
        return (fut.result() if fut.done() else None), time.monotonic() - t0

    def close(self):
        import rclpy
        self.ex.shutdown(0)
        self.node.destroy_node()
        rclpy.shutdown(context=self.context)
