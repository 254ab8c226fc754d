"""The scale class in the step-gain mixture (``inference.sampling.stepgain``): each component's class posterior is
the closed-form evidence of y under its gains, and the mixture weighted with the classes' probabilities recovers an
exactly known class posterior that the q = 1 class allocation of every component misses."""
import torch

from inference.kalman.classes import class_covariance, class_log_evidence
from inference.sampling.context import make_context
from inference.sampling.proposal import step_gain_gaussian
from inference.sampling.stepgain import (
    allocation,
    class_log_posteriors,
    class_priors,
    mixture_draws,
    mixture_log_ratio,
)
from inference.sampling.weights import class_log_posterior
from inference.types import PredictConfig
from osp_pyro.params import get_params

DUT = get_params("osp-pyro-dut")       # 8 classes: velocity scales 1.0 x4, 2.33 x4
N_OBS = 30
P_YIELD = 0.98        # q_g's P(q_t = 0) at the true yield steps: close to the target's gains, not equal


def dense_log_evidence(y: torch.Tensor, g: torch.Tensor, sigma: float, r: float) -> torch.Tensor:
    """[W] log N(y; 0, G C G + r^2 I), both axes: y_t = g_t v_t + N(0, r^2) with v the class's random walk."""
    m = y.shape[1]
    C = class_covariance(m, torch.tensor(sigma, dtype=torch.float64))
    out = []
    for yw, gw in zip(y, g):
        cov = gw[:, None] * C * gw[None, :] + r * r * torch.eye(m, dtype=torch.float64)
        mvn = torch.distributions.MultivariateNormal(torch.zeros(m, dtype=torch.float64), cov)
        out.append(mvn.log_prob(yw.T).sum())
    return torch.stack(out)


def yielding_velocities(W: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(y [W, N_OBS - 1, 2], true gains [W, N_OBS - 1]): class 0's random walk (velocity scale 1.0) from 1.3 m/s,
    seen through gain 0.25 at steps 8..19 (a yield) and 1 elsewhere, observation noise ``obs_sd``."""
    ctx = make_context(DUT, PredictConfig(), N_OBS, 50)
    gen = torch.Generator().manual_seed(seed)
    m = N_OBS - 1
    inc = DUT.sigma_v * DUT.velocity_scales[0] * torch.randn(W, m, 2, dtype=torch.float64, generator=gen)
    inc[:, 0] = torch.tensor([1.3, 0.2], dtype=torch.float64)
    v = inc.cumsum(1)
    g = torch.ones(W, m, dtype=torch.float64)
    g[:, 8:20] = 0.25
    y = g[..., None] * v + ctx.obs_sd * torch.randn(W, m, 2, dtype=torch.float64, generator=gen)
    return y, g


def test_component_class_posteriors_are_the_closed_form_evidence():
    """Gains 1 and gain h: ``weights.class_log_posterior`` (the q = 1 and gain-h models' class posteriors);
    per-step gains g (E[g^2] = E[g]^2): the dense Gaussian evidence of y_t = g_t v_t + noise, normalised."""
    ctx = make_context(DUT, PredictConfig(), N_OBS, 50)
    prec, index = class_priors(ctx, N_OBS)
    y, g = yielding_velocities(3, seed=1)
    log_prior = DUT.scale_prior().log().expand(3, DUT.n_scales).double()
    ones = torch.ones_like(g)
    comps = [step_gain_gaussian(prec, y, a, a * a, ctx.obs_sd) for a in (ones, 0.6 * ones, g)]
    got = class_log_posteriors(comps, index, log_prior)                              # [W, C, J]
    for j, h in ((0, 1.0), (1, 0.6)):
        torch.testing.assert_close(got[:, j], class_log_posterior(ctx, y, h, log_prior), rtol=0, atol=1e-8)
    sigmas = [DUT.sigma_v * s for s in DUT.velocity_scales]
    ll = torch.stack([dense_log_evidence(y, g, s, ctx.obs_sd) for s in sigmas], -1) + log_prior
    torch.testing.assert_close(got[:, 2], ll - ll.logsumexp(-1, keepdim=True), rtol=0, atol=1e-8)
    # the same check for class_log_evidence's dense route at gains 1 (an independent code path)
    ref = class_log_evidence(y, torch.tensor(sigmas, dtype=torch.float64), ctx.obs_sd) + log_prior
    torch.testing.assert_close(got[:, 0], ref - ref.logsumexp(-1, keepdim=True), rtol=0, atol=1e-8)


def class_estimate(per_component: bool, W: int = 3, K: int = 3000) -> tuple[torch.Tensor, torch.Tensor,
                                                                            torch.Tensor]:
    """(the mixture's weighted P(c | y) [W, J], the exact one [W, J], ESS [W]) for a target whose decisions are
    known: pi(c, v) ∝ pi_c p(v | c) prod_t N(y_t; g_t v_t, r^2) with the true gains of ``yielding_velocities``,
    so that pi / q_1 = prod_t N(y_t; g_t v_t, r^2) / N(y_t; v_t, r^2) (the role of L_t / N_t) and P(c | y) is
    the dense closed form. Components q_1, q_h (h = 0.6) and q_g (P(yield) = ``P_YIELD`` at the true yield steps);
    ``per_component``: each allocates by its own class posterior (``allocation``: mixed with the prior), else all
    by q_1's (the old proposal)."""
    ctx = make_context(DUT, PredictConfig(n_samples=K), N_OBS, 50)
    prec, index = class_priors(ctx, N_OBS)
    y, g = yielding_velocities(W, seed=0)
    log_prior = DUT.scale_prior().log().expand(W, DUT.n_scales).double()
    ones = torch.ones_like(g)
    py = P_YIELD * (g < 1).double()
    moments = [(ones, ones), (0.6 * ones, 0.36 * ones), (1 - py * (1 - g), 1 - py * (1 - g * g))]
    comps = [step_gain_gaussian(prec, y, a, b, ctx.obs_sd) for a, b in moments]
    log_post = class_log_posteriors(comps, index, log_prior)                         # [W, C, J]
    log_post = allocation(log_post, log_prior) if per_component else log_post[:, :1].expand_as(log_post)
    rows = (torch.arange(W)[:, None] * 7919 + torch.arange(K)) % ctx.bank.rows
    v, cls, _, _ = mixture_draws(ctx, y, rows, log_post, comps, index)
    vo = v[:, :, :-1]
    r2 = 2 * ctx.obs_sd ** 2
    lr = ((y[:, None] - vo).square() - (y[:, None] - g[:, None, :, None] * vo).square()).sum((-1, -2)) / r2
    log_class = log_post.gather(2, cls[:, None].expand(W, len(comps), K)).transpose(1, 2)
    log_q1 = class_log_posterior(ctx, y, 1.0, log_prior).gather(1, cls)
    w = torch.softmax(lr + mixture_log_ratio(comps, v, index[cls], log_class, log_q1), -1)
    est = torch.stack([(w * (cls == c)).sum(-1) for c in range(DUT.n_scales)], -1)
    sigmas = [DUT.sigma_v * s for s in DUT.velocity_scales]
    ll = torch.stack([dense_log_evidence(y, g, s, ctx.obs_sd) for s in sigmas], -1) + log_prior
    return est, (ll - ll.logsumexp(-1, keepdim=True)).exp(), 1 / w.square().sum(-1)


def test_mixture_recovers_the_exact_class_posterior():
    """The yield makes the q = 1 model explain the slowdown by the rough classes (velocity scale 2.33): its class
    posterior gives the true, smooth classes under 1e-4, so allocated by it no component draws them and the old
    mixture's P(scale 1.0) is 0 where the exact one is 0.3 to 0.9. With each component's own class posterior
    (``allocation``) every class's estimate is the exact one within Monte Carlo error."""
    low = torch.tensor(DUT.velocity_scales) == 1.0
    est, exact, ess = class_estimate(per_component=True)
    old, _, _ = class_estimate(per_component=False)
    p_true = exact[:, low].sum(-1)
    ctx = make_context(DUT, PredictConfig(), N_OBS, 50)
    y, _ = yielding_velocities(3, seed=0)
    q1 = class_log_posterior(ctx, y, 1.0, DUT.scale_prior().log().expand(3, DUT.n_scales).double()).exp()
    assert (q1[:, low].sum(-1) < 1e-4).all(), q1
    assert (p_true > 0.25).all(), p_true
    assert (old[:, low].sum(-1) < 1e-3).all(), old
    tol = 4 * (exact * (1 - exact) / ess[:, None]).sqrt() + 0.01
    assert (ess > 300).all() and ((est - exact).abs() < tol).all(), (est, exact, ess)
    torch.testing.assert_close(est.sum(-1), torch.ones(3, dtype=torch.float64), rtol=0, atol=1e-9)


def test_class_fractions_and_blocked_evidence_are_the_plain_sums():
    """``class_fractions`` (one scatter) is bit for bit the mean of each class's indicators, and
    ``class_log_evidence`` computed ``block`` windows at a time (a multiple of 4) is bit for bit the whole batch's
    at once."""
    from inference.sampling.weights import class_fractions
    g = torch.Generator().manual_seed(3)
    for K in (1, 7, 100, 333):
        cls = torch.randint(0, 8, (50, K), generator=g).sort(1).values
        plain = torch.stack([(cls == c).double().mean(1) for c in range(8)], 1)
        assert torch.equal(class_fractions(cls, 8), plain)
    y = torch.randn(300, N_OBS - 1, 2, generator=g, dtype=torch.float64)
    sig = torch.tensor(DUT.velocity_scales, dtype=torch.float64) * DUT.sigma_v
    whole = class_log_evidence(y, sig, 0.3, block=len(y))
    for block in (4, 8, 128):
        assert torch.equal(class_log_evidence(y, sig, 0.3, block=block), whole)
