"""The ROS_DOMAIN_IDs of the test modules: no two modules use the same one.

``make test`` runs two modules at the same time (pytest-xdist, ``--dist loadfile``,
docs/testing.md): two ROS 2 tests of different modules may then run at once, and they must not
meet on one domain.  The tests of one module run one after the other, so a module may use a
domain in several tests.  The check reads the domains written in the tests' sources, in the
forms they are written in (``domain_id=N``, ``H.env(N)``, ``'--domain', 'N'``, ...); a new
form of writing one must be added to ``FORMS``.
"""
import re
from pathlib import Path

TEST_DIR = Path(__file__).resolve().parent
#: how the tests write a domain (group 1: the id)
FORMS = (r"domain_id=(\d+)", r"\bH\.env\((\d+)\)", r"\bros_env\((\d+)",
         r"ROS_DOMAIN_ID='(\d+)'", r"setenv\('ROS_DOMAIN_ID', '(\d+)'\)",
         r"\['ROS_DOMAIN_ID'\] = '(\d+)'", r"'--domain',\s*'(\d+)'",
         r"\bdomain(?:, \w+)*\s*=\s*(\d+)", r"_serving\(cmd, (\d+)", r"_vcav_run\(out, (\d+)",
         r"\b_run\(out, (\d+)", r"_start_rogue\([^)]*, (\d+)\)",
         r"\b_run\(\w+, [\d.]+, [^,]+, (\d+)", r"\b_run\(\w+\[\w+\], [\d.]+, [^,]+, (\d+) \+ \w+")


def domains_by_module() -> dict[int, set[str]]:
    """{domain id: the test modules that use it} (ids 0..232, the valid ones)."""
    uses: dict[int, set[str]] = {}
    for f in sorted(TEST_DIR.glob('test_*.py')):
        if f.name == Path(__file__).name:
            continue
        src = f.read_text()
        for form in FORMS:
            for m in re.finditer(form, src):
                if int(m.group(1)) <= 232:
                    uses.setdefault(int(m.group(1)), set()).add(f.name)
    return uses


def test_no_two_modules_use_one_domain():
    uses = domains_by_module()
    shared = {d: sorted(m) for d, m in uses.items() if len(m) > 1}
    assert not shared, shared
    # the forms find the domains of the node tests (not an empty check)
    found = set().union(*uses.values())
    assert {'test_ros_distributed.py', 'test_faults.py', 'test_ros_recording.py',
            'test_ros_parameters.py', 'test_ros_realtime.py', 'test_progress.py',
            'test_ros_cli.py', 'test_rt_publish.py'} <= found, found
    assert len(uses) > 30, sorted(uses)


def test_the_check_finds_a_domain_two_modules_share(tmp_path, monkeypatch):
    """The check can fail: two modules of a copy of the suite that write the same domain."""
    for name, text in (('test_a.py', "run_distributed(sc, 0.01, d, domain_id=77)\n"),
                       ('test_b.py', "env = H.env(77)\n"), ('test_c.py', "env = H.env(78)\n")):
        (tmp_path / name).write_text(text)
    monkeypatch.setitem(globals(), 'TEST_DIR', tmp_path)
    uses = domains_by_module()
    assert uses == {77: {'test_a.py', 'test_b.py'}, 78: {'test_c.py'}}
