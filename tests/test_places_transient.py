"""The place level's likelihood with the classes' transients (``transient: "class"``): against its closed form
without them, and against Gaussian conditioning written out from the model's covariances."""
import math

import pytest
import torch

from inference.fit.place import PlaceData, base_population
from inference.fit.scales import window_data
from inference.kalman.classes import class_covariance
from osp_pyro.model import transient_covariance
from osp_pyro.place import class_logits
from tests.test_places import sim_params, simulated_windows

pytestmark = pytest.mark.usefixtures("one_thread")

D = torch.float64


def place_args(pop, seed=0):
    """Base logits, no vehicle-ahead table, and random effects of two places (delta, eta, zeta, xi)."""
    g = torch.Generator().manual_seed(seed)
    delta = 0.3 * torch.randn(2, pop.n_logits, generator=g, dtype=D)
    return (torch.tensor(pop.logits, dtype=D), None, delta, torch.tensor([0.2, -0.1], dtype=D),
            torch.tensor([0.1, 0.4], dtype=D), torch.tensor([0.3, -0.2], dtype=D))


@pytest.mark.parametrize("scales", [(1.0, 1.0), (1.0, 2.5)])
def test_a_vanishing_transient_gives_the_closed_form_likelihood(scales):
    """The dense path (per place, the scale fit's likelihood) equals the eigenbasis closed form when the
    transients vanish: the same windows, places and effects."""
    w = simulated_windows([0.0, 0.3], n=20)
    place = torch.tensor([0] * 20 + [1] * 20)
    p = sim_params().replace(velocity_scales=scales)
    pop = base_population(p)
    plain = PlaceData(w, p, pop, place)
    tiny = PlaceData(w, p.replace(class_transient_scales=(1e-9, 1e-9), class_transient_rhos=(0.5, 0.5)), pop, place)
    assert plain.transient is None and tiny.transient is not None
    args = place_args(pop)
    assert torch.allclose(tiny.nll(*args), plain.nll(*args), rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("free", [None, (0.5, 0.9)])
def test_the_likelihood_with_transients_is_gaussian_conditioning_on_the_models_covariance(free):
    """Each window's -sum_h log sum_c p(c | y) N(z_h; E[z_h | y, c], Var[z_h | y, c] I), written out from the
    velocities' prior covariance (the class's walk and its transient, ``osp_model``'s) with the composite
    likelihood's iid velocity noise sigma_x exp(xi) / dt, at each window's place; ``free``: the transients' own decay
    on the free steps (``OSPParams.class_transient_free_rhos``)."""
    w = simulated_windows([0.0, 0.3], n=4)
    place = torch.tensor([0] * 4 + [1] * 4)
    tr = ((0.05, 0.1), (0.8, 0.95))
    p = sim_params().replace(velocity_scales=(1.0, 2.5), class_transient_scales=tr[0], class_transient_rhos=tr[1],
                             class_transient_free_rhos=free or ())
    pop = base_population(p)
    logits, _, delta, eta, zeta, xi = args = place_args(pop, seed=1)
    got = PlaceData(w, p, pop, place).nll(*args)

    y, z = window_data(w)                                              # [B, m, 2], [B, H, 2]
    m, horizons = y.shape[1], (10, 20, 30, 40, 50)
    n_v = m + max(horizons)
    A = torch.zeros(len(horizons), n_v, dtype=D)
    for i, h in enumerate(horizons):
        A[i, m:m + h] = p.dt
    log_pi = torch.log_softmax(class_logits(pop, delta[place], logits=logits), -1)     # [B, J]
    for b in range(len(place)):
        k = int(place[b])
        terms = []
        for c in range(2):
            s = torch.tensor(p.velocity_scales[c] * p.sigma_v * math.exp(float(zeta[k])), dtype=D)
            f = torch.tensor(p.future_scales[c] * p.sigma_v * math.exp(float(eta[k])), dtype=D)
            C = class_covariance(n_v, s, f, switch=m) + transient_covariance(n_v, tr[0][c], tr[1][c], switch=m,
                                                                             free_rho=free and free[c])
            r2 = (p.sigma_x / p.dt) ** 2 * math.exp(2 * float(xi[k]))
            Syy = C[:m, :m] + r2 * torch.eye(m, dtype=D)
            Szy = A @ C[:, :m]
            gain = torch.linalg.solve(Syy, Szy.T).T                      # [H, m]
            mean = gain @ y[b]                                           # [H, 2]
            var = torch.diagonal(A @ C @ A.T) - (gain * Szy).sum(-1)     # [H]
            ev = sum(torch.distributions.MultivariateNormal(torch.zeros(m, dtype=D), Syy).log_prob(y[b, :, a])
                     for a in range(2))
            lg = -0.5 * (z[b] - mean).square().sum(-1) / var - torch.log(2 * math.pi * var)
            terms.append((ev + log_pi[b, c], lg))
        post = torch.log_softmax(torch.stack([t[0] for t in terms]), 0)   # log p(c | y)
        want = -torch.logsumexp(post[:, None] + torch.stack([t[1] for t in terms]), 0).sum()
        assert float(got[b]) == pytest.approx(float(want), rel=1e-8, abs=1e-8)
