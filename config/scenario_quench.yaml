# Quench: scenario 2 (ADRC / PI) with the Q-slope and a quench gradient just below the flat top.
# The cavity quenches after 0.3 s at or above 8.5 MV/m; the LLRF's quench detector (loaded Q
# from probe and forward) switches the drive off; the run ends with status `quench`.
/**:
  ros__parameters:
    # the default 3.8 kW amplifier of plant.yaml; the start-up it allows (docs/model.md
    # "Start-up with a real amplifier"): the motor tuner sets the resonance at zero field and
    # the piezo loop, closed from t = 0, follows the Lorentz detuning up the ramp (to about
    # +150 V at flat top), and the LLRF limits its drive to 1.2 x the amplifier's saturation
    # drive (3.1 kW) with anti-windup
    scenario:
      name: "quench"
      description: "ADRC / PI, Q-slope and a quench at 8.5 MV/m"
    electrical:
      pretune_field_v: 0.0
      # assumed: medium-field Q-slope, Q0 halved at 20 MV/m (4.2e10 at the 8.7 MV/m flat top)
      q0_slope_field_mv_m: 20.0
    quench:
      # below the 8.67 MV/m of 9 MV: the set point's ramp crosses it at t = 0.091 s, the field
      # (its drive held at llrf_node.drive_limit on the ramp) at t = 0.143 s, as run
      field_mv_m: 8.5
      dwell_s: 0.3                # the quench starts 0.3 s later (a heating defect), t = 0.443 s
      time_s: 1.0e-3              # Q0 collapses to q0_quenched within 1 ms
      q0_quenched: 1.0e7
    run:
      duration_s: 0.6
llrf_node:
  ros__parameters:
    setpoint_ramp_s: 0.1
    algorithm: adrc
    drive_limit: 0.8114           # 1.2 x the saturation drive 0.6762 of the 3.8 kW amplifier
tuner_node:
  ros__parameters:
    enable_s: 0.0
    algorithm: pi
    feedforward: none
