# Beam loading: scenario 2 (ADRC / PI) with a CW beam switched on at 0.4 s and off at 0.7 s.
# Read on top of config/plant.yaml.  The RF PI on the same beam: --set llrf_node.algorithm=pi.
/**:
  ros__parameters:
    # the default 3.8 kW amplifier of plant.yaml; the start-up it allows (docs/model.md
    # "Start-up with a real amplifier"): the motor tuner sets the resonance at zero field and
    # the piezo loop, closed from t = 0, follows the Lorentz detuning up the ramp (to about
    # +150 V at flat top), and the LLRF limits its drive to 1.2 x the amplifier's saturation
    # drive (3.1 kW) with anti-windup
    scenario:
      name: "beam"
      description: "ADRC / PI, 0.1 mA beam on crest from 0.4 s to 0.7 s"
    beam:
      # assumed: 0.1 mA DC, the design average current of LCLS-II, a CW linac of 9-cell TESLA
      # cavities at 1.3 GHz; the RF component is 2 x 0.1 mA (short bunches).  On crest
      # (180 deg: the beam is accelerated, it takes energy from the field): beam power 0.9 kW at
      # 9 MV, the beam-induced voltage R_L I_b = 1.8 MV (20 % of the field), the forward power in
      # steady state 1.13 -> 1.62 kW (docs/model.md "Beam loading")
      current_a: 1.0e-4
      phase_deg: 180.0
      on_s: 0.4
      off_s: 0.7
    electrical:
      pretune_field_v: 0.0
    run:
      duration_s: 1.0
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
