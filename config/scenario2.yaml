# Scenario 2 of the paper: ADRC / PI (RF loop / tuner loop).
# Read on top of config/plant.yaml; pass both with --params-file to run the nodes by hand.
/**:
  ros__parameters:
    scenario:
      name: "2"
      description: "ADRC / PI"
llrf_node:
  ros__parameters:
    algorithm: adrc
tuner_node:
  ros__parameters:
    algorithm: pi
    feedforward: none
