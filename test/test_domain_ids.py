"""The ROS_DOMAIN_IDs of the test modules: no two modules use the same one; and the EPICS
server ports of the tests and benchmarks lie where no DDS participant of any domain binds.

``make test`` runs two modules at the same time (pytest-xdist, ``--dist loadfile``,
docs/testing.md): two ROS 2 tests of different modules may then run at once, and they must not
meet on one domain.  The tests of one module run one after the other, so a module may use a
domain in several tests.  The check reads the domains written in the tests' sources, in the
forms they are written in (``domain_id=N``, ``H.env(N)``, ``'--domain', 'N'``, ...); a new
form of writing one must be added to ``FORMS``.

Fast DDS (the RTPS defaults: port base 7400, domain gain 250, participant gain 2) binds UDP
ports 7400 + 250 d .. 7400 + 250 d + 249 for domain d, one unicast pair per participant on the
host: a CA server port in that range is taken by the third participant of that domain as soon
as one runs (15164 was: domain 31), and the IOC is then never found by a search.  Every port at
or above 7400 is in some domain's range (d = 0 .. 232), so the EPICS ports stay below it.
"""
import re
from pathlib import Path

TEST_DIR = Path(__file__).resolve().parent
BENCH_DIR = TEST_DIR.parent / 'benchmarks'
#: the first UDP port of Fast DDS (domain 0), and the ports each further domain takes
DDS_PORT_BASE, DDS_DOMAIN_GAIN = 7400, 250
#: how the tests and benchmarks write their EPICS server ports (the numbers after ``=`` or
#: ``'ca_port':``)
PORT_FORMS = (r"(?m)^(?:CA|PVA)\w*(?:,\s*(?:CA|PVA)\w*)*\s*=\s*(\d[\d, ]*)$",
              r"'(?:ca|pva|pva_udp)_port':\s*(\d+)")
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


def epics_ports_by_file(dirs=None) -> dict[int, set[str]]:
    """{EPICS server port: the files (test modules, benchmarks) that declare it}."""
    uses: dict[int, set[str]] = {}
    for d in dirs or (TEST_DIR, BENCH_DIR):
        for f in sorted(Path(d).glob('*.py')):
            if f.name == Path(__file__).name:
                continue
            for form in PORT_FORMS:
                for m in re.finditer(form, f.read_text()):
                    for port in re.findall(r'\d+', m.group(1)):
                        uses.setdefault(int(port), set()).add(f.name)
    return uses


def dds_domain_of(port: int) -> int | None:
    """The ROS domain whose Fast DDS ports include ``port`` (None below the base)."""
    return None if port < DDS_PORT_BASE else (port - DDS_PORT_BASE) // DDS_DOMAIN_GAIN


def test_epics_ports_are_below_every_dds_domain_and_not_shared():
    uses = epics_ports_by_file()
    in_dds = {p: (dds_domain_of(p), sorted(f)) for p, f in uses.items() if dds_domain_of(p) is not None}
    assert not in_dds, f'EPICS ports in a DDS domain\'s range (port: (domain, files)): {in_dds}'
    shared = {p: sorted(f) for p, f in uses.items() if len(f) > 1}
    assert not shared, shared
    # the forms find the ports of the EPICS tests and benchmarks (not an empty check)
    found = set().union(*uses.values())
    assert {'test_epics.py', 'test_epics_cryomodule.py', 'epics_cost.py', 'epics_watch_cost.py',
            'cryomodule_epics_cost.py'} <= found, found


def test_the_port_check_finds_a_port_in_a_dds_domain(tmp_path):
    """The check can fail: the port test_epics.py had (15164, domain 31's third participant's
    metatraffic port, which ``ss -ulpn`` shows bound by it) is found in domain 31."""
    (tmp_path / 'test_a.py').write_text("CA_PORT, PVA_PORT, PVA_UDP_PORT = 15164, 15175, 15176\n")
    (tmp_path / 'b.py').write_text("PORTS = {'ca_port': 7064, 'pva_port': 7075}\n")
    uses = epics_ports_by_file([tmp_path])
    assert uses == {15164: {'test_a.py'}, 15175: {'test_a.py'}, 15176: {'test_a.py'},
                    7064: {'b.py'}, 7075: {'b.py'}}
    assert [dds_domain_of(p) for p in (15164, 7399, 7400, 7649, 7650)] == [31, None, 0, 0, 1]
