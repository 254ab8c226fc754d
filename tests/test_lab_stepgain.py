"""The per-step-gain mixture proposal (``inference.sampling.stepgain``): its Gaussians are the closed-form Kalman
posteriors, its weights do not depend on chunking, and the route's evidence on yielding windows, where the q = 1
and gain-h proposals miss a mode, is the reference's."""
import math

import torch

from inference import predict
from inference.lab.draws import STEP_GAIN, osp_draws
from inference.lab.evidence import reference_log_evidence, route_log_evidence
from inference.lab.prior import prior_windows
from inference.nuts.whitening import gain_proposal
from inference.sampling.context import make_context
from inference.sampling.proposal import step_gain_gaussian
from inference.sampling.stepgain import class_priors, mixture_log_ratio, shares
from inference.types import PredictConfig
from osp_pyro.params import get_params

IND = get_params("anderson2020-ind")


def test_constant_gains_are_the_gain_h_closed_form():
    """E[g] = h, E[g^2] = h^2 at every step is the gain-h proposal: the same mean and covariance as the dense
    closed form (``nuts.whitening.gain_proposal``), and log_prob is torch's MultivariateNormal on each axis."""
    w, _ = prior_windows(IND, 3, seed=5)
    ctx = make_context(IND, PredictConfig(), 30, 50)
    prec, index = class_priors(ctx, 30)
    y = (w.observed[:, 1:] - w.observed[:, :-1]).double() / IND.dt
    for h in (1.0, 0.4):
        g = torch.full(y.shape[:2], h, dtype=torch.float64)
        q = step_gain_gaussian(prec, y, g, g * g, ctx.obs_sd)
        ref = gain_proposal(w.observed, IND, h)
        torch.testing.assert_close(q.mean[:, 0], ref.mean, rtol=0, atol=1e-9)
        P = torch.diag(q.diag[0, 0]) + torch.diag(q.off[0, 0], 1) + torch.diag(q.off[0, 0], -1)
        torch.testing.assert_close(torch.linalg.inv(P), ref.tril @ ref.tril.T, rtol=1e-7, atol=1e-10)
        L = torch.diag(q.l_diag[0, 0]) + torch.diag(q.l_sub[0, 0], -1)
        torch.testing.assert_close(L @ L.T, P)
        z = torch.randn(3, 5, 30, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
        u = torch.zeros(3, 5, dtype=torch.long)
        v = q.draw(z, u)
        mvn = torch.distributions.MultivariateNormal(ref.mean[:, None].transpose(-1, -2), ref.tril @ ref.tril.T)
        expected = mvn.log_prob(v.transpose(-1, -2)).sum(-1)                     # [3, 5], both axes
        # (log_prob expands the quadratic form: terms of 1e6 nats cancel to a few hundred, so 1e-10 relative)
        torch.testing.assert_close(q.log_prob(v, u), expected, rtol=1e-10, atol=1e-7)
        # a draw is mean + L^-T z: its whitening L^T (v - mean) gives z back
        d = v - q.mean[:, 0, None]
        Lt = q.l_diag[:, 0, None, :, None] * d
        Lt[:, :, :-1] += q.l_sub[:, 0, None, :, None] * d[:, :, 1:]
        torch.testing.assert_close(Lt, z)


def test_mixture_log_ratio_is_that_of_the_full_densities():
    """``mixture_log_ratio`` (relative densities, the prior term left out) is log q_1(c, v) - log sum_j (n_j / K)
    q_j(c, v) of the full densities (``log_prob`` plus the class probabilities: the components' in the sum, the
    q = 1 proposal's in the numerator), for distinct components and two scale classes' priors; 0 for equal ones."""
    w, _ = prior_windows(IND, 2, seed=6)
    ctx = make_context(IND, PredictConfig(), 30, 50)
    prec, _ = class_priors(ctx, 30)
    prec = tuple(torch.cat([a, 4 * a]) for a in prec)                                # U = 2 random-walk priors
    y = (w.observed[:, 1:] - w.observed[:, :-1]).double() / IND.dt
    g = torch.ones(y.shape[:2], dtype=torch.float64)
    gen = torch.Generator().manual_seed(1)
    h = 0.3 + 0.7 * torch.rand(y.shape[:2], dtype=torch.float64, generator=gen)
    comps = [step_gain_gaussian(prec, y, a, b, ctx.obs_sd) for a, b in ((g, g), (0.5 * g, 0.25 * g), (h, h * h))]
    u = torch.randint(0, 2, (2, 7), generator=gen)
    v = comps[2].draw(torch.randn(2, 7, 30, 2, dtype=torch.float64, generator=gen), u)
    log_class = torch.log_softmax(torch.randn(2, 7, 3, dtype=torch.float64, generator=gen), -1)
    full = torch.stack([q.log_prob(v, u) + log_class[..., j] + math.log(k / 7)
                        for j, (q, k) in enumerate(zip(comps, shares(7, 3)))], -1)
    log_q1 = torch.randn(2, 7, dtype=torch.float64, generator=gen)                    # the numerator's class term
    torch.testing.assert_close(mixture_log_ratio(comps, v, u, log_class, log_q1),
                               comps[0].log_prob(v, u) + log_q1 - full.logsumexp(-1), rtol=0, atol=1e-8)
    same = mixture_log_ratio([comps[0]] * 3, v, u, log_class[..., :1].expand(2, 7, 3), log_class[..., 0])
    torch.testing.assert_close(same, torch.zeros_like(same), rtol=0, atol=1e-10)
    assert shares(100, 3) == [34, 33, 33] and sum(shares(7, 3)) == 7


def test_weights_do_not_depend_on_chunking():
    """The mixture runs in float64: the same weights whether the windows come in one chunk or in chunks of 7."""
    w, _ = prior_windows(IND, 40, seed=3)
    whole = osp_draws(w, IND, chunk=256)
    parts = osp_draws(w, IND, chunk=7)
    assert (whole.gain == STEP_GAIN).any()
    torch.testing.assert_close(whole.weights, parts.weights, rtol=1e-8, atol=1e-12)


def test_evidence_on_a_window_that_yielded_throughout():
    """The first prior window of seed 0 with a vehicle yields at all 29 observed steps (desired speed about
    4.7 m/s, observed about 1.2): before the mixture the route's log Z was 5 nats below the reference's (the
    q = 1 and gain-h proposals missed that mode). Now it is within 0.05 nats, and the window took the mixture."""
    sim, truth = prior_windows(IND, 32, seed=0)
    b = int(sim.vehicle_mask[sim.scene].any(-1).nonzero()[0])
    assert int((truth.q[b, :29] == 0).sum()) == 29
    w = sim.select([b])
    assert float(osp_draws(w, IND).gain[0]) == STEP_GAIN
    est = torch.stack([route_log_evidence(w, IND, PredictConfig(seed=s)) for s in range(3)])
    ref, ess = reference_log_evidence(w, IND, n_draws=20_000)
    assert math.isfinite(float(ref)) and ess > 200
    assert (est.mean() - ref).abs() < 0.05, (est, ref)


def test_fewer_draws_than_mixture_components():
    """K = 1 and 2 are below the mixture's three components (``shares`` gives one of them no draws): the windows that
    take the mixture still get finite draws and weights summing to 1, as at K = 3 (a component without draws has no
    mass; its class fractions were 0 / 0 before)."""
    sim, _ = prior_windows(IND, 32, seed=0)
    mixed = osp_draws(sim, IND).gain == STEP_GAIN
    assert mixed.any()
    for K in (1, 2, 3):
        pred = predict("osp", sim, IND, PredictConfig(n_samples=K, seed=0))
        assert torch.isfinite(pred.samples).all() and pred.samples.shape[1] == K
        torch.testing.assert_close(pred.weights.sum(-1), torch.ones(len(sim), dtype=pred.weights.dtype))
