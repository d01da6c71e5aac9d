"""One declaration per parameter (virtual_cavity.paramspec): the ranges refuse what is outside
them and admit every shipped file, the copies (CHOICES, param_info, docs/parameters.md, the
controller nodes' live parameters) are what the declarations say, an unused parameter is named."""
import argparse
import dataclasses
import math
import typing
from pathlib import Path

import pytest

from llrf_controller.params import LlrfParams
from tuner_controller.params import TunerParams
from virtual_cavity import paramspec as PS
from virtual_cavity.model.params import PlantParams
from virtual_cavity.sim import config as C
from virtual_cavity.sim import param_info as PI
from virtual_cavity.sim.config import ConfigError, check_value, load_scenario
from virtual_cavity.sim.scenario import RunParams

ROOT = Path(__file__).resolve().parent.parent
CLASSES = (('/**.', PlantParams), ('/**.run.', RunParams), ('llrf_node.', LlrfParams),
           ('tuner_node.', TunerParams))


def declared():
    """(key as --set names it, owning class, field, spec, type) of every scenario parameter."""
    out = []
    for prefix, cls in CLASSES:
        for name, owner, f in PS.walk(cls):
            out.append((prefix + name, owner, f, f.metadata.get(PS.KEY),
                        typing.get_type_hints(owner)[f.name]))
    return out


RANGED = [d for d in declared() if d[3] is not None and (d[3].lo is not None or d[3].hi is not None)]


def test_every_parameter_is_declared_and_every_number_has_a_range():
    rows = declared()
    assert len(rows) >= 80
    missing = [k for k, _o, _f, spec, _t in rows if spec is None]
    assert not missing
    unranged = [k for k, _o, _f, spec, typ in rows
                if typ in (int, float, list[float]) and spec.lo is None and spec.hi is None]
    assert not unranged, unranged


def _outside(spec, integer):
    """Values just below lo and just above hi (None where unbounded)."""
    def step(x):
        return 1 if integer else max(abs(x) * 1e-3, 1e-12)
    below = None if spec.lo is None else spec.lo - step(spec.lo)
    above = None if spec.hi is None else spec.hi + step(spec.hi)
    return [v for v in (below, above) if v is not None and v != spec.off]


@pytest.mark.parametrize('key,owner,f,spec,typ', RANGED, ids=[d[0] for d in RANGED])
def test_just_outside_the_range_is_refused_the_bounds_and_default_are_admitted(key, owner, f, spec,
                                                                            typ):
    integer = typ is int
    default = f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default
    check_value('x.yaml', key, default, spec, typ)                     # the default
    for bound in (spec.lo, spec.hi):
        if bound is not None:
            check_value('x.yaml', key, int(bound) if integer else float(bound), spec, typ)
    for bad in _outside(spec, integer):
        value = [bad] * len(default) if isinstance(default, list) else bad
        with pytest.raises(ConfigError) as e:
            load_scenario(None, {key: value}, labels={key: f'--set {key}={bad}'})
        assert e.value.key == (f'{key}[0]' if isinstance(default, list) else key), str(e.value)
        assert str(e.value).startswith(f'--set {key}={bad}: ')
        assert spec.range_text() in e.value.message and e.value.message.startswith('expected')
    if not integer:
        with pytest.raises(ConfigError):
            check_value('x.yaml', key, [math.nan] if isinstance(default, list) else math.nan,
                        spec, typ)


SHIPPED = sorted((ROOT / 'config').glob('scenario*.yaml'))


@pytest.mark.slow
@pytest.mark.parametrize('path', SHIPPED, ids=[p.name for p in SHIPPED])
def test_every_shipped_scenario_loads_without_a_warning(path):
    warnings = []
    load_scenario(path, warn=warnings.append, strict=False)
    assert warnings == []
    load_scenario(path, strict=True)


@pytest.mark.slow
def test_the_shipped_sweep_spec_loads_and_ordinary_mistuning_runs():
    from virtual_cavity.sim.sweep import load_spec

    spec = load_spec(ROOT / 'examples' / 'sweep_tuner_pi.yaml')   # kp 0.1 .. 3, ki 2 .. 3000
    assert spec.parameters
    sc = load_scenario(1, {'tuner_node.kp': 0.25, 'tuner_node.ki': 3000.0}, strict=True)
    assert (sc.tuner.kp, sc.tuner.ki) == (0.25, 3000.0)


@pytest.mark.parametrize('overrides,line', [
    ({'piezo.delay_s': 114}, '--set piezo.delay_s=114: /**.piezo.delay_s = 114: expected seconds '
                             'in 0 .. 0.01'),
    ({'llrf_node.setpoint_v': 9}, '--set llrf_node.setpoint_v=9: llrf_node.setpoint_v = 9: '
                                  'expected volts in 1e5 .. 1e8'),
    ({'electrical.ql': 3e9}, '--set electrical.ql=3000000000.0: /**.electrical.ql = 3e9: expected '
                             'a number in 1e5 .. 1e9'),
    ({'run.seed': -5}, '--set run.seed=-5: /**.run.seed = -5: expected a whole number in 0 .. '
                       '4294967295'),
    ({'run.duration_s': 0.0}, '--set run.duration_s=0.0: /**.run.duration_s = 0: expected seconds '
                              'in 1e-6 .. 1e6'),
    ({'amplifier.bandwidth_hz': 5.0}, '--set amplifier.bandwidth_hz=5.0: /**.amplifier.bandwidth_hz'
                                      ' = 5: expected hertz in 0 or 1000 .. 1e9'),
])
def test_the_issue_examples_are_one_line_naming_option_key_unit_and_range(overrides, line):
    with pytest.raises(ConfigError) as e:
        load_scenario(1, overrides, labels={k: f'--set {k}={v}' for k, v in overrides.items()})
    assert str(e.value) == line


def test_a_duration_shorter_than_one_sample_is_refused():
    with pytest.raises(ConfigError) as e:
        load_scenario(1, {'run.duration_s': 2e-6})
    assert e.value.key == '/**.run.duration_s' and 'one sample' in e.value.message


def _args(**kw):
    base = dict(scenario='5', set=[], seed=None, duration=None, strict=False)
    return argparse.Namespace(**(base | kw))


@pytest.mark.parametrize('kw,line', [
    (dict(duration=-1.0), '--duration -1: /**.run.duration_s = -1: expected seconds in 1e-6 .. 1e6'),
    (dict(duration=0.0), '--duration 0: /**.run.duration_s = 0: expected seconds in 1e-6 .. 1e6'),
    (dict(duration=math.nan), '--duration nan: /**.run.duration_s = nan: expected seconds in '
                              '1e-6 .. 1e6'),
    (dict(seed=-5), '--seed -5: /**.run.seed = -5: expected a whole number in 0 .. 4294967295'),
])
def test_vcav_run_checks_duration_and_seed_with_the_scenario(kw, line):
    from virtual_cavity.cli.run import _load

    with pytest.raises(ConfigError) as e:
        _load(_args(**kw))
    assert str(e.value) == line


@pytest.mark.slow
def test_a_parameter_the_algorithm_does_not_use_is_a_warning_naming_it(capsys):
    from virtual_cavity.cli.run import _load

    sc = _load(_args(set=['llrf_node.kp=1e-6']))
    assert sc.llrf.kp == 1e-6
    err = capsys.readouterr().err.splitlines()
    assert err == ['vcav: warning: --set llrf_node.kp=1e-6: llrf_node.kp has no effect: used with '
                   'algorithm pi (here: algorithm adrc)']
    with pytest.raises(ConfigError) as e:
        _load(_args(set=['llrf_node.kp=1e-6'], strict=True))
    assert e.value.key == 'llrf_node.kp' and '--strict' in str(e.value)
    _load(_args(scenario='1', set=['llrf_node.kp=1e-6'], strict=True))    # PI: used
    # the example of docs/running.md changes a parameter scenario 5 uses
    _load(_args(set=['llrf_node.observer_pole_hz=2000'], seed=3, strict=True))


def test_unused_parameters_follow_the_declarations():
    sc = load_scenario(1)                           # PI / PI, no feedforward
    keys = ['tuner_node.observer_pole_hz', 'tuner_node.delay_value_s', 'tuner_node.aff_gain',
            'tuner_node.kp', 'llrf_node.b0_per_s', '/**.piezo.delay_s', 'run.seed',
            'microphonics.bag_path']
    assert [k for k, _ in C.unused_parameters(sc, keys)] == [
        'tuner_node.observer_pole_hz', 'tuner_node.delay_value_s', 'tuner_node.aff_gain',
        'llrf_node.b0_per_s', '/**.microphonics.bag_path']
    kal = load_scenario(1, {'tuner_node.feedforward': 'kalman', 'tuner_node.delay_source': 'value'})
    assert C.unused_parameters(kal, ['tuner_node.delay_value_s', 'tuner_node.kalman_q_ratio']) == []


def test_a_scenario_file_with_an_unused_key_is_named_in_the_warning(tmp_path):
    p = tmp_path / 's.yaml'
    p.write_text('llrf_node:\n  ros__parameters:\n    algorithm: adrc\n    ki: 0.01\n')
    warnings = []
    load_scenario(p, warn=warnings.append)
    assert warnings == [f'{p}: llrf_node.ki has no effect: used with algorithm pi (here: '
                        'algorithm adrc)']


def test_used_declarations_name_fields_and_choices_of_their_class():
    for _prefix, cls in CLASSES:
        for _name, owner, f in PS.walk(cls):
            for alt in f.metadata[PS.KEY].used:
                for k, vals in alt.items():
                    hint = typing.get_type_hints(owner)[k]
                    allowed = PS.choices(owner, k) or ((True, False) if hint is bool else None)
                    assert allowed is not None, (owner.__name__, f.name, k)
                    assert set(vals) <= set(allowed), (owner.__name__, f.name, k, vals)


def test_choices_are_the_literal_annotations():
    assert C.CHOICES[('LlrfParams', 'algorithm')] == ('pi', 'adrc')
    assert C.CHOICES[('TunerParams', 'algorithm')] == ('pi', 'adrc', 'none', 'dadrc', 'smith_pi')
    for (cls_name, field), allowed in C.CHOICES.items():
        cls = {c.__name__: c for _, c in CLASSES} | {o.__name__: o for _, c in CLASSES
                                                      for _, o, _ in PS.walk(c)}
        assert typing.get_args(typing.get_type_hints(cls[cls_name])[field]) == allowed


def test_param_info_is_the_declarations():
    for key, _owner, f, spec, _typ in declared():
        section, _, name = key.partition('.') if not key.startswith('/**') else ('/**', '', key[4:])
        pi = PI.info(section, name)
        assert pi is not None, key
        assert (pi.unit, pi.text, pi.live, pi.range_text()) == (spec.unit, spec.text, spec.live,
                                                                spec.range_text()), key
        lo, hi = spec.hull()
        assert (pi.lo, pi.hi) == (lo, hi), key
    assert PI.info('/**', 'scenario.name') is not None


def test_live_parameters_of_the_nodes_are_the_declared_live_and_used_ones():
    """The lists the nodes had by hand before the declarations (an independent statement)."""
    from llrf_controller.node import live_parameters as llrf_live
    from tuner_controller.node import live_parameters as tuner_live

    sc = load_scenario(1)
    for alg, gains in (('pi', {'kp', 'ki'}),
                       ('adrc', {'observer_pole_hz', 'adrc_kp_rad_s', 'b0_per_s'})):
        s = dataclasses.replace(sc, llrf=dataclasses.replace(sc.llrf, algorithm=alg))
        assert set(llrf_live(s)) == gains | {'setpoint_v', 'setpoint_phase_deg'}
    for alg, ff, want in (('pi', 'none', {'kp', 'ki'}), ('smith_pi', 'kalman', {'kp', 'ki', 'kalman_q_ratio'}),
                          ('adrc', 'aff', {'observer_pole_hz', 'adrc_kc_rad_s', 'aff_gain'}),
                          ('dadrc', 'none', {'observer_pole_hz', 'adrc_kc_rad_s'}),
                          ('none', 'aff', {'aff_gain'})):
        s = dataclasses.replace(sc, tuner=dataclasses.replace(sc.tuner, algorithm=alg, feedforward=ff))
        assert set(tuner_live(s)) == want, (alg, ff)


def test_docs_parameter_table_is_generated_from_the_declarations():
    text = (ROOT / 'docs' / 'parameters.md').read_text()
    assert text == PI.markdown(), ('docs/parameters.md is stale: python -m '
                                   'virtual_cavity.sim.param_info > docs/parameters.md')
    assert '| `/**.piezo.delay_s` | 1.14e-4 | s | 0 .. 0.01 |' in text


def test_check_overrides_names_the_option_before_a_scenario_is_read():
    C.check_overrides({'tuner_node.kp': 0.4, 'tuner_node.nope': 1})     # unknown: left to the loader
    with pytest.raises(ConfigError) as e:
        C.check_overrides({'llrf_node.setpoint_v': 9}, {'llrf_node.setpoint_v': '--set llrf_node.setpoint_v=9'})
    assert str(e.value) == ('--set llrf_node.setpoint_v=9: llrf_node.setpoint_v = 9: expected volts '
                            'in 1e5 .. 1e8')


@pytest.mark.slow
def test_vcav_run_refuses_the_114_s_delay_before_anything_starts(tmp_path):
    """The command line itself (distributed engine, the default): exit 2, one line, no output."""
    import subprocess
    import sys

    out = tmp_path / 'out'
    r = subprocess.run([sys.executable, '-m', 'virtual_cavity.cli', 'run', '1', '--set',
                        'piezo.delay_s=114', '--out', str(out)], capture_output=True, text=True,
                       timeout=120, cwd=ROOT)
    assert r.returncode == 2
    assert r.stderr.splitlines() == ['vcav: error: --set piezo.delay_s=114: /**.piezo.delay_s = '
                                     '114: expected seconds in 0 .. 0.01']
    assert not out.exists()


@pytest.mark.slow
def test_a_resolved_parameter_file_lists_every_parameter_without_a_warning(tmp_path):
    """params.yaml of a run lists every parameter (llrf_node.kp of an ADRC loop included):
    re-running it warns of nothing, even with --strict; a hand-written file does warn."""
    sc = load_scenario(5)
    f = C.write_ros_params_file(sc, tmp_path / 'params.yaml')
    warnings = []
    again = load_scenario(f, warn=warnings.append, strict=False)
    assert warnings == [] and again.llrf.algorithm == 'adrc'
    load_scenario(f, strict=True)
    g = tmp_path / 'mine.yaml'          # the same without one key: written by hand
    g.write_text(f.read_text().replace('    setpoint_v: 9000000.0\n', '', 1))
    assert g.read_text() != f.read_text()
    load_scenario(g, warn=warnings.append)
    assert any(w.startswith(f'{g}: llrf_node.kp has no effect') for w in warnings), warnings


@pytest.mark.slow
@pytest.mark.parametrize('argv,line', [
    (['--duration', '-1'], '--duration -1: /**.run.duration_s = -1: expected seconds in 1e-6 .. 1e6'),
    (['--duration', '0'], '--duration 0: /**.run.duration_s = 0: expected seconds in 1e-6 .. 1e6'),
    (['--duration', 'nan'], '--duration nan: /**.run.duration_s = nan: expected seconds in 1e-6 '
                            '.. 1e6'),
    (['--jobs', '0'], '--jobs 0: expected a whole number >= 1 (worker processes)'),
])
def test_vcav_paper_refuses_a_bad_duration_before_anything_runs(argv, line, tmp_path, capsys):
    from virtual_cavity import cli

    out = tmp_path / 'paper'
    assert cli.main(['paper', '--out', str(out), *argv]) == 2
    assert capsys.readouterr().err.splitlines() == [f'vcav: error: {line}']
    assert not out.exists()


@pytest.mark.slow
def test_vcav_replay_names_an_override_the_node_does_not_use(tmp_path, capsys, monkeypatch):
    """Scenario 5's RF loop is ADRC: a replay into llrf with --set llrf_node.kp warns (the
    recording's resolved parameters do not), before anything starts."""
    from virtual_cavity import cli
    from virtual_cavity.cli import replay

    run = tmp_path / 'run'
    assert cli.main(['run', '5', '--engine', 'inprocess', '--duration', '0.002', '--out', str(run),
                     '--no-figures', '--no-open-loop', '--quiet']) in (0, 3)
    capsys.readouterr()
    monkeypatch.setattr(replay, 'ros2_missing', lambda: 'ROS 2 left out by the test')
    assert cli.main(['replay', str(run / 'bag'), '--into', 'llrf', '--set', 'llrf_node.kp=1e-6',
                     '--set', 'llrf_node.observer_pole_hz=2000', '--out', str(tmp_path / 'r')]) == 2
    err = capsys.readouterr().err.splitlines()
    assert err == ['vcav: warning: --set llrf_node.kp=1e-6: llrf_node.kp has no effect: used with '
                   'algorithm pi (here: algorithm adrc)',
                   'vcav: error: vcav replay plays the recording through ROS 2 nodes: ROS 2 left '
                   'out by the test']


@pytest.mark.slow
def test_the_measurement_chain_is_declared_and_its_filter_below_nyquist():
    """The front end's 17 parameters are declarations like every other (range, unit, use); the
    one condition between values left is the estimator's low pass below the Nyquist
    frequency."""
    keys = [k for k, *_ in declared() if k.startswith('/**.measurement.')]
    assert len(keys) == 17
    with pytest.raises(ConfigError) as e:
        load_scenario(1, {'measurement.cal_b_mag': 0.7}, labels={'measurement.cal_b_mag':
                                                                  '--set measurement.cal_b_mag=0.7'})
    assert str(e.value) == ('--set measurement.cal_b_mag=0.7: /**.measurement.cal_b_mag = 0.7: '
                            'expected a number in 0 .. 0.5')
    slow = {'ts_s': 1e-4, 'mechanics.omega_n_rad_s': [100.0] * 20}      # Nyquist 5 kHz
    with pytest.raises(ConfigError) as e:
        load_scenario(1, slow)
    assert e.value.key == '/**.measurement.detuning_filter_hz' and '5000 Hz' in e.value.message
    load_scenario(1, slow | {'measurement.detuning_filter_hz': 4000.0})
    sc = load_scenario(1, {'measurement.ideal': True})
    assert [k for k, _ in C.unused_parameters(sc, ['measurement.cal_a_mag', 'measurement.ideal'])] \
        == ['/**.measurement.cal_a_mag']


RUNTIME = [('controller', 'ControllerNodeParams'), ('cavity_node', 'CavityNodeParams'),
           ('player_node', 'PlayerNodeParams'), ('recorder_node', 'RecorderNodeParams')]


@pytest.mark.slow
@pytest.mark.parametrize('section,name', RUNTIME)
def test_the_nodes_runtime_parameters_are_declared_once(section, name):
    """The nodes' defaults, param_info's descriptors and docs/parameters.md are the
    declarations of virtual_cavity.sim.node_params: every number with a range, nothing
    written twice."""
    from virtual_cavity.sim import node_params as NP

    cls = getattr(NP, name)
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        spec = f.metadata[PS.KEY]
        if hints[f.name] in (int, float):
            assert spec.lo is not None and spec.hi is not None, (name, f.name)
        pi = PI.info(section, f.name)
        assert (pi.unit, pi.text, pi.range_text(), (pi.lo, pi.hi)) == (
            spec.unit, spec.text, spec.range_text(), spec.hull()), f.name
        assert not spec.live
        assert spec.admits(PS.defaults(cls)[f.name]), f.name
        assert f'| `{f.name}` |' in PI.markdown()


def test_the_nodes_take_their_defaults_from_the_declarations():
    pytest.importorskip('rclpy')
    from virtual_cavity.ros import (cavity_master, cavity_node, common_node, player_node,
                                    recorder_node)
    from virtual_cavity.sim import node_params as NP

    assert cavity_node.NODE_NAME == cavity_master.NODE_NAME == 'cavity_node'

    assert cavity_master.OWN_PARAMETERS == PS.defaults(NP.CavityNodeParams)
    assert cavity_master.CavityNode.PARAMS is NP.CavityNodeParams
    assert player_node.OWN_PARAMETERS == PS.defaults(NP.PlayerNodeParams)
    assert recorder_node.OWN_PARAMETERS == PS.defaults(NP.RecorderNodeParams)
    assert common_node.ControllerNode.OWN == PS.defaults(NP.ControllerNodeParams)
    # what the nodes had by hand before (an independent statement of a few)
    assert cavity_master.OWN_PARAMETERS['controllers'] == ['llrf', 'tuner']
    assert (cavity_master.OWN_PARAMETERS['reply_timeout_s'], cavity_master.OWN_PARAMETERS[
        'bag_block_steps'], recorder_node.OWN_PARAMETERS['engine']) == (10.0, 2048, 'distributed')


def test_a_runtime_value_out_of_range_is_named_with_unit_and_range():
    """What check_minimum did by hand (> 0, >= 0, finite, >= 1), from the declarations."""
    from virtual_cavity.sim import node_params as NP

    c = NP.CavityNodeParams
    ok = PS.defaults(c)
    assert PS.outside(c, ok) == '' and PS.outside(c, {}) == ''
    assert PS.outside(c, ok | {'reply_timeout_s': 0.0}) == (
        "parameter 'reply_timeout_s' = 0.0: expected seconds in 0.001 .. 1e6")
    assert PS.outside(c, ok | {'linger_s': math.inf}) == (
        "parameter 'linger_s' = inf: expected seconds in 0 .. 1e6")
    assert PS.outside(c, ok | {'resend_s': math.nan}).startswith("parameter 'resend_s' = nan")
    assert PS.outside(c, ok | {'check_every': 0}) == (
        "parameter 'check_every' = 0: expected a whole number in 1 .. 1000000000 steps")
    assert PS.outside(c, ok | {'tuner_lead_steps': -2}).startswith("parameter 'tuner_lead_steps'")
    assert PS.outside(c, ok | {'tuner_lead_steps': -1}) == ''
    r = NP.RecorderNodeParams
    assert PS.outside(r, {'ts_s': 0.0}) == ''                      # 0: from the files
    assert PS.outside(r, {'ts_s': 1.0}) == ("parameter 'ts_s' = 1.0: expected seconds in 0 or "
                                            "1e-8 .. 0.001")
