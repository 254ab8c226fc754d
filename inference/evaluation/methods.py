"""The registry of prediction methods: name -> implementation, config overrides, whether it needs parameters,
and its options class. Implementations are imported lazily (``"module:function"``), so the CLI starts fast.

``--paper-compat`` keeps the method names (the paper's tables call them OSP and OSP-AV) and swaps each OSP
method for its twin built on the original code's sampler (``COMPAT``).
"""
from __future__ import annotations

import importlib
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

from inference.options import (
    CompatOptions,
    CvGaussOptions,
    CvRecentGaussOptions,
    CvRecentOptions,
    GuideOptions,
    KalmanCvOptions,
    NoOptions,
    Options,
    SamplerOptions,
    parse_options,
)
from inference.types import PredictConfig, Predictor

if TYPE_CHECKING:
    from osp_pyro.params import OSPParams


@dataclass(frozen=True)
class Method:
    target: str                     # "module:function" of the predictor
    overrides: dict                 # PredictConfig fields this method fixes (its vehicle scenario)
    needs_params: bool              # OSP parameters required
    options: type[Options]          # the options it reads
    transients: bool = False        # its model has the classes' transients (OSPParams.has_transient)
    damped: bool = False            # its free steps can be damped (OSPParams.free_rho < 1: the sampler's forward)
    preferred: bool = False         # its free steps drift toward a preferred speed (OSPParams.drifting: predict_chunk)
    heading: bool = False           # its transient can be anisotropic (OSPParams.heading_transient: predict_chunk)
    free_decay: bool = False        # its transient can decay at its own rate on the free steps (the sampler's forward)

    @property
    def parts(self) -> frozenset[str]:
        """The optional parts of the model it has, named as ``OSPParams.parts``."""
        return frozenset(n for n, has in (("transients", self.transients), ("damped free steps", self.damped),
                                          ("preferred speed", self.preferred), ("heading transients", self.heading),
                                          ("transient free decay", self.free_decay)) if has)


_SAMPLER = "inference.sampling.sampler:predict_osp"
_COMPAT = "inference.sampling.compat:predict_osp_compat"

METHODS: dict[str, Method] = {
    "cv": Method("inference.baselines:predict_cv", {}, False, NoOptions),
    "cv-recent": Method("inference.baselines:predict_cv_recent", {}, False, CvRecentOptions),
    "cv-gauss": Method("inference.baselines:predict_cv_gauss", {}, False, CvGaussOptions),
    "cv-recent-gauss": Method("inference.baselines:predict_cv_recent_gauss", {}, False, CvRecentGaussOptions),
    "kalman-cv": Method("inference.baselines:predict_kalman_cv", {}, False, KalmanCvOptions),
    "osp": Method(_SAMPLER, {}, True, SamplerOptions, transients=True, damped=True, preferred=True, heading=True,
                  free_decay=True),
    "osp-av": Method(_SAMPLER, {"vehicles": "true"}, True, SamplerOptions, transients=True, damped=True,
                     preferred=True, heading=True, free_decay=True),
    "osp-no-vehicles": Method(_SAMPLER, {"vehicles": "none"}, True, SamplerOptions, transients=True, damped=True,
                              preferred=True, heading=True, free_decay=True),
    "osp-compat": Method(_COMPAT, {}, True, CompatOptions),
    "osp-av-compat": Method(_COMPAT, {"vehicles": "true"}, True, CompatOptions),
    "osp-no-vehicles-compat": Method(_COMPAT, {"vehicles": "none"}, True, CompatOptions),
    "osp-guide": Method("inference.posterior.guide_proposal:predict_guide", {}, True, GuideOptions),
    # the Rao-Blackwellised particle filter, then the sampler's forward (its forward / dtype / kernel options)
    "osp-smc": Method("inference.smc.route:predict_smc", {}, True, SamplerOptions, damped=True),
    "osp-csis": Method("inference.sampling.csis:predict_osp_csis", {}, True, SamplerOptions,   # issue 28 (csis)
                       transients=True, damped=True, preferred=True),
    # Pyro NUTS per window, then the sampler's forward: a slow reference, at most 64 windows (issue 28)
    "osp-nuts": Method("inference.nuts.route:predict_nuts", {}, True, NoOptions, damped=True),
}
COMPAT = {"osp": "osp-compat", "osp-av": "osp-av-compat", "osp-no-vehicles": "osp-no-vehicles-compat"}


def resolve(name: str, paper_compat: bool = False) -> Method:
    """The registry entry behind a method name (its compat twin under ``--paper-compat``)."""
    if name not in METHODS:
        raise ValueError(f"unknown method {name!r}; expected one of {sorted(METHODS)}")
    return METHODS[COMPAT.get(name, name) if paper_compat else name]


def check_options(methods, options, paper_compat: bool = False) -> dict[str, Options]:
    """Each method's parsed options; raises if a key is read by none of ``methods`` or a value is not allowed."""
    methods = [methods] if isinstance(methods, str) else list(methods)
    return parse_options(options, {m: resolve(m, paper_compat).options for m in methods})


# Each optional part of the model (``OSPParams.parts``): the fit option that makes it and whether a value does.
PART_OPTIONS = {"transients": ("transient", bool),
                "damped free steps": ("free_steps", lambda v: v == "damped"),
                "preferred speed": ("preferred_speed", bool),
                "heading transients": ("transient_axes", lambda v: v == "heading"),
                "transient free decay": ("transient_free_decay", bool)}


def fitted_parts(options: dict) -> set[str]:
    """The optional parts of the model a fit with these fit ``options`` has (an option not given: off)."""
    return {part for part, (key, makes) in PART_OPTIONS.items() if key in options and makes(options[key])}


def check_model_parts(methods, parts, paper_compat: bool = False) -> None:
    """Raise if parameters whose model has optional parts (``parts``, as ``OSPParams.parts`` names them) would go to
    a method whose model lacks one: it would predict another model than the file's without a word (the baselines
    take no parameters)."""
    methods = [methods] if isinstance(methods, str) else list(methods)
    missing = {m: set(parts) - resolve(m, paper_compat).parts for m in methods if resolve(m, paper_compat).needs_params}
    lacking = sorted(set().union(*missing.values()))
    blind = [m for m, gap in missing.items() if gap]
    if blind:
        able = sorted(m for m, d in METHODS.items() if set(lacking) <= d.parts)
        option = " and ".join(PART_OPTIONS[p][0] for p in lacking)
        raise ValueError(f"method(s) {', '.join(blind)}{' (--paper-compat)' if paper_compat else ''}: the model has no "
                         f"{' and no '.join(lacking)}, but the parameters have them (the fit option {option}); use "
                         f"{', '.join(able)}, or parameters fitted without them")


def get_predictor(name: str, config: PredictConfig, params: OSPParams | None = None
                  ) -> tuple[Predictor, PredictConfig, OSPParams | None]:
    """(function, config with the method's overrides, the parameters to call it with: ``params``, or None for a
    method that takes none). Raises before any work if the method needs parameters and got none, or if their
    model has parts the method's model lacks (``check_model_parts``)."""
    method = resolve(name, config.paper_compat)
    if method.needs_params and params is None:
        raise ValueError(f"method {name!r} needs parameters (a preset name such as 'osp-pyro-dut', a JSON file or an "
                         f"OSPParams; the CLI's --params)")
    if method.needs_params:
        check_model_parts(name, params.parts, config.paper_compat)
    module, func = method.target.split(":")
    return (getattr(importlib.import_module(module), func), replace(config, **method.overrides),
            params if method.needs_params else None)
