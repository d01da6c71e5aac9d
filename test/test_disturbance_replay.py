"""Disturbance replay: a scenario takes its microphonics from a recorded run."""
import numpy as np
import pytest

from virtual_cavity.cli import main
from virtual_cavity.sim.config import ConfigError, load_scenario
from virtual_cavity.sim.engine import run_inprocess
from virtual_cavity.model.microphonics import DisturbanceExhausted
from virtual_cavity.sim.recording import write_series_bag


@pytest.fixture(scope='module')
def recorded(tmp_path_factory):
    d = tmp_path_factory.mktemp('rec')
    sc = load_scenario(1, {'run.seed': 11})
    res = run_inprocess(sc, 0.15)   # the tuner loops close at 0.12 s
    write_series_bag(d / 'bag', sc, res.series)
    return d / 'bag', res.series


@pytest.mark.slow
def test_replaying_a_run_into_the_same_controllers_is_bit_identical(recorded):
    bag, ser = recorded
    over = {'microphonics.source': 'bag', 'microphonics.bag_path': str(bag)}
    # the receivers' noise follows run.seed (it is not in the recording): the same seed
    again = run_inprocess(load_scenario(1, {**over, 'run.seed': 11}), 0.15).series
    assert again.equal(ser)
    # another seed: the same microphonics, other receiver noise
    other = run_inprocess(load_scenario(1, over), 0.15).series
    assert np.array_equal(other.microphonics_hz, ser.microphonics_hz)
    assert not np.array_equal(other.probe_measured, ser.probe_measured)


@pytest.mark.slow
def test_scenarios_1_and_5_face_the_identical_perturbation(recorded):
    bag, ser = recorded
    over = {'microphonics.source': 'bag', 'microphonics.bag_path': str(bag)}
    s1 = run_inprocess(load_scenario(1, over), 0.15).series
    s5 = run_inprocess(load_scenario(5, over), 0.15).series
    assert np.array_equal(s1.microphonics_hz, ser.microphonics_hz)
    assert np.array_equal(s5.microphonics_hz, ser.microphonics_hz)
    assert not np.array_equal(s5.piezo_v, s1.piezo_v)   # different controllers, same disturbance


@pytest.mark.slow
def test_recording_too_short_or_missing_is_a_clear_error(recorded, tmp_path, capsys):
    bag, _ = recorded
    sc = load_scenario(1, {'microphonics.source': 'bag', 'microphonics.bag_path': str(bag)})
    with pytest.raises(DisturbanceExhausted, match='needs'):
        run_inprocess(sc, 0.2)
    with pytest.raises(ConfigError, match='microphonics.bag_path'):
        load_scenario(1, {'microphonics.source': 'bag', 'microphonics.bag_path': str(tmp_path / 'x')})
    rc = main(['run', '1', '--engine', 'inprocess', '--duration', '0.2', '--out', str(tmp_path / 'o'), '--set',
               'microphonics.source=bag', '--set', f'microphonics.bag_path={bag}'])
    assert rc == 2 and 'the run needs' in capsys.readouterr().err
