"""The argument checks of the public prediction entries (``inference.predict``, ``forecast``), run before any
work: a wrong type is a TypeError, a wrong value a ValueError, each naming the entry and the argument, as the
CLI names its flags. Tables are checked by ``osp_pyro.data.validate``, the one table check (``load`` runs it)."""
from __future__ import annotations

import numbers
from pathlib import Path

from inference.evaluation.methods import METHODS
from inference.types import PredictConfig
from osp_pyro.data import Windows
from osp_pyro.params import OSPParams, get_params


def check_method(caller: str, method) -> str:
    if not isinstance(method, str):
        raise TypeError(f"{caller}: method must be a method name (one of {sorted(METHODS)}), got "
                        f"{type(method).__name__}")
    if method not in METHODS:
        raise ValueError(f"{caller}: method {method!r} is unknown; expected one of {sorted(METHODS)}")
    return method


def check_windows(caller: str, windows) -> Windows:
    if not isinstance(windows, Windows):
        hint = " (a table: make_windows(table) or make_live_windows(table) first, or forecast(table, ...))" \
            if type(windows).__name__ == "DataFrame" else ""
        raise TypeError(f"{caller}: windows must be osp_pyro.data.Windows{hint}, got {type(windows).__name__}")
    return windows


def check_params(caller: str, params) -> OSPParams | None:
    """``params`` as OSPParams: given, a preset name or a JSON file path; None stays None."""
    if params is None or isinstance(params, OSPParams):
        return params
    if isinstance(params, (str, Path)):
        return get_params(params)
    raise TypeError(f"{caller}: params must be OSPParams, a preset name (e.g. 'anderson2020-ind') or a JSON file "
                    f"path, got {type(params).__name__}" + (" (OSPParams(**d) builds one from a dict)"
                                                              if isinstance(params, dict) else ""))


def check_config(caller: str, config) -> PredictConfig:
    if config is None:
        return PredictConfig()
    if not isinstance(config, PredictConfig):
        raise TypeError(f"{caller}: config must be a PredictConfig (e.g. PredictConfig(n_samples=100)), got "
                        f"{type(config).__name__}")
    return config


def check_count(caller: str, name: str, value) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < 1:
        raise (TypeError if not isinstance(value, numbers.Integral) or isinstance(value, bool) else ValueError)(
            f"{caller}: {name} must be a whole number >= 1, got {value!r}")
    return int(value)
