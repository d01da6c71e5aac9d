"""A node's process is in the ROS 2 graph before its heavy imports (issue 25, docs/nodes.md):
what ``python -m llrf_controller.node`` (``tuner_controller.node``,
``virtual_cavity.ros.cavity_node``) imports before it creates its rclpy node loads no numba, no
scipy and no kernel module, and the controller packages' names are loaded on first use as the
same objects their submodules define.

The import checks run in a fresh interpreter (this process has imported everything already).
"""
import importlib.util
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
#: what must not be imported before the rclpy node exists (the slow part of the start-up)
HEAVY = ('numba', 'scipy', 'llrf_controller.kernels', 'tuner_controller.kernels',
         'virtual_cavity.jit', 'virtual_cavity.model.plant', 'virtual_cavity.model.mechanics',
         'virtual_cavity.ros.common_node', 'virtual_cavity.ros.cavity_master')


def _loaded_after(imports: str) -> list[str]:
    """The modules of HEAVY that a fresh interpreter has loaded after ``imports``."""
    code = (f'import sys\n{imports}\n'
            f'print(" ".join(m for m in {HEAVY!r} if m in sys.modules))')
    out = subprocess.run([sys.executable, '-c', code], cwd=ROOT, capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    return out.stdout.split()


@pytest.mark.slow
def test_the_controller_packages_and_node_modules_import_nothing_heavy():
    assert _loaded_after('import llrf_controller, tuner_controller, llrf_controller.node, '
                         'tuner_controller.node, virtual_cavity.ros.cavity_node') == []
    # the control: building a controller does load the kernels (the check can fail)
    assert 'numba' in _loaded_after(
        'import llrf_controller\nfrom virtual_cavity.sim.config import load_scenario\n'
        'sc = load_scenario(5)\n'
        'llrf_controller.make_controller(sc.llrf, sc.plant.ts_s, 1e3, plant=sc.plant)')


@pytest.mark.slow
@pytest.mark.skipif(importlib.util.find_spec('rclpy') is None,
                    reason='rclpy is not installed (pip install .[ros])')
def test_what_creates_the_early_node_imports_nothing_heavy():
    assert _loaded_after('import virtual_cavity.ros.node_process') == []


def test_the_lazy_names_are_the_submodules_objects():
    import llrf_controller
    import tuner_controller
    from llrf_controller import adrc, pi, quench, setpoint
    from tuner_controller import aff, loop, smith

    assert llrf_controller.RfAdrc is adrc.RfAdrc and llrf_controller.IqPiController is pi.IqPiController
    assert llrf_controller.Setpoint is setpoint.Setpoint and llrf_controller.quench is quench
    assert tuner_controller.TunerSmithPi is smith.TunerSmithPi
    assert tuner_controller.OpenLoop is loop.OpenLoop
    assert tuner_controller.feedforward_path is aff.feedforward_path
    for pkg in (llrf_controller, tuner_controller):
        assert set(pkg.__all__) <= set(dir(pkg)), pkg.__name__
        assert all(getattr(pkg, name) is not None for name in pkg.__all__)
        with pytest.raises(AttributeError, match='no attribute'):
            pkg.NoSuchName  # noqa: B018
