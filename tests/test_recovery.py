"""inference.evaluation.recovery: simulated parameter recovery by fit route (tiny sizes; the real run is ``osp-pyro recovery``)."""
from __future__ import annotations

import json

import pytest
import torch

from inference.cli.main import main
from inference.evaluation.recovery import (
    METRICS,
    errors,
    p_continue,
    recovery,
    scene_of_size,
    summary,
    true_candidates,
    truth_params,
)


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


def test_true_candidates_are_the_simulators():
    """The evaluation pairs are the candidates the simulator met: a step has one exactly when its recorded
    attention r is a vehicle (r = -1: R_t empty). Vehicle velocities at a pedestrian's first frame come from the
    vehicle's own track here and from the first-frame rule in the simulator, so a boundary case may flip: 1 %."""
    truth = truth_params(0.01)
    scene = scene_of_size(20, truth, seed=0)
    cand = true_candidates(scene)
    steps = torch.unique(cand["ped"] * 100_000 + cand["t"]).numel()
    recorded = int((scene.latent["r"] >= 0).sum())
    assert recorded > 100 and abs(steps - recorded) <= 0.01 * recorded
    p = p_continue(truth, cand, truth)
    assert ((p > 0) & (p < 1)).all() and 0.05 < float(p.mean()) < 0.95     # decisions are informative
    zero = errors(truth, truth, cand)
    assert all(zero[m] == 0 for m in METRICS if m != "sigma_v") and zero["sigma_v"] == truth.sigma_v
    worse = errors(truth.replace(u=tuple(x - 0.1 for x in truth.u)), truth, cand)
    assert worse["u_rms"] == pytest.approx(0.1) and worse["u_max_err"] == pytest.approx(0.1)


def test_recovery_rows_and_cli(capsys):
    df = recovery(sizes=(20,), seeds=(0,), routes=("block-descent", "svi-map"),
                  fit_options={"svi-map": {"epochs": 20}})
    assert df["route"].tolist() == ["block-descent", "svi-map"] and (df["size"] == 20).all()
    # both routes on the same pedestrians with the same Kalman ML sigma_v (shared data preparation)
    assert df["pedestrians_used"].nunique() == 1 and 0 < df["pedestrians_used"].iloc[0] <= 20
    assert df["sigma_v"].nunique() == 1 and df["sigma_v_rel_err"].iloc[0] < 0.2
    assert (df[list(METRICS)].notna().all()).all() and (df["seconds"] > 0).all()
    # both fits beat the uninformed point (f_u = 0.5 everywhere, P(continue) = 1/2: SVI's neutral start)
    truth = truth_params(0.01)
    cand = true_candidates(scene_of_size(20, truth, seed=0))
    neutral = errors(truth.replace(u=(0.5,) * truth.n_u, beta=(0.0,) * len(truth.beta)), truth, cand)
    assert (df["u_rms"] < neutral["u_rms"]).all() and (df["p_continue_rms"] < neutral["p_continue_rms"]).all()
    assert len(summary(df)) == 2
    assert main(["recovery", "--sizes", "20", "--routes", "svi-map", "--use-all",
                 "--fit-options", '{"svi-map": {"epochs": 3}}', "--json"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["use_all"] and [r["route"] for r in out["rows"]] == ["svi-map+all"]
    assert out["rows"][0]["pedestrians_used"] >= df["pedestrians_used"].iloc[0]
