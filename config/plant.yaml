# virtual_cavity plant: 9-cell TESLA cavity, 1.3 GHz, CW (ROS 2 parameter-file form).
#
# Every value is SI with its unit in the name.  "paper" = stated by the source paper
# (../shared/seed, Jugo et al.); "assumed" / "calibrated" = our choice, with the reason here and
# in docs/model.md.  The `/**` section is shared by every node: the controllers are model based
# (ADRC needs B0, the AFF needs the piezo path), so they read the same plant description.
/**:
  ros__parameters:
    use_sim_time: true
    # RF sample period [s] (paper: Ts = 1e-5 s for the PI of Eq. 1)
    ts_s: 1.0e-5
    electrical:
      f_rf_hz: 1.3e9              # paper
      q0: 5.0e10                  # paper (QL << Q0; the coupler: beta = Q0/Q_ext = 2499, wall loss 1.8 W at 9 MV)
      # assumed: loaded Q of a CW TESLA cavity (DESY/HZB CW literature: 1e7 .. 4e7 and above);
      # f_half = f_rf / (2 QL) = 32.5 Hz, w_half = 204 rad/s; 5x below the beam-matched QL of
      # the beam scenario (docs/model.md "Choice of QL and m")
      ql: 2.0e7
      r_over_q_ohm: 900.0         # paper (TESLA: 1036 linac / 518 circuit; 900 is kept)
      r_over_q_convention: linac  # assumed: 900 is nearer the linac value 1036 than 518
      length_m: 1.038             # 9 cells x lambda/2 at 1.3 GHz: E = |V| / 1.038 m
      # assumed/calibrated: coupler ratio m, so that B0 = R_L w_half / m = 4.99e9 V/s per drive
      # unit: the paper's RF PI (Kp 2e-6, Ki 5e-3, Ts 1e-5) is then critically damped
      # (zeta = 1.0, docs/model.md "Choice of QL and m")
      coupler_ratio: 368.0
      detuning_offset_hz: 0.0     # extra static detuning [Hz] (slow tuner mis-set)
      # assumed: the motor tuner pre-tunes the cavity so that the static Lorentz detuning at
      # this field [V] is cancelled (the paper does not say how its 600 Hz are handled)
      pretune_field_v: 9.0e6
      # medium-field Q-slope 1/Q0(E) = (1/q0)(1 + (E/q0_slope_field_mv_m)^2) [MV/m]; 0 = none
      # (off: the paper's Q0 = 5e10 at every field; docs/model.md "Q-slope and quench")
      q0_slope_field_mv_m: 0.0
    mechanics:
      # 20 modes.  Modes 1-4: paper's Table 2, omega_n read as rad/s (41.7, 93.7, 171.7,
      # 193.5 Hz; read as Hz the stated tuner PI is unstable with the 114 us delay), damping
      # read as the damping ratio zeta.  Modes 5-20 are not in the paper: assumed 250 Hz .. 1 kHz.
      omega_n_rad_s: [262.0, 589.0, 1079.0, 1216.0, 1570.796, 1759.292, 1979.203, 2199.115,
        2450.442, 2701.77, 2984.513, 3267.256, 3581.416, 3895.575, 4272.566, 4649.557,
        5026.548, 5434.955, 5843.362, 6283.185]
      damping_ratio: [0.0025, 0.0045, 0.0036, 0.0047, 0.004, 0.005, 0.004, 0.006, 0.005,
        0.004, 0.006, 0.005, 0.004, 0.006, 0.005, 0.004, 0.006, 0.005, 0.004, 0.006]
      # Hz/(MV/m)^2.  Modes 1-4: paper (0.5 each: 150 Hz at 9 MV).  Modes 5-20: calibrated so
      # that the sum is 7.982 Hz/(MV/m)^2 -> static LFD = -600 Hz at 9 MV (paper: "about 600 Hz")
      lorentz_hz_per_mv_m2: [0.5, 0.5, 0.5, 0.5, 0.37386, 0.37386, 0.37386, 0.37386, 0.37386,
        0.37386, 0.37386, 0.37386, 0.37386, 0.37386, 0.37386, 0.37386, 0.37386, 0.37386,
        0.37386, 0.37386]
      # Hz/V.  Modes 1-4: paper.  Modes 5-20: assumed small, alternating sign (non-collocated)
      piezo_hz_per_v: [-0.008, 0.048, -0.052, 0.038, 0.01, -0.01, 0.01, -0.01, 0.01, -0.01,
        0.01, -0.01, 0.01, -0.01, 0.01, -0.01, 0.01, -0.01, 0.01, -0.01]
      # assumed: microphonics drive the paper's 4 "main" modes with equal force
      microphonics_weight: [1.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
        0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    piezo:
      delay_s: 1.14e-4            # paper: 114 us (11.4 samples, exact fractional delay)
      lag_s: 0.0                  # optional first-order lag [s]
      v_min: -200.0               # assumed actuator range [V]
      v_max: 200.0
      # assumed/calibrated quasi-static piezo path k / (1 + s / (2 pi f_c)): high-frequency gain
      # b = k 2 pi f_c = 4456 Hz/s per V = 28000 rad/s^2 per V, the paper's tuner-ADRC
      # B0 = 3.5714e-5 read as 1/b ("relative order one"); static gain 4 Hz/V (typical)
      static_hz_per_v: 4.0
      corner_hz: 177.3
    microphonics:
      enabled: true
      source: model               # model (seeded noise + line) or bag (replay a recorded run's)
      bag_path: ""                # with source: bag, the bag directory of the recorded run
      rms_hz: 1.7                 # paper: RMS 1.7 Hz, "within -5..5 Hz" = Gaussian, 3 sigma
      line_hz: 80.0               # paper: a pure 80 Hz line
      line_amplitude_hz: 2.0      # assumed (the paper gives no amplitude)
      line_phase_deg: 0.0
    # assumed: a CW solid-state amplifier (docs/model.md "RF amplifier"): 3.8 kW saturated
    # output, the rating of the LCLS-II SSAs that drive one 9-cell TESLA cavity each in CW
    # (3.4x the 1.13 kW needed at 9 MV here); Rapp AM/AM curve (smoothness 2: 4.5 % power
    # compression, 0.20 dB, output-referred at 1.13 kW); bandwidth of a few MHz (its low pass
    # settles within one 10 us sample; its end-of-step value is applied over the step, a lead of
    # half a sample at kHz bandwidths: docs/model.md "RF amplifier"); one sample of loop
    # latency (a digital controller clocked at Ts answers the sample of t_k from t_k+1; the
    # ADC-FPGA-DAC chain of a MicroTCA.4 LLRF takes about 1 us, within it).  The paper's
    # reading (ideal amplifier) is what `vcav paper` runs.
    amplifier:
      bandwidth_hz: 1.0e6         # -3 dB bandwidth [Hz] (0 = ideal)
      saturation_power_w: 3800.0  # saturated output power [W] (0 = use saturation)
      saturation: 0.0             # saturation in drive units (only with saturation_power_w 0)
      rapp_smoothness: 2.0        # Rapp AM/AM smoothness p (0 = tanh curve)
      latency_samples: 1          # loop latency in whole samples
    beam:
      current_a: 0.0              # DC beam current [A] (0 = no beam)
      on_s: 0.0
      off_s: 0.0
      phase_deg: 180.0            # on crest: the beam is accelerated (takes power from the field)
    quench:
      field_mv_m: 0.0             # quench gradient [MV/m] (0 = no quench)
      dwell_s: 0.0                # time at or above it before the quench starts [s]
      time_s: 1.0e-3              # assumed: collapse time of Q0 [s]
      q0_quenched: 1.0e7          # assumed: Q0 with a normal-conducting zone
    # The LLRF's front end: what the controllers measure (docs/model.md "Measurement chain").
    # Defaults of the order of a modern CW LLRF system (sources in docs/model.md).
    measurement:
      ideal: false                # true: the controllers get the plant's truth (the paper's reading)
      reference_field_v: 9.0e6    # the operating point the noise levels refer to [V]
      # receiver noise, complex RMS per sample relative to the channel's level at the operating
      # point: -150 dBc/Hz (probe) and -140 dBc/Hz (forward, reflected) over the 50 kHz band
      # of the 100 kHz sampling: sqrt(1e-15 x 5e4) = 7.07e-6, sqrt(1e-14 x 5e4) = 2.24e-5
      probe_noise_rel_rms: 7.07e-6
      forward_noise_rel_rms: 2.24e-5
      reflected_noise_rel_rms: 2.24e-5
      adc_bits: 0                 # ADC resolution [bits] (0 = no quantisation)
      adc_headroom: 1.5           # ADC full scale / the channel's level at the operating point
      # assumed calibration errors of the directional couplers, uncorrected:
      # forward_m = a F + b R, reflected_m = c F + d R (magnitude [1], phase [deg]);
      # they bias the detuning estimate by about -f_half (Im a + Im b) = -1.7 Hz at the flat top
      cal_a_mag: 1.02
      cal_a_deg: 1.5
      cal_b_mag: 0.05
      cal_b_deg: 30.0
      cal_c_mag: 0.05
      cal_c_deg: -120.0
      cal_d_mag: 0.97
      cal_d_deg: -2.0
      detuning_filter_hz: 1.0e4   # low pass of the detuning estimate [Hz] (0 = none): 11.5 us delay
      min_field_v: 5.0e5          # below this measured field the estimates hold [V]
    run:
      seed: 1                     # seed of the microphonics and of the receivers' noise
      duration_s: 1.0             # default duration of `vcav run` [s]
      settle_s: 0.3               # metrics window starts here [s] (after the 0.1 s ramp)
      divergence_field_factor: 3.0
      divergence_detuning_hz: 1.0e5
      # the piezo at a voltage limit on more than this much time within the last 3x this
      # (a sliding window) = unstable (a limit cycle) [s]
      saturation_limit_s: 0.02
      # the verdict of a completed run over its metrics window (docs/model.md "Run status"):
      # the piezo command on a rail, or the amplifier compressed by more than
      # compression_limit_db, on more than saturation_fraction of the window = saturated [1];
      # 1 dB: the usual "P1dB" compression point of an amplifier (the default 3.8 kW SSA at the
      # 1.13 kW of 9 MV is compressed by 0.20 dB)
      saturation_fraction: 0.05
      compression_limit_db: 1.0
      # detuning RMS above this x the open-loop twin's (same seed, tuner loop open) = limit_cycle
      limit_cycle_factor: 3.0
      # a real-time run that left more than this fraction of the tuner's samples unanswered =
      # degraded [1]
      unanswered_fraction: 0.05
