# Real-time mode: scenario 1 (PI / PI) with the tuner loop at 1 kHz over ROS 2
# (vcav run realtime --real-time).  Read on top of config/plant.yaml.
#
# The paper's tuner PI (kp 0.55 V/Hz, ki 20 V/(Hz s)) was designed for a tuner sampled with the
# RF loop at 100 kHz and a loop delay of 114 us.  Over ROS 2 the answer comes back later: the
# publish/reply latency measured here is about 0.2-0.3 ms at 10 kHz, and the loop is sampled
# at 10 kHz (or 1 kHz).  Measured in-process with the latency emulated (docs/distributed.md,
# "Real-time mode"): with the paper's gains the loop is unstable from 0.3 ms of latency on at
# 10 kHz (and at 1 kHz already without); with both gains x 0.3 it is stable at 10 kHz and 1 kHz
# up to 1 ms of latency (detuning RMS 1.6-2.8 Hz against 1.05 Hz of the lockstep run).
/**:
  ros__parameters:
    scenario:
      name: "realtime"
      description: "PI / PI, tuner at 1 kHz over ROS 2, gains x 0.3 for its latency"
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
    algorithm: pi
    feedforward: none
    # 1 kHz: at 10 kHz (rate_divider 10) the tuner node's answers (rclpy, about 100 us of CPU
    # each) take most of a core of this 2-core machine and come back late (README)
    rate_divider: 100
    kp: 0.165
    ki: 6.0
