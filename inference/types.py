"""The prediction interface every method implements.

A predictor maps a batch of pedestrian-windows to weighted future samples::

    predictor(windows: Windows, params: OSPParams | None, config: PredictConfig) -> Prediction

with ``samples`` [B, K, n_pred, 2] and ``weights`` [B, K] summing to 1 per
row. Deterministic methods return K = 1. Methods are looked up by name in
``inference.evaluation.methods``.
"""
from __future__ import annotations

import numbers
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import torch
from torch import Tensor

from inference.util.noise import BANK_ROWS
from osp_pyro.data import Windows
from osp_pyro.params import OSPParams


@dataclass
class Prediction:
    """Weighted future paths of a batch of pedestrian-windows: p(x_future | data) ~ sum_k w_k delta(x - X_k)."""
    samples: Tensor                 # [B, K, n_pred, 2]
    weights: Tensor                 # [B, K], rows sum to 1
    ess: Tensor | None = None       # [B] effective sample size of the importance weights behind the prediction
    single_sample: Tensor | None = None  # [B] bool: window predicted deterministically (K copies of one path)
    info: dict = field(default_factory=dict)   # method-specific diagnostics (counts, flags)
    log_weights: Tensor | None = None    # [B, K] unnormalised log importance weights (for PSIS / Pareto k)
    p_attention: Tensor | None = None    # [B, n_obs - 1, V] P(r_t = vehicle | observed track), observed steps
    p_yield: Tensor | None = None        # [B, n_obs - 1] P(q_t = 0 | observed track)
    p_none: Tensor | None = None         # [B, n_obs - 1] P(r_t = none | observed track)
    p_scale: Tensor | None = None        # [B, J] P(scale class c | observed track)


MAX_SAMPLES = BANK_ROWS         # samples per window: the rows of the keyed noise bank (inference.util.noise)
MAX_SEED = 2 ** 63              # torch's generators take a seed in [0, 2**63)
VEHICLE_SCENARIOS = ("cv", "true", "none")


def check_whole(owner: str, name: str, value, lo: int, hi: int, allowed: str) -> None:
    """A TypeError unless ``value`` is a whole number (not a bool), a ValueError unless lo <= value < hi;
    both name ``owner``'s argument ``name`` and say what is ``allowed``."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise TypeError(f"{owner}: {name} must be a whole number ({allowed}), got {value!r} ({type(value).__name__})")
    if not lo <= value < hi:
        raise ValueError(f"{owner}: {name} = {value} is not allowed (expected {allowed})")


@dataclass(frozen=True)
class PredictConfig:
    """How a method predicts: K = ``n_samples`` per window (1 .. ``MAX_SAMPLES``), the noise ``seed``
    (0 <= seed < 2**63), the vehicles' future (``vehicles``), the original code's heuristics and the method's
    ``options``. Checked on construction: a bad value is a TypeError or ValueError naming the field."""
    n_samples: int = 100
    seed: int = 0
    vehicles: str = "cv"            # "cv": extrapolated at constant velocity; "true": given (the AV scenario)
    paper_compat: bool = False      # the original code's sampler heuristics (inference.sampling.compat)
    options: dict = field(default_factory=dict)

    def __post_init__(self):
        check_whole("PredictConfig", "n_samples", self.n_samples, 1, MAX_SAMPLES + 1, f"1 <= n_samples <= {MAX_SAMPLES}")
        check_whole("PredictConfig", "seed", self.seed, 0, MAX_SEED, "0 <= seed < 2**63")
        if self.vehicles not in VEHICLE_SCENARIOS:
            raise ValueError(f"PredictConfig: vehicles must be one of {VEHICLE_SCENARIOS}, got {self.vehicles!r}")
        if not isinstance(self.paper_compat, bool):
            raise TypeError(f"PredictConfig: paper_compat must be True or False, got {self.paper_compat!r}")
        if not isinstance(self.options, dict):
            raise TypeError(f"PredictConfig: options must be a dict, got {type(self.options).__name__}")

    def with_options(self, **options) -> PredictConfig:
        return replace(self, options={**self.options, **options})


Predictor = Callable[[Windows, "OSPParams | None", PredictConfig], Prediction]

HORIZON_STEPS = (10, 20, 30, 40, 50)     # 1..5 s at 10 Hz, 1-based predicted steps: where forecasts are scored


def name_windows(windows: Windows, bad: Tensor) -> str:
    """'N pedestrian-window(s) (clip c, start_frame f, agent_id a; ...)' for the flags ``bad`` [B], up to 5 named."""
    idx = bad.nonzero().squeeze(-1)
    rows = windows.index.iloc[idx[:5].numpy()]
    named = "; ".join(f"clip {r.clip}, start_frame {r.start_frame}, agent_id {r.agent_id}" for r in rows.itertuples())
    return f"{len(idx)} pedestrian-window(s) ({named}{'; ...' if len(idx) > 5 else ''})"


def finite_rows(a: Tensor) -> Tensor:
    """[B] bool: every element of ``a[b]`` is finite. A sum is finite iff all its terms are (or it overflowed), so
    the element-wise test runs only on rows whose sum is not (a sum reads the samples ~20x faster here)."""
    flat = a.flatten(1)
    ok = torch.isfinite(flat.sum(-1))
    if not ok.all():
        bad = (~ok).nonzero().squeeze(-1)
        ok[bad] = torch.isfinite(flat[bad]).all(-1)
    return ok


def check_prediction(windows: Windows, pred: Prediction) -> Prediction:
    """``pred`` if its samples, weights and ESS are finite; otherwise a ValueError naming the windows."""
    ok = finite_rows(pred.samples) & finite_rows(pred.weights)
    if pred.ess is not None:
        ok &= torch.isfinite(pred.ess)
    if not ok.all():
        raise ValueError(f"non-finite samples, weights or ESS in {name_windows(windows, ~ok)}: coordinates or "
                         "displacements too large for the arithmetic (overflow)?")
    return pred
