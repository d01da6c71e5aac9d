# Scenario 3 of the paper: ADRC / ADRC (RF loop / tuner loop).
# Read on top of config/plant.yaml; pass both with --params-file to run the nodes by hand.
/**:
  ros__parameters:
    scenario:
      name: "3"
      description: "ADRC / ADRC"
    # the paper's reading: an ideal amplifier (no power limit, bandwidth or latency).  With the
    # default 3.8 kW amplifier of plant.yaml this start-up (motor pre-tune for 9 MV, piezo loop
    # closed at flat top) cannot reach 9 MV: on the ramp the cavity is up to 450 Hz off
    # resonance and needs 58 kW (docs/model.md "RF amplifier")
    amplifier:
      bandwidth_hz: 0.0
      saturation_power_w: 0.0
      latency_samples: 0
llrf_node:
  ros__parameters:
    # CW start-up: a 0.1 s raised-cosine ramp to 9 MV (a step would ring the mechanical modes
    # with up to 600 Hz through the Lorentz force; docs/model.md "Start-up")
    setpoint_ramp_s: 0.1
    algorithm: adrc
tuner_node:
  ros__parameters:
    # the piezo loop closes once the field is at its flat top (docs/model.md "Start-up")
    enable_s: 0.12
    algorithm: adrc
    feedforward: none
