"""Suite-wide set-up.

The compiled kernels are compiled (or loaded from their disk cache) before the tests are
collected, so that three nodes started together do not each compile, and no test pays for a
first compile inside its timeouts.  Three compiles take a cold cache's minutes (measured on the
shared 2-core machine at load 4-6: about 65 s of CPU for the block loop ``run_block``, 70 s for
the real-time loop's one-argument block, ``virtual_cavity.sim.rtblock``, compiled when it is
imported, 20 s for the per-step functions of the nodes).  Under pytest-xdist (``make test``:
``-n 2``) one worker compiles the block loop while the other compiles the other two, at
the same time, each task under its own lock file, then load the other's from the cache, so
that no two workers compile one of them at once (numba's cache index of a function is rewritten
whole by each process that saves to it: two processes saving two signatures of one function at
once may lose one).  The small kernels both need (the plant's discretisation) have one
signature each; numba writes every cache file whole (a temporary file, renamed), so two saves of
the same signature leave one valid entry.

With xdist, every test marked ``ros`` (it starts ROS 2 node processes) is put in one
``xdist_group`` (``--dist loadgroup``): the node tests run one after the other on one worker, as
in a serial run, while the other worker runs the rest; the tests of one other module stay on one
worker (its module fixtures run once).
"""
import fcntl
import os
import tempfile
from pathlib import Path

import pytest


def _compile_block_loop():
    from virtual_cavity.sim.engine import compile_block_loop

    compile_block_loop()


def _compile_rt_block():
    import virtual_cavity.sim.rtblock  # noqa: F401  (its cfunc compiles on import)


def _compile_step_functions():
    from virtual_cavity.sim.engine import compile_step_functions

    compile_step_functions()


#: the warm-up tasks (virtual_cavity.sim.engine.compile_kernels and the real-time block) in the
#: order of one process; xdist worker k starts with the k-th and takes them in turn from there
_TASKS = {'block_loop': _compile_block_loop, 'rt_block': _compile_rt_block,
          'step_functions': _compile_step_functions}
#: the order of worker 1 (gw1): the real-time block, then the per-step functions while worker 0
#: compiles the block loop (about as long as both); the block loop last, from the cache
_ORDER_GW1 = ('rt_block', 'step_functions', 'block_loop')


def _is_xdist_controller(config) -> bool:
    """True in the process of ``pytest -n N`` that only hands out the tests."""
    return (not hasattr(config, 'workerinput')
            and bool(getattr(config.option, 'numprocesses', None)))


def pytest_sessionstart(session):
    config = session.config
    if _is_xdist_controller(config):
        return
    worker = getattr(config, 'workerinput', None)
    if worker is None:                  # one process: each in turn
        for task in _TASKS.values():
            task()
        return
    # xdist: one lock file per task, in the run's temporary directory (the parent of each
    # worker's basetemp; elsewhere when pytest was given --basetemp)
    base = getattr(config.option, 'basetemp', None)
    locks = (Path(base).parent if base else Path(tempfile.gettempdir())) / (
        f'vcav-warmup-{worker["testrunuid"]}')
    locks.mkdir(parents=True, exist_ok=True)
    order = _ORDER_GW1 if worker['workerid'] == 'gw1' else tuple(_TASKS)
    for name in order:
        with open(locks / f'{name}.lock', 'w') as f:
            fcntl.flock(f, fcntl.LOCK_EX)       # the other worker may be compiling it
            try:
                _TASKS[name]()                  # compiles, or loads what the other compiled
            finally:
                fcntl.flock(f, fcntl.LOCK_UN)


def pytest_collection_modifyitems(session, config, items):
    if not config.pluginmanager.hasplugin('xdist'):
        return
    for item in items:
        if item.get_closest_marker('ros'):
            group = 'ros'
        else:
            group = os.path.relpath(str(item.path), str(config.rootpath))
        item.add_marker(pytest.mark.xdist_group(group))
