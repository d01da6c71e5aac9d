# Scenario 1 of the paper: PI / PI (RF loop / tuner loop).
# Read on top of config/plant.yaml; pass both with --params-file to run the nodes by hand.
/**:
  ros__parameters:
    scenario:
      name: "1"
      description: "PI / PI"
llrf_node:
  ros__parameters:
    algorithm: pi
tuner_node:
  ros__parameters:
    algorithm: pi
    feedforward: none
