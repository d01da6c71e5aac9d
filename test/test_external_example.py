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


class _ExampleLaw:
    """The example's control law (its pi_law and ramp_fraction, its default gains) behind the
    in-process controller interface (docs/interfaces.md)."""

    def __init__(self, ex, ramp_s):
        self.ex, self.ramp_s = ex, ramp_s
        self.reset()

    def reset(self):
        self.x = (0.0, 0.0)

    def step(self, t_s, y_i, y_q):
        u, self.x = self.ex.pi_law(9.0e6 * self.ex.ramp_fraction(t_s, self.ramp_s), y_i, y_q,
                                   self.x, 1.0e-5, 0.05, 1.0e-5)
        return u


def test_ramped_start_up_asks_the_scenarios_forward_power(example):
    # a step to 9 MV asks about 67 MW of forward power; the scenarios' 0.1 s raised cosine
    # about 58 kW: the example's ramp stays within 5 % of scenario 5's own start-up peak
    from virtual_cavity.analysis import metrics as mx
    from virtual_cavity.sim.config import load_scenario
    from virtual_cavity.sim.engine import run_inprocess
    sc = load_scenario(5)
    f = mx.forward_w_per_v2(sc.plant)

    def peak(res):
        return f * float(np.max(np.abs(res.series.forward))) ** 2

    ref = peak(run_inprocess(sc, 0.15))
    ramped = run_inprocess(sc, 0.15, llrf=_ExampleLaw(example, 0.1))
    step = run_inprocess(sc, 0.15, llrf=_ExampleLaw(example, 0.0))
    assert abs(peak(ramped) / ref - 1.0) < 0.05, (peak(ramped), ref)
    assert peak(step) > 100 * ref
    assert abs(abs(ramped.series.probe[-1]) / 9.0e6 - 1.0) < 1e-3
