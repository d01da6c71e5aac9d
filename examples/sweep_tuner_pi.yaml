# vcav sweep examples/sweep_tuner_pi.yaml --out out/sweep
# The tuner PI's stability map around the paper's operating point (kp 0.55 V/Hz, ki 20 V/(Hz s)),
# scenario 1, over three microphonics seeds: 7 x 6 x 3 = 126 runs of 0.6 s.
scenario: 1
duration_s: 0.6
settle_s: 0.3
mode: grid
parameters:
  tuner_node.kp: {range: [0.1, 3.0], num: 7, scale: log}
  tuner_node.ki: {range: [2.0, 3000.0], num: 6, scale: log}
  /**.run.seed: {values: [1, 2, 3]}
maps: [[tuner_node.kp, tuner_node.ki]]
