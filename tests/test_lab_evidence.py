"""The evidence log p(observed window): exact without vehicles (closed form), the route's log weights are the
model's up to a constant per window, and the reference agrees with the route where its proposal is good."""
from dataclasses import replace

import torch

from inference.lab.draws import STEP_GAIN, osp_draws
from inference.lab.evidence import (
    gain_proposal,
    guide_log_evidence,
    log_weights,
    reference_log_evidence,
    route_log_evidence,
)
from inference.lab.prior import prior_windows
from inference.sampling.context import make_context
from inference.types import PredictConfig
from osp_pyro.model import random_walk_covariance
from osp_pyro.params import get_params

IND = get_params("anderson2020-ind")


def closed_form_log_evidence(observed, params):
    """Without vehicles: dxhat per axis ~ N(0, dt^2 H C H^T + sigma_x^2 I), C the random-walk prior covariance."""
    T = observed.shape[1]
    dx = (observed[:, 1:] - observed[:, :-1]).double()
    H = torch.eye(T, dtype=torch.float64)[:-1]
    S = params.dt ** 2 * H @ random_walk_covariance(T, params.sigma_v) @ H.T
    S = S + params.sigma_x ** 2 * torch.eye(T - 1, dtype=torch.float64)
    mvn = torch.distributions.MultivariateNormal(torch.zeros(T - 1, dtype=torch.float64), S)
    return mvn.log_prob(dx[..., 0]) + mvn.log_prob(dx[..., 1])


def test_without_vehicles_route_and_reference_are_the_closed_form():
    w, _ = prior_windows(IND, 4, seed=2, with_vehicles=False)
    exact = closed_form_log_evidence(w.observed, IND)
    torch.testing.assert_close(route_log_evidence(w, IND), exact, rtol=0, atol=1e-8)
    ref, ess = reference_log_evidence(w, IND, n_draws=20_000)
    assert ((ref - exact).abs() < 5 / ess.sqrt()).all()        # the mixture's weights vary; ESS ~ 4000 of 20000


def test_gain_proposals_are_the_samplers_and_route_weights_the_models():
    """gain_proposal's mean is the sampler's Kalman smoother (another code path), and the route's float32 log
    weights differ from log p(v) + sum log L_t - log q(v) (model densities, float64) by one constant per window."""
    w, _ = prior_windows(IND, 40, seed=1)
    ctx = make_context(IND, PredictConfig(), 30, 50)
    y = (w.observed[:, 1:] - w.observed[:, :-1]).double() / IND.dt
    for h in (1.0, 0.4):
        torch.testing.assert_close(gain_proposal(w.observed, IND, h).mean, ctx.proposal(h).mean(y), rtol=0, atol=1e-9)
    d = osp_draws(w, IND)
    assert (d.gain == 1.0).any()
    # the step-gain mixture's windows (gain STEP_GAIN): tests/test_lab_stepgain.py checks their evidence
    for h in d.gain.unique().tolist():
        if h == STEP_GAIN:
            continue
        idx = (d.gain == h).nonzero().squeeze(-1)
        ws = w.select(idx)
        diff = log_weights(ws, d.v[idx], IND, [gain_proposal(ws.observed, IND, h)]) - d.log_weights[idx]
        assert (diff.amax(1) - diff.amin(1)).max() < 1e-2, h


def test_route_evidence_near_reference_on_interacting_windows():
    """On prior windows whose route ESS is high (the q = 1 proposal covers the posterior) the K = 100 estimate is
    within a few of its own Monte Carlo errors of a 20,000-draw reference."""
    w, _ = prior_windows(IND, 12, seed=4)
    d = osp_draws(w, IND)
    good = ((d.ess > 50) & w.vehicle_mask.any(-1)).nonzero().squeeze(-1)[:3]
    assert len(good) >= 2
    w = w.select(good)
    est = torch.stack([route_log_evidence(w, IND, PredictConfig(seed=s)) for s in range(4)])    # [4, b]
    ref, _ = reference_log_evidence(w, IND, n_draws=20_000, seed=1)
    assert ((est.mean(0) - ref).abs() < 0.05 + 4 * est.std(0) / 2).all(), (est, ref)


def test_guide_evidence_is_exact_without_vehicles_and_near_reference_with_them():
    """``osp-guide``'s log mean weight: the closed form where it fits nothing (no candidate), and within its Monte
    Carlo error of a 20,000-draw reference where it fits (a short fit: the estimator is unbiased for any guide)."""
    cfg = PredictConfig(options={"guide_steps": 10})
    w, _ = prior_windows(IND, 2, seed=2, with_vehicles=False)
    torch.testing.assert_close(guide_log_evidence(w, IND, cfg), closed_form_log_evidence(w.observed, IND),
                               rtol=0, atol=1e-8)
    w, _ = prior_windows(IND, 12, seed=4)
    w = w.select(w.vehicle_mask.any(-1).nonzero().squeeze(-1)[:2])
    est = torch.stack([route_log_evidence(w, IND, replace(cfg, seed=s), "osp-guide") for s in range(2)])   # [2, 2]
    ref, _ = reference_log_evidence(w, IND, n_draws=20_000, seed=1)
    assert ((est.mean(0) - ref).abs() < 0.05 + 4 * est.std(0)).all(), (est, ref)


def test_validate_evidence_cli(capsys):
    """One window per set, 2 seeds, a small reference: a row per set with finite bias and sd, JSON last."""
    import json
    import math

    from inference.cli.main import main
    assert main(["validate", "evidence", "--windows", "1", "--seeds", "2", "--reference", "2000", "--json"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert [r["windows_from"] for r in out["rows"]] == ["simulated", "dut"]
    assert all(r["windows"] == 1 and r["seeds"] == 2 and math.isfinite(r["logz_bias"]) for r in out["rows"])
