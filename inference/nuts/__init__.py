"""``osp-nuts``, the NUTS reference of one window's posterior: ``whitening`` (the q = 1 and gain-h Kalman posteriors
of v in closed form) -> ``kernel`` (Pyro NUTS on v whitened by q = 1, the decisions summed out, with mode-hop moves
between the whitenings) -> ``route`` (``osp-nuts`` as a prediction route: NUTS, then the osp sampler's forward).
Slow by design, for small window counts; the lab's agreement, SBC and table run it."""
from inference.nuts.kernel import NutsResult, nuts_window
from inference.nuts.route import MAX_WINDOWS, nuts_paths, predict_nuts
from inference.nuts.whitening import GaussianProposal, gain_proposal

__all__ = ["MAX_WINDOWS", "GaussianProposal", "NutsResult", "gain_proposal", "nuts_paths", "nuts_window",
           "predict_nuts"]
