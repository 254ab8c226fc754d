"""One parameter object for the OSP model, with validation, JSON save/load and named presets.

Units: meters, seconds; ``sigma_v`` is the per-step (dt) standard deviation
of the desired-velocity random walk in m/s; ``sigma_x`` the observation noise
in m. ``u`` holds f_u at |x_perp| = 0, 1, ..., u_max (``functions.py``);
``beta`` is ``[bias, 5x5 grid row-major (rows log10 d, columns log10 tau)]``.
"""
from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import torch
from torch import Tensor

# Parameter values hard-coded in the original authors' public OSP implementation (MIT licence, 2020),
# as listed in ../shared/reference/osp_reference_params.json. "ind" was trained on inD and produced the
# paper's DUT results; "dut" was trained on DUT.
_REFERENCE = {
    "ind": {"sigma_v": 0.0027, "u": [-0.39, 1.0, 0.0, 0.34, 0.46, 0.7, 0.06], "beta_bias": 5.62,
            "beta_grid": [[-16.47, -13.18, 0.59, 2.25, 0.48], [-5.36, -2.5, 0.56, 2.57, 0.94],
                          [23.31, 2.79, 1.07, 2.44, 0.87], [-4.5, 3.33, 2.56, 1.58, 0.06],
                          [-4.31, 1.17, 0.84, 0.45, 4.09]]},
    "dut": {"sigma_v": 0.0035, "u": [0.0, -1.0, 0.52, 0.23, 0.43, 0.89, 0.08], "beta_bias": 6.23,
            "beta_grid": [[-19.65, -27.79, 21.83, 0.4, 0.02], [-8.03, -1.77, 3.35, 1.07, 0.07],
                          [24.54, 5.11, 2.13, 1.83, 0.21], [0.0, 0.06, 0.74, 0.53, 0.04],
                          [0.0, 0.0, 0.0, 0.0, 1.54]]},
}
_SOURCE = ("original OSP implementation (Anderson et al., MIT licence, 2020), hard-coded values; "
           "see ../shared/reference/osp_reference_params.json")


@dataclass(frozen=True)
class OSPParams:
    u: tuple[float, ...] = (1.0,) * 7            # f_u at the nodes, each in [-1, 1]
    beta: tuple[float, ...] = (0.0,) * 26        # [bias, grid]; beta . z = logit P(continue)
    sigma_v: float = 0.0027                      # m/s per step
    sigma_x: float = 0.05                        # m
    dt: float = 0.1                              # s
    u_max: float = 6.0                           # m, range of f_u and of the candidate set
    l: float = 2.0                               # m, vehicle half length (candidates have x_par >= -l)
    min_vehicle_speed: float = 0.5               # m/s, a slower vehicle has no path to cross: never a candidate
    grid_lo: float = 0.0                         # log10 units, range of the f_beta grid
    grid_hi: float = 1.6
    alpha_u: float = 1 / 20**2                   # prior strength, -log p(u) = alpha_u |u|^2
    alpha_beta: float = 1 / 10**2
    source: str = "default"
    extra: dict = field(default_factory=dict)    # provenance of fitted parameters (not used by the model)

    def __post_init__(self):
        object.__setattr__(self, "u", tuple(float(x) for x in self.u))
        object.__setattr__(self, "beta", tuple(float(x) for x in self.beta))
        self.validate()

    @property
    def n_u(self) -> int:
        return len(self.u)

    @property
    def n_b(self) -> int:
        return round(math.sqrt(len(self.beta) - 1))

    def validate(self) -> None:
        problems = []
        if self.n_u < 2:
            problems.append(f"u needs at least 2 nodes, got {self.n_u}")
        if any(not -1.0 <= x <= 1.0 for x in self.u):
            problems.append(f"u must lie in [-1, 1], got {self.u}")
        if self.n_b < 2 or self.n_b**2 + 1 != len(self.beta):
            problems.append(f"beta must have 1 + n_b^2 entries, got {len(self.beta)}")
        if any(not math.isfinite(x) for x in self.u + self.beta):
            problems.append("u and beta must be finite")
        for name in ("sigma_v", "sigma_x", "dt", "u_max"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                problems.append(f"{name} must be positive, got {value}")
        if not self.grid_hi > self.grid_lo:
            problems.append("grid_hi must exceed grid_lo")
        if problems:
            raise ValueError("invalid OSPParams: " + "; ".join(problems))

    def tensors(self, dtype=torch.float64) -> tuple[Tensor, Tensor]:
        """(u [n_u], beta [1 + n_b^2]) as tensors."""
        return torch.tensor(self.u, dtype=dtype), torch.tensor(self.beta, dtype=dtype)

    def replace(self, **changes) -> "OSPParams":
        return replace(self, **changes)

    def to_json(self, path: str | Path | None = None) -> str:
        text = json.dumps(asdict(self), indent=2)
        if path is not None:
            Path(path).write_text(text + "\n")
        return text

    @classmethod
    def from_dict(cls, d: dict) -> "OSPParams":
        d = dict(d)
        if "beta" not in d and "beta_bias" in d:              # the reference file's layout
            d["beta"] = [d.pop("beta_bias")] + [x for row in d.pop("beta_grid") for x in row]
        known = set(cls.__dataclass_fields__)
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"unknown parameter field(s) {unknown}; expected some of {sorted(known)}")
        return cls(**d)

    @classmethod
    def load(cls, path: str | Path) -> "OSPParams":
        path = Path(path)
        try:
            return cls.from_dict(json.loads(path.read_text()))
        except (ValueError, TypeError) as e:
            raise ValueError(f"file {path}: {e}") from None


PRESETS = {
    "anderson2020-ind": lambda: OSPParams.from_dict({**_REFERENCE["ind"], "source": "inD-trained: " + _SOURCE}),
    "anderson2020-dut": lambda: OSPParams.from_dict({**_REFERENCE["dut"], "source": "DUT-trained: " + _SOURCE}),
}


def get_params(name_or_path: str | Path) -> OSPParams:
    """A preset name (``anderson2020-ind``, ``anderson2020-dut``) or a JSON file written by ``to_json``."""
    if str(name_or_path) in PRESETS:
        return PRESETS[str(name_or_path)]()
    path = Path(name_or_path)
    if not path.exists():
        raise ValueError(f"unknown parameters {name_or_path!r}: not a preset {sorted(PRESETS)} nor a file")
    return OSPParams.load(path)
