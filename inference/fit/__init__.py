"""Fitting (u, beta, sigma_v): the paper's block descent (``block_descent``), Pyro SVI (``svi``) and the one entry
point for both (``routes.fit_route``)."""

FIT_METHODS = ("block-descent", "svi-map", "svi-normal")     # the fit routes, named once
# The route a fit takes unless told: SVI-MAP, measured better than the paper's block descent on held-out clips for the
# point forecast and the predictive (README, sections 4 and "The predictive distribution").
DEFAULT_FIT_METHOD = "svi-map"
DEFAULT_CLASSES = 4       # free-step sds of the velocity random walk's scale classes (``scales``); 1: the paper's
DEFAULT_PAST_CLASSES = 2  # observed-window sds, paired with each of them (``scales.fit_scales``)
