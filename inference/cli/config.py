"""Typed configuration of the CLI: one dataclass per subcommand, holding every option's one default.

``build_parser`` (``cli/main.py``) declares the flags without defaults and then calls
``parser.set_defaults(**defaults(PredictArgs))``, so ``--help``'s ``%(default)s`` and a run read the same
value; ``parse`` turns argparse's namespace into the command's dataclass, which the ``cmd_*`` function
receives (``args.samples``: no attribute looked up with a fallback default). A new option: a field here (its
default) and a flag in the command's ``add_*`` parser function. Torch-free, so that ``--help`` is fast.
"""
from __future__ import annotations

from dataclasses import MISSING, dataclass, field, fields

from inference.fit import (  # constants only: no torch
    DEFAULT_CLASSES,
    DEFAULT_FIT_METHOD,
    DEFAULT_FREE_STEPS,
    DEFAULT_INLINE_PRIOR,
    DEFAULT_PLACES,
    DEFAULT_PREFERRED_SPEED,
    DEFAULT_TRANSIENT_AXES,
    DEFAULT_YIELD_FORM,
    FIT_METHODS,
)


@dataclass
class DataArgs:
    """``--data``, ``--format``, ``--fps``: shared by every command that reads a dataset."""
    data: str | None = None                 # None: the 10 Hz DUT copy (the embedded scene for predict / plot)
    format: str | None = None               # None: tt
    fps: float | None = None


@dataclass
class DataCmdArgs(DataArgs):
    json: bool = False


@dataclass
class PredictionArgs(DataArgs):
    """What ``evaluate`` and ``predict`` share: the parameters and the sampler's settings."""
    params: str | None = None
    samples: int = 100
    seed: int = 0
    paper_compat: bool = False
    options: dict | None = None
    no_progress: bool = False
    scheduler: str | None = None


@dataclass
class EvaluateArgs(PredictionArgs):
    method: list[str] = field(default_factory=lambda: ["cv"])
    subset: list[str] = field(default_factory=lambda: ["all"])
    chunk_size: int = 2048
    every: int = 1
    compare: list[str] | None = None
    calibration: str | None = None
    headroom: str | None = None
    by_clip: bool = False
    fit_method: str = DEFAULT_FIT_METHOD
    use_all: bool = False
    fit_options: dict | None = None
    out: str = "outputs/results.csv"


@dataclass
class PredictArgs(PredictionArgs):
    method: str = "osp"
    at: str | None = None
    vehicle_future: str | None = None
    workers: int | None = None
    stream: bool = False                    # replay --data frame by frame through osp-smc's live filters
    out: str = "outputs/predictions.zarr"


@dataclass
class FitArgs(DataArgs):
    method: str = DEFAULT_FIT_METHOD
    clips: list[str] | None = None
    seed: int = 0
    restarts: int = 5                       # block descent only
    scale_classes: int = DEFAULT_CLASSES
    use_all: bool = False
    places: bool = DEFAULT_PLACES           # the place level's population (what osp-pyro adapt and a new place need)
    transient: str = "none"                 # inference.fit.TRANSIENTS: the desired velocity's transient
    free_steps: str = DEFAULT_FREE_STEPS    # inference.fit.FREE_STEPS: the random walk or damped free steps
    preferred_speed: bool = DEFAULT_PREFERRED_SPEED   # the free steps drift toward a preferred walking speed
    yield_form: str = DEFAULT_YIELD_FORM    # inference.fit.YIELD_FORMS: the paper's f_u scaling, or none
    inline_prior: bool = DEFAULT_INLINE_PRIOR         # a third class-prior table for a vehicle ahead in line
    transient_axes: str = DEFAULT_TRANSIENT_AXES      # inference.fit.TRANSIENT_AXES: the transient's axes
    transient_free_decay: bool = False                # each class transient's own decay on the predicted steps
    adapt_clip_spread: bool = False                   # adapt: a new clip over the place's clips' spread
    adapt_ahead_rule: str | None = None               # adapt: the rule its refit chooses the vehicle context by
    ahead_rule: str = "auto"                          # the classes' vehicle context (fit.DEFAULT_AHEAD_RULE)
    out: str = "outputs/params.json"


@dataclass
class RecoveryArgs:
    sizes: list[int] = field(default_factory=lambda: [40, 160, 640])
    seeds: list[int] = field(default_factory=lambda: [0])
    routes: list[str] = field(default_factory=lambda: list(FIT_METHODS))
    sigma_x: float = 0.01
    use_all: bool = False
    fit_options: dict | None = None
    json: bool = False


@dataclass
class PlotArgs(DataArgs):
    what: str = "all"
    params: str | None = None
    out: str = "outputs/figures"


@dataclass
class BenchArgs:
    what: str = "predict"
    json: bool = False
    threads: int | None = None
    quick: bool = False
    workers: int | None = None
    params: str | None = None               # None: osp-pyro-dut, the default fit
    kernel: str = "fused"                   # "torch": time the torch code the fused kernels replace
    scheduler: str | None = None
    original: str | None = None             # a checkout of umautobots/osp, timed beside bench predict
    original_every: int = 10


@dataclass
class ValidateArgs:
    what: str = "sbc"
    method: str = "osp"
    windows: int | None = None              # None: 500 for sbc, 8 for evidence
    params: str = "anderson2020-ind"
    samples: int = 100
    seed: int = 0
    control: str | None = None
    scenes: str = "vehicles"
    figure: str | None = None
    workers: int | None = None              # sbc --method osp-nuts; None: one per core
    seeds: int = 10
    reference: int = 100_000
    steps: int = 400                        # csis-train: Adam steps
    json: bool = False


@dataclass
class AdaptArgs(DataArgs):
    params: str = ""                        # required on the command line
    site: str | None = None                 # None: the data's own site
    seed: int = 0
    out: str = ""                           # required on the command line


COMMANDS = {"data": DataCmdArgs, "evaluate": EvaluateArgs, "predict": PredictArgs, "fit": FitArgs,
            "recovery": RecoveryArgs, "plot": PlotArgs, "bench": BenchArgs,
            "validate": ValidateArgs, "adapt": AdaptArgs}


def defaults(cls) -> dict:
    """Every field's default (list factories called): what ``set_defaults`` gives the command's parser."""
    out = {}
    for f in fields(cls):
        if f.default is not MISSING:
            out[f.name] = f.default
        elif f.default_factory is not MISSING:
            out[f.name] = f.default_factory()
    return out


def parse(cls, namespace):
    """The command's dataclass from argparse's namespace (its other entries, command and func, are dropped)."""
    given = vars(namespace)
    return cls(**{f.name: given[f.name] for f in fields(cls) if f.name in given})
