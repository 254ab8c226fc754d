"""Live windows (``osp_pyro.data.live``): a scene cut at frame t forecasts exactly like the evaluation window
ending at t, never reads a frame after t, and carries no fabricated truth."""
import numpy as np
import pytest
import torch

from inference.evaluation.methods import get_predictor
from inference.evaluation.metrics import window_metrics
from inference.types import PredictConfig
from osp_pyro.data import DataError, load, make_live_windows, make_windows
from osp_pyro.simulate import embedded_scene

T = 150                                 # the cut: last observed frame (the embedded clips span frames 0..299)
KEY = ["clip", "start_frame", "agent_id"]


@pytest.fixture(scope="module")
def scene():
    return embedded_scene()


@pytest.fixture(scope="module")
def live_and_eval(scene):
    """(live windows of the table cut at T, make_windows' windows of the whole table ending at T, and the
    row pairs (live row, evaluation row) of the same pedestrian-window)."""
    table = scene.table
    live = make_live_windows(table[table["frame"] <= T])
    ev = make_windows(table)
    ev = ev.select(torch.from_numpy((ev.index["start_frame"] + ev.n_obs - 1 == T).to_numpy().copy()))
    pairs = live.index.reset_index().merge(ev.index.reset_index(), on=KEY, suffixes=("_live", "_eval"))
    return live, ev, torch.tensor(pairs["index_live"].to_numpy()), torch.tensor(pairs["index_eval"].to_numpy())


def test_live_index_is_evaluation_index(scene, live_and_eval):
    live, ev, li, ei = live_and_eval
    # Every evaluation window ending at T is a live window, with the same index row.
    assert len(ei) == len(ev) > 0
    assert live.index.loc[li.numpy(), KEY].reset_index(drop=True).equals(ev.index.loc[ei.numpy(), KEY].reset_index(drop=True))
    # The other live windows are the pedestrians who leave within the predicted frames (no evaluation window).
    table = scene.table
    last = table[table["agent_type"] == "pedestrian"].groupby(["clip", "agent_id"])["frame"].max()
    extra = live.index.drop(index=li.numpy())
    assert len(extra) > 0
    assert (last.loc[list(zip(extra["clip"], extra["agent_id"]))].to_numpy() < T + ev.n_pred).all()
    assert (live.index["start_frame"] == T - live.n_obs + 1).all()
    assert live.scenes["clip"].tolist() == sorted(table["clip"].unique())


def test_live_tensors_equal_evaluation_tensors(live_and_eval):
    live, ev, li, ei = live_and_eval
    assert torch.equal(live.observed[li], ev.observed[ei])
    lv, lm = live.vehicle_tracks()                                    # [B, V, 80, 2], [B, V]
    evv, em = ev.vehicle_tracks()
    assert torch.equal(lm[li], em[ei])
    assert torch.equal(lv[li, :, :live.n_obs], evv[ei, :, :ev.n_obs])
    # cv: the extrapolation uses the observed frames only, so it is the evaluation window's.
    lpos, lvel, _ = live.scenario_vehicles("cv")
    epos, evel, _ = ev.scenario_vehicles("cv")
    assert torch.equal(lpos[live.scene[li]], epos[ev.scene[ei]]) and torch.equal(lvel[live.scene[li]], evel[ev.scene[ei]])


def test_live_has_no_truth(live_and_eval):
    live, _, _, _ = live_and_eval
    assert not live.has_future and not live.has_vehicle_future
    assert live.future.shape == (len(live), 50, 2) and torch.isnan(live.future).all()
    # The vehicles' predicted frames are unknown, and the AV scenario is refused rather than run on NaN.
    assert torch.isnan(live.vehicles[live.vehicle_mask][:, live.n_obs:]).all()
    with pytest.raises(ValueError, match="vehicle_future"):
        live.scenario_vehicles("true")
    for scenario in ("cv", "none"):
        pos, vel, _ = live.scenario_vehicles(scenario)
        assert torch.isfinite(pos).all() and torch.isfinite(vel).all()
    # Scoring a live window by accident gives NaN, never a number.
    samples = live.observed[:, -1:, None].expand(-1, 2, 50, 2).clone()              # [B, K=2, 50, 2]
    m = window_metrics(samples, torch.full((len(live), 2), 0.5, dtype=samples.dtype), live.future)
    assert torch.isnan(m.ed).all() and torch.isnan(m.ade).all()


@pytest.mark.parametrize("method", ["osp", "osp-av"])
def test_live_predictions_equal_evaluation_predictions(scene, live_and_eval, method):
    """Same index rows -> same keyed noise -> the same samples and weights, bit for bit."""
    live, ev, li, ei = live_and_eval
    if method == "osp-av":                      # the AV scenario: the vehicles' future given as a table
        table = scene.table
        live = make_live_windows(table[table["frame"] <= T], vehicle_future=table[table["frame"] > T])
        assert live.has_vehicle_future
    keep = torch.zeros(len(live), dtype=torch.bool)
    keep[li] = True                             # predict only the windows with an evaluation twin (saves time)
    fn, config, _ = get_predictor(method, PredictConfig(), scene.params)
    p_live = fn(live.select(keep), scene.params, config)
    p_eval = fn(ev.select(ei), scene.params, config)
    order = torch.argsort(li)                   # live.select(keep) keeps live's order
    assert torch.equal(p_live.samples, p_eval.samples[order])
    assert torch.equal(p_live.weights, p_eval.weights[order])


def test_live_reads_nothing_after_at(scene):
    table = scene.table
    cut = make_live_windows(table[table["frame"] <= T])
    whole = make_live_windows(table, at=T)
    assert whole.index.equals(cut.index) and torch.equal(whole.observed, cut.observed)
    assert torch.equal(whole.vehicles.nan_to_num(), cut.vehicles.nan_to_num())


def test_vehicle_future_incomplete_names_the_vehicle(scene):
    table = scene.table
    future = table[(table["frame"] > T) & (table["agent_type"] == "vehicle")]
    gap = future[~((future["clip"] == "sim_01") & (future["agent_id"] == 2) & (future["frame"] == T + 7))]
    with pytest.raises(DataError, match=rf"vehicle_future clip sim_01, agent 2: 1 of the 50 predicted frames "
                                        rf"{T + 1}..{T + 50} missing \({T + 7}\)"):
        make_live_windows(table[table["frame"] <= T], vehicle_future=gap)


def test_live_arguments():
    table = embedded_scene().table
    for at in (-1, 1.5, True, "first"):
        with pytest.raises(ValueError, match="at must be 'last' or a 10 Hz frame number"):
            make_live_windows(table, at=at)
    with pytest.raises(ValueError, match="make_live_windows: n_obs must be a whole number"):
        make_live_windows(table, n_obs=0)
    with pytest.raises(ValueError, match="no pedestrian is present in the 30 frames up to frame 10"):
        make_live_windows(table, at=10)


def test_live_scene_from_dut_table_file(tt_dut, tmp_path):
    """The last 3 s of one DUT clip, written as a canonical CSV and read back as format table at 10 Hz: one
    live window per pedestrian present in all 30 frames."""
    clip = load(tt_dut / "intersection_05.txt", "tt")
    last = int(clip["frame"].max())
    recent = clip[clip["frame"] > last - 30]
    recent[["clip", "frame", "agent_id", "agent_type", "x", "y"]].to_csv(tmp_path / "now.csv", index=False)
    table = load(tmp_path / "now.csv", "table", fps=10)
    assert table["frame"].max() == last                                 # 10 Hz frames kept as written

    live = make_live_windows(table)
    n_frames = recent[recent["agent_type"] == "pedestrian"].groupby("agent_id").size()
    assert sorted(live.index["agent_id"]) == sorted(n_frames.index[n_frames == 30])
    assert live.observed.shape == (len(live), 30, 2) and (live.index["start_frame"] == last - 29).all()
    first = live.index["agent_id"].iloc[0]
    track = recent[recent["agent_id"] == first].sort_values("frame")[["x", "y"]].to_numpy()
    assert np.array_equal(live.observed[0].numpy(), track)
    short = live.exclusions[live.exclusions["agent_type"] == "pedestrian"]
    assert int(short["n_agents"].sum()) == int(((n_frames < 30) & (recent.groupby("agent_id")["frame"].max()
                                                                     .reindex(n_frames.index) == last)).sum())
