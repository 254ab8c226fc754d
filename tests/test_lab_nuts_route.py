"""osp-nuts as a route: NUTS draws of v_29 thinned evenly, the sampler's forward from them, reproducible per window
(independent of batch order), refused beyond its window limit; the table's osp-smc and osp-nuts rows; the
agreement's z-scores; osp-smc's evidence exact without vehicles."""
import numpy as np
import pytest
import torch

from inference.evaluation.methods import resolve
from inference.lab.agreement import window_agreement
from inference.lab.evidence import q1_log_evidence, route_log_evidence
from inference.lab.prior import prior_windows
from inference.lab.table import route_row
from inference.nuts.kernel import NutsResult
from inference.nuts.route import MAX_WINDOWS, predict_nuts, thin
from inference.types import PredictConfig
from osp_pyro.params import get_params

IND = get_params("anderson2020-ind")
TINY = {"num_samples": 8, "warmup": 8, "chains": 2}


def test_thin_takes_evenly_spaced_draws_over_the_pooled_chains():
    v = np.arange(2 * 5 * 2, dtype=float).reshape(2, 5, 2)                # chain 0: rows 0..4, chain 1: rows 5..9
    torch.testing.assert_close(thin(v, 4), torch.tensor(v.reshape(-1, 2)[[0, 3, 6, 9]]))


def test_predict_nuts_refuses_many_windows_before_any_work():
    w, _ = prior_windows(IND, 1, seed=0)
    with pytest.raises(ValueError, match=f"at most {MAX_WINDOWS} windows"):
        predict_nuts(w.select(torch.zeros(MAX_WINDOWS + 1, dtype=torch.long)), IND, PredictConfig())


def test_osp_nuts_is_in_the_registry_of_methods():
    """``--method osp-nuts`` resolves to ``predict_nuts`` (parameters needed, no options), which refuses more than
    ``MAX_WINDOWS`` windows before any work."""
    from inference.evaluation.methods import get_predictor
    predictor, _, passed = get_predictor("osp-nuts", PredictConfig(), IND)
    assert predictor is predict_nuts and passed is IND and resolve("osp-nuts").target == "inference.nuts.route:predict_nuts"
    w, _ = prior_windows(IND, 1, seed=0, with_vehicles=False)
    with pytest.raises(ValueError, match="at most 64 windows"):
        predictor(w.select(torch.zeros(MAX_WINDOWS + 1, dtype=torch.long)), IND, PredictConfig())


def test_predict_nuts_is_reproducible_and_independent_of_batch_order():
    """Windows without vehicles (a standard normal potential after whitening: short trees, a fast test)."""
    w, _ = prior_windows(IND, 2, seed=4, with_vehicles=False)
    cfg = PredictConfig(n_samples=10)
    both = predict_nuts(w, IND, cfg, **TINY)
    second = predict_nuts(w.select([1]), IND, cfg, **TINY)
    assert both.samples.shape == (2, 10, w.n_pred, 2) and torch.isfinite(both.samples).all()
    torch.testing.assert_close(both.weights, torch.full((2, 10), 0.1, dtype=both.weights.dtype))
    torch.testing.assert_close(both.samples[1:], second.samples, rtol=0, atol=0)
    assert (both.ess > 0).all() and both.info["rhat_max"] > 0


def test_table_rows_for_smc_and_nuts():
    w, _ = prior_windows(IND, 3, seed=4)
    cfg = PredictConfig()
    smc = route_row("osp-smc", w, IND, cfg, n_evidence=1, evidence_seeds=2, n_reference=2000)
    free, _ = prior_windows(IND, 2, seed=4, with_vehicles=False)
    nuts = route_row("osp-nuts", free, IND, cfg, 0, 0, 0, nuts={"windows": 1, **TINY})
    cols = ("route", "ess", "ess_per_s", "khat_over_07", "logz_bias", "logz_sd", "energy_5s", "seconds_per_window")
    assert all(c in smc for c in cols) and all(c in nuts for c in cols)
    assert smc["windows"] == 3 and np.isfinite(smc["logz_bias"]) and 0 <= smc["khat_over_07"] <= 1
    assert nuts["windows"] == 1 and nuts["khat_over_07"] is None and nuts["logz_bias"] is None
    assert "no importance weights" in nuts["note"] and nuts["ess"] > 0


def test_smc_evidence_is_exact_without_vehicles():
    """No vehicle: every particle's weight is the closed-form q = 1 evidence, so the filter's is exact."""
    w, _ = prior_windows(IND, 3, seed=2, with_vehicles=False)
    torch.testing.assert_close(route_log_evidence(w, IND, PredictConfig(), "osp-smc"),
                               q1_log_evidence(w.observed, IND), rtol=0, atol=1e-8)


def test_window_agreement_z_scores():
    """osp: draws +-1 with equal weight (mean 0, sd 1), ESS 4; NUTS: mean 0.5, sd 1.5, mcse 0 -> z = 0.5 / (1 / 2)
    = 1 for the mean and 0.5 / (1 / sqrt(8)) = sqrt(2) for the sd."""
    v = torch.tensor([[1.0, 1.0], [-1.0, -1.0], [1.0, 1.0], [-1.0, -1.0]], dtype=torch.float64)
    z = np.zeros(2)
    r = NutsResult(np.zeros((1, 1, 2)), z + 1.0, z + 100, z + 0.5, z + 1.5, z, z)
    row = window_agreement(torch.full((4,), 0.25, dtype=torch.float64), v, 4.0, r)
    np.testing.assert_allclose(row["z_mean"], [1.0, 1.0])
    np.testing.assert_allclose(row["z_sd"], [2 ** 0.5, 2 ** 0.5])
    assert row["agree"] and row["rhat_ok"]


def test_osp_nuts_runs_in_sbc_and_gives_p_values(monkeypatch, capsys):
    """``validate sbc --method osp-nuts`` end to end on 2 windows without vehicles (the potential is then exactly
    standard normal: short trees) and a short NUTS budget: every statistic gets a rank in 0 .. 99 and a p-value;
    the route's K draws behind it are NUTS's whole paths of v, equally weighted."""
    import json

    import inference.lab.sbc as sbc
    from inference.cli.main import main
    monkeypatch.setattr(sbc, "NUTS_SBC", {"num_samples": 50, "warmup": 20, "chains": 2})
    w, _ = prior_windows(IND, 2, seed=0, with_vehicles=False)
    d = sbc.nuts_draws(w, IND, PredictConfig(n_samples=10))
    assert d.v.shape == (2, 10, w.n_obs, 2) and torch.isfinite(d.v).all() and (d.ess == 10).all()
    torch.testing.assert_close(d.weights, torch.full((2, 10), 0.1, dtype=torch.float64))
    assert main(["validate", "sbc", "--method", "osp-nuts", "--windows", "2", "--scenes", "none", "--json"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["method"] == "osp-nuts" and out["windows"] == 2 and out["constant"] == ["yields"]
    assert set(out["p_values"]) == {"v_x", "v_y", "x1_x", "x1_y", "x5_x", "x5_y"}
    assert all(0 <= p <= 1 for p in out["p_values"].values())


def test_validate_sbc_osp_nuts_gives_the_same_result_whatever_the_workers(monkeypatch, capsys):
    """``validate sbc --method osp-nuts --workers N`` runs the windows in N forked processes: the same draws for 1
    and 3 workers (3 windows without vehicles, a short NUTS budget), and the CLI passes the option on; ``--workers``
    with another route is an error (exit 2) before any work."""
    import json

    import inference.lab.sbc as sbc
    from inference.cli.main import main
    monkeypatch.setattr(sbc, "NUTS_SBC", {"num_samples": 10, "warmup": 10, "chains": 2, "workers": 2})
    w, _ = prior_windows(IND, 3, seed=0, with_vehicles=False)
    cfg = PredictConfig(n_samples=10)
    one, three = (sbc.nuts_draws(w, IND, cfg, workers=n) for n in (1, 3))
    torch.testing.assert_close(one.v, three.v, rtol=0, atol=0)
    torch.testing.assert_close(one.samples, three.samples, rtol=0, atol=0)
    args = ["validate", "sbc", "--method", "osp-nuts", "--windows", "3", "--scenes", "none", "--samples", "10",
            "--workers", "3", "--json"]
    assert main(args) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["nuts"]["window_workers"] == 3 and out["nuts"]["hops"] > 0 and len(out["p_values"]) == 6
    assert main(["validate", "sbc", "--method", "osp", "--windows", "3", "--workers", "2"]) == 2
    assert "only osp-nuts" in capsys.readouterr().err
