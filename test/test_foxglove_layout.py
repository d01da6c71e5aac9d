"""The Foxglove layout shipped with the package (docs/foxglove/virtual_cavity_layout.json): every
topic it plots is a topic of a recorded run (or the output of one of its user scripts, whose
inputs are), every field path exists in the message as an independent reader (mcap-ros2-support)
decodes it from the bag's own schema, the scripts' constants are the package's, and setup.py
installs the layout to share/virtual_cavity/foxglove."""
import json
import math
import re
import subprocess
import sys
from pathlib import Path

import pytest

from virtual_cavity.cli import main

ROOT = Path(__file__).resolve().parent.parent
LAYOUT = ROOT / 'docs' / 'foxglove' / 'virtual_cavity_layout.json'
SCRIPT_PREFIX = '/studio_script/'


@pytest.fixture(scope='module')
def layout():
    return json.loads(LAYOUT.read_text())


@pytest.fixture(scope='module')
def bag(tmp_path_factory):
    out = tmp_path_factory.mktemp('foxglove') / 'run'
    assert main(['run', '5', '--engine', 'inprocess', '--duration', '0.01', '--out', str(out),
                 '--quiet', '--no-figures', '--no-open-loop']) == 0
    return out


@pytest.fixture(scope='module')
def first_messages(bag):
    """{topic: the first message of the topic, decoded by mcap-ros2-support}."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    out = {}
    (mcap_file,) = (bag / 'bag').glob('*.mcap')
    with open(mcap_file, 'rb') as f:
        for _schema, channel, _message, msg in make_reader(
                f, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
            out.setdefault(channel.topic, msg)
    return out


def _leaves(node):
    if isinstance(node, str):
        return [node]
    assert node['direction'] in ('row', 'column')
    return _leaves(node['first']) + _leaves(node['second'])


def _scripts(layout):
    """{output topic: (inputs, output fields, fields read from event.message)}."""
    out = {}
    for node in layout['userNodes'].values():
        src = node['sourceCode']
        inputs = json.loads(re.search(r'export const inputs = (\[.*?\]);', src).group(1))
        output = re.search(r'export const output = "([^"]+)";', src).group(1)
        body = re.search(r'type Output = \{(.*?)\};', src, re.S).group(1)
        fields = set(re.findall(r'(\w+): number;', body))
        read = set(re.findall(r'event\.message\.([\w.]+)', src))
        out[output] = (inputs, fields, read)
    return out


def _field(msg, path: str):
    for name in path.split('.'):
        msg = getattr(msg, name)      # AttributeError: no such field
    return msg


def _constant(layout, name: str) -> float:
    src = '\n'.join(n['sourceCode'] for n in layout['userNodes'].values())
    return float(re.search(rf'const {name} = ([-+0-9.e]+);', src).group(1))


def test_the_layout_is_a_foxglove_layout(layout):
    assert {'configById', 'globalVariables', 'userNodes', 'playbackConfig', 'layout'} <= set(layout)
    assert sorted(_leaves(layout['layout'])) == sorted(layout['configById'])
    kinds = {pid.split('!')[0] for pid in layout['configById']}
    assert kinds == {'Plot'}
    for pid, cfg in layout['configById'].items():
        assert cfg['xAxisVal'] == 'timestamp' and cfg['paths'], pid
        assert cfg['foxglovePanelTitle'] == cfg['title'], pid
        assert re.search(r'\[.+\]|relative', cfg['title']), f'{pid}: a title with the unit'
        for p in cfg['paths']:
            assert p['enabled'] is True and p['timestampMethod'] in ('receiveTime', 'headerStamp')
            assert p['label'], pid


@pytest.mark.slow
def test_every_topic_and_field_of_the_layout_is_in_a_recorded_bag(layout, bag, first_messages):
    scripts = _scripts(layout)
    for output, (inputs, _fields, read) in scripts.items():
        assert output.startswith(SCRIPT_PREFIX)
        for topic in inputs:
            assert topic in first_messages, f'script {output}: input {topic} is not in the bag'
            for path in read:
                assert isinstance(_field(first_messages[topic], path), float), (topic, path)
    plotted = set()
    for pid, cfg in layout['configById'].items():
        for p in cfg['paths']:
            value = p['value']
            try:
                float(value)          # a reference line (a set point)
                continue
            except ValueError:
                pass
            topic, _, path = value.partition('.')
            plotted.add(topic)
            if topic.startswith(SCRIPT_PREFIX):
                assert topic in scripts, f'{pid}: {topic} is no script output of the layout'
                assert path in scripts[topic][1], f'{pid}: {value}: no field {path}'
            else:
                assert topic in first_messages, f'{pid}: {topic} is not a topic of the bag'
                assert isinstance(_field(first_messages[topic], path), float), f'{pid}: {value}'
    # the panels the layout promises: field, detuning and its parts, piezo, powers
    assert {'/cavity/detuning', '/cavity/detuning_parts', '/tuner/piezo',
            '/studio_script/vcav_field', '/studio_script/vcav_power'} <= plotted


@pytest.mark.slow
def test_the_scripts_constants_are_the_packages(layout, bag, first_messages):
    from virtual_cavity.analysis.metrics import forward_w_per_v2
    from virtual_cavity.sim.config import load_scenario

    for name in ('1', '2', '3', '4', '5', 'beam', 'quench', 'realtime'):
        sc = load_scenario(name)
        assert _constant(layout, 'SETPOINT_V') == sc.llrf.setpoint_v, name
        assert _constant(layout, 'SETPOINT_PHASE_DEG') == sc.llrf.setpoint_phase_deg, name
        assert _constant(layout, 'W_PER_V2') == pytest.approx(forward_w_per_v2(sc.plant),
                                                              rel=1e-15), name
    # the script's power formula on the recorded forward wave gives the run's peak power
    from virtual_cavity.storage.bag import read_messages
    peak = max(m.vector.x ** 2 + m.vector.y ** 2
               for _t, _ty, _ns, m in read_messages(bag / 'bag', ['/cavity/forward']))
    run = json.loads((bag / 'metrics.json').read_text())['metrics']
    # the topic carries the forward wave as measured (the couplers' calibration errors): its
    # peak power is that of the series' forward_measured; the run's metric is of the truth
    import numpy as np
    measured = np.load(bag / 'series.npz')['forward_measured']
    assert peak * _constant(layout, 'W_PER_V2') == pytest.approx(
        float(np.max(np.abs(measured) ** 2)) * forward_w_per_v2(load_scenario('5').plant),
        rel=1e-12)
    assert peak * _constant(layout, 'W_PER_V2') == pytest.approx(run['forward_power_peak_w'],
                                                                  rel=0.1)
    assert math.isfinite(run['forward_power_peak_w'])


@pytest.mark.slow
def test_setup_installs_the_layout(tmp_path):
    done = subprocess.run([sys.executable, 'setup.py', '-q', 'install_data', '-d', str(tmp_path)],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    installed = tmp_path / 'share' / 'virtual_cavity' / 'foxglove' / LAYOUT.name
    assert installed.read_bytes() == LAYOUT.read_bytes()
