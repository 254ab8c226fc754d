"""The prediction interface every method implements, and the registry of methods.

A predictor maps a batch of pedestrian-windows to weighted future samples::

    predictor(windows: Windows, params: OSPParams | None, config: PredictConfig) -> Prediction

with ``samples`` [B, K, n_pred, 2] and ``weights`` [B, K] summing to 1 per
row. Deterministic methods return K = 1. Methods are looked up by name
(``METHODS``) and imported lazily, so the CLI starts fast.
"""
from __future__ import annotations

import importlib
from dataclasses import dataclass, field, replace
from typing import Callable

from torch import Tensor

from osp_pyro.data import Windows
from osp_pyro.params import OSPParams


@dataclass
class Prediction:
    samples: Tensor                 # [B, K, n_pred, 2]
    weights: Tensor                 # [B, K], rows sum to 1
    ess: Tensor | None = None       # [B] effective sample size of the weights
    single_sample: Tensor | None = None  # [B] bool: window predicted deterministically (K copies of one path)
    info: dict = field(default_factory=dict)   # method-specific diagnostics (counts, flags)


@dataclass(frozen=True)
class PredictConfig:
    n_samples: int = 100
    seed: int = 0
    vehicles: str = "cv"            # "cv": extrapolated at constant velocity; "true": given (the AV scenario)
    paper_compat: bool = False      # the original code's sampler heuristics (see importance_compat.py)
    options: dict = field(default_factory=dict)

    def with_options(self, **options) -> "PredictConfig":
        return replace(self, options={**self.options, **options})


Predictor = Callable[[Windows, "OSPParams | None", PredictConfig], Prediction]

# The ``config.options`` keys each predictor reads. The same options go to every method of an evaluation run,
# so a key that none of the requested methods reads is a typo, not a setting: ``check_options`` says so.
_SAMPLER_OPTIONS = frozenset({"sampler", "forward", "dtype", "out_dtype", "kernel", "collapse_fraction", "l",
                              "refine_fraction",
                              "chunk_size", "workers", "threads",
                              "min_speed", "fallback", "posterior"})     # the last three: importance_compat
_GUIDE_OPTIONS = frozenset({"guide_steps", "guide_lr", "guide_particles", "guide_learn_scale", "guide_scale",
                            "forward", "collapse_fraction"})

# name -> ("module:function", config overrides, needs params, option keys)
METHODS: dict[str, tuple[str, dict, bool, frozenset]] = {
    "cv": ("inference.baselines:predict_cv", {}, False, frozenset()),
    "cv-recent": ("inference.baselines:predict_cv_recent", {}, False, frozenset({"m"})),
    "cv-gauss": ("inference.baselines:predict_cv_gauss", {}, False, frozenset({"sigma", "sigma_v", "sigma_x"})),
    "cv-recent-gauss": ("inference.baselines:predict_cv_recent_gauss", {}, False,
                        frozenset({"m", "sigma", "sigma_v", "sigma_x"})),
    "kalman-cv": ("inference.baselines:predict_kalman_cv", {}, False, frozenset({"sigma_v", "sigma_x", "samples"})),
    "osp": ("inference.importance:predict_osp", {}, True, _SAMPLER_OPTIONS),
    "osp-av": ("inference.importance:predict_osp", {"vehicles": "true"}, True, _SAMPLER_OPTIONS),
    "osp-no-vehicles": ("inference.importance:predict_osp", {"vehicles": "none"}, True, _SAMPLER_OPTIONS),
    "osp-guide": ("inference.guides:predict_guide", {}, True, _GUIDE_OPTIONS),
}


def check_options(methods, options: dict) -> None:
    """Raise if an option key is read by none of ``methods`` (unknown methods raise too)."""
    methods = [methods] if isinstance(methods, str) else list(methods)
    unknown = sorted(set(methods) - set(METHODS))
    if unknown:
        raise ValueError(f"unknown method(s) {unknown}; expected one of {sorted(METHODS)}")
    known = frozenset().union(*(METHODS[m][3] for m in methods))
    bad = sorted(set(options) - known)
    if bad:
        raise ValueError(f"option(s) {bad} are read by none of the methods {methods}; "
                         f"they read {sorted(known) or 'no option'}")


def get_predictor(name: str, config: PredictConfig) -> tuple[Predictor, PredictConfig, bool]:
    """(function, config with the method's overrides, whether it needs parameters)."""
    if name not in METHODS:
        raise ValueError(f"unknown method {name!r}; expected one of {sorted(METHODS)}")
    target, overrides, needs_params, _ = METHODS[name]
    module, func = target.split(":")
    return getattr(importlib.import_module(module), func), replace(config, **overrides), needs_params
