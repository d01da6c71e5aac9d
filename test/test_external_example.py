"""The external controller example's set-point ramp is the scenarios' raised cosine
(llrf_controller.setpoint), computed independently in the example (it imports nothing from the
package)."""
import importlib.util
from pathlib import Path

import numpy as np
import pytest

from llrf_controller.setpoint import Setpoint

EXAMPLE = Path(__file__).resolve().parents[1] / 'examples' / 'external_llrf_controller.py'


@pytest.fixture(scope='module')
def example():
    pytest.importorskip('rclpy')
    spec = importlib.util.spec_from_file_location('external_llrf_controller', EXAMPLE)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.parametrize('ramp_s', [0.1, 0.02, 0.0])
def test_ramp_is_the_scenarios(example, ramp_s):
    sp = Setpoint(9.0e6, 0.0, ramp_s, 'cosine')
    for t in np.linspace(0.0, 0.15, 301):
        assert example.ramp_fraction(t, ramp_s) * 9.0e6 == pytest.approx(sp(t)[0], rel=1e-12,
                                                                           abs=1e-6), t


def test_default_ramp_is_scenario_5s():
    from virtual_cavity.sim.config import load_scenario
    text = EXAMPLE.read_text()
    assert "declare_parameter('setpoint_ramp_s', 0.1)" in text
    sc = load_scenario(5)
    assert sc.llrf.setpoint_ramp_s == 0.1 and sc.llrf.setpoint_ramp_shape == 'cosine'
