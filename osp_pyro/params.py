"""One parameter object for the OSP model, with validation, JSON save/load and named presets.

Units: meters, seconds; ``sigma_v`` is the per-step (dt) standard deviation
of the desired-velocity random walk in m/s; ``sigma_x`` the observation noise
in m. ``u`` holds f_u at |x_perp| = 0, 1, ..., u_max (``functions.py``);
``beta`` is ``[bias, 5x5 grid row-major (rows log10 d, columns log10 tau)]``.
``velocity_scales`` ``(s_1, .., s_J)`` and ``scale_probs`` ``(pi_1, .., pi_J)`` are the per-window scale class
of the desired-velocity random walk (``model.py``: ``c ~ Cat(pi)``, innovations of sd ``s_c sigma_v``); the
defaults ``(1.0,)``, ``(1.0,)`` (J = 1) are the paper's single random walk. ``future_scales`` ``(f_1, .., f_J)``
(optional) gives class c another sd ``f_c sigma_v`` on the free steps after the last observed frame, so that a
class pairs how a pedestrian moved in the observed window with how they move next (empty: f = s).
``ahead_scale_probs`` (optional) is the classes' prior for windows with a vehicle ahead
(``geometry.vehicle_ahead``: a vehicle's candidate region on the pedestrian's constant-velocity path), which
``scale_probs`` then serves only for the others (empty: one prior for every window). ``ahead_rule`` says what
"ahead" means: ``"toward"`` (default) the candidate rule, walking toward the vehicle's line; ``"near"`` the
candidate region entered whichever way the pedestrian walks (``geometry.meets_vehicles(toward=False)``); ``"scene"``
some moving vehicle in the window's scene at its last observed frame, wherever it is (not a rule the fits' ``"auto"``
tries: ``SCENE_RULE``).
``inline_scale_probs`` (optional, with ``ahead_scale_probs``) splits the windows with a vehicle ahead: those whose
vehicle moves along the pedestrian's walking line (within 45 degrees either way: from behind or head-on,
``geometry.vehicle_context``), where pedestrians step aside, get this table; ``ahead_scale_probs`` the crossing ones.
``population`` (optional) is the place level's population (``osp_pyro.place.Population``: the base class table,
the spread of the place effects, the places seen). With an empty ``place`` (the default fit's file) the class
fields are the fit's own table, for the places it was fitted on, and ``osp_pyro.place.for_sites`` gives a place the
population never saw its table; else they hold the table at one place (``osp_pyro.place.at_place``), which
``place`` names (``{"site": None}``: an unseen place). Empty: no place level.
``transient_scale`` and ``transient_rho`` (optional, 0: the paper's form) add a transient to the desired velocity:
the pedestrian moves at ``v_t + e_t`` with ``e_t = rho e_{t-1} + N(0, transient_scale^2 I)`` while observed, a
stationary AR(1) deviation (a sway, a step aside, a brief slowdown) that decays, ``e_t = rho e_{t-1}``, once the
forecast starts (``osp_pyro.model``). ``class_transient_scales`` and ``class_transient_rhos`` (optional, one entry per
scale class; empty: every class has ``transient_scale``, ``transient_rho``) give each scale class its own transient,
e.g. a calm class whose sway fades in half a second and a manoeuvring one whose slowdown or swerve fades over
seconds, toward a velocity the window's whole track shows (``class_transient``).
``free_rho`` (default 1: the paper's random walk) damps the desired velocity's free deviation from the last observed
one: on the free steps ``v_{m+j} = v_m + w_j`` with ``w_j = free_rho w_{j-1} + N(0, (f_c sigma_v)^2 I)``, ``w_0 = 0``,
an AR(1) that forgets, where the walk's spread grows faster with the horizon than pedestrians' (``osp_pyro.model``).
``preferred_speed`` (default 0: none, the paper's form) gives the free steps a drift toward a preferred walking
speed v* along the observed heading: ``v_{m+j}`` gains ``(1 - preferred_rho^j) d`` with ``d = (v* - |vbar|)
vbar / |vbar|``, vbar the observed velocity over the last observed second (``osp_pyro.drift.preferred_drift``),
so a pedestrian seen slowed (waiting for a vehicle, starting) speeds back up, and one seen hurrying eases off.
``transient_along`` (optional, one entry b_c per scale class; empty: isotropic, the default) turns the transient
anisotropic in the frame of the observed heading (``osp_pyro.drift.observed_heading``; a window with no heading
takes the x axis): class c's innovations have sd ``b_c scale`` along the walk and ``scale / b_c`` across it
(``osp_pyro.model.transient_frame``); b_c = 1 for every class is the isotropic transient.
``class_transient_free_rhos`` (optional, one per scale class with ``class_transient_scales``; empty: each class's
``class_transient_rhos``) is the rate the transient decays at once the forecast starts, ``e_t = rho_f e_{t-1}``:
how long the sway or swerve seen at the last observed frame persists into the forecast.
"""
from __future__ import annotations

import json
import math
import numbers
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import torch
from torch import Tensor

# Parameter values hard-coded in the original authors' public OSP implementation (MIT licence, 2020),
# copied from its source. "ind" was trained on inD and produced the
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
_SOURCE = "original OSP implementation (Anderson et al., MIT licence, 2020), hard-coded values"
_CONVENTIONS = {"dt": 0.1, "sigma_x": 0.05}      # the reference file's "conventions" (dt_s, sigma_x_m)

# Unit, allowed range and meaning of every scalar field: (unit, lowest value, lowest allowed?, meaning).
# Every range is open at the top: values must be finite. u and beta are unitless (fractions, logit weights).
_SCALARS = {
    "sigma_v": ("m/s", 0.0, False, "per-step sd of the desired-velocity random walk"),
    "sigma_x": ("m", 0.0, False, "observation noise sd"),
    "dt": ("s", 0.0, False, "time step, must equal the data's"),
    "u_max": ("m", 0.0, False, "range of f_u and of the candidate set"),
    "l": ("m", 0.0, True, "vehicle half length"),
    "min_vehicle_speed": ("m/s", 0.0, True, "slower vehicles are never candidates"),
    "grid_lo": ("log10 units", -math.inf, False, "low end of the f_beta grid"),
    "grid_hi": ("log10 units", -math.inf, False, "high end of the f_beta grid"),
    "alpha_u": ("", 0.0, False, "prior strength, -log p(u) = alpha_u |u|^2"),
    "alpha_beta": ("", 0.0, False, "prior strength, -log p(beta) = alpha_beta |beta|^2"),
    "transient_scale": ("m/s", 0.0, True, "per-step sd of the transient's innovations (0: no transient)"),
    "transient_rho": ("", 0.0, True, "per-step decay of the transient, in [0, 1)"),
    "free_rho": ("", 0.0, True, "per-step damping of the free steps' velocity deviation, in [0, 1] (1: the walk)"),
    "preferred_speed": ("m/s", 0.0, True, "speed the free steps drift toward along the observed heading (0: none)"),
    "preferred_rho": ("", 0.0, True, "per-step decay of the gap to the preferred speed, in [0, 1]"),
}
# Fields a parameter file must give: the fitted parameters and the settings they were fitted under, which
# have no value valid for every data set. The other fields are the paper's constants (documented
# defaults, stated in the error; docs/errors.md).
REQUIRED = ("u", "beta", "sigma_v", "sigma_x", "dt")
AHEAD_RULES = ("toward", "near")      # what ``vehicle_ahead`` tests (module docstring); the fits' "auto" tries these
# A rule only asked for (``ahead_rule`` "scene", or "auto-scene" in the fits): the classes' second prior table for
# every window whose scene has a moving vehicle. Why: at citr_dev clips with and without the cart differ in spread
# far more than windows with and without a vehicle ahead do.
SCENE_RULE = "scene"
ALL_AHEAD_RULES = (*AHEAD_RULES, SCENE_RULE)


def _with_unit(text: str, name: str) -> str:
    unit = _SCALARS[name][0]
    return f"{text} {unit}" if unit else text


def _range(name: str) -> str:
    _, low, closed, _ = _SCALARS[name]
    return _with_unit(f"{'[' if closed else '('}{low:g}, inf)", name)


def _is_number(x) -> bool:
    """A real number; bools are not (JSON ``true`` would otherwise pass as 1)."""
    return isinstance(x, numbers.Real) and not isinstance(x, bool)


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
    velocity_scales: tuple[float, ...] = (1.0,)  # s_c: class c's random walk has sd s_c sigma_v per step
    scale_probs: tuple[float, ...] = (1.0,)      # pi_c = p(c), the per-window scale class's prior
    future_scales: tuple[float, ...] = ()        # f_c: class c's sd on the free steps, f_c sigma_v (empty: s_c)
    ahead_scale_probs: tuple[float, ...] = ()    # p(c | a vehicle ahead) (empty: scale_probs for every window)
    inline_scale_probs: tuple[float, ...] = ()   # p(c | a vehicle ahead along the walking line) (empty: ahead's)
    ahead_rule: str = "toward"                   # what "a vehicle ahead" means (AHEAD_RULES, module docstring)
    transient_scale: float = 0.0                 # m/s per step, sd of the transient's innovations (0: the paper's form)
    transient_rho: float = 0.0                   # per-step decay of the transient e_t = rho e_{t-1} + ...
    class_transient_scales: tuple[float, ...] = ()   # class c's transient_scale (empty: transient_scale for every c)
    class_transient_rhos: tuple[float, ...] = ()     # class c's transient_rho (empty: transient_rho for every c)
    transient_along: tuple[float, ...] = ()      # b_c: class c's transient sd x b_c along the heading, / b_c across
    class_transient_free_rhos: tuple[float, ...] = ()   # class c's transient decay on the free steps (empty: its rho)
    free_rho: float = 1.0                        # damping of the free steps' velocity deviation (1: the random walk)
    preferred_speed: float = 0.0                 # m/s, v* the free steps drift toward (0: no drift, the paper's form)
    preferred_rho: float = 1.0                   # per-step decay of the gap to v* (1: no drift)
    population: dict = field(default_factory=dict)   # osp_pyro.place.Population.to_dict() (empty: no place level)
    place: dict = field(default_factory=dict)        # the place the class fields are for (osp_pyro.place.at_place)
    source: str = "default"
    extra: dict = field(default_factory=dict)    # provenance of fitted parameters (not used by the model)

    def __post_init__(self):
        # Type checks first (naming the field), then store plain floats, then the ranges.
        problems = []
        for name, what in (("u", "f_u at |x_perp| = 0 .. u_max, each in [-1, 1]"),
                           ("beta", "1 + n_b^2 logit weights: bias, then the n_b x n_b grid"),
                           ("velocity_scales", "s_c, the random-walk sd of scale class c in units of sigma_v"),
                           ("scale_probs", "pi_c, the prior probability of scale class c"),
                           ("future_scales", "f_c, the free steps' random-walk sd of class c in units of sigma_v"),
                           ("ahead_scale_probs", "p(c | a vehicle ahead), the scale classes' prior there"),
                           ("inline_scale_probs", "p(c | a vehicle ahead along the walking line)"),
                           ("class_transient_scales", "class c's transient_scale, m/s per step"),
                           ("class_transient_rhos", "class c's transient_rho, per step"),
                           ("transient_along", "b_c, class c's transient sd factor along the observed heading"),
                           ("class_transient_free_rhos", "class c's transient decay on the free steps, per step")):
            value = getattr(self, name)
            items = None if isinstance(value, (str, bytes, dict)) or not hasattr(value, "__iter__") else list(value)
            if items is None or not all(_is_number(x) for x in items):
                problems.append(f"{name} must be a list of numbers ({what}), got {value!r}")
            else:
                object.__setattr__(self, name, tuple(float(x) for x in items))
        for name in _SCALARS:
            value = getattr(self, name)
            if _is_number(value):
                object.__setattr__(self, name, float(value))
            else:
                problems.append(f"{name} must be a number in {_range(name)} ({_SCALARS[name][3]}), "
                                f"got {value!r} ({type(value).__name__})")
        if not isinstance(self.source, str):
            problems.append(f"source must be a string, got {self.source!r}")
        if self.ahead_rule not in ALL_AHEAD_RULES:
            problems.append(f"ahead_rule must be one of {list(ALL_AHEAD_RULES)} (what a vehicle ahead means), got "
                            f"{self.ahead_rule!r}")
        for name in ("extra", "population", "place"):
            if not isinstance(getattr(self, name), dict):
                problems.append(f"{name} must be a dict (a JSON object), got {getattr(self, name)!r}")
        if problems:
            raise ValueError("invalid OSPParams: " + "; ".join(problems))
        self.validate()

    @property
    def n_u(self) -> int:
        return len(self.u)

    @property
    def n_b(self) -> int:
        return round(math.sqrt(max(len(self.beta) - 1, 0)))

    def validate(self) -> None:
        """Every field in its range; the message names each bad field, its value, unit and allowed range."""
        problems = []
        if self.n_u < 2:
            problems.append(f"u needs at least 2 nodes (f_u at |x_perp| = 0 .. u_max), got {self.n_u}")
        bad_u = [(i, x) for i, x in enumerate(self.u) if not -1.0 <= x <= 1.0]
        if bad_u:
            problems.append(f"u[{bad_u[0][0]}] = {bad_u[0][1]} is out of range: every u (a fraction of the "
                            "velocity kept, unitless) must be in [-1, 1]")
        if self.n_b < 2 or self.n_b**2 + 1 != len(self.beta):
            problems.append(f"beta must have 1 + n_b^2 entries with n_b >= 2 (bias, then the n_b x n_b grid "
                            f"row-major), got {len(self.beta)}")
        bad_beta = [(i, x) for i, x in enumerate(self.beta) if not math.isfinite(x)]
        if bad_beta:
            problems.append(f"beta[{bad_beta[0][0]}] = {bad_beta[0][1]} is not finite (logit weights, unitless)")
        J = len(self.velocity_scales)
        if J < 1 or len(self.scale_probs) != J:
            problems.append(f"velocity_scales and scale_probs must be non-empty and of the same length (one entry "
                            f"per scale class), got {len(self.velocity_scales)} and {len(self.scale_probs)}")
        if self.inline_scale_probs and not self.ahead_scale_probs:
            problems.append("inline_scale_probs splits the windows with a vehicle ahead: it needs ahead_scale_probs")
        for name in ("future_scales", "ahead_scale_probs", "inline_scale_probs"):
            if getattr(self, name) and len(getattr(self, name)) != J:
                problems.append(f"{name} must be empty or have one entry per scale class ({J}), got "
                                f"{len(getattr(self, name))}")
        for name in ("velocity_scales", "future_scales"):
            bad = [(i, x) for i, x in enumerate(getattr(self, name)) if not (math.isfinite(x) and x > 0)]
            if bad:
                problems.append(f"{name}[{bad[0][0]}] = {bad[0][1]} is out of range: every scale (a factor on "
                                "sigma_v, unitless) must be in (0, inf)")
        for name in ("scale_probs", "ahead_scale_probs", "inline_scale_probs"):
            probs = getattr(self, name)
            bad_p = [(i, x) for i, x in enumerate(probs) if not (math.isfinite(x) and x >= 0)]
            if bad_p:
                problems.append(f"{name}[{bad_p[0][0]}] = {bad_p[0][1]} is out of range: every probability must "
                                "be in [0, 1]")
            elif probs and not math.isclose(sum(probs), 1.0, rel_tol=0.0, abs_tol=1e-6):
                problems.append(f"{name} must sum to 1 (a distribution over the scale classes), got "
                                f"{sum(probs):.6g}")
        for name, (_unit, low, closed, meaning) in _SCALARS.items():
            value = getattr(self, name)
            if not (math.isfinite(value) and (value >= low if closed else value > low)):
                problems.append(f"{name} = {value} is out of range: must be in {_range(name)} ({meaning})")
        if not self.transient_rho < 1.0:
            problems.append(f"transient_rho = {self.transient_rho} is out of range: must be in [0, 1) (the "
                            "transient's per-step decay; 1 would be a second random walk)")
        if not self.free_rho <= 1.0:
            problems.append(f"free_rho = {self.free_rho} is out of range: must be in [0, 1] (the free steps' damping; "
                            "1 is the random walk)")
        if not self.preferred_rho <= 1.0:
            problems.append(f"preferred_rho = {self.preferred_rho} is out of range: must be in [0, 1] (the per-step "
                            "decay of the gap to the preferred speed)")
        problems += self._class_transient_problems()
        problems += self._along_problems()
        problems += self._free_rho_problems()
        if not self.grid_hi > self.grid_lo:
            problems.append(f"grid_hi = {self.grid_hi} must exceed grid_lo = {self.grid_lo} (log10 units)")
        if problems:
            raise ValueError("invalid OSPParams: " + "; ".join(problems))

    def _class_transient_problems(self) -> list[str]:
        scales, rhos = self.class_transient_scales, self.class_transient_rhos
        if not scales and not rhos:
            return []
        if len(scales) != self.n_scales or len(rhos) != self.n_scales:
            return [f"class_transient_scales and class_transient_rhos must both be empty or have one entry per scale "
                    f"class ({self.n_scales}), got {len(scales)} and {len(rhos)}"]
        bad = [f"class_transient_scales[{c}] = {s} is out of range: must be in (0, inf) m/s"
               for c, s in enumerate(scales) if not (math.isfinite(s) and s > 0)]
        return bad + [f"class_transient_rhos[{c}] = {r} is out of range: must be in [0, 1) (class c's per-step decay)"
                      for c, r in enumerate(rhos) if not 0.0 <= r < 1.0]

    def _along_problems(self) -> list[str]:
        b = self.transient_along
        if not b:
            return []
        if len(b) != self.n_scales or not self.has_transient:
            return [f"transient_along must be empty or have one entry per scale class ({self.n_scales}) of a model "
                    f"with a transient, got {len(b)} entries (transient: {self.has_transient})"]
        return [f"transient_along[{c}] = {x} is out of range: must be in (0, inf) (the transient's sd factor along "
                "the observed heading)" for c, x in enumerate(b) if not (math.isfinite(x) and x > 0)]

    @property
    def has_transient(self) -> bool:
        """Some scale class has a transient (``class_transient``): the model has the ``e_t`` sites."""
        return bool(self.class_transient_scales) or self.transient_scale > 0

    def _free_rho_problems(self) -> list[str]:
        rf = self.class_transient_free_rhos
        if not rf:
            return []
        if len(rf) != len(self.class_transient_scales):
            return [f"class_transient_free_rhos must be empty or have one entry per class transient "
                    f"({len(self.class_transient_scales)}), got {len(rf)}"]
        return [f"class_transient_free_rhos[{c}] = {r} is out of range: must be in [0, 1) (class c's transient decay "
                "on the free steps)" for c, r in enumerate(rf) if not 0.0 <= r < 1.0]

    @property
    def free_transient_decay(self) -> bool:
        """The transient decays at a rate of its own once the forecast starts (``class_transient_free_rhos``)."""
        return bool(self.class_transient_free_rhos) and self.class_transient_free_rhos != self.class_transient_rhos

    @property
    def free_transient_rhos(self) -> tuple[float, ...]:
        """Each class's transient decay on the free steps (``class_transient_free_rhos``, else its rho)."""
        return self.class_transient_free_rhos or self.transients[1]

    @property
    def heading_transient(self) -> bool:
        """The transient is anisotropic in the observed heading's frame (some ``transient_along`` b_c != 1)."""
        return any(b != 1.0 for b in self.transient_along)

    @property
    def damped(self) -> bool:
        """The free steps' velocity deviation is damped (``free_rho`` < 1), not the paper's random walk."""
        return self.free_rho < 1.0

    @property
    def drifting(self) -> bool:
        """The free steps drift toward ``preferred_speed`` (``osp_pyro.drift.preferred_drift``)."""
        return self.preferred_speed > 0 and self.preferred_rho < 1.0

    @property
    def parts(self) -> frozenset[str]:
        """The optional parts of the model these parameters have (``"transients"``, ``"damped free steps"``,
        ``"preferred speed"``, ``"heading transients"``, ``"transient free decay"``): a method whose model lacks one must refuse them
        (``inference.evaluation.methods.check_model_parts``)."""
        return frozenset(name for name, has in (("transients", self.has_transient),
                                                ("damped free steps", self.damped),
                                                ("preferred speed", self.drifting),
                                                ("heading transients", self.heading_transient),
                                                ("transient free decay", self.free_transient_decay)) if has)

    @property
    def transients(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """(scales, rhos) of the scale classes' transients, one per class (``class_transient``)."""
        pairs = [self.class_transient(c) for c in range(self.n_scales)]
        return tuple(a for a, _ in pairs), tuple(b for _, b in pairs)

    def class_transient(self, c: int) -> tuple[float, float]:
        """(scale, rho) of scale class c's transient: ``class_transient_*[c]``, else the shared fields."""
        if self.class_transient_scales:
            return self.class_transient_scales[c], self.class_transient_rhos[c]
        return self.transient_scale, self.transient_rho

    def class_along(self, c: int) -> float:
        """b_c of scale class c's transient (``transient_along``; 1: isotropic)."""
        return self.transient_along[c] if self.transient_along else 1.0

    def check_dt(self, dt: float, what: str = "the data") -> None:
        """Raise unless ``dt`` (s, e.g. ``Windows.dt``) is the parameters' step: ``sigma_v`` is per step and
        the velocities behind ``u``, ``beta`` were measured at that step, so they do not carry over."""
        if not math.isclose(self.dt, dt, rel_tol=1e-6, abs_tol=0.0):     # float noise of a rate is no mismatch
            raise ValueError(f"parameters have dt = {self.dt!r} s but {what} has dt = {dt!r} s: parameters "
                             f"hold at the step they were fitted at; fit them on {dt:.6g} s data")

    @property
    def n_scales(self) -> int:
        """J, the number of scale classes of the desired-velocity random walk (1: the paper's model)."""
        return len(self.velocity_scales)

    @property
    def free_scales(self) -> tuple[float, ...]:
        """f_c, the classes' random-walk sd on the free steps in units of sigma_v (``velocity_scales`` unless given)."""
        return self.future_scales or self.velocity_scales

    def single_walk(self) -> OSPParams:
        """The same parameters with the paper's one random walk: J = 1, no scale class (nor its f, pi, pi(ahead))."""
        return replace(self, velocity_scales=(1.0,), scale_probs=(1.0,), future_scales=(), ahead_scale_probs=(),
                       inline_scale_probs=(), population={}, place={}, class_transient_scales=(),
                       class_transient_rhos=(), transient_along=(), class_transient_free_rhos=())

    def scale_prior(self, ahead: Tensor | None = None, dtype=torch.float64) -> Tensor:
        """p(c | window) [B, J] (``ahead`` [B] bool, ``geometry.vehicle_ahead``; with ``inline_scale_probs`` its
        levels, long: 0 none, 1 crossing, 2 along the line), or p(c) [J] without ``ahead`` or ``ahead_scale_probs``."""
        pi = torch.tensor(self.scale_probs, dtype=dtype)
        if ahead is None or not self.ahead_scale_probs:
            return pi
        if self.inline_scale_probs and ahead.dtype != torch.bool:
            tables = torch.tensor([self.scale_probs, self.ahead_scale_probs, self.inline_scale_probs], dtype=dtype)
            return tables[ahead.long()]
        return torch.where(ahead.bool()[..., None], torch.tensor(self.ahead_scale_probs, dtype=dtype), pi)

    def tensors(self, dtype=torch.float64) -> tuple[Tensor, Tensor]:
        """(u [n_u], beta [1 + n_b^2]) as tensors."""
        return torch.tensor(self.u, dtype=dtype), torch.tensor(self.beta, dtype=dtype)

    def replace(self, **changes) -> OSPParams:
        return replace(self, **changes)

    def to_json(self, path: str | Path | None = None) -> str:
        d = asdict(self)
        if d["ahead_rule"] == "toward":   # the rule files had before it was a field: written as they were (their
            del d["ahead_rule"]           # fingerprints, e.g. osp-csis's networks, and older readers unchanged)
        for name in ("class_transient_scales", "class_transient_rhos", "inline_scale_probs", "transient_along",
                     "class_transient_free_rhos"):
            if not d[name]:               # the same: files without class transients are written as before
                del d[name]
        if d["free_rho"] == 1.0:          # and files of the walk
            del d["free_rho"]
        if d["preferred_speed"] == 0.0 and d["preferred_rho"] == 1.0:    # and files without the drift
            del d["preferred_speed"], d["preferred_rho"]
        text = json.dumps(d, indent=2)
        if path is not None:
            Path(path).write_text(text + "\n")
        return text

    @classmethod
    def from_dict(cls, d: dict) -> OSPParams:
        """Parameters as in a JSON file: every field of ``REQUIRED``; the others default (message lists them)."""
        d = dict(d)
        if "beta" not in d and "beta_bias" in d:              # the reference file's layout
            grid = d.pop("beta_grid", None)
            if not isinstance(grid, list) or not all(isinstance(row, list) for row in grid):
                raise ValueError(f"beta_bias needs beta_grid, a list of rows of numbers; got {grid!r}")
            d["beta"] = [d.pop("beta_bias")] + [x for row in grid for x in row]
        known = set(cls.__dataclass_fields__)
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"unknown parameter field(s) {unknown}; expected some of {sorted(known)}")
        missing = [name for name in REQUIRED if name not in d]
        if missing:
            defaults = ", ".join(_with_unit(f"{name} = {cls.__dataclass_fields__[name].default:g}", name)
                                 for name in _SCALARS if name not in REQUIRED)
            raise ValueError(f"missing field(s) {missing}: a parameter file must give {list(REQUIRED)} "
                             f"(no default fits every data set); the others default to {defaults}")
        return cls(**d)

    @classmethod
    def load(cls, path: str | Path) -> OSPParams:
        """A JSON object file as written by ``to_json``; every error names the file (and line, column)."""
        path = Path(path)
        if path.is_dir():
            raise ValueError(f"file {path}: is a folder, not a JSON parameter file")
        try:
            text = path.read_bytes().decode("utf-8-sig")        # a byte-order mark is read past, as in CSV files
        except UnicodeDecodeError as e:
            raise ValueError(f"file {path}: not UTF-8 text (byte 0x{e.object[e.start]:02x} at offset {e.start}), "
                             "not a JSON parameter file") from None
        except OSError as e:
            raise ValueError(f"file {path}: cannot read ({e.strerror or e})") from None
        try:
            d = json.loads(text, object_pairs_hook=unique_keys)
        except json.JSONDecodeError as e:
            raise ValueError(f"file {path}, line {e.lineno}, column {e.colno}: not valid JSON ({e.msg})") from None
        except ValueError as e:                                 # unique_keys
            raise ValueError(f"file {path}: {e}") from None
        if not isinstance(d, dict):
            kind = {list: "an array", str: "a string", bool: "a boolean", type(None): "null"}.get(type(d), "a number")
            raise ValueError(f"file {path}: expected a JSON object of parameter fields "
                             f'({{"u": [...], "beta": [...], ...}}), got {kind}')
        try:
            return cls.from_dict(d)
        except ValueError as e:
            raise ValueError(f"file {path}: {e}") from None


PRESET_DIR = Path(__file__).resolve().parent / "presets"     # fitted presets, JSON with their provenance in extra
PRESETS = {
    "anderson2020-ind": lambda: OSPParams.from_dict({**_REFERENCE["ind"], **_CONVENTIONS,
                                                     "source": "inD-trained: " + _SOURCE}),
    "anderson2020-dut": lambda: OSPParams.from_dict({**_REFERENCE["dut"], **_CONVENTIONS,
                                                     "source": "DUT-trained: " + _SOURCE}),
    # this project's default fit (osp-pyro fit) on all of DUT; extra["provenance"]: command, version, commit, data;
    # regenerated by benchmarks/make_preset.py
    "osp-pyro-dut": lambda: OSPParams.load(PRESET_DIR / "osp-pyro-dut.json"),
}


def unique_keys(pairs: list) -> dict:
    """A JSON object's pairs as a dict, or a ValueError naming a key given twice (json keeps the last silently)."""
    keys = [k for k, _ in pairs]
    twice = sorted({k for k in keys if keys.count(k) > 1})
    if twice:
        raise ValueError(f"key(s) {twice} given more than once in one JSON object")
    return dict(pairs)


def get_params(name_or_path: str | Path) -> OSPParams:
    """A preset name (``anderson2020-ind``, ``anderson2020-dut``, ``osp-pyro-dut``) or a JSON file written by
    ``to_json``."""
    if not isinstance(name_or_path, (str, Path)):
        raise TypeError(f"get_params: name_or_path must be a preset name {sorted(PRESETS)} or a JSON file path, "
                        f"got {type(name_or_path).__name__}")
    if str(name_or_path) in PRESETS:
        return PRESETS[str(name_or_path)]()
    path = Path(name_or_path)
    if not path.exists():
        raise ValueError(f"unknown parameters {name_or_path!r}: not a preset {sorted(PRESETS)} nor a file")
    return OSPParams.load(path)
