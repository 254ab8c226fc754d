"""Fitting (u, beta, sigma_v): the paper's block descent (``block_descent``), Pyro SVI (``svi``) and the one entry
point for both (``routes.fit_route``)."""

FIT_METHODS = ("block-descent", "svi-map", "svi-normal")     # the fit routes, named once
