"""The keyed noise bank (``inference.util.noise``): its antithetic blocks, and the sampler's exact means from them.

(a) an antithetic bank's normals sum to zero over every aligned block of 4 rows at every step, each row is still
    a draw of iid standard normals (moments and a Kolmogorov-Smirnov test against scipy), and no two rows of a
    block are mirror images over a whole path; a window's rows start at a multiple of 4;
(b) with no vehicle and one random walk the importance weights are uniform and every sample is linear in its
    normals, so the K = 100 samples' mean *is* the closed-form predictive mean (to rounding) with the antithetic
    bank, and off by Monte Carlo error without it; the predictive variance is the same either way.
"""
from __future__ import annotations

import pytest
import torch
from scipy import stats

from inference.sampling import predict_osp
from inference.types import PredictConfig
from inference.util.noise import NoiseBank
from osp_pyro.params import OSPParams
from tests.test_importance import make_scene
from tests.test_velocity import closed_form_moments

pytestmark = pytest.mark.usefixtures("one_thread")
F64 = torch.float64


def test_antithetic_blocks_sum_to_zero_and_rows_stay_standard_normal():
    bank = NoiseBank.create(3, 12, 2, rows=4096, antithetic=True)
    blocks = bank.normal.view(1024, 4, 12, 2)
    assert float(blocks.sum(1).abs().max()) < 1e-12                       # every block, step and axis
    z = bank.normal[:, :, 0]                                              # [M, T] one axis
    assert abs(float(z.mean())) < 0.03 and abs(float(z.std()) - 1) < 0.03
    for t in (0, 1, 2, 7):                                                # each step's marginal over the rows
        assert stats.kstest(z[:, t].numpy(), "norm").pvalue > 1e-3
    # the pairing changes with the step: no row of a block is the negative (or a copy) of another over a path
    for a in range(4):
        for b in range(a + 1, 4):
            assert not torch.allclose(blocks[:, a], -blocks[:, b]) and not torch.allclose(blocks[:, a], blocks[:, b])
    iid = NoiseBank.create(3, 12, 2, rows=4096)
    assert float(iid.normal.view(1024, 4, 12, 2).sum(1).abs().min()) > 0  # the plain bank is not balanced
    assert torch.equal(iid.uniform, bank.uniform)                         # uniforms stay iid
    keys = torch.tensor([0, 5, 4094, 4095])
    assert torch.equal(bank.rows(keys, 3)[:, 0], torch.tensor([0, 4, 4092, 4092]))
    assert torch.equal(iid.rows(keys, 3)[:, 0], keys)
    with pytest.raises(ValueError, match="multiple of 4"):
        NoiseBank.create(3, 12, 2, rows=4094, antithetic=True)


def test_antithetic_samples_have_the_exact_predictive_mean():
    g = torch.Generator().manual_seed(5)
    obs = torch.cumsum(torch.randn(30, 2, generator=g, dtype=F64) * 0.03 + torch.tensor([0.12, 0.03]), 0)
    params = OSPParams(sigma_v=0.05, sigma_x=0.03)
    w = make_scene(obs.tolist(), [], n_pred=50)
    steps = (10, 30, 50)
    exact_mean, exact_var = closed_form_moments(params, obs, steps, (1.0,))
    sd = float(exact_var.max().sqrt())
    got = {}
    for anti in (True, False):
        pred = predict_osp(w, params, PredictConfig(n_samples=100, options={"dtype": "float64",
                                                                             "antithetic": anti}))
        assert torch.allclose(pred.weights[0].double(), torch.full((100,), 0.01, dtype=F64), atol=1e-12)
        z = pred.samples[0][:, torch.tensor(steps) - 1] - w.observed[0, -1]          # [K, H, 2]
        got[anti] = z.mean(0), z.var(0)
    assert torch.allclose(got[True][0], exact_mean, atol=1e-9 * (1 + sd)), (got[True][0], exact_mean)
    assert float((got[False][0] - exact_mean).abs().max()) > 1e-3 * sd         # iid: off by Monte Carlo error
    for anti in (True, False):                                                 # 100 draws: the variance to ~15 %
        assert torch.allclose(got[anti][1], exact_var, rtol=0.35), (anti, got[anti][1], exact_var)
