"""Each prediction method's options, declared once as a frozen dataclass: its fields are the allowed keys.

``--options`` is one JSON object for every method of a run. ``parse_options`` turns it into each requested
method's dataclass before any work starts: a key that none of the methods declares, a value of the wrong type,
or one outside the allowed values is a ``ValueError`` naming the key, the value and what is allowed. Methods
read their options as attributes (``SamplerOptions.of(config).forward``), never with ``dict.get`` defaults, so
the defaults below are the only ones.
"""
from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from typing import Any

FORWARD_MODES = ("posterior-mean", "sample")
DTYPES = ("float32", "float64")
MAX_WORKERS = 256


def option(default, doc: str, *, choices: tuple | None = None, lo: float | None = None, hi: float | None = None,
           lo_open: bool = False, optional: bool = False):
    """A dataclass field with its documentation and allowed values (closed [lo, hi], or (lo, hi] if ``lo_open``);
    ``optional``: ``null`` (None) is allowed too and means "the method's own default" (said in ``doc``)."""
    return field(default=default, metadata={"doc": doc, "choices": choices, "lo": lo, "hi": hi,
                                            "lo_open": lo_open, "optional": optional})


def _allowed(f) -> str:
    m = f.metadata
    if m["choices"]:
        text = " | ".join(repr(c) for c in m["choices"])
    else:
        kind = {"int": "an integer", "float": "a number", "bool": "true or false",
                "list": "a positive number or a list of them"}[_kind(f)]
        lo = "" if m["lo"] is None else f"{m['lo']} {'<' if m['lo_open'] else '<='} "
        hi = "" if m["hi"] is None else f" <= {m['hi']}"
        text = f"{lo}{kind}{hi}" if (lo or hi) else kind
    return text + (" or null" if m["optional"] else "")


def _kind(f) -> str:
    t = f.type if isinstance(f.type, str) else f.type.__name__
    return t.replace(" | None", "").strip()


def _check(cls_name: str, f, value: Any):
    """``value`` converted to the field's type, or a ValueError naming the key, the value and what is allowed."""
    m = f.metadata
    bad = ValueError(f"option {f.name!r} = {value!r} is not allowed ({cls_name}): expected {_allowed(f)}")
    if value is None:
        if m["optional"]:
            return None
        raise bad
    kind = _kind(f)
    if kind == "list":                                     # a list of finite positive numbers (or one number)
        items = value if isinstance(value, list) else [value]
        if not items or any(isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x)
                            or x <= 0 for x in items):
            raise bad
        return [float(x) for x in items]
    if kind == "bool":
        if not isinstance(value, bool):
            raise bad
        return value
    if kind == "str":
        if not isinstance(value, str) or (m["choices"] and value not in m["choices"]):
            raise bad
        return value
    # numbers: JSON true / false are not numbers, and an int option takes whole numbers only
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise bad
    if kind == "int":
        if float(value) != int(value):
            raise bad
        value = int(value)
    else:
        value = float(value)
    lo, hi = m["lo"], m["hi"]
    if (lo is not None and (value <= lo if m["lo_open"] else value < lo)) or (hi is not None and value > hi):
        raise bad
    return value


@dataclass(frozen=True)
class Options:
    """Base of the per-method option classes."""

    @classmethod
    def keys(cls) -> frozenset[str]:
        return frozenset(f.name for f in fields(cls))

    @classmethod
    def parse(cls, raw: Mapping[str, Any]) -> Options:
        """The options of ``raw`` this class declares, validated; keys it does not declare are left to the others."""
        return cls(**{f.name: _check(cls.__name__, f, raw[f.name]) for f in fields(cls) if f.name in raw})

    @classmethod
    def of(cls, config) -> Options:
        """This method's options from a ``PredictConfig`` (its ``options`` mapping)."""
        return cls.parse(config.options)

    @classmethod
    def describe(cls) -> str:
        """One line per key: name, allowed values, default, meaning (for help texts and docs)."""
        return "\n".join(f"{f.name}: {_allowed(f)} (default {f.default!r}) -- {f.metadata['doc']}"
                         for f in fields(cls))


@dataclass(frozen=True)
class NoOptions(Options):
    """A method that reads no option (``cv``)."""


RECENT_M = 10             # cv-recent's m when not tuned (the original code's)
SIGMA_X = 0.05            # the random-walk baselines' position noise (m), as OSP's


@dataclass(frozen=True)
class CvRecentOptions(Options):
    m: int = option(RECENT_M, "number of most recent observed displacements averaged", lo=1, hi=29)


@dataclass(frozen=True)
class KalmanCvOptions(Options):
    sigma_v: float | None = option(None, "random-walk sd per step, m/s (null: params.sigma_v, else the ML value "
                                         "on the observed frames)", lo=0.0, lo_open=True, optional=True)
    sigma_x: float = option(SIGMA_X, "position noise sd, m", lo=0.0, lo_open=True)
    samples: bool = option(True, "true: n_samples draws of the posterior predictive; false: its mean (one path)")


@dataclass(frozen=True)
class CvGaussOptions(Options):
    """``cv-gauss``: cv's forecast with an isotropic Gaussian spread per predicted step."""
    sigma: list | None = option(None, "sd per predicted step, m: one number or one per step (null: the random-walk "
                                      "model's on the observed frames; cv:K fits it on the training clips)",
                                optional=True)
    sigma_v: float | None = option(None, "random-walk sd per step behind the default sigma, m/s (null: ML on the "
                                         "observed frames)", lo=0.0, lo_open=True, optional=True)
    sigma_x: float = option(SIGMA_X, "position noise sd of that model, m", lo=0.0, lo_open=True)


@dataclass(frozen=True)
class CvRecentGaussOptions(CvGaussOptions):
    """``cv-recent-gauss``: cv-recent's forecast with the same spread."""
    m: int = option(RECENT_M, "number of most recent observed displacements averaged", lo=1, hi=29)


@dataclass(frozen=True)
class SamplerOptions(Options):
    """``osp``, ``osp-av``, ``osp-no-vehicles``: the importance sampler (``inference.sampling``)."""
    forward: str = option("sample", "the future: 'sample' (the model's posterior predictive: each sample's own "
                          "v_29 and random walk) or 'posterior-mean' (every sample moves with E[v | data], "
                          "decisions sampled)", choices=FORWARD_MODES)
    antithetic: bool = option(False, "antithetic normals (blocks of 4 samples whose normals sum to zero at every "
                              "step; inference.util.noise): every sample an exact draw and the weighted mean's "
                              "Monte Carlo error smaller, but the samples are no longer independent, which the "
                              "HDR coverage test assumes")
    dtype: str = option("float32", "hot-loop dtype (positions relative to each window's last observed position; "
                        "samples are returned in float64)", choices=DTYPES)
    kernel: str = option("fast", "mixture kernel: 'fast' (closed forms) or 'reference' (interaction())",
                         choices=("fast", "reference"))
    collapse_fraction: float = option(0.05, "a window whose ESS is below this fraction of K counts as collapsed",
                                      lo=0.0, hi=1.0)
    l: float | None = option(None, "candidate-set half length, m (null: params.l)", lo=0.0, optional=True)
    refine_fraction: float = option(0.1, "windows with ESS below this fraction of K also try the gain-h "
                                    "proposals (0: never)", lo=0.0, hi=1.0)
    chunk_size: int = option(4096, "pedestrian-windows per chunk", lo=1)
    workers: int = option(1, "forked worker processes", lo=1, hi=MAX_WORKERS)
    threads: int = option(1, "torch threads per process", lo=1, hi=MAX_WORKERS)


@dataclass(frozen=True)
class CompatOptions(Options):
    """The original code's sampler (``--paper-compat``; ``inference.sampling.compat``)."""
    dtype: str = option("float32", "hot-loop dtype (positions relative to each window's last observed position; "
                        "samples are returned in float64)", choices=DTYPES)
    kernel: str = option("fast", "mixture kernel", choices=("fast", "reference"))
    collapse_fraction: float = option(0.05, "collapsed-weights threshold, fraction of K", lo=0.0, hi=1.0)
    l: float | None = option(None, "candidate-set half length, m (null: the original code's 0)", lo=0.0,
                             optional=True)
    chunk_size: int = option(4096, "pedestrian-windows per chunk", lo=1)
    workers: int = option(1, "forked worker processes", lo=1, hi=MAX_WORKERS)
    threads: int = option(1, "torch threads per process", lo=1, hi=MAX_WORKERS)
    min_speed: float = option(1e-6, "vehicles slower than this are points at rest, m/s", lo=0.0)
    fallback: str = option("no-vehicle", "windows predicted by CV: without any vehicle, without a moving one, "
                           "or none", choices=("no-vehicle", "no-moving", "none"))
    posterior: str = option("all", "'all': the original weights; 'free': FFBS over the free frames only",
                            choices=("all", "free"))


@dataclass(frozen=True)
class GuideOptions(Options):
    """``osp-guide``: importance sampling with a per-window SVI-fitted Gaussian proposal."""
    guide_steps: int = option(100, "SVI steps per window (0: the Kalman posterior itself)", lo=0)
    guide_lr: float = option(0.05, "Adam learning rate", lo=0.0, lo_open=True)
    guide_particles: int = option(4, "ELBO particles per step", lo=1)
    guide_learn_scale: bool = option(False, "also fit per-window log scales of the Kalman factor")
    guide_scale: float = option(1.0, "final inflation of the proposal's factor", lo=0.0, lo_open=True)
    forward: str = option("posterior-mean", "the future, as osp's option of that name (whose default is 'sample')",
                          choices=FORWARD_MODES)
    collapse_fraction: float = option(0.05, "collapsed-weights threshold, fraction of K", lo=0.0, hi=1.0)


def parse_options(raw: Any, classes: Mapping[str, type[Options]]) -> dict[str, Options]:
    """Each method's options (``classes``: method -> its Options class) from one ``--options`` object.

    Raises ValueError if ``raw`` is not an object, if a key is declared by none of the methods, or if a value
    is not allowed for a method that declares it."""
    if raw is None:
        raw = {}
    if not isinstance(raw, Mapping):
        raise ValueError(f"options must be a JSON object of key: value, got {type(raw).__name__} {raw!r}")
    known = frozenset().union(*(c.keys() for c in classes.values()))
    unknown = sorted(set(raw) - known)
    if unknown:
        raise ValueError(f"option(s) {unknown} are read by none of the methods {list(classes)}; "
                         f"they read {sorted(known) or 'no option'}")
    return {name: cls.parse(raw) for name, cls in classes.items()}
