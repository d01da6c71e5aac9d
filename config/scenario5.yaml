# Scenario 5 of the paper: ADRC / PI + adaptive feedforward (RF loop / tuner loop).
# Read on top of config/plant.yaml; pass both with --params-file to run the nodes by hand.
/**:
  ros__parameters:
    scenario:
      name: "5"
      description: "ADRC / PI + adaptive feedforward"
llrf_node:
  ros__parameters:
    algorithm: adrc
tuner_node:
  ros__parameters:
    algorithm: pi
    feedforward: aff
