"""osp-nuts: the potential is the model's posterior of v (exact check without vehicles), and on a single window
osp's posterior mean and sd of v_29 agree with NUTS's within 3 Monte Carlo standard errors (slow)."""
import numpy as np
import pytest
import torch

from inference.lab.draws import osp_draws
from inference.lab.nuts import nuts_window, potential
from inference.lab.prior import prior_windows
from osp_pyro.params import get_params

IND = get_params("anderson2020-ind")


def test_potential_without_vehicles_is_the_whitened_kalman_posterior():
    """No vehicle: the posterior of v is the q = 1 Kalman posterior, so with v = m + L z the potential is
    |z|^2 / 2 plus a constant: prior, likelihood and change of variables checked at once."""
    w, _ = prior_windows(IND, 1, seed=2, with_vehicles=False)
    fn, _ = potential(w, IND)
    g = torch.Generator().manual_seed(0)
    base = fn({"z": torch.zeros(30, 2, dtype=torch.float64)})
    for _ in range(3):
        z = torch.randn(30, 2, generator=g, dtype=torch.float64)
        torch.testing.assert_close(fn({"z": z}) - base, 0.5 * z.square().sum(), rtol=1e-9, atol=1e-8)


@pytest.mark.slow
def test_osp_agrees_with_nuts_on_an_interacting_window():
    """A prior-predictive window with a vehicle where osp's proposal is good (ESS > 50): 4 chains, R-hat < 1.01;
    |osp - NUTS| of the mean and the sd of v_29 within 3 combined MC standard errors (osp's: sd / sqrt(ESS) and
    sd / sqrt(2 ESS), NUTS's: ArviZ's mcse)."""
    w, _ = prior_windows(IND, 12, seed=4)
    d = osp_draws(w, IND)
    i = int(((d.ess > 50) & w.vehicle_mask.any(-1)).nonzero()[0])
    r = nuts_window(w.select([i]), IND, num_samples=300, warmup=200, chains=4, seed=0)
    assert (r.rhat < 1.01).all(), r.rhat
    wt, v = d.weights[i], d.v[i, :, -1]
    mean = (wt[:, None] * v).sum(0)
    sd = (wt[:, None] * (v - mean).square()).sum(0).sqrt()
    ess = float(d.ess[i])
    se_mean = np.hypot(sd.numpy() / np.sqrt(ess), r.mcse_mean)
    se_sd = np.hypot(sd.numpy() / np.sqrt(2 * ess), r.mcse_sd)
    assert (np.abs(mean.numpy() - r.mean) < 3 * se_mean).all(), (mean, r.mean, se_mean)
    assert (np.abs(sd.numpy() - r.sd) < 3 * se_sd).all(), (sd, r.sd, se_sd)
