"""`vcav run --external llrf` (the default distributed engine) with the example controller."""
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def test_vcav_run_external_llrf_with_the_example_controller(tmp_path):
    env = dict(os.environ, ROS_DOMAIN_ID='61', ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    ext = subprocess.Popen([sys.executable, str(REPO / 'examples' / 'external_llrf_controller.py')],
                           env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        out = tmp_path / 'run'
        r = subprocess.run([sys.executable, '-m', 'virtual_cavity.cli', 'run', '1', '--external',
                            'llrf', '--duration', '0.02', '--out', str(out), '--no-figures',
                            '--quiet'], env=env, capture_output=True, text=True,
                           timeout=240)
        assert r.returncode == 0, r.stdout + r.stderr
        assert 'waiting for external node(s): llrf' in r.stderr
        doc = json.loads((out / 'metrics.json').read_text())
        assert doc['engine'] == 'distributed' and doc['status'] == 'completed'
        assert doc['metrics']['n_samples'] == 2000
        # the example's own PI (a step to 9 MV) holds the field within 1e-3 over 10-20 ms
        # (measured 9.6e-5 peak; the Lorentz-force ringing of the step limits the phase)
        assert doc['metrics']['amplitude_error_rel_peak'] < 1e-3
        assert doc['metrics']['phase_error_deg_peak'] < 2.0
        assert (out / 'bag' / 'metadata.yaml').is_file()
        # the run says which controller was external, everywhere, and compares it with no
        # open loop of the built-in RF controller
        assert doc['external'] == ['llrf'] and doc['description'] == 'external RF controller / PI'
        assert 'suppression_factor' not in doc['metrics']
        assert doc['open_loop_reference'].startswith('not comparable')
        assert 'scenario 1 (external RF controller / PI)' in r.stdout
        from virtual_cavity.storage.bag import bag_info
        prov = bag_info(out / 'bag')['metadata']['run_provenance']
        assert prov['description'] == 'external RF controller / PI'
    finally:
        ext.send_signal(signal.SIGTERM)
        try:
            ext.wait(timeout=20)
        except subprocess.TimeoutExpired:
            ext.kill()
            ext.wait(timeout=10)
