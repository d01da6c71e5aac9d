"""What both controller packages build on (a layer below ``llrf_controller`` and
``tuner_controller``, above the physics): the discrete PI's gains and frequency response
(:mod:`.eq1`, the paper's Eq. 1; the loops themselves run in the compiled kernels) and
the design helpers of the extended state observers (:mod:`.eso`: the observer gains from a pole,
the zero-order-hold discretisation)."""
