"""Suite-wide set-up.

The compiled kernels are compiled (or loaded from their disk cache) before the tests are
collected, so that three nodes started together do not each compile, and no test pays for a
first compile inside its timeouts.  Three compiles take a cold cache's minutes (measured on the
shared 2-core machine at load 4-6: about 65 s of CPU for the block loop ``run_block``, 70 s for
the real-time loop's one-argument block, ``virtual_cavity.sim.rtblock``, compiled when it is
imported (with the cryomodule's calls, ``rtmodule`` and the vector sum's ``rtvsum``, about 30 s
more), 20 s for the per-step functions of the nodes; the bag's kernels, about 10 s, are
compiled here too, not by the first cavity node that records).  Under pytest-xdist (``make
test``: ``-n 2``) one worker compiles the block loop and the bag's while the other compiles the
other two, at
the same time, each task under its own lock file, then load the other's from the cache, so
that no two workers compile one of them at once (numba's cache index of a function is rewritten
whole by each process that saves to it: two processes saving two signatures of one function at
once may lose one).  The small kernels both need (the plant's discretisation) have one
signature each; numba writes every cache file whole (a temporary file, renamed), so two saves of
the same signature leave one valid entry.

With xdist (``--dist loadfile``) the tests of a module run on one worker, one after the other
(its module fixtures run once); two modules run at the same time, two ROS 2 ones too: each
module's tests use ROS_DOMAIN_IDs of their own (listed in its docstring), no two modules the
same.  The longest modules are handed out first (``_LONGEST_FIRST``).
"""
import fcntl
import tempfile
from pathlib import Path


def _compile_block_loop():
    from virtual_cavity.sim.engine import compile_block_loop

    compile_block_loop()


def _compile_rt_block():
    """The real-time loop's compiled calls (cfuncs, compiled on import), its publishing
    thread's kernels and the replay's schedule kernel: the first real-time test compiled the
    last two otherwise (8 s of a test warm, 37 s from this warm-up's cache alone)."""
    import numpy as np

    from virtual_cavity.ros import rt_publish  # (its C sender, a cfunc, too)
    import virtual_cavity.ros.rt_take  # noqa: F401  (the answers' take, a cfunc)
    import virtual_cavity.sim.rtblock  # noqa: F401  (its cfunc compiles on import)
    import virtual_cavity.sim.rtmodule  # noqa: F401  (the cryomodule's, too)
    import virtual_cavity.sim.rtvsum  # noqa: F401  (the vector-sum module's, too)
    from virtual_cavity.sim.config import load_scenario
    from virtual_cavity.sim.realtime import replay_schedule

    rt_publish.load_kernels()
    replay_schedule(load_scenario('realtime'), 20, np.array([0, 10], np.int64),
                    np.array([0.0, 1.0]))


def _compile_step_functions():
    from virtual_cavity.sim.engine import compile_step_functions

    compile_step_functions()


def _compile_bag_kernels():
    """The bag writer's and reader's kernels (virtual_cavity.storage.chunkcore, chunkread): a
    cavity node that records compiles them otherwise, inside a test's timeouts (a first run
    from a cold cache: about 10 s of a test that kills a node and waits 12 s for the end)."""
    from virtual_cavity.sim.config import Scenario
    from virtual_cavity.sim.recording import series_from_bag, write_series_bag
    from virtual_cavity.sim.series import Series

    sc = Scenario()
    with tempfile.TemporaryDirectory(prefix='vcav-warmup-bag-') as d:
        write_series_bag(Path(d) / 'bag', sc, Series.empty(20, sc.plant.ts_s))
        series_from_bag(Path(d) / 'bag')


def _compile_cryomodule_kernels():
    """The cryomodule's in-process blocks (virtual_cavity.sim.cmblock, both topologies): the
    first cryomodule test compiles them otherwise, and the two workers' at once when both start
    with a cryomodule module (beside two busy loops, 66 and 73 s of a test each)."""
    from virtual_cavity.sim import cryomodule as CM
    from virtual_cavity.sim.cryomodule_engine import run_cryomodule

    for topology in ('per_cavity', 'vector_sum'):
        cms = CM.load_cryomodule('cryomodule', {'cryomodule.n_cavities': 2,
                                                'cryomodule.topology': topology})
        run_cryomodule(cms, 0.001)


#: the warm-up tasks (virtual_cavity.sim.engine.compile_kernels, the real-time block and the
#: bag's kernels) in the order of one process and of xdist worker 0 (gw0)
_TASKS = {'block_loop': _compile_block_loop, 'bag': _compile_bag_kernels,
          'cryomodule': _compile_cryomodule_kernels, 'rt_block': _compile_rt_block,
          'step_functions': _compile_step_functions}
#: the order of worker 1 (gw1): the real-time block, then the per-step functions while worker 0
#: compiles the block loop, the bag's kernels and the cryomodule's (about as long as both);
#: then, from the cache, the others
_ORDER_GW1 = ('rt_block', 'step_functions', 'bag', 'block_loop', 'cryomodule')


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


#: the modules that took longest (their tests' durations summed, a suite run on an idle machine
#: with a warm cache, 2026-12-24: 13-70 s each; the cryomodule's in-process modules compile its
#: kernels on a cold cache, 25-40 s), longest first: under xdist the modules are handed out in
#: this order, then the others in the order collected, so that no long module is left for the
#: end of the run
_LONGEST_FIRST = ('test_faults.py', 'test_ros_distributed.py', 'test_epics_cryomodule.py',
                  'test_ros_cryomodule_controllers.py', 'test_ros_cryomodule.py',
                  'test_cryomodule_lockstep.py', 'test_cryomodule.py', 'test_epics.py',
                  'test_progress.py', 'test_ros_recording.py', 'test_ros_realtime.py',
                  'test_realtime.py', 'test_ros_cryomodule_vector_sum.py',
                  'test_ros_cryomodule_replay.py', 'test_ros_parameters.py', 'test_paper.py',
                  'test_ros_cryomodule_vector_sum_bags.py', 'test_ros_cli.py', 'test_stepcore.py')


def pytest_configure(config):
    if _is_xdist_controller(config):
        config.option.loadscopereorder = False   # the order of pytest_collection_modifyitems


def pytest_collection_modifyitems(session, config, items):
    if not hasattr(config, 'workerinput'):
        return
    rank = {name: i for i, name in enumerate(_LONGEST_FIRST)}
    order = {id(item): i for i, item in enumerate(items)}
    items.sort(key=lambda item: (rank.get(item.path.name, len(rank)), order[id(item)]))
