"""Inference for the OSP model: the public API (dynamax-style: pure functions returning named results).

Predict and forecast::

    predict(method, windows, params, config) -> Prediction            weighted samples [B, K, n_pred, 2]
    forecast(table | windows, params, at=None) -> xarray.Dataset      the same as arrays, with decision posteriors
    to_inference_data(dataset) -> arviz.InferenceData                 (the ``arviz`` extra)
    window_decisions(windows, params) -> DecisionMarginals            P(r_t = i | data), P(q_t = 0 | data)
    sample_discrete(windows, params, v=None)                          infer_discrete draws / the MAP path of (r, q)

Fit and evaluate::

    fit_route(table, method="block-descent" | "svi-map" | "svi-normal") -> RouteFit (.params)
    evaluate(windows, methods, params, config, subsets) -> DataFrame  metrics at 1..5 s
    run_experiment(...) -> ExperimentResult                           the ``osp-pyro evaluate`` workflow

Types: ``PredictConfig``, ``Prediction``, the per-method option classes (``SamplerOptions`` ...), ``METHODS``.
"""
from inference.evaluation.evaluate import evaluate
from inference.evaluation.experiment import ExperimentResult, run_experiment
from inference.evaluation.forecast import forecast, to_inference_data
from inference.evaluation.methods import METHODS, get_predictor
from inference.fit.routes import fit_route
from inference.options import CompatOptions, CvRecentOptions, GuideOptions, KalmanCvOptions, SamplerOptions
from inference.posterior.discrete import DecisionMarginals, decision_marginals, sample_discrete, window_decisions
from inference.types import HORIZON_STEPS, PredictConfig, Prediction


def predict(method: str, windows, params=None, config: PredictConfig = PredictConfig()) -> Prediction:
    """Weighted future samples of every window by ``method`` (a name of ``METHODS``): p(x_future | data) ~
    sum_k w_k delta(x - X_k)."""
    from inference.evaluation.methods import check_options
    check_options([method], config.options, config.paper_compat)
    predictor, cfg, needs_params = get_predictor(method, config)
    if needs_params and params is None:
        raise ValueError(f"method {method!r} needs parameters (e.g. osp_pyro.get_params('anderson2020-ind'))")
    return predictor(windows, params if needs_params else None, cfg)


__all__ = ["CompatOptions", "CvRecentOptions", "DecisionMarginals", "ExperimentResult", "GuideOptions",
           "HORIZON_STEPS", "KalmanCvOptions", "METHODS", "PredictConfig", "Prediction", "SamplerOptions",
           "decision_marginals", "evaluate", "fit_route", "forecast", "predict", "run_experiment",
           "sample_discrete", "to_inference_data", "window_decisions"]
