"""The commands of the docs work when pasted in order: every recording a command reads
(``out/NAME/...``) is written by an earlier command of the same page (``--out out/NAME``) or by
``make demo`` (its ``--out`` in the Makefile)."""
import re
import shlex
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PAGES = sorted([p for p in (ROOT / 'docs').glob('*.md')] + [ROOT / 'README.md'])
#: a path under out/ a command reads: a positional argument, or a parameter's value
READ = re.compile(r'(?:^|=)(out/[^/\s]+)')


def make_demo_out() -> str:
    """The directory ``make demo`` writes (its ``--out``, from the Makefile)."""
    text = (ROOT / 'Makefile').read_text()
    block = text.split('\ndemo:', 1)[1].split('\n\n', 1)[0]
    return re.search(r'--out\s+(\S+)', block).group(1)


def commands(page: Path):
    """The shell commands of ``page``'s code blocks (4-space indented lines, a line ending in
    a backslash continued on the next) that run vcav."""
    lines = page.read_text().splitlines()
    n = 0
    while n < len(lines):
        first, line = n + 1, lines[n]
        while line.endswith('\\') and n + 1 < len(lines):
            n += 1
            line = line[:-1] + ' ' + lines[n].strip()
        n += 1
        if line.startswith('    ') and re.search(r'\bvcav\b', line):
            cmd = line.split('#', 1)[0].strip().rstrip('&').strip()
            if cmd:
                yield first, shlex.split(cmd)


def missing_inputs(page: Path, made=()) -> list[str]:
    """Inputs under out/ that no earlier command of ``page`` (nor ``made``) writes."""
    written = set(made)
    bad = []
    for n, argv in commands(page):
        outs = {argv[i + 1].rstrip('/') for i, a in enumerate(argv[:-1]) if a == '--out'}
        for i, a in enumerate(argv):
            if i and argv[i - 1] == '--out':
                continue
            for m in READ.finditer(a):
                if m.group(1) not in written:
                    bad.append(f'{page.name}:{n}: reads {m.group(1)}, which no earlier command '
                               f'writes')
        written |= outs
    return bad


def test_make_demo_out_parsed():
    assert make_demo_out().startswith('out/')


def test_each_read_recording_is_written_before():
    demo = make_demo_out()
    bad = [b for p in PAGES for b in missing_inputs(p, made=(demo,))]
    assert not bad, '\n'.join(bad)


def test_the_check_finds_a_missing_recording(tmp_path):
    page = tmp_path / 'p.md'
    page.write_text('    .venv/bin/vcav replay out/s5/bag --out out/s5_again\n'
                    '    .venv/bin/vcav run 5 --out out/s5\n'
                    '    .venv/bin/vcav report out/s5/bag\n')
    assert missing_inputs(page) == ['p.md:1: reads out/s5, which no earlier command writes']


def test_documented_files_exist():
    # files the commands name as parameters (config/..., examples/...) are in the repository
    for page in PAGES:
        for n, argv in commands(page):
            for a in argv:
                if re.match(r'(config|examples)/\S+\.(ya?ml|py)$', a):
                    assert (ROOT / a).is_file(), f'{page.name}:{n}: {a} does not exist'


def test_a_command_continued_on_the_next_line_is_read_whole(tmp_path):
    page = tmp_path / 'p.md'
    page.write_text('    vcav run cryomodule --out out/cm \\\n'
                    "        --set 'cryomodule.shared_bag_path=out/s1/bag'\n")
    assert [a for _n, a in commands(page)] == [
        ['vcav', 'run', 'cryomodule', '--out', 'out/cm', '--set',
         'cryomodule.shared_bag_path=out/s1/bag']]
    assert missing_inputs(page) == ['p.md:1: reads out/s1, which no earlier command writes']
