"""Deterministic baselines: the paper's constant velocity and a recent-velocity variant.

``cv`` (the paper's): last observed position plus the *mean* of the 29
observed one-step displacements, per step. ``cv-recent``: the mean of the
last ``m`` displacements (``config.options["m"]``, default 10; choose it on
training clips only).
"""
from __future__ import annotations

import torch

from osp_pyro.data import Windows
from .predict import Prediction, PredictConfig


def constant_velocity(observed: torch.Tensor, n_pred: int, m: int | None = None) -> torch.Tensor:
    """[B, n_obs, 2] -> [B, n_pred, 2]: extrapolate the mean of the last ``m`` one-step displacements."""
    steps = observed[:, 1:] - observed[:, :-1]
    if m is not None:
        steps = steps[:, -m:]
    k = torch.arange(1, n_pred + 1, dtype=observed.dtype)
    return observed[:, -1:] + k[None, :, None] * steps.mean(1, keepdim=True)


def deterministic(pred: torch.Tensor) -> Prediction:
    return Prediction(samples=pred[:, None], weights=torch.ones(pred.shape[0], 1, dtype=pred.dtype))


def predict_cv(windows: Windows, params, config: PredictConfig) -> Prediction:
    return deterministic(constant_velocity(windows.observed, windows.n_pred))


def predict_cv_recent(windows: Windows, params, config: PredictConfig) -> Prediction:
    return deterministic(constant_velocity(windows.observed, windows.n_pred, int(config.options.get("m", 10))))
