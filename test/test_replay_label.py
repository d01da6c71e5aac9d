"""The description a replay's recording carries (vcav report's label): the controller that ran
in the replay, not the source scenario's controllers."""
import dataclasses

from virtual_cavity.orchestration.replay import replay_description
from virtual_cavity.sim.config import load_scenario

SRC = {'scenario': '5', 'description': 'ADRC / PI + adaptive feedforward'}


def test_a_changed_llrf_algorithm_is_named():
    sc = load_scenario(5, {'llrf_node.algorithm': 'pi'})
    d = replay_description(sc, 'llrf', SRC)
    assert d.startswith('RF PI replayed open loop') and 'scenario 5: ADRC / PI' in d
    sc2 = load_scenario(5)                      # the recording's own: ADRC
    assert replay_description(sc2, 'llrf', SRC).startswith('RF ADRC replayed')


def test_tuner_and_plain_replays():
    sc = load_scenario(5)
    sc = dataclasses.replace(sc, tuner=dataclasses.replace(sc.tuner, algorithm='adrc'))
    assert replay_description(sc, 'tuner', SRC).startswith('tuner ADRC replayed open loop')
    assert replay_description(None, None, SRC) == (
        'replay of the recording (scenario 5: ADRC / PI + adaptive feedforward), the recorded '
        'answers')
