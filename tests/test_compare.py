"""evaluate.compare: the paired gap of two methods and its clip bootstrap, against a direct computation."""
import numpy as np
import pandas as pd
import pytest
import torch

from inference.evaluation.evaluate import compare
from inference.evaluation.metrics import WindowMetrics
from osp_pyro.data import Windows


def metrics(ed, se):
    B = ed.shape[0]
    z = torch.zeros(B, dtype=torch.float64)
    return WindowMetrics(ed=ed, se=se, mean_d=ed, mean_pred=torch.zeros(B, ed.shape[1], 2, dtype=ed.dtype),
                         ade=z, fde=z, eade=z, efde=z, min_ade=z, min_fde=z,
                         energy=ed, nll=ed, hdr=ed, nll_grid=ed[..., None])


def windows_with_clips(clips):
    B = len(clips)
    return Windows(observed=torch.zeros(B, 30, 2), future=torch.zeros(B, 50, 2), scene=torch.zeros(B, dtype=torch.long),
                   vehicles=torch.zeros(1, 0, 80, 2), vehicle_mask=torch.zeros(1, 0, dtype=torch.bool),
                   index=pd.DataFrame({"clip": clips, "start_frame": range(B), "agent_id": 0, "scene": 0}),
                   scenes=pd.DataFrame({"clip": ["c"], "start_frame": [0]}))


def test_gap_and_bootstrap_match_a_direct_computation():
    rng = np.random.default_rng(1)
    clips = np.repeat(["a", "b", "c", "d", "e"], [3, 7, 2, 5, 4])
    B = len(clips)
    ed_a, ed_b = torch.from_numpy(rng.random((B, 5))), torch.from_numpy(rng.random((B, 5)))
    se_a, se_b = ed_a**2 + 0.1, ed_b**2 + 0.2
    w = windows_with_clips(clips)
    everything = {"all": torch.ones(B, dtype=torch.bool)}
    out = compare({"A": metrics(ed_a, se_a), "B": metrics(ed_b, se_b)}, "A", "B", w, everything, draws=400, seed=3)
    assert len(out) == 5 and (out["n"] == B).all() and (out["clips"] == 5).all()
    assert np.allclose(out["ed_gap"], (ed_a - ed_b).mean(0).numpy(), rtol=0, atol=1e-12)
    assert np.allclose(out["rmse_gap"], (se_a.mean(0).sqrt() - se_b.mean(0).sqrt()).numpy(), rtol=0, atol=1e-12)
    # the bootstrap by its definition: resample whole clips, pool their windows, recompute the gap
    names = np.unique(clips)
    picks = np.random.default_rng(3).integers(0, len(names), (400, len(names)))
    gaps = np.array([(ed_a - ed_b).numpy()[np.concatenate([np.flatnonzero(clips == names[c]) for c in p])].mean(0)
                     for p in picks])
    assert np.allclose(out["ed_gap_lo"], np.percentile(gaps, 2.5, axis=0), atol=1e-12)
    assert np.allclose(out["ed_gap_hi"], np.percentile(gaps, 97.5, axis=0), atol=1e-12)
    per_clip_better = [sum(bool(ed_a[clips == c, h].mean() < ed_b[clips == c, h].mean()) for c in names)
                       for h in range(5)]
    assert out["clips_a_better"].tolist() == per_clip_better


def test_identical_methods_have_a_zero_gap():
    clips = np.repeat(["a", "b", "c"], [4, 2, 3])
    ed = torch.rand(len(clips), 5, dtype=torch.float64)
    m = metrics(ed, ed**2)
    everything = {"all": torch.ones(len(clips), dtype=torch.bool)}
    out = compare({"A": m, "B": m}, "A", "B", windows_with_clips(clips), everything, draws=100)
    cols = ["ed_gap", "ed_gap_lo", "ed_gap_hi", "rmse_gap", "rmse_gap_lo", "rmse_gap_hi", "clips_a_better"]
    assert (out[cols].abs().to_numpy() < 1e-12).all()
