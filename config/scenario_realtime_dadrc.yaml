# Real-time mode with a delay-compensated tuner: scenario 1's RF loop (PI), the tuner an ADRC
# whose observer knows the loop delay (dadrc, tuner_controller/dadrc.py) at 1 kHz over ROS 2
# (vcav run realtime_dadrc --real-time).  Read on top of config/plant.yaml.
#
# The delay it assumes, 414 us, is the 114 us piezo delay plus the median tuner latency measured
# over ROS 2 here (about 0.3 ms, README "Real-time mode").  Linearised at 1 kHz
# (analysis/loop_analysis.py), the loop is stable for any latency from 0 to 8 ms with a phase
# margin of about 100 deg and a stationary detuning RMS of 1.7-2.0 Hz, where the PI of the
# scenario 'realtime' (gains x 0.3) goes unstable beyond 2.3 ms and the paper's PI is unstable
# at 1 kHz already without latency; test/test_realtime.py checks it with the in-process loop
# at constant latencies.
/**:
  ros__parameters:
    scenario:
      name: "realtime_dadrc"
      description: "PI / delay-aware ADRC at 1 kHz over ROS 2 (delay 414 us assumed)"
    # the paper's reading of the amplifier, as scenario 1
    amplifier:
      bandwidth_hz: 0.0
      saturation_power_w: 0.0
      latency_samples: 0
llrf_node:
  ros__parameters:
    setpoint_ramp_s: 0.1
    algorithm: pi
tuner_node:
  ros__parameters:
    enable_s: 0.12
    algorithm: dadrc
    feedforward: none
    rate_divider: 100
    delay_source: value
    delay_value_s: 414.0e-6
