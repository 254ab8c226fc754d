"""The prediction interface every method implements.

A predictor maps a batch of pedestrian-windows to weighted future samples::

    predictor(windows: Windows, params: OSPParams | None, config: PredictConfig) -> Prediction

with ``samples`` [B, K, n_pred, 2] and ``weights`` [B, K] summing to 1 per
row. Deterministic methods return K = 1. Methods are looked up by name in
``inference.evaluation.methods``.
"""
from __future__ import annotations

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

HORIZON_STEPS = (10, 20, 30, 40, 50)     # 1..5 s at 10 Hz, 1-based predicted steps: where forecasts are scored
