"""The compiled step core against the dense numpy reference, and its bit-identity contracts.

- every scenario (and a plant with every optional effect on) agrees with the dense reference
  (:class:`virtual_cavity.model.reference_plant.ReferencePlant`, the pre-compiled model, with the
  controllers called from Python in the same order) to 1e-12 relative in every series field;
- the per-step path (a controller of the user's own, called from Python around the compiled
  plant) gives the same bits as the compiled block loop;
- the series are the same bits under two BLAS kernels (OPENBLAS_CORETYPE), in subprocesses;
- a configuration the core cannot take is refused at load time, naming the file and the key.
"""
import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import llrf_controller
import tuner_controller
from virtual_cavity.model import stepcore as core
from virtual_cavity.sim.config import load_scenario
from virtual_cavity.sim.engine import run_inprocess
from virtual_cavity.model.plant import Plant, b0_per_s
from tuner_controller import tuner_plant_info
from virtual_cavity.model.reference_plant import ReferencePlant
from virtual_cavity.sim.series import FIELDS, Series

REL = 1e-12
ROOT = Path(__file__).resolve().parent.parent


def reference_run(sc, n: int) -> Series:
    """The pre-compiled engine's loop: dense reference plant, controllers called from Python."""
    p = sc.plant
    plant = ReferencePlant(p, seed=sc.run.seed)
    llrf = llrf_controller.make_controller(sc.llrf, p.ts_s, b0_per_s(p), plant=p)
    div = sc.tuner.rate_divider
    tuner = tuner_controller.make_controller(sc.tuner, p.ts_s * div, tuner_plant_info(p, div))
    ser = Series.empty(n, p.ts_s)
    d = ser.data
    piezo_v = 0.0
    for k in range(n):
        s = plant.sample()
        di, dq = llrf.step(s.t_s, s.probe_measured.real, s.probe_measured.imag)
        if k % div == 0:
            piezo_v = tuner.step(s.t_s, s.detuning_estimate_hz)
        for f in ('t_s', 'probe', 'forward', 'reflected', 'detuning_hz', 'lorentz_hz',
                  'microphonics_hz', 'piezo_hz', 'probe_measured', 'forward_measured',
                  'reflected_measured', 'detuning_estimate_hz', 'half_bandwidth_estimate_hz'):
            d[f][k] = getattr(s, f)
        d['drive'][k] = complex(di, dq)
        d['piezo_v'][k] = piezo_v
        plant.step(complex(di, dq), piezo_v)
    return ser


def every_effect(sc):
    """Amplifier (bandwidth, saturation, latency), a beam switched on and off, a piezo lag, a
    whole-sample delay and a multi-rate tuner closed from t = 0."""
    p = sc.plant
    plant = dataclasses.replace(
        p,
        amplifier=dataclasses.replace(p.amplifier, bandwidth_hz=20e3, saturation=0.6,
                                      saturation_power_w=0.0, rapp_smoothness=0.0,
                                      latency_samples=2),
        beam=dataclasses.replace(p.beam, current_a=1e-4, on_s=0.02, off_s=0.05, phase_deg=160.0),
        piezo=dataclasses.replace(p.piezo, lag_s=5e-5, delay_s=100e-6))
    tuner = dataclasses.replace(sc.tuner, rate_divider=3, enable_s=0.0)
    return dataclasses.replace(sc, plant=plant, tuner=tuner, name=f'{sc.name}+effects')


CASES = [(s, False) for s in (1, 2, 3, 4, 5)] + [(5, True), (3, True)]


@pytest.mark.slow
@pytest.mark.parametrize('scenario,effects', CASES)
def test_compiled_core_agrees_with_the_dense_reference(scenario, effects):
    sc = load_scenario(scenario)
    if effects:
        sc = every_effect(sc)
    n = 13000 if not effects else 7000   # the PI/ADRC tuners close at 0.12 s in the scenarios
    got = run_inprocess(sc, n * sc.plant.ts_s)
    assert got.status == 'completed'
    ref = reference_run(sc, n)
    assert np.array_equal(got.series.t_s, ref.t_s)
    for f in FIELDS:
        a, b = got.series.data[f], ref.data[f]
        scale = float(np.max(np.abs(b)))
        err = float(np.max(np.abs(a - b)))
        assert err <= REL * max(scale, 1e-300), f'{f}: {err:.3g} against {scale:.3g}'
    # the run exercised the part of the model under test (not a trivially quiet series)
    assert np.max(np.abs(ref.piezo_v)) > 0.1
    if effects:
        assert np.ptp(np.abs(ref.drive[2000:])) > 0.0


@pytest.mark.slow
def test_quench_and_q_slope_agree_with_the_dense_reference():
    """The field-dependent Q0 (Q-slope) and a quench (the decay rate computed every step, the
    LLRF's detector switching the drive off) against the dense reference, to 1e-12; the beam
    scenario likewise."""
    sc = load_scenario('scenario_quench')
    sc = dataclasses.replace(sc, plant=dataclasses.replace(
        sc.plant, quench=dataclasses.replace(sc.plant.quench, dwell_s=0.02)))
    got = run_inprocess(sc, 0.2)
    assert got.status == 'quench'
    n = len(got.series)
    ref = reference_run(sc, n)
    for f in FIELDS:
        a, b = got.series.data[f], ref.data[f]
        scale = float(np.max(np.abs(b)))
        assert float(np.max(np.abs(a - b))) <= REL * max(scale, 1e-300), f
    assert ref.drive[-1] == 0 and got.quench["drive_off_s"] is not None
    sc = load_scenario('scenario_beam')
    sc = dataclasses.replace(sc, plant=dataclasses.replace(
        sc.plant, beam=dataclasses.replace(sc.plant.beam, on_s=0.04, off_s=0.07)))
    got = run_inprocess(sc, 0.1)
    ref = reference_run(sc, len(got.series))
    for f in FIELDS:
        a, b = got.series.data[f], ref.data[f]
        assert float(np.max(np.abs(a - b))) <= REL * max(float(np.max(np.abs(b))), 1e-300), f


class Wrapped:
    """A controller 'of the user's own': the built-in one behind a plain Python object."""

    def __init__(self, ctrl):
        self.ctrl = ctrl

    def step(self, *args):
        return self.ctrl.step(*args)


@pytest.mark.slow
@pytest.mark.parametrize('scenario,effects', [(5, False), (3, True)])
def test_python_controller_path_gives_the_compiled_bits(scenario, effects):
    from virtual_cavity.sim.engine import make_objects

    sc = load_scenario(scenario)
    if effects:
        sc = every_effect(sc)
    d = 0.13
    compiled = run_inprocess(sc, d, block_steps=4000)
    _, llrf, tuner = make_objects(sc)
    python = run_inprocess(sc, d, block_steps=3000, llrf=Wrapped(llrf), tuner=Wrapped(tuner))
    assert len(compiled.series) == int(round(d / sc.plant.ts_s))
    assert compiled.series.equal(python.series)


def test_per_step_plant_gives_the_block_loop_bits():
    """What the cavity node does (command, mechanics, RF, one call each) = the block loop."""
    sc = load_scenario(5)
    n = 3000
    ref = run_inprocess(sc, n * sc.plant.ts_s).series
    plant = Plant(sc.plant, seed=sc.run.seed)
    probe = np.zeros(n, complex)
    det = np.zeros(n)
    for k in range(n):
        s = plant.sample()
        probe[k], det[k] = s.probe, s.detuning_hz
        plant.command_piezo(ref.piezo_v[k])
        plant.step_mechanics()
        plant.step_rf(ref.drive[k])
    assert np.array_equal(probe, ref.probe) and np.array_equal(det, ref.detuning_hz)


def test_plant_refuses_steps_out_of_order():
    sc = load_scenario(5)
    plant = Plant(sc.plant)
    d = plant.piezo_lead_steps
    with pytest.raises(RuntimeError, match='before step_mechanics'):
        plant.step_rf(0.1)
    for _ in range(d):            # the delay lets the mechanics run d steps ahead
        plant.step_mechanics()
        plant.step_rf(0.1)
    with pytest.raises(RuntimeError, match='not given yet'):
        plant.step_mechanics()
    for _ in range(d + 1):
        plant.command_piezo(1.0)
    with pytest.raises(RuntimeError, match='holds no more'):
        plant.command_piezo(1.0)


SCRIPT = r'''
import hashlib, json, sys
from virtual_cavity.sim.config import load_scenario
from virtual_cavity.sim.engine import run_inprocess
from threadpoolctl import threadpool_info
res = run_inprocess(load_scenario(5), 0.13)
h = hashlib.sha256()
for f in sorted(res.series.data):
    h.update(res.series.data[f].tobytes())
print(json.dumps({'sha': h.hexdigest(), 'n': len(res.series),
                  'kernels': sorted({i.get('architecture') or '?' for i in threadpool_info()
                                     if i.get('internal_api') == 'openblas'})}))
'''


def _cpu_flags() -> set:
    try:
        for line in Path('/proc/cpuinfo').read_text().splitlines():
            if line.startswith('flags'):
                return set(line.split(':', 1)[1].split())
    except OSError:
        pass
    return set()


@pytest.mark.slow
def test_series_are_the_same_bits_under_two_blas_kernels():
    kernels = ['Nehalem', 'Haswell' if 'avx2' in _cpu_flags() else 'Sandybridge']
    if 'avx' not in _cpu_flags() and kernels[1] == 'Sandybridge':
        kernels[1] = 'Core2'
    out = {}
    for kern in kernels:
        env = dict(os.environ, OPENBLAS_CORETYPE=kern)
        r = subprocess.run([sys.executable, '-c', SCRIPT], env=env, capture_output=True,
                           text=True, timeout=300, cwd=ROOT)
        assert r.returncode == 0, r.stderr[-2000:]
        out[kern] = json.loads(r.stdout.strip().splitlines()[-1])
        assert out[kern]['kernels'] == [kern], out[kern]   # the kernel really was in force
    a, b = out.values()
    assert a['n'] == b['n'] == 13000
    assert a['sha'] == b['sha']


@pytest.mark.slow
def test_mode_table_the_core_cannot_take_is_refused_by_vcav_run(tmp_path):
    n = 20
    damping = [0.004] * n
    damping[7] = -0.01
    f = tmp_path / 'bad_modes.yaml'
    f.write_text('/**:\n  ros__parameters:\n    mechanics:\n      damping_ratio: '
                 + json.dumps(damping) + '\n')
    r = subprocess.run([sys.executable, '-m', 'virtual_cavity.cli', 'run', str(f), '--engine',
                        'inprocess', '--duration', '0.01', '--out', str(tmp_path / 'o')],
                       capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert r.returncode == 2
    assert str(f) in r.stderr and 'mechanics.damping_ratio[7]' in r.stderr
    assert 'Traceback' not in r.stderr and 'numba' not in r.stderr.lower()


def test_state_layout_is_consistent():
    """The named indices of the core do not overlap the tables they precede."""
    plant = Plant(load_scenario(5).plant)
    n = int(plant.mi[core.N_MODES])
    assert plant.mi[core.OFF_HIST] == core.SF_SCALARS + core.STATE_COLS * n
    assert len(plant.mf) == core.MF_SCALARS + core.MODE_COLS * n + 2 * int(plant.mi[core.N_MIC])
    assert max(core.V_RE, core.MIC_MODAL, core.Q) < core.SF_SCALARS
    assert core.DECAY < core.MF_SCALARS
