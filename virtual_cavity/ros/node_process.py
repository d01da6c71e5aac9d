"""How a node process starts and ends: rclpy set up and torn down, errors as exit codes, and
the rclpy node created before the node's own imports.

This module imports rclpy and nothing heavy, so that a node's process can create its rclpy
node first (:func:`early_node`), be in the ROS 2 graph at once, and only then import what it
runs (the controller packages and their compiled kernels, scipy, the plant): the imports took
3.3-5 s of the 6.7 s a controller node needed to be listed at load 8 (docs/nodes.md).  The
node's parameter services start only once it has declared what it uses
(:func:`serve_parameters`), and it subscribes and publishes only once it can answer, so a
peer that waits for its endpoints or its parameter services (the time master, ``ros2 param``)
still finds it ready.
"""
from __future__ import annotations

import faulthandler
import sys
from collections.abc import Callable

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.parameter_service import ParameterService

from virtual_cavity.threads import single_thread_blas

#: exit code of a node that stops on an error (bad parameters, timeout, lost peer)
EXIT_ERROR = 2


class NodeError(RuntimeError):
    """A node cannot go on; the message says why (printed, exit code EXIT_ERROR)."""


#: nodes to destroy when the process ends (see run_main)
_OWNED_NODES: list = []
#: the DDS teardown of a process must end within this time, else the process exits (code 1)
CLEANUP_TIMEOUT_S = 5.0


def own_node(node: Node) -> Node:
    """Register ``node`` to be destroyed by :func:`run_main` at the end of the process."""
    _OWNED_NODES.append(node)
    return node


#: the end of every node's --help: ros2cli's number parsing (a YAML 1.1 float needs a dot)
PARAM_SET_HELP = (
    'ros2 param set: ros2cli reads the value as YAML, where 1e-6 is a string; write 1.0e-6\n'
    'for a double (the node takes a string that reads as a number for a double parameter,\n'
    'with a warning; rclpy itself would refuse it: "Wrong parameter type")')


def run_main(factory: Callable[[list | None], int], args=None) -> int:
    """Run a node's body with rclpy set up and torn down; map errors to exit codes.

    The teardown (destroying the nodes, shutting rclpy down) runs under a C-level watchdog
    (``faulthandler``, independent of the GIL): Fast DDS 2.14 can livelock in
    ``DomainParticipant::set_listener`` while destroying a participant at the moment a remote
    participant leaves (seen here as a node spinning at 100 % CPU after its run); the watchdog
    then prints the stack and ends the process with exit code 1 after CLEANUP_TIMEOUT_S.
    """
    argv = sys.argv if args is None else args
    if any(a in ('-h', '--help') for a in argv[1:]) and '--ros-args' not in argv[1:2]:
        print(factory.__doc__ or '')
        print(PARAM_SET_HELP)
        return 0
    single_thread_blas()  # the per-step algebra is tiny: one BLAS thread
    rclpy.init(args=argv)
    code = EXIT_ERROR
    try:
        code = factory(argv)
    except NodeError as e:
        print(f'error: {e}', file=sys.stderr, flush=True)
        code = EXIT_ERROR
    except (KeyboardInterrupt, ExternalShutdownException):
        code = 130
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        faulthandler.dump_traceback_later(CLEANUP_TIMEOUT_S, exit=True)
        try:
            while _OWNED_NODES:
                try:
                    _OWNED_NODES.pop().destroy_node()
                except Exception:  # noqa: BLE001 - context already shut down by a signal
                    pass
            try:
                rclpy.try_shutdown()
            except Exception:  # noqa: BLE001 - already shut down by a signal
                pass
        finally:
            faulthandler.cancel_dump_traceback_later()
    return code


def early_node(name: str) -> Node:
    """The rclpy node ``name`` of this process, created before the node's heavy imports.

    It is in the ROS 2 graph from now on (``ros2 node list`` lists it), with the parameters of
    the command line as overrides (declared), but without parameter services: call
    :func:`serve_parameters` once the node has declared every parameter it uses.  Destroyed by
    :func:`run_main` at the end of the process.
    """
    return own_node(Node(name, automatically_declare_parameters_from_overrides=True,
                         start_parameter_services=False))


def namespaced_node(name: str, ns: str, params_file) -> Node:
    """The rclpy node ``name`` in namespace ``ns`` with the parameters of ``params_file`` only
    (not the process's command line: one process holding the nodes of many namespaces, each
    with its own file), without parameter services (:func:`serve_parameters`); destroyed by
    :func:`run_main` at the end of the process."""
    return own_node(Node(name, namespace=ns,
                         cli_args=['--ros-args', '--params-file', str(params_file)],
                         use_global_arguments=False,
                         automatically_declare_parameters_from_overrides=True,
                         start_parameter_services=False))


def serve_parameters(node: Node) -> ParameterService:
    """Start the parameter services of a node made by :func:`early_node` (what rclpy's
    ``Node(start_parameter_services=True)`` creates); ``ros2 param`` finds the node from now on."""
    return ParameterService(node)


def after_imports() -> None:
    """What a node made by :func:`early_node` does once its heavy imports are done: one BLAS
    thread (the per-step algebra is tiny), set now that numpy and scipy have loaded their BLAS
    (:func:`virtual_cavity.threads.single_thread_blas` limits the libraries already loaded)."""
    single_thread_blas()
