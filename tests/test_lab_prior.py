"""The lab's prior-predictive windows are draws of ``osp_model`` itself, and a route's draws are the sampler's."""
import pytest
import torch
from pyro import poutine

from inference.lab.draws import observed_yields, osp_draws
from inference.lab.prior import prior_windows, yield_count
from inference.posterior.discrete import sample_discrete
from osp_pyro.geometry import vehicle_ahead
from osp_pyro.model import osp_model
from osp_pyro.params import get_params

IND = get_params("anderson2020-ind")
# Two scale classes, their free-step factors, and the vehicle-ahead prior: every branch of the prior's sampling.
CLASSES = IND.replace(velocity_scales=(0.5, 3.0), scale_probs=(0.7, 0.3), future_scales=(0.8, 2.0),
                      ahead_scale_probs=(0.4, 0.6))


@pytest.mark.parametrize("params", [IND, CLASSES], ids=["J=1", "J=2-ahead"])
def test_a_draw_fed_back_into_osp_model_recovers_its_noise(params):
    """Condition osp_model on a draw's latents: its observed sites' means are the draw's xhat_t minus exactly the
    noise added, and its free positions are the draw's future (so the draw is the model's, step for step)."""
    w, truth = prior_windows(params, 24, seed=3)
    veh, mask = w.vehicle_tracks()
    data = {f"v_{t}": truth.v[:, t] for t in range(truth.v.shape[1])}
    data.update({f"r_{t}": truth.r[:, t - 1] for t in range(1, 80)})
    data.update({f"q_{t}": truth.q[:, t - 1].double() for t in range(1, 80)})
    if params.n_scales > 1:
        data["scale"] = truth.scale
    tr = poutine.trace(poutine.condition(osp_model, data=data)).get_trace(w.observed, veh, mask, params, n_free=50)
    for t in range(1, 30):
        mean = tr.nodes[f"xhat_{t}"]["fn"].mean
        torch.testing.assert_close(w.observed[:, t] - mean, truth.noise[:, t - 1], rtol=0, atol=1e-12)
    free = torch.stack([tr.nodes[f"x_{t}"]["value"] for t in range(30, 80)], 1)
    torch.testing.assert_close(free, w.future, rtol=0, atol=1e-9)
    assert (truth.noise.std() - params.sigma_x).abs() < 0.1 * params.sigma_x
    if params.ahead_scale_probs:       # the rejection step kept windows whose own flag is the one drawn under
        assert vehicle_ahead(w.observed, veh, mask, params).any()


def test_prior_windows_interact_and_are_reproducible():
    w, truth = prior_windows(IND, 120, seed=1)
    w2, truth2 = prior_windows(IND, 120, seed=1)
    assert torch.equal(w.observed, w2.observed) and torch.equal(truth.q, truth2.q)
    assert (yield_count(truth.q, 30) > 0).float().mean() > 0.1     # the decisions matter in these scenes
    quiet, qt = prior_windows(IND, 20, seed=1, with_vehicles=False)
    assert not quiet.vehicle_mask.any() and (yield_count(qt.q, 30) == 0).all()


def test_route_draws_are_the_predictions_and_yields_are_exact_given_v():
    """osp_draws checks its weights against the Prediction's; its v_29 are what the forecast moves on (with
    no vehicle the first free step is x_29 + v_29 dt exactly). observed_yields draws q from p(q | v, data): over
    many draws of one v its mean is that of pyro's infer_discrete on osp_model conditioned on v (another path)."""
    w, _ = prior_windows(IND, 40, seed=2)
    d = osp_draws(w, IND)
    assert d.v.shape == (40, 100, 30, 2) and torch.isfinite(d.v).all()
    quiet = ~w.vehicle_mask.any(-1)
    step = w.observed[:, -1, None] + d.v[:, :, -1] * IND.dt
    torch.testing.assert_close(d.samples[quiet, :, 0], step[quiet], rtol=0, atol=1e-5)
    yc = observed_yields(w, d.v, torch.Generator().manual_seed(0), IND)
    b = int(yc.float().mean(1).argmax())                        # a window that yields
    copies = d.v[b:b + 1, :1].expand(1, 4000, 30, 2)
    draws = observed_yields(w.select([b]), copies, torch.Generator().manual_seed(1), IND).double()
    veh, mask = w.vehicle_tracks()
    _, q = sample_discrete((w.observed[b:b + 1], veh[b:b + 1], mask[b:b + 1]), IND, v=d.v[b:b + 1, 0],
                           num_samples=4000, seed=0)                                 # [4000, 1, 29]
    other = (q == 0).sum(-1).double().flatten()
    assert other.mean() > 0.5
    se = (draws.var() / 4000 + other.var() / 4000).sqrt()
    assert (draws.mean() - other.mean()).abs() < 4 * se
