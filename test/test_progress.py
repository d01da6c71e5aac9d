"""Progress of long work (virtual_cavity.sim.progress): the distributed `vcav run` and `vcav
replay` (followed on /clock by virtual_cavity.orchestration.clock_watch), `vcav report` and `vcav
paper`; in a log a line every LOG_INTERVAL_S (0 here: at every update), none with --quiet.

The ROS tests use ROS_DOMAIN_ID 226-227 with discovery on LOCALHOST.
"""
import re

import pytest

from virtual_cavity.cli import main
from virtual_cavity.sim import progress

#: the tier (pytest.ini): these tests start ROS 2 node processes
pytestmark = pytest.mark.ros

DURATION = 0.15
STEPS = 15_000


def _counts(text: str, desc: str) -> list[tuple[int, int]]:
    """(done, total) of every progress line of ``desc`` in ``text``."""
    return [(int(a), int(b)) for a, b in
            re.findall(rf'^{re.escape(desc)}: (\d+)/(\d+) \w+s \(\d+ %\)', text, re.M)]


@pytest.fixture(scope='module')
def run_dir(tmp_path_factory):
    """A distributed run of scenario 1 with progress in a log (every update shown)."""
    mp = pytest.MonkeyPatch()
    mp.setattr(progress, 'LOG_INTERVAL_S', 0.0)
    mp.setenv('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    out = tmp_path_factory.mktemp('progress') / 'run'
    import io
    import contextlib
    err, std = io.StringIO(), io.StringIO()
    try:
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(std):
            rc = main(['run', '1', '--duration', str(DURATION), '--out', str(out), '--domain',
                       '226', '--no-open-loop', '--no-figures'])
    finally:
        mp.undo()
    assert rc == 0, err.getvalue()
    return out, err.getvalue(), std.getvalue()


def test_a_distributed_run_shows_its_progress_during_the_run(run_dir):
    out, err, _ = run_dir
    seen = _counts(err, 'scenario 1')
    assert seen, err
    assert all(total == STEPS for _, total in seen)
    # during the run (followed on /clock, every 100 steps), not only at its end
    assert any(0 < done < STEPS for done, _ in seen), seen
    assert [d for d, _ in seen] == sorted(d for d, _ in seen)
    assert seen[-1] == (STEPS, STEPS)
    assert (out / 'distributed' / 'logs' / 'progress.log').is_file()


def test_a_distributed_run_lists_what_it_wrote(run_dir):
    out, _, printed = run_dir
    listed = re.search(rf'outputs in {re.escape(str(out))}/ \((.*)\)', printed).group(1)
    written = {p.name + ('/' if p.is_dir() else '') for p in out.iterdir()}
    assert set(listed.split(', ')) == written and 'distributed/' in written


def test_a_quiet_distributed_run_shows_none(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(progress, 'LOG_INTERVAL_S', 0.0)
    monkeypatch.setenv('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    out = tmp_path / 'quiet'
    assert main(['run', '1', '--duration', '0.02', '--out', str(out), '--domain', '227',
                 '--no-open-loop', '--no-figures', '--no-bag', '--quiet']) == 0
    assert not _counts(capsys.readouterr().err, 'scenario 1')
    assert not (out / 'distributed' / 'logs' / 'progress.log').exists()   # no watcher


def test_a_replay_shows_its_progress_during_the_replay(run_dir, tmp_path, capsys, monkeypatch):
    out, _, _ = run_dir
    monkeypatch.setattr(progress, 'LOG_INTERVAL_S', 0.0)
    monkeypatch.setenv('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    # paced at 0.02 x real time: 7.5 s of wall time to follow (the /clock watcher is a process
    # of its own, best effort: on a loaded machine its start and discovery took over 3 s, and
    # at 0.05 x it saw only the end)
    assert main(['replay', str(out / 'bag'), '--out', str(tmp_path / 'rep'), '--domain', '226',
                 '--real-time-factor', '0.02']) == 0
    seen = _counts(capsys.readouterr().err, 'replay of bag')
    assert seen and all(total == STEPS for _, total in seen)
    assert any(0 < done < STEPS for done, _ in seen), seen
    assert seen[-1] == (STEPS, STEPS)
    assert main(['replay', str(out / 'bag'), '--out', str(tmp_path / 'rep_quiet'), '--domain',
                 '227', '--quiet']) == 0
    assert not _counts(capsys.readouterr().err, 'replay of bag')


def test_a_report_shows_the_messages_read(run_dir, tmp_path, capsys, monkeypatch):
    out, _, _ = run_dir
    monkeypatch.setattr(progress, 'LOG_INTERVAL_S', 0.0)
    assert main(['report', str(out / 'bag'), '--out', str(tmp_path / 'rep'), '--no-figures']) == 0
    err = capsys.readouterr().err
    read = _counts(err, f'reading {out / "bag"}')
    # every message of the topics the series is built from (all but /clock and /cavity/status)
    from virtual_cavity.storage.bag import bag_info
    total = sum(v['count'] for t, v in bag_info(out / 'bag')['topics'].items()
                if t not in ('/clock', '/cavity/status'))
    assert read and read[-1] == (total, total) and len(read) >= 2
    # the compiled reader builds the series with numpy in one pass: no row-by-row phase
    assert not _counts(err, f'building the series of {out / "bag"}')
    assert main(['report', str(out / 'bag'), '--out', str(tmp_path / 'q'), '--no-figures',
                 '--quiet']) == 0
    assert 'reading' not in capsys.readouterr().err


def test_paper_shows_the_runs_done(monkeypatch, capsys):
    from virtual_cavity import logconfig
    from virtual_cavity.paper import runs as P
    from virtual_cavity.paper.specs import build_specs

    logconfig.configure()       # the library logs; the command line shows it on stderr

    monkeypatch.setattr(progress, 'LOG_INTERVAL_S', 0.0)
    specs = build_specs(0.1, (100.0, 50.0), (100.0, 50.0), 'inprocess')

    def fake(spec):      # the bookkeeping of run_all without the runs
        return {'key': spec.key, 'label': spec.label, 'reason': '', 'wall_s': 0.0,
                'sim_s': spec.duration_s, 'engine': 'inprocess', 'status': 'completed'}
    monkeypatch.setattr(P, 'execute', fake)
    res = P.run_all(specs, 1, progress=True)
    assert len(res) == len(specs)
    seen = _counts(capsys.readouterr().err, 'vcav paper')
    assert [d for d, _ in seen] == list(range(1, len(specs) + 1))
    assert {t for _, t in seen} == {len(specs)}
    P.run_all(specs, 1, progress=False)
    assert not _counts(capsys.readouterr().err, 'vcav paper')
