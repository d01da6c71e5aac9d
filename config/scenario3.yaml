# Scenario 3 of the paper: ADRC / ADRC (RF loop / tuner loop).
# Read on top of config/plant.yaml; pass both with --params-file to run the nodes by hand.
/**:
  ros__parameters:
    scenario:
      name: "3"
      description: "ADRC / ADRC"
llrf_node:
  ros__parameters:
    algorithm: adrc
tuner_node:
  ros__parameters:
    algorithm: adrc
    feedforward: none
