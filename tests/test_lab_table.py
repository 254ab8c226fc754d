"""The comparison table's pieces: the k-hat share (ArviZ PSIS) and the combination of window sets."""
import pytest
import torch

from inference.lab.table import combine, khat_share


def test_khat_share_counts_heavy_tails_and_not_exact_proposals():
    g = torch.Generator().manual_seed(0)
    equal = torch.zeros(5, 100, dtype=torch.float64)                      # an exact proposal: no tail
    light = 0.1 * torch.randn(5, 100, generator=g, dtype=torch.float64)   # k-hat well below 0.5
    # weights with a Pareto tail of index 1 / k = 1 (k = 1): log w = -log U
    heavy = -torch.log(torch.rand(5, 1000, generator=g, dtype=torch.float64))
    assert khat_share(equal) == 0.0
    assert khat_share(light) == 0.0
    assert khat_share(heavy) >= 0.8


def test_combine_weights_by_windows_and_keeps_the_parts():
    a = {"route": "osp", "windows": 30, "ess": 90.0, "khat_over_07": 0.0, "energy_5s": 1.0,
         "seconds_per_window": 0.01, "logz_bias": -0.01, "logz_sd": 0.02, "logz_windows": 2}
    b = {**a, "windows": 10, "ess": 50.0, "khat_over_07": 0.4, "energy_5s": 2.0, "seconds_per_window": 0.03,
         "logz_bias": -0.05, "logz_sd": 0.1, "logz_windows": 6}
    row = combine({"dut": a, "simulated": b})
    assert row["windows"] == 40 and row["ess"] == pytest.approx(80.0) and row["khat_over_07"] == pytest.approx(0.1)
    assert row["seconds_per_window"] == pytest.approx(0.015) and row["ess_per_s"] == pytest.approx(80 / 0.015)
    assert row["logz_bias"] == pytest.approx(-0.04) and row["logz_sd"] == pytest.approx(0.08)
    assert row["dut"] is a and row["simulated"] is b
    none = combine({"dut": {**a, "khat_over_07": None, "logz_bias": None}})
    assert none["khat_over_07"] is None and none["logz_bias"] is None
