"""Fitting (u, beta, sigma_v): the paper's block descent (``block_descent``), SVI (``svi``), the scale classes
(``scales``) and the one entry point (``routes.fit_route``), on the data both fits share (``tracks``: the tracks,
R-hat, exclusions and the Kalman-smoothed v; ``steps``: the SVI's packed steps; these two sit in the shared layer,
docs/design.md)."""

FIT_METHODS = ("block-descent", "svi-map", "svi-normal")     # the fit routes, named once
# The route a fit takes unless told: SVI-MAP, measured better than the paper's block descent on held-out clips for the
# point forecast and the predictive (docs/results: correct metrics, the predictive distribution).
DEFAULT_FIT_METHOD = "svi-map"
DEFAULT_CLASSES = 4       # free-step sds of the velocity random walk's scale classes (``scales``); 1: the paper's
DEFAULT_PAST_CLASSES = 2  # observed-window sds, paired with each of them (``scales.fit_scales``)
# The transient of the desired velocity (OSPParams.transient_scale / transient_rho), fitted with the scale classes
# (``scales.fit_scales(transient=True)``); False: the paper's random walk alone.
DEFAULT_TRANSIENT = False
# The transient's forms by name (``osp-pyro fit --transient``): none, one shared by every class, one per class.
TRANSIENTS = {"none": False, "shared": True, "class": "class"}
# The free steps' velocity deviation (OSPParams.free_rho): "walk" the paper's random walk (free_rho = 1), "damped" an
# AR(1) whose damping is fitted with the scale classes (``scales.fit_scales(damped=True)``).
FREE_STEPS = ("walk", "damped")
DEFAULT_FREE_STEPS = "walk"
# The free steps' drift toward a preferred walking speed along the observed heading (OSPParams.preferred_speed,
# osp_pyro.drift), fitted with the scale classes (``scales.fit_scales(heading=...)``); False: none, the paper's form.
DEFAULT_PREFERRED_SPEED = False
# The yield's effect on the step (``osp_pyro.functions.influence``): "scale" the paper's (a yielding pedestrian's step is
# scaled by the fitted f_u), "none" f_u = 1 (u = 1 at every node: the vehicles enter through the classes' prior only).
YIELD_FORMS = ("scale", "none")
# A third prior table of the classes for a vehicle ahead moving along the walking line (OSPParams.inline_scale_probs,
# geometry.vehicle_context); False: the two tables (none / a vehicle ahead).
DEFAULT_INLINE_PRIOR = False
DEFAULT_YIELD_FORM = "scale"
# The transient's axes (OSPParams.transient_along): "isotropic" one sd on both axes, "heading" its sd x b along the
# observed heading and / b across it, b fitted with the scale classes (``scales.fit_scales(frame=...)``).
TRANSIENT_AXES = ("isotropic", "heading")
DEFAULT_TRANSIENT_AXES = "isotropic"
# The place level's population (``place.fit_population``) on top of the classes: the default fit's file then holds
# what ``osp-pyro adapt`` and an unseen place need (``osp_pyro.place.for_sites``); its own table is unchanged.
DEFAULT_PLACES = True
# What the classes' second prior table calls a vehicle ahead (``routes.class_step``): "auto" fits it under each of
# ``osp_pyro.params.AHEAD_RULES`` and keeps the lower training loss.
DEFAULT_AHEAD_RULE = "auto"
# The rules a fit or adapt may be given (``--ahead-rule``, ``--adapt-ahead-rule``): each of
# ``osp_pyro.params.ALL_AHEAD_RULES`` and the two choices among them by training loss ("auto-scene": all three).
AHEAD_RULE_CHOICES = ("toward", "near", "scene", "auto", "auto-scene")
