"""Configuration files: packaged files load, bad files give an error naming file and key."""

import pytest

from virtual_cavity.sim.config import (ConfigError, load_scenario, scenario_from_ros_params, write_ros_params_file)
from virtual_cavity.model.params import PlantParams
from virtual_cavity.sim.scenario import RunParams


def test_dataclass_defaults_equal_the_packaged_plant_file():
    """The documented plant.yaml and the code defaults are the same model."""
    sc = load_scenario(None)
    assert sc.plant == PlantParams()
    assert sc.run == RunParams()


@pytest.mark.parametrize('n,llrf,tuner,ff', [(1, 'pi', 'pi', 'none'), (2, 'adrc', 'pi', 'none'),
                                             (3, 'adrc', 'adrc', 'none'), (4, 'pi', 'adrc', 'none'),
                                             (5, 'adrc', 'pi', 'aff')])
def test_paper_scenarios(n, llrf, tuner, ff):
    sc = load_scenario(n)
    assert (sc.name, sc.llrf.algorithm, sc.tuner.algorithm, sc.tuner.feedforward) == (
        str(n), llrf, tuner, ff)


def write(tmp_path, text, name='bad.yaml'):
    p = tmp_path / name
    p.write_text(text)
    return p


BAD = [
    ('llrf_node:\n  ros__parameters:\n    kpp: 1.0\n', 'llrf_node.kpp', 'unknown key'),
    ('llrf_node:\n  ros__parameters:\n    kp: fast\n', 'llrf_node.kp', 'expected a number'),
    ('llrf_node:\n  ros__parameters:\n    algorithm: pid\n', 'llrf_node.algorithm', 'allowed: pi, adrc'),
    ('tuner_node:\n  ros__parameters:\n    algorithm: lqr\n', 'tuner_node.algorithm', 'allowed: pi, adrc, none'),
    ('/**:\n  ros__parameters:\n    electrical:\n      ql: 0.0\n', '/**.electrical.ql = 0',
     'expected a number in 1e5 .. 1e9'),
    ('/**:\n  ros__parameters:\n    electrical:\n      ql: -2.0e7\n', '/**.electrical.ql = -2e7',
     'expected a number in 1e5 .. 1e9'),
    ('/**:\n  ros__parameters:\n    ts_s: 0.0\n', '/**.ts_s = 0', 'expected seconds in 1e-8 .. 0.001'),
    ('/**:\n  ros__parameters:\n    ts_s: -1.0e-5\n', '/**.ts_s', 'expected seconds in'),
    ('/**:\n  ros__parameters:\n    amplifier:\n      latency_samples: 1.5\n',
     'amplifier.latency_samples', 'whole number'),
    ('tuner_node:\n  ros__parameters:\n    rate_divider: 2.5\n', 'tuner_node.rate_divider', 'whole number'),
    ('/**:\n  ros__parameters:\n    mechanics:\n      damping_ratio: [0.1]\n',
     'mechanics.damping_ratio', 'one per mode'),
    ('/**:\n  ros__parameters:\n    electrical:\n      qll: 1.0\n', 'electrical.qll', 'unknown key'),
    ('/**:\n  ros__parameters:\n    piezo:\n      delay_s: -1.0e-6\n', '/**.piezo.delay_s = -1e-6',
     'expected seconds in 0 .. 0.01'),
    ('/**:\n  ros__parameters:\n    piezo:\n      delay_s: 114\n', '/**.piezo.delay_s = 114',
     'expected seconds in 0 .. 0.01'),
    ('llrf_node:\n  ros__parameters:\n    setpoint_v: 9\n', 'llrf_node.setpoint_v = 9',
     'expected volts in 1e5 .. 1e8'),
    ('/**:\n  ros__parameters:\n    run: {seed: -5}\n', '/**.run.seed = -5',
     'expected a whole number in 0 .. 4294967295'),
    ('/**:\n  ros__parameters:\n    mechanics:\n      damping_ratio: [0.1, 0.1, 1.5, 0.1]\n'
     '      omega_n_rad_s: [100.0, 200.0, 300.0, 400.0]\n',
     '/**.mechanics.damping_ratio[2] = 1.5', 'expected a number in 1e-6 .. 0.99'),
    ('cavity_nod:\n  ros__parameters: {}\n', 'cavity_nod', 'unknown node section'),
    ('llrf_node:\n  kp: 1.0\n', 'llrf_node', 'ros__parameters'),
    ('llrf_node: [\n', '<file>', 'not valid YAML'),
    ('/**:\n  ros__parameters:\n    electrical: 3\n', 'electrical', 'expected a mapping'),
    ('/**:\n  ros__parameters:\n    microphonics:\n      enabled: yes please\n',
     'microphonics.enabled', 'true or false'),
]


@pytest.mark.parametrize('text,key,msg', BAD)
def test_bad_config_names_file_and_key(tmp_path, text, key, msg):
    p = write(tmp_path, text)
    with pytest.raises(ConfigError) as e:
        load_scenario(p)
    s = str(e.value)
    assert str(p) in s
    assert key in s
    assert msg in s


def test_missing_file_is_a_clear_error(tmp_path):
    with pytest.raises(ConfigError) as e:
        load_scenario(tmp_path / 'nope.yaml')
    assert 'nope.yaml' in str(e.value)


def test_overrides_and_round_trip_through_a_ros_params_file(tmp_path):
    sc = load_scenario(5, {'llrf_node.kp': 1e-6, 'electrical.ql': 3e7, 'run.seed': 7})
    assert (sc.llrf.kp, sc.plant.electrical.ql, sc.run.seed) == (1e-6, 3e7, 7)
    path = write_ros_params_file(sc, tmp_path / 'params.yaml')
    again = load_scenario(path)
    assert again.plant == sc.plant and again.llrf == sc.llrf and again.tuner == sc.tuner
    assert again.run == sc.run and again.name == sc.name


def test_scenario_from_flat_ros_parameters():
    sc = scenario_from_ros_params({'electrical.ql': 3e7, 'algorithm': 'adrc', 'use_sim_time': True,
                                   'run.seed': 4}, source='llrf_node', section='llrf_node')
    assert sc.plant.electrical.ql == 3e7 and sc.llrf.algorithm == 'adrc' and sc.run.seed == 4
    with pytest.raises(ConfigError) as e:
        scenario_from_ros_params({'electrical.ql': -1.0}, source='cavity_node')
    assert 'cavity_node' in str(e.value) and 'electrical.ql' in str(e.value)


@pytest.mark.slow
def test_packaged_scenarios_by_number_or_name_and_the_hint_lists_what_is_accepted():
    assert load_scenario('scenario1').name == load_scenario(1).name == '1'
    assert load_scenario('scenario5.yaml').llrf == load_scenario(5).llrf
    for bad in ('9', 'scenario9'):
        with pytest.raises(ConfigError) as e:
            load_scenario(bad)
        assert '1, 2, 3, 4, 5' in str(e.value)
    for n in '12345':   # every name the hint offers is accepted
        assert load_scenario(n).name == n
