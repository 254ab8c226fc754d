"""osp-pyro: the OSP pedestrian model (Anderson, Vasudevan, Johnson-Roberson 2020) as a Pyro model.

The model side: data, geometry, learned functions, parameters and the Pyro model. Inference algorithms live in
the separate ``inference`` package, which this package never imports. The public API::

    load, make_windows, make_live_windows, Windows, data_root,           the canonical table, its evaluation
    dut_10hz_path, DataError                                             windows and live windows (no future)
    OSPParams, get_params, PRESETS                                        parameters (presets, JSON files)
    interaction, step_log_likelihood                                      one step: attention r_t, yield q_t,
                                                                          L_t = sum_{r,q} p(r,q) N(xhat_t; ...)
    osp_model, osp_steps_model, sample_paths                              the Pyro model (sequential / time-plated)
    simulate_scene, embedded_scene                                        scenes from known parameters
"""
from .data import DataError, Windows, data_root, dut_10hz_path, load, make_live_windows, make_windows
from .interaction import interaction, step_log_likelihood
from .model import osp_model, osp_steps_model, sample_paths
from .params import PRESETS, OSPParams, get_params
from .simulate import embedded_scene, simulate_scene

__version__ = "0.1.0"

__all__ = ["DataError", "OSPParams", "PRESETS", "Windows", "data_root", "dut_10hz_path", "embedded_scene",
           "get_params", "interaction", "load", "make_live_windows", "make_windows", "osp_model", "osp_steps_model", "sample_paths",
           "simulate_scene", "step_log_likelihood"]
