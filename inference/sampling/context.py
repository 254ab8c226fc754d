"""The samplers' context: the one place that reads ``PredictConfig.options`` (as the typed
``inference.options.SamplerOptions`` / ``CompatOptions``); ``make_context`` builds what every chunk shares: the
keyed bank with its proposals, the mixture kernel, the options.
"""
from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import torch

from inference.options import CompatOptions, SamplerOptions
from inference.sampling.kernel import INTERACTIONS, Kernel
from inference.sampling.proposal import Bank, Proposal, bank_proposal, noise_bank
from inference.sampling.transient import TransientProposal, transient_proposal
from inference.types import PredictConfig
from osp_pyro.params import OSPParams

DTYPES = {"float32": torch.float32, "float64": torch.float64}
COMPAT_L = 0.0               # the original predictor's candidates have x_par >= 0


def read_options(config: PredictConfig, compat: bool = False) -> SamplerOptions | CompatOptions:
    """The typed options of ``osp*`` (``SamplerOptions``) or of the original code's sampler (``CompatOptions``);
    keys of other methods are left to ``evaluation.methods.check_options``."""
    return (CompatOptions if compat else SamplerOptions).of(config)


@dataclass
class Context:
    """What every chunk of one prediction shares."""
    params: OSPParams
    options: SamplerOptions | CompatOptions
    random_walk: bool                # forward desired velocity: a random walk, or held at its posterior mean
    kernel: Kernel
    interaction: Callable            # ``kernel.INTERACTIONS[options.kernel]``
    bank: Bank
    n_samples: int
    obs_sd: float                    # sd of the proposal's velocity observations
    first: int = 0                   # frame of the first velocity observation (``proposal.make_proposal``)
    seed: int = 0                    # of the bank (``proposal.bank_proposal``)
    max_elems: int = 1 << 16         # elements per evaluation block (keeps temporaries in cache)
    decisions: bool = True           # keep the observed steps' decision posteriors (``sampling.decisions``)
    derived: dict = field(default_factory=dict)   # contexts derived from this one, built once (``sampling.stepgain``)

    @property
    def dtype(self) -> torch.dtype:
        return DTYPES[self.options.dtype]

    @property
    def fast(self) -> bool:
        """The fast kernel, with its closed forms for one and two candidates."""
        return self.options.kernel == "fast"

    @property
    def sigma_fwd(self) -> float:
        """Per-step sd of the forward desired-velocity innovations."""
        return self.params.sigma_v if self.random_walk else 0.0

    @property
    def scales(self) -> tuple[float, ...]:
        """s_c of the scale classes (``OSPParams.velocity_scales``; ``(1.0,)``: the paper's single random walk)."""
        return self.params.velocity_scales

    def transient(self, gain: float, c: int = 0) -> TransientProposal:
        """The gain-h proposal of scale class c with the desired velocity's transient (``sampling.transient``)."""
        p = self.params
        scale, rho = p.class_transient(c)
        return transient_proposal(self.seed, self.bank.bank.normal.shape[1], self.bank.proposal.dev.shape[1],
                                  float(p.sigma_v * self.scales[c]), self.obs_sd, gain, self.dtype,
                                  float(scale), float(rho), self.first,
                                  self.bank.bank.antithetic, float(p.class_along(c)) if p.heading_transient else None)

    def class_proposal(self, gain: float, c: int) -> Proposal:
        """The gain-h proposal of scale class c: the q = 1 Kalman pieces with random-walk sd s_c sigma_v."""
        if self.params.has_transient:
            return self.transient(gain, c).proposal
        if self.params.n_scales == 1:
            return self.proposal(gain)
        return self._proposal(gain, float(self.params.sigma_v * self.scales[c]))

    def proposal(self, gain: float) -> Proposal:
        if gain == 1.0:
            return self.bank.proposal
        return self._proposal(gain, float(self.params.sigma_v))

    def _proposal(self, gain: float, sigma_v: float) -> Proposal:
        return bank_proposal(*self.proposal_args(gain, sigma_v))

    def proposal_args(self, gain: float, sigma_v: float) -> tuple:
        """What the gain-h proposal with random-walk sd ``sigma_v`` is a function of (``proposal.bank_proposal``'s
        arguments): a key for what is built from it once per process."""
        return (self.seed, self.bank.bank.normal.shape[1], self.bank.proposal.dev.shape[1], sigma_v, self.obs_sd,
                gain, self.dtype, self.first, self.bank.bank.antithetic)


def make_context(params: OSPParams, config: PredictConfig, n_obs: int, n_pred: int, compat: bool = False,
                 options: SamplerOptions | CompatOptions | None = None) -> Context:
    """The context of ``osp*`` or (``compat``) of the original code's sampler, whose proposal observes the
    backward differences of frames 1..29 with the differencing noise sd sqrt(2) sigma_x / dt."""
    opts = read_options(config, compat) if options is None else options
    random_walk = compat or opts.forward == "sample"          # the original code's forward is the random walk
    obs_sd = (math.sqrt(2.0) if compat else 1.0) * params.sigma_x / params.dt
    first = 1 if compat else 0
    antithetic = not compat and opts.antithetic         # the original code draws its samples independently
    if compat and params.parts:   # the original code's model is the paper's walk (methods.check_model_parts: entries)
        raise ValueError(f"the original code's sampler (osp-compat, --paper-compat) has the paper's random walk alone, "
                         f"but the parameters have {' and '.join(sorted(params.parts))}; use osp, or parameters "
                         "fitted without them")
    bank = noise_bank(int(config.seed), n_obs, n_pred, float(params.sigma_v), float(obs_sd), float(params.dt),
                      DTYPES[opts.dtype], first, antithetic, float(params.free_rho))
    l = opts.l if opts.l is not None else (COMPAT_L if compat else params.l)
    return Context(params, opts, random_walk, Kernel.of(params, float(l), DTYPES[opts.dtype]),
                   INTERACTIONS[opts.kernel], bank, config.n_samples, float(obs_sd), first, int(config.seed))
