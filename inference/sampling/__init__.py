"""OSP sampling: the importance sampler (``sampler.predict_osp``) and the original code's (``compat``).

proposal (bank, q = 1 and gain-h proposals) -> kernel (the step's interaction, fast or reference) ->
vehicles (per-window vehicles, candidate pairs) -> context (options, shared state) -> decisions (the observed
steps' decision posteriors from the weighted draws) -> weights (observed window: one ``inference.importance`` step
per proposal) -> forward (free steps) -> sampler (chunks, workers, predictor, ``window_decisions``) -> compat.
"""
from inference.sampling.compat import predict_osp_compat
from inference.sampling.context import make_context, read_options
from inference.sampling.kernel import INTERACTIONS, fast_interaction, reference_interaction
from inference.sampling.proposal import GAINS
from inference.sampling.sampler import predict_osp, run_chunks, track_decisions, window_decisions

__all__ = ["predict_osp", "predict_osp_compat", "make_context", "read_options", "run_chunks",
           "GAINS", "INTERACTIONS", "fast_interaction", "reference_interaction", "track_decisions",
           "window_decisions"]
