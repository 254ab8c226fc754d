"""``osp-csis`` (``inference.sampling.csis``, ``inference.lab.csis``): the training objective is Pyro CSIS's loss,
training lowers it on held-out windows, the route equals ``osp`` where osp does not mix, and it finds
its network by the parameters' fingerprint."""
import pyro
import pyro.distributions as dist
import pytest
import torch
from pyro.infer import CSIS

from inference.evaluation.methods import get_predictor
from inference.lab.csis import csis_loss, proposal, train_csis, training_set
from inference.lab.prior import prior_windows
from inference.sampling.csis import YieldNet, find_net, fingerprint
from inference.types import PredictConfig
from osp_pyro.params import get_params

IND = get_params("anderson2020-ind")


def one_window(data, i):
    return type(data)(type(data.features)(*(a[i:i + 1] for a in data.features)), data.y[i:i + 1], data.v[i:i + 1],
                      data.u[i:i + 1], data.prior, data.obs_sd, data.gain[i:i + 1])


def test_csis_loss_is_pyro_csis_loss():
    """The same guide, the route's proposal mixture {q_1, q_h, q_net} with the network's shares (each component a
    Pyro MultivariateNormal per axis, precision from the tridiagonal), scored by ``pyro.infer.CSIS`` at a model
    trace whose latent v is the window's truth: -log q(v | data), as ``csis_loss`` computes it in closed form."""
    w, truth = prior_windows(IND, 12, seed=7)
    data = training_set(w, truth, IND)
    assert len(data.y) >= 2
    torch.manual_seed(0)
    net = YieldNet()
    torch.nn.init.normal_(net.mlp[-1].weight, std=0.5)      # a network that says something
    for i in range(2):
        d = one_window(data, i)
        comps, shares = proposal(net, d)
        assert (shares > 0).all() and torch.allclose(shares.sum(-1), torch.ones(1, dtype=shares.dtype))
        P = torch.stack([torch.diag(q.diag[0, 0]) + torch.diag(q.off[0, 0], 1) + torch.diag(q.off[0, 0], -1)
                         for q in comps])                                                  # [3, n, n]
        loc = torch.stack([q.mean[0, 0].T for q in comps])                                 # [3, 2, n]
        n = P.shape[-1]

        def model(observations=None, n=n):
            v = pyro.sample("v", dist.Normal(torch.zeros(2, n, dtype=torch.float64), 1.0).to_event(2))
            pyro.sample("y", dist.Normal(v[:, :-1], 1.0).to_event(2), obs=(observations or {}).get("y"))

        def guide(observations=None, loc=loc, P=P, shares=shares):   # the window's data fix the features
            parts = dist.MultivariateNormal(loc, precision_matrix=P[:, None]).to_event(1)   # batch [3], event [2, n]
            pyro.sample("v", dist.MixtureSameFamily(dist.Categorical(shares[0]), parts))

        csis = CSIS(model, guide, pyro.optim.Adam({"lr": 1e-3}), training_batch_size=1)
        trace = csis._sample_from_joint(observations={"y": d.y[0].T})
        trace.nodes["v"]["value"] = d.v[0].T
        with torch.no_grad():
            pyro_loss = csis.loss_and_grads(False, [trace], observations={"y": d.y[0].T})
            ours = float(csis_loss(net, d))
        assert abs(pyro_loss - ours) < 1e-8 * abs(ours), (pyro_loss, ours)


def test_training_lowers_the_loss_on_held_out_windows():
    w, truth = prior_windows(IND, 240, seed=8)
    train = training_set(w.select(torch.arange(160)), type(truth)(*(a[:160] for a in truth)), IND)
    held = training_set(w.select(torch.arange(160, 240)), type(truth)(*(a[160:] for a in truth)), IND)
    net, info = train_csis(train, IND, steps=30, batch=128, lr=1e-2)
    assert info["loss_after"] < info["loss_before"]
    untrained, _ = train_csis(train, IND, steps=0)
    with torch.no_grad():
        assert float(csis_loss(net, held)) < float(csis_loss(untrained, held))


def test_osp_csis_is_osp_without_vehicles_and_needs_its_network():
    """No vehicle, no candidate step: the network flags nothing and osp-csis's weights and samples are osp's."""
    w, _ = prior_windows(IND, 6, seed=9, with_vehicles=False)
    preds = {}
    for m in ("osp", "osp-csis"):
        fn, cfg, p = get_predictor(m, PredictConfig(), IND)
        preds[m] = fn(w, p, cfg)
    torch.testing.assert_close(preds["osp-csis"].weights, preds["osp"].weights, rtol=0, atol=0)
    torch.testing.assert_close(preds["osp-csis"].samples, preds["osp"].samples, rtol=0, atol=0)
    other = IND.replace(sigma_x=0.051)
    assert fingerprint(other) != fingerprint(IND)
    with pytest.raises(ValueError, match="csis-train"):
        find_net(other)


def test_validate_sbc_osp_csis_small(capsys):
    """SBC of osp-csis on 100 prior windows (CI's small budget; the full 500 in the report): every p >= 0.001."""
    import json

    from inference.cli.main import main
    assert main(["validate", "sbc", "--method", "osp-csis", "--windows", "100", "--json"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["method"] == "osp-csis" and out["min_p"] >= 1e-3, out["p_values"]


@pytest.mark.parametrize("preset", ["anderson2020-ind", "osp-pyro-dut"])
def test_shipped_networks_match_their_presets(preset):
    """Each preset's shipped network is found for it: its fingerprint is the preset's as this version writes it (a
    new parameter field changes every fingerprint, and the networks must then be trained again)."""
    from inference.sampling.csis import net_path
    net, d = YieldNet.from_json(net_path(preset).read_text())
    assert d["fingerprint"] == fingerprint(get_params(preset))
    assert isinstance(find_net(get_params(preset)), YieldNet)


def test_osp_csis_keeps_osp_weights_where_osp_does_not_mix():
    """The network joins only the windows osp's own trigger takes (and changes their weights): elsewhere the
    weights are osp's to the bit."""
    from inference.sampling.context import make_context, read_options
    from inference.sampling.csis import csis_weights
    from inference.sampling.sampler import relative_observations
    from inference.sampling.stepgain import step_gain_weights
    from inference.sampling.vehicles import Vehicles
    from inference.util.noise import window_keys
    w, _ = prior_windows(IND, 60, seed=3)
    cfg = PredictConfig()
    ctx = make_context(IND, cfg, w.n_obs, w.n_pred, options=read_options(cfg))
    origin, obs = relative_observations(w)
    rows = ctx.bank.bank.rows(window_keys(w.index), 100)
    veh = Vehicles.of(w, "cv", IND.min_vehicle_speed, origin)
    osp, osp_mixed = step_gain_weights(ctx, obs, veh, rows)
    new, mixed = csis_weights(ctx, obs, veh, rows, find_net(IND))
    assert osp_mixed is not None and torch.equal(mixed.idx, osp_mixed.idx)
    rest = torch.ones(len(obs), dtype=torch.bool)
    rest[mixed.idx] = False
    assert rest.any() and torch.equal(new.log_ratio[rest], osp.log_ratio[rest])
    assert not torch.equal(new.log_ratio[mixed.idx], osp.log_ratio[mixed.idx])
