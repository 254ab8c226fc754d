"""Inference for the OSP model: the public API (dynamax-style: pure functions returning named results).

Predict and forecast::

    predict(method, windows, params, config) -> Prediction            weighted samples [B, K, n_pred, 2]
    forecast(table | windows, params, at=None) -> xarray.Dataset      the same as arrays, with decision posteriors
    to_inference_data(dataset) -> arviz.InferenceData                 (the ``arviz`` extra)
    window_decisions(windows, params) -> DecisionMarginals            P(r_t = i), P(q_t = 0), P(c) | data: the sampler's
    decisions_given_draws(..., v, log_weights) -> DecisionMarginals   the same for given weighted draws of v
    sample_discrete(windows, params, v=None)                          infer_discrete draws / the MAP path of (r, q)

Fit and evaluate::

    fit_route(table, method="block-descent" | "svi-map" | "svi-normal") -> RouteFit (.params)
    evaluate(windows, methods, params, config, subsets) -> DataFrame  metrics at 1..5 s
    run_experiment(...) -> ExperimentResult                           the ``osp-pyro evaluate`` workflow

Types: ``PredictConfig``, ``Prediction``, the per-method option classes (``SamplerOptions`` ...), ``METHODS``.
"""
from importlib import import_module

# name -> module: imported when first used (PEP 562), so ``osp-pyro --help`` and the CLI's first lines do not
# wait for torch and pyro, and Ctrl-C during start-up is handled by the CLI like any other.
_PUBLIC = {
    "evaluate": "inference.evaluation.evaluate",
    "ExperimentResult": "inference.evaluation.experiment", "run_experiment": "inference.evaluation.experiment",
    "forecast": "inference.prediction.forecast", "to_inference_data": "inference.prediction.forecast",
    "METHODS": "inference.evaluation.methods", "get_predictor": "inference.evaluation.methods",
    "fit_route": "inference.fit.routes",
    "CompatOptions": "inference.options", "CvRecentOptions": "inference.options", "GuideOptions": "inference.options",
    "KalmanCvOptions": "inference.options", "SamplerOptions": "inference.options",
    "DecisionMarginals": "inference.importance", "decisions_given_draws": "inference.posterior.discrete",
    "decision_marginals": "inference.posterior.discrete",
    "sample_discrete": "inference.posterior.discrete", "window_decisions": "inference.sampling.sampler",
    "HORIZON_STEPS": "inference.types", "PredictConfig": "inference.types", "Prediction": "inference.types",
}


def __getattr__(name: str):
    if name in _PUBLIC:
        return getattr(import_module(_PUBLIC[name]), name)
    raise AttributeError(f"module 'inference' has no attribute {name!r}")


def predict(method: str, windows, params=None, config=None):
    """Weighted future samples of every window by ``method`` (a name of ``METHODS``): p(x_future | data) ~
    sum_k w_k delta(x - X_k). Returns a ``Prediction``. ``params``: OSPParams, a preset name or a JSON file;
    ``config``: a ``PredictConfig`` (None: the default). Every argument is checked first (TypeError /
    ValueError naming it)."""
    from inference.evaluation.methods import check_options, check_transients, get_predictor
    from inference.prediction.checks import check_config, check_method, check_params, check_windows
    method = check_method("predict", method)
    windows = check_windows("predict", windows)
    params = check_params("predict", params)
    config = check_config("predict", config)
    check_options([method], config.options, config.paper_compat)
    predictor, cfg, needs_params = get_predictor(method, config)
    if needs_params and params is None:
        raise ValueError(f"method {method!r} needs parameters (e.g. osp_pyro.get_params('anderson2020-ind'))")
    if needs_params:
        params.check_dt(windows.dt, "the windows")
        check_transients(method, params.parts, config.paper_compat)
    return predictor(windows, params if needs_params else None, cfg)


__all__ = ["CompatOptions", "CvRecentOptions", "DecisionMarginals", "ExperimentResult", "GuideOptions",
           "HORIZON_STEPS", "KalmanCvOptions", "METHODS", "PredictConfig", "Prediction", "SamplerOptions",
           "decision_marginals", "decisions_given_draws", "evaluate", "fit_route", "forecast", "get_predictor",
           "predict", "run_experiment", "sample_discrete", "to_inference_data", "window_decisions"]
