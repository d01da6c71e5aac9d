"""`vcav calibrate`: each calibration step against its target, and the configuration against it."""
import math

import pytest

from virtual_cavity.analysis import calibrate as C
from virtual_cavity.cli import main
from virtual_cavity.sim.config import load_scenario
from virtual_cavity.model.mechanics import piezo_hf_gain_hz_per_s_v


@pytest.fixture(scope='module')
def res():
    return C.calibrate()


@pytest.mark.slow
def test_every_configured_value_equals_its_calibration(res):
    bad = [k for k, v in res.items() if not v['ok']]
    assert not bad, bad


@pytest.mark.slow
def test_lorentz_couplings_give_600_hz_at_9_mv(res):
    L = res['lorentz']
    assert L['sum_hz_per_mv_m2'] == pytest.approx(600.0 / (9.0 / 1.038) ** 2, rel=1e-12)
    assert L['calibrated_each_hz_per_mv_m2'] == pytest.approx((7.98105 - 2.0) / 16, rel=1e-4)
    assert L['config_static_lfd_hz'] == pytest.approx(-600.0, abs=0.1)


@pytest.mark.slow
def test_microphonics_scale_gives_1p7_hz_and_mode_shares(res):
    M = res['microphonics']
    assert M['stationary_rms_check_hz'] == pytest.approx(1.7, rel=1e-9)
    assert M['modes'] == [1, 2, 3, 4]
    # equal force: stationary variance ~ omega / zeta, modes 3 and 4 carry 71 %
    assert sum(M['variance_share'][2:]) == pytest.approx(0.703, abs=0.01)


@pytest.mark.slow
def test_piezo_b_from_the_tuner_adrc_b0(res):
    B = res['piezo_b']
    assert B['calibrated_b_hz_per_s_v'] == pytest.approx(1 / 3.5714e-5 / (2 * math.pi), rel=1e-12)
    assert B['calibrated_b_hz_per_s_v'] == pytest.approx(4456.37, abs=0.01)


@pytest.mark.slow
def test_piezo_static_gain_from_the_350_hz_bandwidth(res):
    K = res['piezo_k']
    assert K['calibrated_k_hz_per_v'] == pytest.approx(4.1185, abs=1e-3)
    assert K['calibrated_corner_hz'] == pytest.approx(172.21, abs=0.05)
    # the configured k = 4 Hz/V is within the 1 % tolerance of the figure
    assert K['config_design_crossover_hz'] == pytest.approx(347.4, abs=0.2)
    sc = load_scenario(1)
    b = piezo_hf_gain_hz_per_s_v(sc.plant.piezo)
    assert C.design_crossover_of(sc, K['calibrated_k_hz_per_v'], b) == pytest.approx(350.0, abs=0.5)
    # crossover grows with k towards Kp b / (2 pi); no k reaches above it
    assert K['crossover_limit_k_to_inf_hz'] == pytest.approx(0.55 * 4456.37 / (2 * math.pi), rel=1e-6)


@pytest.mark.slow
def test_a_mis_set_piezo_gain_is_reported():
    sc = load_scenario(1, {'piezo.static_hz_per_v': 20.0, 'piezo.corner_hz': 35.46})
    assert not C.piezo_k_step(sc)['ok']
    assert C.piezo_b_step(sc)['ok']                 # b = 20 * 2 pi * 35.46 is unchanged


@pytest.mark.slow
def test_rf_coupler_ratio_for_a_critically_damped_pi(res):
    R = res['rf_m']
    assert R['calibrated_m_discrete'] == pytest.approx(383.0, abs=0.5)
    assert R['calibrated_m_continuous'] == pytest.approx(383.4, abs=0.5)
    assert R['config_damping'] == pytest.approx(1.020, abs=0.005)
    assert C.rf_pair_damping(load_scenario(1), R['calibrated_m_discrete'])['damping'] == \
        pytest.approx(1.0, abs=1e-4)
    assert R['margins_pi']['gain_margin_db_scan'] > 20


@pytest.mark.slow
def test_cli_calibrate_check_and_json(tmp_path, capsys):
    out = tmp_path / 'cal.json'
    assert main(['calibrate', '--check', '--json', str(out)]) == 0
    text = capsys.readouterr().out
    assert 'piezo static gain k' in text and 'used for calibration' in text
    assert out.is_file() and '"piezo_k"' in out.read_text()
