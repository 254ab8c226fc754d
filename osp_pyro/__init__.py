"""osp-pyro: the OSP pedestrian model (Anderson, Vasudevan, Johnson-Roberson 2020) as a Pyro model.

The model side: data, geometry, learned functions, parameters and the Pyro
model. Inference algorithms live in the separate ``inference`` package, which
this package never imports.
"""
__version__ = "0.1.0"
