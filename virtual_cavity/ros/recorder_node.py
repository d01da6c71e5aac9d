"""recorder_node: records every topic of the contract into a rosbag2 (MCAP) bag directory.

Raw (serialized) subscriptions to the sample topics and ``/clock`` (no decode / re-encode):
each message is written as received, with log time = its header stamp (the simulated time of
the sample; for ``/clock`` its own time), so that two runs of the same scenario and seed give
the same message stream, and the bag equals the one the in-process engine writes
(:class:`virtual_cavity.sim.recording.BagSink`: same topics, types, QoS metadata, stamps, payloads
and, step by step, the same message order).

The recorder knows the step schedule (``tuner_rate_divider``, ``clock_every``; every other topic
has a message per step), so it knows when every message of a step has arrived: it writes the
messages of complete steps in the canonical order of one step (``recording.RECORDED_TOPICS``)
and acknowledges on ``/recorder/ack`` (see ``virtual_cavity.lockstep.topics``): x = number of complete
steps.  A time master (cavity_node or player_node with ``recorder: true``) waits for these acks
so that nothing is ever lost (no subscriber queue of depth QOS_DEPTH can overflow) and the run
does not end before the recorder has everything.  A repeated sample (the master re-publishes
the current step at start-up, and the controllers answer it again) is recorded once; any other
message is recorded, also a stray one (a faulty controller's answer with a stale, future or
repeated stamp and other bytes, which the time master ignores): nothing published is lost.

The run's provenance (``provenance_file``: a JSON object written by the orchestrator, or built
from ``params_file``) is the ``run_provenance`` metadata record; the final status is the
``run_status`` record: from ``/cavity/status`` ('finished <status>[: <reason>]'), or
'interrupted' on SIGINT/SIGTERM (or 'failed' with the text of ``abort_reason_file`` when the
orchestrator wrote one before stopping the run), or 'failed' after ``idle_timeout_s`` without a
message.  The bag is finalised (summary, statistics, metadata.yaml) in every case; if the
recorder is killed (SIGKILL), every chunk written before survives (``vcav bag recover``).

Parameters: :class:`virtual_cavity.sim.node_params.RecorderNodeParams` declares each with its
default, unit, range and meaning (docs/parameters.md lists them); a value out of its range is
refused at start.  ``bag`` is required.

Exit code: 0 after a recorded run ('finished' received), 130 after SIGINT/SIGTERM, 2 on an
error (bad parameters, bag directory not empty, idle timeout).
"""
from __future__ import annotations

import glob
import json
import math
import os
import signal
import struct
import sys
import time
from pathlib import Path

from geometry_msgs.msg import Vector3Stamped
from rclpy.node import Node
from rclpy.signals import uninstall_signal_handlers
from std_msgs.msg import String

from virtual_cavity import __version__
from virtual_cavity import paramspec as PS
from virtual_cavity.lockstep import topics as T
from virtual_cavity.lockstep.protocol import LockstepError, ts_ns_of
from virtual_cavity.lockstep.step_assembler import StepAssembler
from virtual_cavity.ros import qos as Q
from virtual_cavity.ros.common_node import NodeError, Waiter, own_node, take_own_parameters
from virtual_cavity.ros.extra_recorder import ExtraRecording
from virtual_cavity.ros.master_services import MasterServices
from virtual_cavity.ros.node_process import run_main
from virtual_cavity.sim import node_params as NP
from virtual_cavity.sim.config import ConfigError, load_scenario
from virtual_cavity.sim.recording import (RECORDED_TOPICS, STATIC_DETUNING_KEY, TRUTH_TOPICS,
                                          add_status_topic, provenance)
from virtual_cavity.storage.bag import BagError, BagWriter, qos_profile_yaml
from virtual_cavity.wire.cdr import (STAMP_OFFSET, STAMP_STRUCT, Vector3StampedCodec,
                                     decode_vector3_stamped, encode_string)

NODE_NAME = 'recorder_node'

#: the node's own parameters and their defaults (their declaration: RecorderNodeParams)
OWN_PARAMETERS = PS.defaults(NP.RecorderNodeParams)

# ------------------------------------------------------------------------------------------
# the time master's side of the recorder handshake (cavity_node, player_node)

class RecorderSync:
    """A time master's view of the recorder's acknowledgements on ``/recorder/ack``.

    ``wait_for(n)`` blocks until the recorder has acknowledged n complete steps (calling
    ``resend`` every ``resend_s`` meanwhile), or raises ``error_cls`` after ``timeout_s``.
    :meth:`before_step` is the window rule (at steps k % window == 0, the recorder must have
    k - window steps), cheap when the recorder keeps up (it only takes the queued acks).
    """

    def __init__(self, node, window: int, timeout_s: float, error_cls=RuntimeError):
        if not 1 <= int(window) <= T.QOS_DEPTH // 2:
            raise error_cls(f'parameter recorder_window = {window!r}: must be 1 .. '
                            f'{T.QOS_DEPTH // 2} (QOS_DEPTH / 2)')
        self.window = int(window)
        self.timeout_s = float(timeout_s)
        self.error_cls = error_cls
        self.sub = node.create_subscription(Vector3Stamped, T.RECORDER_ACK, lambda m: None,
                                            Q.ack_qos(), raw=True)
        self.waiter = Waiter(node, [self.sub])
        self.acked = -1            # -1: no ack yet (recorder not ready)
        self.waits = 0             # window checks that had to wait
        self.examples: list = []   # the first few: (step, acked before, wait [s])
        self.long_waits: list = []  # the first few waits > 50 ms: (steps, what, wait [s])
        self.wait_s = 0.0

    def poll(self) -> int:
        take = self.waiter.take
        while True:
            d = take(0)
            if d is None:
                return self.acked
            try:
                n = int(decode_vector3_stamped(d).x)
            except (ValueError, OverflowError):
                continue
            if n > self.acked:
                self.acked = n

    def wait_for(self, n: int, timeout_s: float | None = None, resend=None,
                 resend_s: float = 0.25, what: str = '') -> float:
        """Block until the recorder acknowledged >= n steps; returns the time waited [s]."""
        if self.poll() >= n:
            return 0.0
        timeout = self.timeout_s if timeout_s is None else float(timeout_s)
        t0 = time.monotonic()
        deadline = t0 + timeout
        t_resend = t0 + resend_s if resend is not None else math.inf
        while True:
            now = time.monotonic()
            if now >= deadline:
                got = 'no acknowledgement' if self.acked < 0 else \
                    f'acknowledged {self.acked} steps'
                raise self.error_cls(
                    f'recorder_node (on /recorder/ack) {got} within {timeout:g} s, '
                    f'{n} needed{" " + what if what else ""} (is it running, subscribed to '
                    'every topic, keeping up?)')
            if now >= t_resend:
                resend()
                t_resend = now + resend_s
            self.waiter.wait(min(deadline, t_resend) - now)
            if self.poll() >= n:
                dt = time.monotonic() - t0
                self.wait_s += dt
                if len(self.long_waits) < 10 and dt > 0.05:
                    self.long_waits.append((n, what, round(dt, 3)))
                return dt

    def before_step(self, k: int) -> None:
        """The window rule, called before step k is published."""
        w = self.window
        if k and k % w == 0 and self.poll() < k - w:
            self.waits += 1
            before = self.acked
            dt = self.wait_for(k - w, what=f'before step {k} (recorder_window {w})')
            if len(self.examples) < 10:
                self.examples.append((k, before, round(dt, 4)))

    def close(self) -> None:
        self.waiter.close()

    def summary(self) -> dict[str, object]:
        return {'acked_steps': self.acked, 'window': self.window,
                'window_waits': self.waits, 'wait_s': self.wait_s,
                'window_wait_examples': self.examples, 'long_waits': self.long_waits}


# ------------------------------------------------------------------------------------------
# the node

class RecorderNode:
    """The recorder.  Build with the parsed ROS arguments (after rclpy.init), then :meth:`run`."""

    def __init__(self):
        self.T = T
        self.NodeError = NodeError
        self.node = own_node(Node(NODE_NAME, automatically_declare_parameters_from_overrides=True))
        self.log = self.node.get_logger()
        own, rest = take_own_parameters(self.node, OWN_PARAMETERS)
        self.own = own
        why = PS.outside(NP.RecorderNodeParams, own)
        if why:
            raise NodeError(why)
        # its parameters described, every set refused with the reason; the services answer from
        # the waits and the batch pauses of its loop (virtual_cavity.ros.master_services)
        self.services = MasterServices(self.node, NODE_NAME, dict(own), OWN_PARAMETERS,
                                       error_cls=NodeError, also_fixed=rest)
        # parameters the node does not know are ignored (e.g. a whole --params-file of a run)
        if not own['bag']:
            raise NodeError("parameter 'bag' (the bag directory to write) is required")
        #: the recording of foreign topics (extra_topics), or None: the contract's topics
        self.extra = None
        if any(own['extra_topics']):
            self.extra = ExtraRecording(self.node, own['extra_topics'], own['bag'],
                                        own['engine'], own['drain_s'], NodeError,
                                        own['extra_ready_file'])
            return
        topics = [t for t in own['topics'] if t] or ['all']
        if topics == ['all']:
            topics = list(RECORDED_TOPICS)
        for t in topics:
            if t not in T.TYPES or t in (T.STATUS, T.RECORDER_ACK):
                raise NodeError(f'parameter topics: {t!r} is not a recordable topic of the '
                                f'contract ({", ".join(RECORDED_TOPICS)})')
        # canonical order of one step, whatever order the parameter lists them in
        rank = {t: i for i, t in enumerate(RECORDED_TOPICS)}
        self.topics = sorted(dict.fromkeys(topics), key=lambda t: rank.get(t, len(rank)))

        prov, div_from_params = self._provenance(own)
        self.provenance = prov
        if STATIC_DETUNING_KEY not in prov:
            # an ideal front end (or a run without provenance): the cavity node publishes no
            # truth topics, the contract topics are the truth
            self.topics = [t for t in self.topics if t not in TRUTH_TOPICS]
        ts_s = own['ts_s'] or _float(prov.get('ts_s'))
        if not ts_s:
            raise NodeError('no sample period: give params_file, provenance_file (with ts_s) '
                            'or ts_s')
        try:
            self.ts_ns = ts_ns_of(ts_s)
        except LockstepError as e:
            raise NodeError(str(e)) from None
        div = own['tuner_rate_divider'] or div_from_params or 1
        clock_every = own['clock_every']
        if T.CLOCK in self.topics and clock_every == 0:
            self.topics.remove(T.CLOCK)
        self.rate_divider, self.clock_every = div, clock_every
        periods = [div if t == T.PIEZO else clock_every if t == T.CLOCK else 1
                   for t in self.topics]
        self.asm = StepAssembler(self.topics, periods, self.ts_ns)

        try:
            self.writer = BagWriter(own['bag'], metadata={'scenario': prov.get('scenario', ''),
                                                         'engine': own['engine']})
        except BagError as e:
            raise NodeError(str(e)) from None
        qos = qos_profile_yaml(depth=T.QOS_DEPTH)
        # every topic of the in-process bag, in its order (the channels are those of BagSink)
        self.cids = [self.writer.add_topic(t, T.TYPES[t], qos) for t in self.topics]
        # /cavity/status as a BagSink records it: 'running' first, 'finished ...' at the end
        add_status_topic(self.writer)
        self.writer.write_metadata('run_provenance', prov)
        self.writer.write(T.STATUS, encode_string(T.STATUS_RUNNING), 0)

        n = self.node
        q = Q.sample_qos()
        self.subs = [n.create_subscription(Q.message_class(t), t, lambda m: None, q, raw=True)
                     for t in self.topics]
        self.status_sub = n.create_subscription(String, T.STATUS, lambda m: None,
                                                Q.status_qos())
        self.ack_pub = n.create_publisher(Q.message_class(T.RECORDER_ACK), T.RECORDER_ACK,
                                          Q.ack_qos())
        self.ack_encode = Vector3StampedCodec(T.FRAME_IDS[T.RECORDER_ACK]).encode
        self.stop_signal = ''
        self.log.info(f'recording {", ".join(self.topics)} into {own["bag"]} '
                      f'(tuner every {div}, /clock every {clock_every} steps)')

    # ------------------------------------------------------------------------------------

    def _provenance(self, own) -> tuple[dict[str, str], int]:
        """(run_provenance record, tuner rate divider from params_file or 0)."""
        prov: dict[str, str] = {}
        div = 0
        if own['params_file']:
            try:
                sc = load_scenario(own['params_file'])
            except ConfigError as e:
                raise self.NodeError(f'params_file: {e}') from None
            prov = provenance(sc, own['engine'])
            div = sc.tuner.rate_divider
        if own['provenance_file']:
            try:
                doc = json.loads(Path(own['provenance_file']).read_text())
            except (OSError, ValueError) as e:
                raise self.NodeError(f'provenance_file {own["provenance_file"]}: {e}') from None
            if not isinstance(doc, dict):
                raise self.NodeError(f'provenance_file {own["provenance_file"]}: not a JSON object')
            prov = {str(k): v if isinstance(v, str) else json.dumps(v) for k, v in doc.items()}
        if not prov:
            prov = {'package': 'virtual_cavity', 'version': __version__,
                    'engine': own['engine']}
        return prov, div

    def _on_signal(self, signum, frame) -> None:
        self.stop_signal = signal.Signals(signum).name

    def _ack(self, n: int) -> None:
        t = max(0, (n - 1) * self.ts_ns)
        sec, nsec = divmod(t, 1_000_000_000)
        self.ack_pub.publish(self.ack_encode(sec, nsec, float(n), float(sum(self.asm.counts)),
                                             0.0))

    def _ready(self) -> bool:
        return all(s.get_publisher_count() >= 1 for s in self.subs)

    def run(self) -> int:
        """Record until the run has finished (or a timeout, a signal); returns the exit code
        (0, 2 when it failed, 130 when stopped by SIGINT/SIGTERM).  The loop is
        :class:`RecorderLoop`; the extra-topics mode is :mod:`virtual_cavity.ros.extra_recorder`."""
        if self.extra is not None:
            return self.extra.run()
        if self.own['nice']:
            _renice(self.own['nice'])
        if self.own['sched_idle']:
            _sched_idle()
        # SIGINT/SIGTERM only set a flag: the bag is never left half-written by an exception
        uninstall_signal_handlers()
        signal.signal(signal.SIGINT, self._on_signal)
        signal.signal(signal.SIGTERM, self._on_signal)
        return RecorderLoop(self).run()

    def _timed_out(self, quiet_s: float, started: bool) -> str:
        """Why the recorder gives up after ``quiet_s`` [s] without a message (idle_timeout_s
        once messages came, start_timeout_s before the first; 0 = never), or ''."""
        own = self.own
        if started:
            limit = own['idle_timeout_s']
            why = f'no message for {limit:g} s (idle_timeout_s): the time master is gone'
        else:
            limit = own['start_timeout_s']
            why = f'no message within {limit:g} s (start_timeout_s)'
        return f'recorder_node: {why}' if limit and quiet_s > limit else ''

    def _stopped_status(self) -> tuple[str, str]:
        f = self.own['abort_reason_file']
        if f:
            try:
                text = Path(f).read_text(errors='replace').strip()
            except OSError:
                text = ''
            if text:
                return 'failed', text
        last = self.asm.last_probe_ns
        at = f' at t = {last / 1e9:.6g} s' if last is not None else ' before the first sample'
        return 'interrupted', f'{self.stop_signal} to recorder_node{at} (Ctrl-C or SIGTERM)'

    def writer_close(self, status, reason, stopped, counts, steps, undecodable) -> None:
        w = self.writer
        if w.closed:
            return
        T = self.T
        w.write(T.STATUS, encode_string(T.finished_text(status, reason)),
                max(steps - 1, 0) * self.ts_ns)
        counts = dict(counts)
        counts[T.STATUS] = 2
        rec = {'status': status, 'reason': reason,
               'stopped_at_s': '' if stopped is None else repr(stopped),
               'message_counts': json.dumps(counts),
               'steps_recorded': str(steps),
               'repeated_messages_dropped': str(sum(self.asm.repeated)),
               'out_of_order_messages': str(sum(self.asm.out_of_order)),
               'undecodable_messages': str(undecodable),
               'recorder': NODE_NAME}
        w.write_metadata('run_status', rec)
        w.close()


class RecorderLoop:
    """The loop of a :class:`RecorderNode`: take the samples, write the complete steps,
    acknowledge them, finish when the run has; the bag is finalised in every case.

    Messages are taken in batches (:meth:`drain`): one pass over the queues every ``batch_s``
    while they arrive (waking up per message would cost more than the message), a blocking wait
    when nothing came (:meth:`idle`).  The run's end comes on ``/cavity/status`` ('finished
    ...'), then ``drain_s`` without messages closes the bag; ``start_timeout_s`` without a first
    message or ``idle_timeout_s`` without any fails it; SIGINT/SIGTERM stop it
    (:meth:`stopped`).

    Parameters
    ----------
    rec : RecorderNode
        The node: its subscriptions, step assembler, bag writer and parameters.
    """

    def __init__(self, rec):
        self.rec = rec
        T, asm = rec.T, rec.asm
        self.waiter = Waiter(rec.node, rec.subs + [rec.status_sub])
        self.takes = [h.take_message for h in self.waiter.handles]
        self.types = self.waiter.types
        self.ns = len(rec.subs)
        self.probe_j = rec.topics.index(T.PROBE) if T.PROBE in rec.topics else -1
        self.acked = -1
        self.written = 0
        self.ready = False
        self.seen_run = False         # a sample or a 'waiting'/'running' status was seen
        self.finishing = False
        self.status, self.reason = '', ''
        self.undecodable = 0
        self.t_start = self.t_last = time.monotonic()
        self.n_in = 0
        self.exit_code = 0
        self.cpu0 = time.process_time()
        step_now = lambda: asm.complete_steps  # noqa: E731
        self.wait = rec.services.waiting(self.waiter.wait, step_now)
        self.sleep = rec.services.serving(time.sleep, step_now)

    def run(self) -> int:
        """Record, then finalise the bag; returns the exit code."""
        rec = self.rec
        try:
            self.record()
            if rec.stop_signal:
                self.stopped()
        except BaseException as e:  # noqa: BLE001 - the bag is finalised in every case
            self.status, self.reason = 'failed', f'recorder_node: {type(e).__name__}: {e}'
            self.exit_code = 2
            rec.log.error(self.reason)
        finally:
            self.close()
        asm = rec.asm
        rec.log.info(f'bag {rec.own["bag"]} closed: status {self.status or "failed"}'
                     + (f' ({self.reason})' if self.reason else '')
                     + f'; {self.written} messages, {asm.complete_steps} complete steps, '
                     f'{sum(asm.repeated)} repeated dropped; '
                     f'cpu {time.process_time() - self.cpu0:.2f} s in run()'
                     + _thread_cpu())
        if self.exit_code == 2:
            print(f'error: {self.reason}', file=sys.stderr, flush=True)
        return self.exit_code

    def record(self) -> None:
        """Batches while messages come, :meth:`idle` when none did; until a stop signal, the
        end of the run or a timeout."""
        rec = self.rec
        while not rec.stop_signal:
            got = self.drain()
            if got:
                self.took(got)
                continue
            if self.idle():
                break

    def drain(self) -> int:
        """Take every queued message of every subscription; returns the samples taken."""
        asm, T = self.rec.asm, self.rec.T
        takes, types, offer, unpack, probe_j = (self.takes, self.types, asm.offer,
                                                STAMP_STRUCT.unpack_from, self.probe_j)
        got = 0
        for i in range(self.ns):
            tm, typ = takes[i], types[i]
            while True:
                r = tm(typ, True)
                if r is None:
                    break
                data = r[0]
                try:
                    sec, nsec = unpack(data, STAMP_OFFSET)
                except struct.error:
                    self.undecodable += 1
                    continue
                got += 1
                t = sec * 1_000_000_000 + nsec
                if offer(i, t, data) and i == probe_j:
                    asm.last_probe_ns = t
        ns = self.ns
        while True:                       # /cavity/status
            r = takes[ns](types[ns], False)
            if r is None:
                break
            text = r[0].data
            if text in (T.STATUS_WAITING, T.STATUS_RUNNING):
                self.seen_run = True
            st, why = T.parse_finished(text)
            if st and (self.seen_run or got):
                self.finishing, self.status, self.reason = True, st, why
        return got

    def write_ready(self, everything: bool = False) -> None:
        """Write the steps that are complete (``everything``: and the incomplete rest)."""
        idx, payloads, times = self.rec.asm.pop_ready(everything)
        if idx:
            cids = self.rec.cids
            self.rec.writer.write_many([cids[j] for j in idx], payloads, times)
            self.written += len(idx)

    def took(self, got: int) -> None:
        """After a batch of ``got`` samples: write and acknowledge every ``ack_every`` complete
        steps, then let the next batch queue for ``batch_s``."""
        rec = self.rec
        self.n_in += got
        self.seen_run = True
        self.t_last = time.monotonic()
        c = rec.asm.update()
        if c - self.acked >= rec.own['ack_every']:
            self.write_ready()
            rec._ack(c)
            self.acked = c
        if rec.own['batch_s']:
            self.sleep(rec.own['batch_s'])

    def idle(self) -> bool:
        """Nothing queued: write what is complete, acknowledge, watch the end of the run and the
        timeouts, then wait for messages; returns True when the recording ends."""
        rec, own = self.rec, self.rec.own
        c = rec.asm.update()
        self.write_ready()
        if not self.ready:
            self.ready = rec._ready()
            if self.ready:
                rec.log.info('subscribed to every topic and matched with its publisher')
        if self.ready and c != self.acked:
            rec._ack(c)
            self.acked = c
        now = time.monotonic()
        if self.finishing and now - self.t_last >= own['drain_s']:
            return True
        late = rec._timed_out(now - (self.t_last if self.n_in else self.t_start), self.n_in > 0)
        if late:
            self.status, self.reason, self.exit_code = 'failed', late, 2
            return True
        self.wait(min(own['drain_s'], 0.05) if self.finishing else 0.1)
        return False

    def stopped(self) -> None:
        """Stopped by SIGINT/SIGTERM: why, and what is already queued or in flight (published
        before the stop) taken for 0.3 s at most."""
        self.exit_code = 130
        self.status, self.reason = self.rec._stopped_status()
        t_end = time.monotonic() + 0.3
        while time.monotonic() < t_end and self.wait(0.05):
            self.drain()
        self.drain()

    def close(self) -> None:
        """Everything taken written, the bag closed with the run's status and counts, the last
        acknowledgement (after a clean run), the waiter and the services closed."""
        rec, asm = self.rec, self.rec.asm
        try:
            c = asm.update()
            self.write_ready()
            self.write_ready(everything=True)
            stopped = None
            if self.status == 'unstable' and asm.last_probe_ns is not None:
                stopped = asm.last_probe_ns / 1e9
            counts = {t: asm.counts[j] for j, t in enumerate(rec.topics)}
            rec.writer_close(self.status or 'failed', self.reason, stopped, counts, c,
                             self.undecodable)
            if self.ready and self.exit_code == 0:
                try:
                    rec._ack(c)
                except Exception:  # noqa: BLE001 - context gone
                    pass
        finally:
            self.waiter.close()
            rec.services.close()


# ------------------------------------------------------------------------------------------
# a recorder started by hand (docs/distributed.md, "Fast DDS profile")

#: Fast DDS profile for the processes of a run recorded by this node: reliable writers send a heartbeat
#: every 20 ms (Fast DDS default: 3 s).  A sample lost on the way to the recorder (a full
#: shared-memory port queue or socket buffer while its receive thread waits for a CPU, seen on
#: a loaded 2-core machine) is then repaired within tens of ms instead of 1-3 s, a stall that
#: would hold the lockstep at the recorder window.  Only the writers' timing changes.
FASTDDS_PROFILE = """<?xml version="1.0" encoding="UTF-8" ?>
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <data_writer profile_name="virtual_cavity_recorded_run" is_default_profile="true">
    <times>
      <heartbeatPeriod>
        <sec>0</sec>
        <nanosec>20000000</nanosec>
      </heartbeatPeriod>
    </times>
  </data_writer>
</profiles>
"""
def _renice(inc: int) -> None:
    """Add ``inc`` to the niceness of every thread of this process (Linux: per thread)."""
    for f in glob.glob('/proc/self/task/*'):
        try:
            tid = int(f.rsplit('/', 1)[1])
            os.setpriority(os.PRIO_PROCESS, tid,
                           min(19, os.getpriority(os.PRIO_PROCESS, tid) + int(inc)))
        except (OSError, ValueError):
            pass


def _sched_idle() -> None:
    """Put every thread of this process under SCHED_IDLE (Linux: per thread; threads made
    later inherit it).  Lowering the policy needs no privilege; elsewhere it is a no-op."""
    if not hasattr(os, 'SCHED_IDLE'):
        return
    for f in glob.glob('/proc/self/task/*'):
        try:
            os.sched_setscheduler(int(f.rsplit('/', 1)[1]), os.SCHED_IDLE, os.sched_param(0))
        except (OSError, ValueError):
            pass


def _thread_cpu() -> str:
    """' (main thread X s, DDS threads Y s)': CPU of this process by thread (Linux)."""
    try:
        tick = os.sysconf('SC_CLK_TCK')
        main, other = 0.0, 0.0
        for f in glob.glob('/proc/self/task/*/stat'):
            with open(f) as fh:
                head, tail = fh.read().rsplit(')', 1)
            fields = tail.split()
            cpu = (int(fields[11]) + int(fields[12])) / tick
            if f.split('/')[-2] == str(os.getpid()):
                main += cpu
            else:
                other += cpu
        return f' (since start: main thread {main:.2f} s, other threads {other:.2f} s)'
    except (OSError, ValueError, IndexError):
        return ''


def _float(v) -> float:
    try:
        return float(v)
    except (TypeError, ValueError):
        return 0.0


def _body(argv):
    """recorder_node: records the virtual cavity's topics into a rosbag2 (MCAP) bag (ROS 2 node).

usage: recorder_node --ros-args -p bag:=DIR [-p params_file:=FILE] [-p name:=value ...]

  raw subscriptions to /cavity/probe, /cavity/detuning, /cavity/forward, /cavity/reflected,
  /cavity/detuning_parts, /llrf/drive, /tuner/piezo, /clock; log time = header stamp
  (simulated time); acknowledges complete steps on /recorder/ack; finalises the bag on
  'finished' (/cavity/status), SIGINT/SIGTERM or idle_timeout_s.
  parameters: bag, topics, tuner_rate_divider, clock_every, params_file, provenance_file, ts_s,
  engine, abort_reason_file, ack_every, batch_s, idle_timeout_s, start_timeout_s, drain_s
  (see the module docstring of virtual_cavity.ros.recorder_node).
"""
    return RecorderNode().run()


def main(args=None) -> int:
    return run_main(_body, args)


if __name__ == '__main__':
    sys.exit(main())
