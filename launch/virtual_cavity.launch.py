"""ROS 2 launch file of virtual_cavity: one scenario run, the three nodes in lockstep.

    ros2 launch virtual_cavity virtual_cavity.launch.py scenario:=5 duration_s:=0.5 out:=out/launch
    ros2 launch virtual_cavity virtual_cavity.launch.py external:=llrf   # your own RF controller

It starts ``llrf_node``, ``tuner_node`` and ``cavity_node`` (the time master, which records the
bag) with the scenario's resolved parameters, exactly as ``vcav run SCENARIO --engine
distributed`` does: the plan comes from ``virtual_cavity.orchestration.orchestrate.plan_launch``
(no second copy of how parameters are resolved).  The run is written to ``<out>``: the bag in
``<out>/bag``, ``metrics.json``, ``series.npz``, ``params.yaml`` and the figures, as ``vcav
run`` writes them (without the tuner-open-loop companion run).  ``ros2 launch`` exits 0 when the
run has ended (completed, quench, or one of the unstable statuses: unstable, saturated,
limit_cycle, degraded, as metrics.json says) and 1 when it failed.

Arguments: ``scenario`` (1-5, a name or a YAML path; default 5), ``duration_s`` (simulated
seconds; default: the scenario's), ``out`` (default ``out/launch``), ``external`` (comma-separated
roles left to your own nodes: ``llrf``, ``tuner``; default none), ``reply_timeout_s`` (default
10), ``figures`` (true/false, default true).  The nodes run on the environment's ROS_DOMAIN_ID.

Without an ament index entry of virtual_cavity (an editable ``pip install -e .``), the nodes are
started as ``python -m <module>`` with this interpreter instead of ``lib/virtual_cavity/<node>``.
"""
from __future__ import annotations

import sys
import time
from pathlib import Path

ARGUMENTS = {
    'scenario': ('5', 'scenario number 1-5, name or path of a scenario YAML file'),
    'duration_s': ('', "simulated duration [s] (empty: the scenario's run.duration_s)"),
    'out': ('out/launch', 'output directory of the run (the bag in <out>/bag)'),
    'external': ('', 'comma-separated roles left to your own nodes: llrf, tuner'),
    'reply_timeout_s': ('10.0', 'wall-clock wait for the answers of one step [s]'),
    'figures': ('true', 'write the figures of the run (true/false)'),
}


def resolve(values: dict[str, str]):
    """Launch arguments (strings) -> ``(scenario, plan, nodes)``.

    ``scenario`` is the loaded scenario with the run's duration, ``plan`` and ``nodes`` are
    :func:`virtual_cavity.orchestration.orchestrate.plan_launch`'s.  Raises ConfigError (bad
    scenario) or ValueError (bad argument) with a message naming the argument.
    """
    # local: the launch file is read by ros2 launch before it runs (no package import at parse)
    from virtual_cavity.orchestration.orchestrate import plan_launch
    from virtual_cavity.sim.config import load_scenario, write_ros_params_file

    sc = load_scenario(values.get('scenario') or ARGUMENTS['scenario'][0])
    text = values.get('duration_s', '').strip()
    try:
        duration = float(text) if text else None
        reply = float(values.get('reply_timeout_s') or ARGUMENTS['reply_timeout_s'][0])
    except ValueError as e:
        raise ValueError(f'duration_s / reply_timeout_s: not a number ({e})') from None
    if duration is not None and not duration > 0:
        raise ValueError(f'duration_s:={text}: must be > 0 (seconds)')
    external = tuple(r.strip() for r in values.get('external', '').split(',') if r.strip())
    out = Path(values.get('out') or ARGUMENTS['out'][0])
    plan, nodes = plan_launch(sc, duration, out, external, reply_timeout_s=reply)
    write_ros_params_file(plan.sc, out / 'params.yaml')
    return plan.sc, plan, nodes


def _executable(node):
    """(executable, arguments) of a node: the package's console script when virtual_cavity is
    in the ament index, else ``python -m <module>``."""
    # local: ament_index_python is a ROS 2 package (the launch file runs only under ros2 launch)
    from ament_index_python.packages import PackageNotFoundError, get_package_prefix
    try:
        prefix = Path(get_package_prefix('virtual_cavity'))
    except (PackageNotFoundError, OSError):   # OSError: no AMENT_PREFIX_PATH at all
        prefix = None
    if prefix is not None and (prefix / 'lib' / 'virtual_cavity' / node.executable).exists():
        return 'virtual_cavity', node.executable, []
    return None, sys.executable, ['-m', node.module]


def _nodes(context):
    """OpaqueFunction: the node actions of the run and the handler of its end."""
    # local: launch and launch_ros exist only where ros2 launch runs this file
    from launch.actions import EmitEvent, RegisterEventHandler
    from launch.event_handlers import OnProcessExit
    from launch.events import Shutdown
    from launch_ros.actions import Node

    values = {k: context.launch_configurations.get(k, d) for k, (d, _) in ARGUMENTS.items()}
    sc, plan, nodes = resolve(values)
    figures = values['figures'].strip().lower() not in ('false', '0', 'no')
    t0 = time.perf_counter()
    actions = []
    for n in nodes:
        package, executable, args = _executable(n)
        actions.append(Node(package=package, executable=executable, arguments=args,
                            name=n.name, namespace='/', output='screen',
                            parameters=[str(plan.params_file), n.params]))

    def finish(event, ctx):
        # local: the outputs are vcav run's (analysis loads only at the end)
        from virtual_cavity.cli.exits import EXIT_OK, EXIT_UNSTABLE
        from virtual_cavity.cli.outputs import finish as write_outputs
        from virtual_cavity.orchestration.orchestrate import DistributedRunError, launch_result
        code = event.returncode
        try:
            res = launch_result(plan, code, say=print)
        except DistributedRunError as e:
            if e.result is None:
                raise RuntimeError(f'the run failed: {e}') from None
            res = e.result
        status = write_outputs(sc, res, plan.base, time.perf_counter() - t0, None,
                               figures=figures and res.status != 'failed')
        if status not in (EXIT_OK, EXIT_UNSTABLE):      # ran to its end: exit 0 (metrics.json)
            raise RuntimeError(f'the run failed: {res.status}: {res.reason}')
        return [EmitEvent(event=Shutdown(reason=f'run {res.status}'))]

    actions.append(RegisterEventHandler(OnProcessExit(
        target_action=actions[-1], on_exit=finish)))
    return actions


def generate_launch_description():
    """The launch description: the arguments of ``ARGUMENTS`` and the run."""
    # local: launch exists only where ros2 launch runs this file
    from launch import LaunchDescription
    from launch.actions import DeclareLaunchArgument, OpaqueFunction

    return LaunchDescription(
        [DeclareLaunchArgument(k, default_value=d, description=text)
         for k, (d, text) in ARGUMENTS.items()] + [OpaqueFunction(function=_nodes)])
