"""The nodes' own runtime parameters (not a scenario's: how a node runs, not what it simulates),
each declared once with its default, unit, range and meaning (:func:`virtual_cavity.paramspec.param`).

The nodes take their defaults from here (:func:`virtual_cavity.paramspec.defaults`), check the
values they are given against the ranges (:func:`virtual_cavity.paramspec.outside`), and
describe them with these facts (``ros2 param describe``, through
:mod:`virtual_cavity.sim.param_info`); ``docs/parameters.md`` lists them.  None of them is live:
a node builds what it runs from them at start.  Conditions between values (a tuner lead within
the piezo delay, a batch that divides ``check_every``, a recorder window within the QoS depth)
are checked by the node that knows both.
"""
from __future__ import annotations

from dataclasses import dataclass

from virtual_cavity.paramspec import param

#: the longest wall-clock time a node is told to wait or stay [s] (about 11.6 days)
WAIT_MAX_S = 1e6
#: the largest step count of a period or a block
STEPS_MAX = 10 ** 9


def _wait(default: float, text: str, lo: float = 0.0):
    """A wall-clock time [s] in ``lo`` .. :data:`WAIT_MAX_S`."""
    return param(default, 's', lo, WAIT_MAX_S, text)


def _steps(default: int, text: str, lo: int = 0, unit: str = 'steps'):
    """A number of steps in ``lo`` .. :data:`STEPS_MAX`."""
    return param(default, unit, lo, STEPS_MAX, text)


def _text(default: str, text: str):
    return param(default, '-', text=text)


@dataclass
class ControllerNodeParams:
    """The runtime parameters of a controller node (llrf_node, tuner_node:
    ``virtual_cavity.ros.common_node.ControllerNode``).

    Attributes
    ----------
    idle_timeout_s : float
        Exit when no sample came for this long after the first one [s] (0 = never).
    start_timeout_s : float
        Exit when no first sample came within this [s] (0 = wait forever).
    latest_only : bool
        Answer only the newest of the samples queued when the node wakes up (the real-time
        mode: an old sample's answer would only be overtaken); the others are counted as
        skipped.
    parameter_schedule_file : str
        JSON ``[[k, {name: value}], ...]``: live parameters set from step k (a replay of a
        recording with sets).
    rt_priority : int
        SCHED_FIFO priority of every thread of the node (0 = not asked; the real-time mode:
        one below the cavity loop).
    """
    idle_timeout_s: float = _wait(10.0, 'exit when no sample came for this long (0 = never)')
    start_timeout_s: float = _wait(0.0, 'exit when no first sample within this (0 = wait '
                                   'forever)')
    latest_only: bool = _text(False, 'answer only the newest queued sample (the real-time mode)')
    parameter_schedule_file: str = _text('', 'JSON [[k, {name: value}], ...]: live parameters '
                                         'set from step k (a replay of a recording with sets)')
    rt_priority: int = param(0, '1', 0, 99, 'SCHED_FIFO priority of every thread of the node '
                             '(0 = not asked; the real-time mode: one below the cavity loop)')


@dataclass
class CavityNodeParams:
    """The runtime parameters of the cavity node (``virtual_cavity.ros.cavity_node``).

    Attributes
    ----------
    controllers : list of str
        Roles whose answers are awaited ('none' or [] = open loop: drive 0, piezo 0).
    tuner_rate_divider : int
        The tuner answers every Nth sample (= tuner_node's rate_divider; the orchestrator sets
        it).
    reply_timeout_s : float
        Wall-clock wait for the answers of one step [s], then stop with an error naming the
        node and topic (exit 2).
    discovery_timeout_s : float
        Wall-clock wait for the controllers' endpoints [s].
    discovery_settle_s : float
        Then watch this long for a second publisher on a reply topic [s] (two controllers of a
        role: the run is refused).
    resend_s : float
        Re-publish the current sample (same stamp) when no answer came for this long [s]
        (start-up races); 0 = never.
    clock_every : int
        Publish /clock every N steps (0 = never).
    real_time_factor : float
        0 = as fast as possible; r > 0 paces t_sim = r * t_wall.
    check_every : int
        Divergence check period [steps], as the in-process engine.
    out_dir : str
        Where to write series.npz and cavity_run.json at the end.
    linger_s : float
        Keep the node up after 'finished' so that it reaches everyone [s].
    recorder : bool
        A recorder_node takes part: wait for its /recorder/ack before step 0, after step 0,
        every recorder_window steps and before 'finished' (``virtual_cavity.ros.recorder_node``).
    recorder_window : int
        At most 2 x this many steps unacknowledged (below the QoS depth).
    tuner_lead_steps : int
        Steps the plant may run ahead of the tuner's answers: -1 = the piezo delay in whole
        samples, 0 = wait at every step.
    tuner_batch_steps : int
        Detuning and analysis samples in bursts of N steps (0 = min(4, lead // 2), at least 1;
        must divide check_every).
    bag : str
        Record the run into this rosbag2 (MCAP) directory (must not exist or be empty): every
        sample published, every answer applied, /clock, the provenance and the run status.
    bag_compression : str
        Chunk compression of the bag: '' (none), 'zstd', 'lz4'.
    bag_analysis_topics : bool
        False: leave /cavity/forward, /cavity/reflected and /cavity/detuning_parts out of the
        bag.
    bag_block_steps : int
        Hand the steps to the bag writer in blocks of N.
    bag_drive : bool
        Record ``/llrf/drive`` (the drive the plant used) though no LLRF answers this node: its
        drive is given by another lane of its process (a cryomodule's vector sum).
    provenance_file : str
        JSON object: the bag's run_provenance record (default: built from the scenario).
    abort_reason_file : str
        On SIGINT/SIGTERM: if this file exists, the bag's status is 'failed' with its text as
        the reason (the orchestrator writes why it stops a run), else 'interrupted'.
    real_time : bool
        The real-time mode (``virtual_cavity.ros.realtime_loop``): the plant and the RF
        controller here at wall-clock pace, only the tuner over ROS 2 (controllers: [tuner] or
        none).
    rt_block_steps : int
        Real-time mode: steps per block (10 = 100 us).
    monitor_every : int
        The live view: ``/cavity/monitor`` every N steps in both modes (the epics_node's
        input), and in the real-time mode the probe, forward, reflected and detuning parts
        too (0 = never).
    rt_priority : int
        Real-time mode: SCHED_FIFO priority of the loop (0 = do not ask); what was in force is
        reported.
    rt_sample_thread : bool
        Real-time mode: the tuner's samples handed by the block's compiled call to a thread of
        their own on the other CPU (SCHED_FIFO ``rt_priority``), which publishes them in order;
        false: the call publishes them itself (docs/realtime.md: measured, the thread does not
        pay on this machine).
    rt_mlock : bool
        Real-time mode: mlockall (reported).
    scenario_file : str
        Real-time mode: the run's parameter file, whose llrf_node section configures the RF
        controller run here (a node gets only its own and the shared section).
    """
    controllers: list[str] = param(lambda: ['llrf', 'tuner'], '-', text="roles whose answers "
                                   "are awaited: llrf, tuner ('none' = open loop)")
    tuner_rate_divider: int = _steps(1, 'the tuner answers every Nth sample', 1, 'RF samples')
    reply_timeout_s: float = _wait(10.0, 'wall-clock wait for the answers of one step', 1e-3)
    discovery_timeout_s: float = _wait(30.0, 'wall-clock wait for the controllers to be '
                                       'discovered', 1e-3)
    discovery_settle_s: float = _wait(0.5, 'watch this long for a second publisher on a reply '
                                      'topic')
    resend_s: float = _wait(0.5, 're-publish the current sample after this without an answer '
                            '(0 = never)')
    clock_every: int = _steps(100, 'publish /clock every N steps (0 = never)')
    real_time_factor: float = param(0.0, '1', 0.0, 1e6, 'pace simulated time to this x wall '
                                    'time (0 = flat out)')
    check_every: int = _steps(100, 'divergence check period', 1)
    out_dir: str = _text('', 'directory for series.npz and cavity_run.json')
    linger_s: float = _wait(0.3, "stay up after 'finished' so that it reaches everyone")
    recorder: bool = _text(False, 'a recorder_node takes part (acknowledgement handshake)')
    recorder_window: int = _steps(400, 'at most 2 x this many steps unacknowledged', 1)
    tuner_lead_steps: int = _steps(-1, 'steps the plant may run ahead of the tuner (-1 = the '
                                   'piezo delay)', -1)
    tuner_batch_steps: int = _steps(0, 'detuning samples in bursts of N steps (0 = auto)')
    bag: str = _text('', 'record the run into this bag directory')
    bag_compression: str = _text('', "chunk compression: '', 'zstd', 'lz4'")
    bag_analysis_topics: bool = _text(True, 'record forward, reflected and detuning parts too')
    bag_block_steps: int = _steps(2048, 'steps handed to the bag writer per block', 1)
    bag_drive: bool = _text(False, 'record /llrf/drive, the drive given by another lane '
                            '(a cryomodule\'s vector sum)')
    provenance_file: str = _text('', "JSON file of the bag's run_provenance record")
    abort_reason_file: str = _text('', 'reason of a stop by the orchestrator')
    real_time: bool = _text(False, 'the real-time mode (plant and RF loop at wall-clock pace)')
    rt_block_steps: int = _steps(10, 'real-time mode: steps per block', 1)
    monitor_every: int = _steps(100, 'live view (/cavity/monitor) period (0 = never)')
    rt_priority: int = param(10, '1', 0, 99, 'real-time mode: SCHED_FIFO priority (0 = not '
                             'asked)')
    rt_sample_thread: bool = _text(False, "real-time mode: the tuner's samples published by "
                                   'a thread of their own')
    rt_mlock: bool = _text(True, 'real-time mode: mlockall')
    scenario_file: str = _text('', "real-time mode: the run's parameter file")


@dataclass
class CryomoduleNodeParams:
    """The runtime parameters of the cryomodule node (``virtual_cavity.ros.cryomodule_node``),
    the one time master of a cryomodule's cavities; each cavity's own (a cavity node's, of
    :class:`CavityNodeParams`) are in its cavity file.

    Attributes
    ----------
    cryomodule_file : str
        The resolved cryomodule file (``params.yaml`` of the run): the cavities and the shared
        disturbance.
    cavity_files_dir : str
        The directory of the cavity files ``cav<i>.yaml`` (one per cavity: its scenario, its
        cavity node's and its controllers' sections in its namespace).
    """
    cryomodule_file: str = _text('', 'the resolved cryomodule file (the shared disturbance)')
    cavity_files_dir: str = _text('', 'the directory of the cavity files cav<i>.yaml')


@dataclass
class ControllersNodeParams:
    """The runtime parameters of the one node serving every controller of a cryomodule
    (``virtual_cavity.ros.cryomodule_controllers``); each controller's own (of
    :class:`ControllerNodeParams`) and its algorithm's are in its cavity's file.

    Attributes
    ----------
    cryomodule_file : str
        The resolved cryomodule file (``params.yaml`` of the run): the number of cavities and
        the topology.
    cavity_files_dir : str
        The directory of the cavity files ``cav<i>.yaml`` (and ``vector_sum.yaml``): each
        cavity's controllers and their sections in its namespace.
    external : list of str
        Controllers left to nodes of your own (``cav1.tuner``, ``cav2.llrf``,
        ``vector_sum.llrf``): not served here.
    """
    cryomodule_file: str = _text('', 'the resolved cryomodule file (the cavities, the topology)')
    cavity_files_dir: str = _text('', 'the directory of the cavity files cav<i>.yaml')
    external: list[str] = param(lambda: ['none'], '-', text="controllers not served here "
                                "(cav1.tuner, ...; 'none': every one is)")


@dataclass
class PlayerNodeParams:
    """The runtime parameters of the player node (``virtual_cavity.ros.player_node``).

    Attributes
    ----------
    bag : str
        The recording to play (bag directory or .mcap file); required.
    into : list of str
        Controller roles that answer (llrf, tuner); their recorded answers are not published.
    tuner_rate_divider : int
        The tuner (into: tuner) answers every Nth sample.
    reply_timeout_s : float
        Wall-clock wait for an answer, then stop (exit 2) [s].
    discovery_timeout_s : float
        Wall-clock wait for the answering nodes and the recorder [s].
    resend_s : float
        Re-publish the current input after this long without an answer [s] (0 = never).
    real_time_factor : float
        0 = as fast as possible; r > 0: t_sim = r x t_wall.
    recorder : bool
        Wait for a recorder_node's acknowledgements (as the cavity node does), so that it
        records every step.
    recorder_window : int
        As the cavity node's.
    linger_s : float
        Stay up after 'finished' so that it reaches everyone [s].
    out_dir : str
        Write player_run.json (summary) here.
    record_bag : str
        Record the replay into this rosbag2 (MCAP) directory (must not exist or be empty):
        every message it publishes and every answer it accepts, as they are, step by step in
        the order of one step, with the provenance and the run status.
    bag_block_steps : int
        Hand the steps to the bag writer in blocks of N.
    provenance_file : str
        JSON object: the new bag's run_provenance record (default: that of the played bag).
    abort_reason_file : str
        On SIGINT/SIGTERM: if this file exists, the bag's status is 'failed' with its text as
        the reason, else 'interrupted'.
    """
    bag: str = _text('', 'the recording to play')
    into: list[str] = param(lambda: [''], '-', text='controller roles that answer (llrf, tuner)')
    tuner_rate_divider: int = _steps(1, 'the tuner answers every Nth sample', 1, 'RF samples')
    reply_timeout_s: float = _wait(10.0, 'wall-clock wait for an answer', 1e-3)
    discovery_timeout_s: float = _wait(30.0, 'wall-clock wait for the answering nodes', 1e-3)
    resend_s: float = _wait(0.5, 're-publish the current input after this without an answer (0 '
                            '= never)')
    real_time_factor: float = param(0.0, '1', 0.0, 1e6, 'pace simulated time to this x wall '
                                    'time (0 = flat out)')
    recorder: bool = _text(False, "wait for a recorder_node's acknowledgements")
    recorder_window: int = _steps(400, 'at most 2 x this many steps unacknowledged', 1)
    linger_s: float = _wait(0.3, "stay up after 'finished' so that it reaches everyone")
    out_dir: str = _text('', 'directory for player_run.json')
    record_bag: str = _text('', 'record the replay into this bag directory')
    bag_block_steps: int = _steps(2048, 'steps handed to the bag writer per block', 1)
    provenance_file: str = _text('', "JSON file of the new bag's run_provenance record")
    abort_reason_file: str = _text('', 'reason of a stop by the orchestrator')


@dataclass
class RecorderNodeParams:
    """The runtime parameters of the recorder node (``virtual_cavity.ros.recorder_node``).

    Attributes
    ----------
    bag : str
        Bag directory to create (must not exist or be empty); required.
    topics : list of str
        Topics to record ('all': ``recording.RECORDED_TOPICS``).
    tuner_rate_divider : int
        /tuner/piezo every N steps (0: from params_file, else 1).
    clock_every : int
        /clock every N steps (0 = no /clock expected).
    params_file : str
        Resolved parameter file of the run (Ts, provenance).
    provenance_file : str
        JSON object: the run_provenance record (wins over the one built from params_file).
    ts_s : float
        Sample period when neither file gives it [s] (0 = from the files).
    engine : str
        Engine name in the bag's custom_data and provenance.
    abort_reason_file : str
        On SIGTERM: if this file exists, status 'failed' with its text as the reason.
    ack_every : int
        Acknowledge every N complete steps (and whenever idle).
    batch_s : float
        While messages arrive, take them every batch_s [s] (0 = as they come); nothing queued
        = idle: write and acknowledge.
    idle_timeout_s : float
        Finalise as 'failed' and exit when no message came for this long after the first one
        [s] (0 = never).
    start_timeout_s : float
        The same before the first one [s] (0 = wait forever).
    drain_s : float
        After 'finished': keep taking messages until idle this long [s].
    nice : int
        Raise the niceness of every thread of the recorder by this much (Linux; the recorder is
        not on the lockstep's critical path, the acknowledgement window lets it lag).
    sched_idle : bool
        Run every thread of the recorder under SCHED_IDLE (Linux): it takes only CPU time the
        lockstep leaves idle, and while it waits its turn the samples queue up, so a burst
        costs the publishers one wake-up instead of one per message.
    extra_topics : list of str
        Record these foreign topics instead (topics the time master does not see, e.g. a
        foreign controller's diagnostics; ``virtual_cavity.ros.extra_recorder``), until drain_s
        after 'finished' or SIGINT/SIGTERM.
    extra_ready_file : str
        With extra_topics: written once every one of them is subscribed and matched with a
        publisher.
    """
    bag: str = _text('', 'bag directory to create')
    topics: list[str] = param(lambda: ['all'], '-', text="topics to record ('all': the "
                              "contract's)")
    tuner_rate_divider: int = _steps(0, '/tuner/piezo every N steps (0 = from params_file)',
                                     unit='RF samples')
    clock_every: int = _steps(100, '/clock every N steps (0 = none expected)')
    params_file: str = _text('', 'resolved parameter file of the run (Ts, provenance)')
    provenance_file: str = _text('', "JSON file of the bag's run_provenance record")
    ts_s: float = param(0.0, 's', 1e-8, 1e-3, 'sample period when neither file gives it (0 = '
                        'from them)', off=0.0)
    engine: str = _text('distributed', "engine name in the bag's provenance")
    abort_reason_file: str = _text('', 'reason of a stop by the orchestrator')
    ack_every: int = _steps(200, 'acknowledge every N complete steps', 1)
    batch_s: float = _wait(0.01, 'while messages arrive, take them every batch_s')
    idle_timeout_s: float = _wait(10.0, "finalise as 'failed' after this without a message (0 = "
                                  "never)")
    start_timeout_s: float = _wait(0.0, 'the same before the first message (0 = wait forever)')
    drain_s: float = _wait(0.1, "after 'finished': take messages until idle this long")
    nice: int = param(0, '1', 0, 19, 'raise the niceness of every thread by this much')
    sched_idle: bool = _text(True, 'run every thread under SCHED_IDLE')
    extra_topics: list[str] = param(lambda: [''], '-', text='record these foreign topics instead')
    extra_ready_file: str = _text('', 'written once every extra topic is subscribed and matched')


@dataclass
class EpicsNodeParams:
    """The runtime parameters of the epics_node (``virtual_cavity.ros.epics_node``: the run
    served as EPICS PVs; docs/epics.md).

    Attributes
    ----------
    prefix : str
        Prepended verbatim to every PV name (``VCAV:`` gives ``VCAV:CAV:AMPL``).
    interfaces : str
        The addresses served, space separated (EPICS_CAS_INTF_ADDR_LIST and
        EPICS_PVAS_INTF_ADDR_LIST; 127.0.0.1 = this host only).
    ca_port : int
        Channel Access server port (TCP and UDP).
    pva_port : int
        PV Access server port (TCP).
    pva_udp_port : int
        PV Access search port (UDP).
    access_file : str
        EPICS access-security file ('' = the shipped one: writes from 127.0.0.1 only).
    scenario_file : str
        The run's parameter file (the controllers' sections give the writable PVs' starting
        values; '' = the defaults).
    real_time : bool
        The run is in the real-time mode: the RF loop's parameters are the cavity node's.
    monitor_every : int
        The time master's live-view period (sizes the waveforms of the last 0.1 s).
    update_period_s : float
        Wall-clock period of the read-backs' updates [s].
    linger_s : float
        Stay up this long after the run's 'finished' status (the final values stay readable).
    nice : int
        The node's nice value (os.nice): its wake-ups yield to the run's nodes on a busy
        machine (the lockstep waits for the CPU at every step; the PVs can wait).
    ready_file : str
        Written once the IOC is up ('' = none): ``vcav run --epics`` starts the run's nodes
        after it, so that the node's start-up (about 1.7 s of CPU) is not taken from the run
        and the PVs exist from the first step.
    """
    prefix: str = _text('VCAV:', 'prepended verbatim to every PV name')
    interfaces: str = _text('127.0.0.1', 'addresses served (space separated)')
    ca_port: int = param(5064, '-', 1, 65535, 'Channel Access server port')
    pva_port: int = param(5075, '-', 1, 65535, 'PV Access server port (TCP)')
    pva_udp_port: int = param(5076, '-', 1, 65535, 'PV Access search port (UDP)')
    access_file: str = _text('', "access-security file ('' = writes from 127.0.0.1 only)")
    scenario_file: str = _text('', "the run's parameter file (the writable PVs' start values)")
    real_time: bool = _text(False, "real-time run: the RF loop's parameters are the cavity "
                            "node's")
    monitor_every: int = _steps(100, "the time master's live-view period", 1)
    update_period_s: float = param(0.05, 's', 0.001, 10.0, 'period of the read-backs\' updates')
    linger_s: float = _wait(1.0, "stay up after the run's 'finished' status")
    nice: int = param(10, '1', 0, 19, "the node's nice value (yields to the run's nodes)")
    ready_file: str = _text('', "written once the IOC is up ('' = none)")
