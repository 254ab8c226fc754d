"""The samplers' options and context: the one place that reads ``PredictConfig.options``.

``read_options`` turns the options dict into ``SamplerOptions`` (checked, defaults filled in); ``make_context``
builds what every chunk shares: the keyed bank with its proposals, the mixture kernel, the options.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import torch

from osp_pyro.params import OSPParams
from inference.sampling.kernel import INTERACTIONS, Kernel
from inference.sampling.proposal import Bank, Proposal, make_proposal, noise_bank
from inference.types import PredictConfig

DTYPES = {"float32": torch.float32, "float64": torch.float64}
FORWARD_MODES = ("posterior-mean", "sample")
FALLBACKS = ("no-vehicle", "no-moving", "none")
POSTERIORS = ("all", "free")
REFINE_FRACTION = 0.1        # a window with ESS below this fraction of K tries the gain-h proposals
COMPAT_L = 0.0               # the original predictor's candidates have x_par >= 0


@dataclass(frozen=True)
class SamplerOptions:
    """``config.options`` of the OSP samplers (``osp*``: the first block; ``osp*-compat``: the marked ones)."""
    dtype: str = "float32"            # hot loops (positions relative to the window's origin); both
    kernel: str = "fast"              # "fast" | "reference" (``kernel.INTERACTIONS``); both
    forward: str = "posterior-mean"   # "posterior-mean" | "sample" (``forward.py``)
    refine_fraction: float = REFINE_FRACTION   # 0 keeps the q = 1 proposal only
    collapse_fraction: float = 0.05   # ESS below this fraction of K is counted as collapsed; both
    l: float | None = None            # R_t's half-length; None: params.l (compat: COMPAT_L); both
    chunk_size: int = 4096            # pedestrian-windows per internal chunk; both
    workers: int = 1                  # forked processes sharing the chunks (results do not depend on it); both
    threads: int = 1                  # torch threads per process (``inference.util.threads``); both
    min_speed: float = 1e-6           # compat: a vehicle slower than this at a frame has no heading there
    fallback: str = "no-vehicle"      # compat: "no-vehicle" | "no-moving" | "none" (``compat.py``, step 4)
    posterior: str = "all"            # compat: "all" | "free" (``compat.py``)


def read_options(config: PredictConfig) -> SamplerOptions:
    """The options of ``config`` (unknown keys are ``evaluation.methods.check_options``'s to reject)."""
    options, d = config.options, SamplerOptions()
    opts = SamplerOptions(
        dtype=str(options.get("dtype", d.dtype)), kernel=str(options.get("kernel", d.kernel)),
        forward=str(options.get("forward", d.forward)),
        refine_fraction=float(options.get("refine_fraction", d.refine_fraction)),
        collapse_fraction=float(options.get("collapse_fraction", d.collapse_fraction)),
        l=None if options.get("l") is None else float(options.get("l")),
        chunk_size=int(options.get("chunk_size", d.chunk_size)), workers=int(options.get("workers", d.workers)),
        threads=int(options.get("threads", d.threads)), min_speed=float(options.get("min_speed", d.min_speed)),
        fallback=str(options.get("fallback", d.fallback)), posterior=str(options.get("posterior", d.posterior)))
    for key, allowed in (("dtype", tuple(DTYPES)), ("kernel", tuple(INTERACTIONS)), ("forward", FORWARD_MODES),
                         ("fallback", FALLBACKS), ("posterior", POSTERIORS)):
        if getattr(opts, key) not in allowed:
            raise ValueError(f"options[{key!r}] must be one of {allowed}, got {getattr(opts, key)!r}")
    if opts.chunk_size < 1 or opts.workers < 1 or opts.threads < 1:
        raise ValueError("options 'chunk_size', 'workers' and 'threads' must be >= 1")
    return opts


@dataclass
class Context:
    """What every chunk of one prediction shares."""
    params: OSPParams
    options: SamplerOptions
    kernel: Kernel
    interaction: Callable            # ``kernel.INTERACTIONS[options.kernel]``
    bank: Bank
    n_samples: int
    obs_sd: float                    # sd of the proposal's velocity observations
    first: int = 0                   # frame of the first velocity observation (``proposal.make_proposal``)
    max_elems: int = 1 << 16         # elements per evaluation block (keeps temporaries in cache)
    proposals: dict = field(default_factory=dict)   # gain -> Proposal, built when first needed

    @property
    def dtype(self) -> torch.dtype:
        return DTYPES[self.options.dtype]

    @property
    def fast(self) -> bool:
        """The fast kernel, with its closed forms for one and two candidates."""
        return self.options.kernel == "fast"

    @property
    def random_walk(self) -> bool:
        """Forward desired velocity: a random walk (``"sample"``) or held at its posterior mean."""
        return self.options.forward == "sample"

    @property
    def sigma_fwd(self) -> float:
        """Per-step sd of the forward desired-velocity innovations."""
        return self.params.sigma_v if self.random_walk else 0.0

    def proposal(self, gain: float) -> Proposal:
        if gain == 1.0:
            return self.bank.proposal
        if gain not in self.proposals:
            self.proposals[gain] = make_proposal(self.bank.bank, self.bank.proposal.dev.shape[1],
                                                 float(self.params.sigma_v), self.obs_sd, gain, self.dtype, self.first)
        return self.proposals[gain]


def make_context(params: OSPParams, config: PredictConfig, n_obs: int, n_pred: int, compat: bool = False,
                 options: SamplerOptions | None = None) -> Context:
    """The context of ``osp*`` or (``compat``) of the original code's sampler, whose proposal observes the
    backward differences of frames 1..29 with the differencing noise sd sqrt(2) sigma_x / dt."""
    opts = read_options(config) if options is None else options
    if compat:
        opts = SamplerOptions(**{**opts.__dict__, "forward": "sample"})   # its forward is the random walk
    obs_sd = (math.sqrt(2.0) if compat else 1.0) * params.sigma_x / params.dt
    first = 1 if compat else 0
    bank = noise_bank(int(config.seed), n_obs, n_pred, float(params.sigma_v), float(obs_sd), float(params.dt),
                      DTYPES[opts.dtype], first)
    l = opts.l if opts.l is not None else (COMPAT_L if compat else params.l)
    return Context(params, opts, Kernel.of(params, float(l), DTYPES[opts.dtype]), INTERACTIONS[opts.kernel], bank,
                   config.n_samples, float(obs_sd), first)
