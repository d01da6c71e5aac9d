"""The documentation site builds with ``mkdocs build --strict``: every page of the nav exists, no
link is broken, the API pages (mkdocstrings) render; any warning fails the build."""
import importlib.util
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

# the build takes 7-9 s on a loaded 2-core machine: the slow tier
pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(importlib.util.find_spec('mkdocs') is None,
                                 reason='mkdocs is not importable (pip install -e .[docs])')]


def test_the_site_builds_strict(tmp_path):
    out = tmp_path / 'site'
    proc = subprocess.run([sys.executable, '-m', 'mkdocs', 'build', '--strict', '-d', str(out)],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-4000:]
    assert 'WARNING' not in proc.stderr, proc.stderr[-4000:]
    # the README's front door points at pages that are in the site
    for page in ('running', 'realtime', 'nodes', 'configuration', 'testing', 'layout'):
        assert (out / page / 'index.html').is_file(), page
    api = (out / 'api' / 'virtual_cavity.sim' / 'index.html').read_text()
    assert 'id="virtual_cavity.sim.engine.run_inprocess"' in api
    ctl = (out / 'api' / 'llrf_controller' / 'index.html').read_text()
    assert 'id="llrf_controller.adrc.RfAdrc"' in ctl


def test_the_api_pages_are_the_generated_ones_and_hold_every_module():
    from virtual_cavity import api_pages as AP
    listed = set()
    for pkg in AP.PACKAGES:
        assert AP.page_path(pkg).read_text() == AP.page(pkg), (
            f'{AP.page_path(pkg)}: regenerate: python -m virtual_cavity.api_pages --write')
        listed |= set(AP.modules(pkg))
    on_disk = set()
    for top in ('virtual_cavity', 'llrf_controller', 'tuner_controller'):
        for f in (ROOT / top).rglob('*.py'):
            parts = f.relative_to(ROOT).with_suffix('').parts
            if any(x.startswith('_') and x != '__init__' for x in parts):
                continue
            on_disk.add('.'.join(parts[:-1] if parts[-1] == '__init__' else parts))
    assert on_disk == listed, sorted(on_disk ^ listed)
