"""The inference lab: the prediction routes validated against the model itself (issue 28).

Layers within the lab, bottom up:

* ``prior``: windows drawn from the prior predictive of ``osp_model`` (its one transition, its anchored
  observation model), with the latents behind them;
* ``draws``: a route's weighted posterior draws of the latents (v, scale class, observed yields) beside its
  Prediction;
* ``sbc``: simulation-based calibration (``osp-pyro validate sbc``);
* ``evidence``: log p(observed window), the route's estimate against a 100,000-draw reference;
* ``agreement``: osp's posterior mean and sd of v_29 against NUTS's (``inference.nuts``, the slow reference), in Monte Carlo standard errors;
* ``table``: the routes' comparison table (``osp-pyro bench inference``).
"""
