"""Sequential Monte Carlo for OSP: ``keyed`` (counter-based noise) -> ``filter`` (the Rao-Blackwellised particle
filter over the decisions, v exact given them) -> ``route`` (``osp-smc``: the filter over each window, then the
osp sampler's forward sampling). Streaming, a filter per live pedestrian, is ``inference.stream``."""
from inference.smc.filter import Draws, Particles, StepInputs
from inference.smc.route import filter_windows, predict_smc, run_smc

__all__ = ["Draws", "Particles", "StepInputs", "filter_windows", "predict_smc", "run_smc"]
