"""Simulation-based calibration: the rank statistic is uniform for a correct posterior and not for a wrong one,
and ``osp-pyro validate sbc`` runs it end to end (small budgets; the full ones are in the report commands)."""
import json

import numpy as np
import pytest
import torch

from inference.cli.main import main
from inference.lab.sbc import RANK_DRAWS, STATISTICS, n_bins_for, ranks_of, run_sbc, uniformity_p
from osp_pyro.params import get_params

IND = get_params("anderson2020-ind")
CLASSES = IND.replace(velocity_scales=(0.5, 3.0), scale_probs=(0.7, 0.3), future_scales=(0.8, 2.0),
                      ahead_scale_probs=(0.4, 0.6))


def discrete_posterior_case(n: int, K: int, narrow: float | None, seed: int):
    """Weighted draws of a discrete posterior with many ties (values 0..3) and truths drawn from it exactly; with
    ``narrow``, the truths come from a wider distribution than the draws (a too-narrow posterior)."""
    g = torch.Generator().manual_seed(seed)
    draws = torch.randint(0, 4, (n, K), generator=g).double()
    weights = torch.rand(n, K, generator=g, dtype=torch.float64)
    weights /= weights.sum(-1, keepdim=True)
    pick = torch.multinomial(weights, 1, generator=g)[:, 0]
    truth = draws.gather(1, pick[:, None])[:, 0]
    if narrow is not None:
        truth = truth + narrow * torch.randn(n, generator=g, dtype=torch.float64)
    return truth, draws, weights, g


def test_ranks_of_an_exact_discrete_posterior_are_uniform_with_ties_broken():
    truth, draws, weights, g = discrete_posterior_case(4000, 30, None, 0)
    r = ranks_of(truth, draws, weights, g).numpy()
    assert r.min() >= 0 and r.max() <= RANK_DRAWS
    assert uniformity_p(r, RANK_DRAWS, 20) > 0.01
    # without the random share of the ties the same ranks are far from uniform (why it is needed)
    pick = torch.multinomial(weights, RANK_DRAWS, replacement=True, generator=g)
    below = (draws.gather(1, pick) < truth[:, None]).sum(-1).numpy()
    assert uniformity_p(below, RANK_DRAWS, 20) < 1e-6


def test_ranks_see_a_too_narrow_and_a_too_wide_posterior():
    truth, draws, weights, g = discrete_posterior_case(1000, 30, 1.0, 1)
    assert uniformity_p(ranks_of(truth, draws, weights, g).numpy(), RANK_DRAWS, 20) < 1e-6
    truth, draws, weights, g = discrete_posterior_case(1000, 30, None, 2)
    assert uniformity_p(ranks_of(truth, draws, weights, g, control="wide").numpy(), RANK_DRAWS, 20) < 1e-6


def test_bins_hold_five_windows_each():
    assert [n_bins_for(n) for n in (20, 60, 500)] == [2, 10, 20]


def test_validate_sbc_cli_passes_the_exact_route_and_fails_the_wide_control(tmp_path, capsys):
    """Without vehicles osp's proposal is the exact posterior: no statistic is rejected. The wide control on the
    same 60 windows is (min p well below 0.001: the hump of a too-wide posterior). The figure is written."""
    args = ["validate", "sbc", "--method", "osp", "--windows", "60", "--scenes", "none", "--seed", "0", "--json"]
    fig = tmp_path / "sbc.png"
    assert main(args + ["--figure", str(fig)]) == 0
    out = capsys.readouterr().out
    ok = json.loads(out.strip().splitlines()[-1])
    # J = 1: no scale class; no vehicle: no yield, truth and draws all 0, so no test of them either
    assert set(ok["p_values"]) == set(STATISTICS) - {"scale", "yields"} and ok["constant"] == ["yields"]
    assert ok["windows"] == 60
    assert min(ok["p_values"].values()) >= 0.001, ok["p_values"]
    assert fig.stat().st_size > 1000 and "chi-square p =" in out
    assert main(args + ["--control", "wide"]) == 0
    wide = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert min(wide["p_values"].values()) < 0.001, wide["p_values"]


@pytest.mark.parametrize("argv, message", [
    (["--method", "osp-guide"], "not available"),
    (["--figure", "out.txt"], "png"),
])
def test_validate_sbc_bad_arguments_exit_2(argv, message, capsys):
    assert main(["validate", "sbc", "--windows", "5", *argv]) == 2
    assert message in capsys.readouterr().err


def test_run_sbc_with_vehicles_reports_every_statistic():
    """With vehicles (the decisions matter) and two scale classes with the vehicle-ahead prior, a small run: every
    statistic has a p-value in [0, 1], the draws' classes are both classes. (Whether osp passes there at 500 windows is measured, not asserted here.)"""
    res = run_sbc(CLASSES, 20, seed=5)
    assert set(res.p_values) == set(STATISTICS)
    assert all(0.0 <= p <= 1.0 for p in res.p_values.values())
    assert all(len(r) == 20 and np.all((r >= 0) & (r <= RANK_DRAWS)) for r in res.ranks.values())
    assert res.info["ess_mean"] > 1.0
    assert len(np.unique(res.ranks["scale"])) > 5
