# Scenario 5 of the paper: ADRC / PI + adaptive feedforward (RF loop / tuner loop).
# Read on top of config/plant.yaml; pass both with --params-file to run the nodes by hand.
/**:
  ros__parameters:
    scenario:
      name: "5"
      description: "ADRC / PI + adaptive feedforward"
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
    algorithm: pi
    feedforward: aff
