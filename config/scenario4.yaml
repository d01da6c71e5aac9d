# Scenario 4 of the paper: PI / ADRC (RF loop / tuner loop).
# Read on top of config/plant.yaml; pass both with --params-file to run the nodes by hand.
/**:
  ros__parameters:
    scenario:
      name: "4"
      description: "PI / ADRC"
llrf_node:
  ros__parameters:
    algorithm: pi
tuner_node:
  ros__parameters:
    algorithm: adrc
    feedforward: none
