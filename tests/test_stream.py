"""Streaming (``inference.stream``): a live filter per pedestrian, one step per frame.

1. The stream's filter is the window route's: a table holding one prior-predictive window, streamed frame by
   frame, gives after its 30 observed frames the draws and the evidence of ``osp-smc`` on that window.
2. Pedestrians who appear start a filter and those who leave are dropped; a gap in the frames ends every filter.
3. Replaying the start of a DUT clip gives, at each frame, the forecast Dataset (``forecast``'s variables; no
   window before a pedestrian has 3 s), which round-trips through ``to_zarr`` / ``xr.open_zarr`` (checked on the
   last frames: an empty one and ones with windows); ``write_stream`` writes them all, a group per frame.
"""
from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
import torch
import xarray as xr

from inference.lab.prior import prior_windows
from inference.smc.route import filter_windows
from inference.stream import Stream, frames_of, replay, write_stream
from inference.types import PredictConfig
from osp_pyro.data import load, make_windows
from osp_pyro.params import get_params

PARAMS = get_params("anderson2020-ind")
pytestmark = pytest.mark.usefixtures("one_thread")


def window_table(seed: int = 5) -> pd.DataFrame:
    """A canonical table of one prior-predictive window: pedestrian 0 over its 80 frames, its vehicles 1, 2."""
    windows, _ = prior_windows(PARAMS, 1, seed=seed)
    xy = torch.cat([windows.observed[0], windows.future[0]]).numpy()
    rows = [pd.DataFrame({"agent_id": 0, "agent_type": "pedestrian", "frame": np.arange(80), "x": xy[:, 0],
                          "y": xy[:, 1]})]
    for i in windows.vehicle_mask[0].nonzero().squeeze(-1).tolist():
        v = windows.vehicles[0, i].numpy()
        rows.append(pd.DataFrame({"agent_id": i + 1, "agent_type": "vehicle", "frame": np.arange(80),
                                  "x": v[:80, 0], "y": v[:80, 1]}))
    table = pd.concat(rows, ignore_index=True).assign(clip="streamed")
    return table.sort_values(["frame", "agent_id"], ignore_index=True)


def test_the_stream_is_the_window_filter():
    table = window_table()
    windows = make_windows(table)
    w = windows.select(torch.as_tensor(np.flatnonzero(windows.index["start_frame"].to_numpy() == 0)))
    assert len(w) == 1 and int(w.vehicle_mask.sum()) >= 1
    cfg = PredictConfig(n_samples=60)
    route = filter_windows(w, PARAMS, cfg).draws
    stream = Stream(PARAMS, cfg)
    for fr in list(frames_of(table))[:30]:
        stream.update(fr)
    live = stream.state.finish()
    assert len(stream.state.records)                       # the window has steps with a possible candidate
    torch.testing.assert_close(live.log_evidence, route.log_evidence, atol=1e-8, rtol=0)
    torch.testing.assert_close(live.v, route.v, atol=1e-8, rtol=0)


def test_pedestrians_start_leave_and_gaps_end_every_filter():
    table = window_table()
    extra = table[(table["agent_id"] == 0) & (table["frame"].between(5, 9))].assign(agent_id=9, x=lambda d: d.x + 3)
    table = pd.concat([table, extra], ignore_index=True).sort_values(["frame", "agent_id"], ignore_index=True)
    stream = Stream(PARAMS, PredictConfig(n_samples=20))
    seen = []
    for fr in frames_of(table[table["frame"] < 14]):
        stream.update(fr)
        seen.append(sorted(stream.agents.tolist()))
    assert seen[4] == [0] and seen[5] == [0, 9] and seen[9] == [0, 9] and seen[10] == [0]
    assert stream.state.log_w.shape == (1, 20)
    stream.update(next(f for f in frames_of(table) if f.frame == 20))             # frames 14..19 missing
    assert stream.agents.tolist() == [0] and int(stream.state.start[0]) == stream.state.column   # a new filter
    with pytest.raises(ValueError, match="one frame of one clip"):
        stream.update(table[table["frame"].isin([21, 22])])


def test_a_replayed_dut_clip_round_trips_through_zarr(tt_dut, tmp_path):
    table = load(tt_dut / "intersection_01.txt", "tt")
    table = table[table["frame"] <= 31]
    K = 20
    frames = 0
    for _, frame, ds in replay(table, PARAMS, PredictConfig(n_samples=K)):
        frames += 1
        assert ds.attrs["method"] == "osp-smc" and ds.sizes["sample"] == K and ds.sizes["step"] == 50
        n = ds.sizes["window"]
        assert n == 0 if frame < 29 else n > 0, frame
        if n:
            assert (ds["start_frame"].values == frame - 29).all()
            np.testing.assert_allclose(ds["weight"].sum("sample").values, 1.0, atol=1e-9)
            assert np.isfinite(ds["samples"].values).all()
            assert {"p_attention", "p_none", "p_yield", "p_scale"} <= set(ds.data_vars)
        if frame >= 28:                               # an empty forecast, then forecasts with windows
            path = tmp_path / f"{frame}.zarr"
            ds.to_zarr(path, mode="w", zarr_format=2)
            xr.testing.assert_identical(xr.open_zarr(path).load(), ds)
    assert frames == 32
    out = tmp_path / "all.zarr"
    counts = write_stream(table[table["frame"] <= 29], PARAMS, PredictConfig(n_samples=K), out)
    assert counts["frames"] == 30 and counts["windows"] > 0
    back = xr.open_zarr(out, group="intersection_01/000029").load()
    assert back.sizes["window"] > 0 and back.attrs["method"] == "osp-smc"


@pytest.mark.parametrize("part", ["transients", "preferred speed"])
def test_the_stream_refuses_parameters_with_a_part_its_filters_lack(part):
    """osp-smc's live filters have neither transients nor the preferred-speed drift: a file with one is refused
    before any frame (it used to be replayed without that part, unsaid)."""
    p = get_params("osp-pyro-dut")
    p = p.replace(transient_scale=0.05, transient_rho=0.9) if part == "transients" else \
        p.replace(preferred_speed=1.3, preferred_rho=0.95)
    assert part in p.parts
    with pytest.raises(ValueError, match=f"osp-smc: the model has no {part}"):
        Stream(p)
