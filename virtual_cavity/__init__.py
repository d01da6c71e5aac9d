"""virtual_cavity: a virtual CW 9-cell TESLA SRF cavity with LLRF and piezo-tuner loops.

The plant (`cavity`, `mechanics`, `piezo`, `microphonics`, `amplifier`, `beam`, composed in
`plant`), the parameters (`params`, `config`), the in-process engine (`engine`) and the
metrics (`metrics`) are plain numpy/scipy.  The ROS 2 adapters live in the `*_node` modules.
"""
__version__ = '0.1.0'
