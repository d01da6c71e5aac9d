"""The outputs table of docs/running.md ("What the outputs mean") and the outputs paragraphs of
`vcav report` are what the commands write, and what they print as written; the printed summary
has no 'nan'.  Every `vcav` command line of the README and of the pages moved out of it parses."""
import re
from pathlib import Path

import pytest

from virtual_cavity.cli import main

ROOT = Path(__file__).resolve().parent.parent
#: the README and the pages its sections moved to (the commands and options they name)
PAGES = ['README.md', 'docs/index.md', 'docs/running.md', 'docs/realtime.md', 'docs/nodes.md',
         'docs/configuration.md']
FIGURES = {'filling.png', 'detuning_time.png', 'detuning_spectrum.png'}


def _section(title: str) -> str:
    text = (ROOT / 'docs' / 'running.md').read_text()
    start = text.index(title)
    return text[start:text.index('\n## ', start)]


def _table_rows():
    """(names in the first cell, the first cell) of every row of the outputs table."""
    rows = []
    for line in _section('### What the outputs mean').splitlines():
        if line.startswith('| `'):
            first = line.split(' | ')[0]
            rows.append(([n for n in re.findall(r'`([^`]+)`', first) if not n.startswith('-')],
                         first))
    return rows


def _written(out: Path) -> set[str]:
    return {p.name + ('/' if p.is_dir() else '') for p in out.iterdir()}


def _printed(text: str, out: Path) -> set[str]:
    m = re.search(rf'outputs in {re.escape(str(out))}/ \((.*)\)', text)
    assert m, text
    return set(m.group(1).split(', '))


@pytest.mark.slow
def test_an_inprocess_run_writes_what_the_table_says(tmp_path, capsys):
    out = tmp_path / 'run'
    assert main(['run', '5', '--engine', 'inprocess', '--duration', '0.05', '--out', str(out),
                 '--quiet', '--no-open-loop']) == 0
    printed = capsys.readouterr().out
    expected = set()
    for names, first in _table_rows():
        if 'distributed engine only' in first or '--real-time' in first:
            continue
        expected |= set(names)
    assert _written(out) == expected
    assert _printed(printed, out) == expected
    # a run that has not settled says so (it printed 'nan s' before)
    assert ' nan' not in printed and 'not settled within the run' in printed


def test_the_table_names_the_distributed_and_real_time_outputs():
    rows = {n: first for names, first in _table_rows() for n in names}
    assert 'distributed engine only' in rows['distributed/']
    assert '--real-time' in rows['tuner_latency.png']
    table = _section('### What the outputs mean')
    # the files the distributed run writes (test_ros_*: run_distributed's files)
    for name in ('logs/', 'progress.log', 'cavity_run.json', 'provenance.json', 'params.yaml'):
        assert name in table
    assert 'fastdds_profiles.xml' not in table       # the time master records: none written


@pytest.mark.slow
def test_a_report_writes_what_the_docs_say(tmp_path, capsys):
    run = tmp_path / 'run'
    assert main(['run', '1', '--engine', 'inprocess', '--duration', '0.05', '--out', str(run),
                 '--quiet', '--no-open-loop', '--no-figures']) == 0
    capsys.readouterr()
    assert main(['report', str(run / 'bag'), '--quiet']) == 0       # default: beside the bag
    out = run / 'report'
    assert _written(out) == {'metrics.json', 'params_from_bag.yaml'} | FIGURES
    assert _printed(capsys.readouterr().out, out) == _written(out)
    para = next(p for p in _section('### What the outputs mean').split('\n\n')
                if p.startswith('`vcav report BAG'))
    for name in _written(out):
        assert f'`{name}`' in para or (name in FIGURES and 'the three figures' in para)
    assert 'no `series.npz`' in para and '`report/` beside the bag' in para


def _options(parser) -> set[str]:
    """Every --option of ``parser`` and of its sub-commands."""
    import argparse
    out = set()
    for action in parser._actions:
        out |= {s for s in action.option_strings if s.startswith('--')}
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                out |= _options(sub)
    return out


@pytest.mark.slow
def test_every_vcav_command_of_the_docs_parses(monkeypatch):
    import pytest

    from virtual_cavity.cli import _parser
    from virtual_cavity.sim.config import load_scenario

    text = '\n'.join((ROOT / page).read_text() for page in PAGES)
    commands = re.findall(r'^    \.venv/bin/vcav (.*?)(?:\s+#.*)?$', text, re.M)
    assert len(commands) > 15
    for cmd in commands:
        argv = cmd.split()
        if argv == ['--help']:
            continue
        try:
            args = _parser().parse_args(argv)
        except SystemExit:
            pytest.fail(f'{PAGES}: `vcav {cmd}` is not a valid command line')
        if args.command == 'run' and not args.scenario.endswith('.yaml'):
            load_scenario(args.scenario)             # a scenario that exists
    # every --option these pages name is one of vcav's (or of the tools it names beside it)
    others = {'--params-file', '--ros-args',          # ROS 2 nodes
              '--nthreads', '--nworkers',             # dask worker
              '--tuner-lead', '--tuner-batch',        # benchmarks/ros_lockstep.py
              '--no-lost-messages',                   # ros2 topic echo
              '--no-daemon', '--spin-time',           # ros2 node list
              '--delays-us',                          # python -m ...analysis.tuner_study
              '--trees', '--kinds', '--rounds',       # benchmarks/node_discovery_time.py
              '--write'}                              # the generators (summary_table)
    unknown = set(re.findall(r'(?<![\w-])--[a-z][a-z0-9-]*', text)) - _options(_parser()) - others
    assert not unknown, f'{PAGES} name options vcav does not have: {sorted(unknown)}'
