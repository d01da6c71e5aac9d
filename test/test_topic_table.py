"""The topic table of the documentation is the one generated from lockstep/topics.py."""
from pathlib import Path

from virtual_cavity.lockstep import topic_table as TT
from virtual_cavity.lockstep import topics as T

ROOT = Path(__file__).resolve().parents[1]


def test_every_copy_is_the_generated_table():
    for copy in TT.COPIES:
        text = (ROOT / copy).read_text()
        assert TT.current(text) == TT.block(), (
            f'{copy}: the topic table differs from lockstep/topics.py; regenerate it: '
            'python -m virtual_cavity.lockstep.topic_table --write')


def test_every_topic_is_described_and_in_the_table():
    missing = [t for t in T.TYPES if t not in T.DESCRIPTIONS]
    assert not missing, f'topics without a description in topics.DESCRIPTIONS: {missing}'
    assert set(T.DESCRIPTIONS) <= set(T.TYPES), 'a description of a topic not in topics.TYPES'
    rows = TT.markdown().splitlines()[2:]
    assert [r.split('`')[1] for r in rows] == list(T.TYPES)
    for topic, fid in T.FRAME_IDS.items():
        assert f'| `{topic}` | `{T.TYPES[topic]}` |' in TT.markdown()
        assert f'| `{fid}` |' in next(r for r in rows if r.startswith(f'| `{topic}` '))


def test_rewrite_puts_the_table_in_place_of_an_old_one(tmp_path):
    f = tmp_path / 'x.md'
    f.write_text(f'before\n{TT.BEGIN}\n| old |\n{TT.END}\nafter\n')
    assert TT.rewrite(f) is True
    assert f.read_text() == f'before\n{TT.block()}\nafter\n'
    assert TT.rewrite(f) is False
    f.write_text('no block')
    try:
        TT.rewrite(f)
    except ValueError as e:
        assert 'x.md' in str(e)
    else:
        raise AssertionError('no ValueError')
