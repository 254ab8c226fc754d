"""The registry of prediction methods: name -> implementation, config overrides, whether it needs parameters,
and the option keys it reads. Implementations are imported lazily, so the CLI starts fast."""
from __future__ import annotations

import importlib
from dataclasses import replace

from inference.types import PredictConfig, Predictor

# The ``config.options`` keys each predictor reads. The same options go to every method of an evaluation run,
# so a key that none of the requested methods reads is a typo, not a setting: ``check_options`` says so.
# (inference.sampling.context.SamplerOptions). With --paper-compat, osp* run their compat twin (COMPAT_TWINS),
# so they declare its keys too.
_COMPAT_OPTIONS = frozenset({"dtype", "kernel", "collapse_fraction", "l", "chunk_size", "workers", "threads",
                             "min_speed", "fallback", "posterior"})
_SAMPLER_OPTIONS = frozenset({"forward", "refine_fraction"}) | _COMPAT_OPTIONS
_GUIDE_OPTIONS = frozenset({"guide_steps", "guide_lr", "guide_particles", "guide_learn_scale", "guide_scale",
                            "forward", "collapse_fraction"})

# name -> ("module:function", config overrides, needs params, option keys)
METHODS: dict[str, tuple[str, dict, bool, frozenset]] = {
    "cv": ("inference.baselines:predict_cv", {}, False, frozenset()),
    "cv-recent": ("inference.baselines:predict_cv_recent", {}, False, frozenset({"m"})),
    "kalman-cv": ("inference.baselines:predict_kalman_cv", {}, False, frozenset({"sigma_v", "sigma_x", "samples"})),
    "osp": ("inference.sampling.sampler:predict_osp", {}, True, _SAMPLER_OPTIONS),
    "osp-av": ("inference.sampling.sampler:predict_osp", {"vehicles": "true"}, True, _SAMPLER_OPTIONS),
    "osp-no-vehicles": ("inference.sampling.sampler:predict_osp", {"vehicles": "none"}, True, _SAMPLER_OPTIONS),
    "osp-compat": ("inference.sampling.compat:predict_osp_compat", {}, True, _COMPAT_OPTIONS),
    "osp-av-compat": ("inference.sampling.compat:predict_osp_compat", {"vehicles": "true"}, True, _COMPAT_OPTIONS),
    "osp-no-vehicles-compat": ("inference.sampling.compat:predict_osp_compat", {"vehicles": "none"}, True,
                               _COMPAT_OPTIONS),
    "osp-guide": ("inference.fit.svi:predict_guide", {}, True, _GUIDE_OPTIONS),
}


# The original code's sampler of each OSP method, run instead of it when ``config.paper_compat`` is set.
COMPAT_TWINS = {"osp": "osp-compat", "osp-av": "osp-av-compat", "osp-no-vehicles": "osp-no-vehicles-compat"}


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
    """(function, config with the method's overrides, whether it needs parameters); with ``config.paper_compat``
    an OSP method runs its compat twin (the caller keeps the name it asked for)."""
    if name not in METHODS:
        raise ValueError(f"unknown method {name!r}; expected one of {sorted(METHODS)}")
    if config.paper_compat:
        name = COMPAT_TWINS.get(name, name)
    target, overrides, needs_params, _ = METHODS[name]
    module, func = target.split(":")
    return getattr(importlib.import_module(module), func), replace(config, **overrides), needs_params
