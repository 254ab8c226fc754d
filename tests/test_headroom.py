"""inference.evaluation.headroom: the oracles against their geometric definitions, the learned correction against a bias it
must find and noise it must not, the features' frame invariance, and the CLI on DUT."""
import math

import pandas as pd
import pytest
import torch

from inference.evaluation.headroom import features, fold_of, learned_correction, oracle_errors, waiting
from osp_pyro.data import Windows

pytestmark = pytest.mark.usefixtures("one_thread")


def test_oracles_leave_the_cross_track_error_and_the_reach_error():
    g = torch.Generator().manual_seed(0)
    B, H = 200, 5
    x0 = torch.randn(B, 2, generator=g, dtype=torch.float64)
    heading = torch.rand(B, 1, generator=g, dtype=torch.float64) * 2 * math.pi
    along = torch.cat([torch.cos(heading), torch.sin(heading)], -1)                 # [B, 2]
    across = torch.stack([-along[:, 1], along[:, 0]], -1)
    reach = torch.linspace(0.5, 6.0, H, dtype=torch.float64)                         # a straight forecast
    forecast = x0[:, None] + reach[None, :, None] * along[:, None]
    a, b = torch.randn(B, H, generator=g, dtype=torch.float64), torch.randn(B, H, generator=g, dtype=torch.float64)
    truth = forecast + a[..., None] * along[:, None] + b[..., None] * across[:, None]
    out = oracle_errors(x0, forecast, truth)
    assert torch.allclose(out["oracle-speed"], b.abs(), atol=1e-12)
    # heading oracle by its definition: the forecast rotated about x0 onto the truth's bearing, length kept
    bearing = (truth - x0[:, None]) / (truth - x0[:, None]).norm(dim=-1, keepdim=True)
    rotated = x0[:, None] + (forecast - x0[:, None]).norm(dim=-1, keepdim=True) * bearing
    assert torch.allclose(out["oracle-heading"], (rotated - truth).norm(dim=-1), atol=1e-12)
    # each oracle leaves at most the forecast's own error, per window
    err = (forecast - truth).norm(dim=-1)
    assert (out["oracle-speed"] <= err + 1e-12).all() and (out["oracle-heading"] <= err + 1e-12).all()


def synthetic(B=4000, seed=0):
    g = torch.Generator().manual_seed(seed)
    X = torch.randn(B, 6, generator=g, dtype=torch.float64)
    forecast = torch.randn(B, 5, 2, generator=g, dtype=torch.float64)
    fold = torch.arange(B) % 4
    return g, X, forecast, fold


@pytest.mark.parametrize("hidden", [0, 16])
def test_learned_correction_finds_a_bias_the_features_predict(hidden):
    g, X, forecast, fold = synthetic()
    shift = torch.stack([0.8 * X[:, 2], -0.5 * X[:, 4]], -1)[:, None].expand(-1, 5, -1)
    truth = forecast + shift + 0.05 * torch.randn(forecast.shape, generator=g, dtype=torch.float64)
    corrected = learned_correction(X, forecast, truth, fold, hidden, steps=1000)
    before = (forecast - truth).norm(dim=-1).mean()
    after = (corrected - truth).norm(dim=-1).mean()
    assert after < 0.2 * before


def test_learned_correction_does_not_fit_noise_on_held_out_folds():
    g, X, forecast, fold = synthetic()
    truth = forecast + torch.randn(forecast.shape, generator=g, dtype=torch.float64)      # independent of X
    corrected = learned_correction(X, forecast, truth, fold, 16, steps=1000)
    before = (forecast - truth).norm(dim=-1).mean()
    after = (corrected - truth).norm(dim=-1).mean()
    # scored on held-out rows only, so it cannot gain (a learner scored in-sample would)
    assert after > before - 0.01
    assert torch.equal(corrected, learned_correction(X, forecast, truth, fold, 16, steps=1000))   # seeded


def rotation(angle: float) -> torch.Tensor:
    return torch.tensor([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]], dtype=torch.float64)


def moved(w: Windows, R: torch.Tensor, t: torch.Tensor) -> Windows:
    def move(p):
        return p @ R.T.to(p.dtype) + t.to(p.dtype)
    return Windows(observed=move(w.observed), future=move(w.future), scene=w.scene, vehicles=move(w.vehicles),
                   vehicle_mask=w.vehicle_mask, index=w.index, scenes=w.scenes)


def test_features_do_not_depend_on_the_scene_frame():
    from osp_pyro.data import make_windows
    from osp_pyro.simulate import embedded_scene
    w = make_windows(embedded_scene(0).table)
    w = w.select(torch.arange(min(len(w), 300)))
    forecast = w.future[:, [9, 19, 29, 39, 49]].to(torch.float64) + 0.3
    R, t = rotation(0.7), torch.tensor([3.0, -7.0], dtype=torch.float64)
    a = features(w, forecast)
    b = features(moved(w, R, t), forecast @ R.T + t)
    assert a.shape[1] == 20 + 4 + 10 + 10 and torch.isfinite(a).all()
    assert torch.allclose(a, b, atol=1e-6)


def test_evaluate_headroom_on_dut(tmp_path):
    from inference.cli.main import main
    out = tmp_path / "r.csv"
    assert main(["evaluate", "--method", "cv", "--headroom", "cv", "--every", "16", "--subset", "all,interacting",
                 "--no-progress", "--out", str(out)]) == 0
    room = pd.read_csv(tmp_path / "r.headroom.csv")
    assert set(room["reading"]) == {"forecast", "learned-linear", "learned-mlp", "oracle-speed", "oracle-heading",
                                    "rule-wait"}
    assert set(room["subset"]) == {"all", "interacting"} and len(room) == 2 * 6 * 5
    table = pd.read_csv(out)
    cv = table[table["subset"] == "all"].set_index("horizon_s")["mean_d"]
    base = room[(room["subset"] == "all") & (room["reading"] == "forecast")].set_index("horizon_s")["ed"]
    assert (base - cv).abs().max() < 1e-4                          # the forecast is the evaluated prediction
    for reading in ("oracle-speed", "oracle-heading"):
        assert (room[room["reading"] == reading]["gain"] > 0).all()


def crossing(vehicle_start: list[tuple[float, float]], vehicle_speed: list[float]) -> tuple[Windows, torch.Tensor]:
    """One pedestrian at (0, -5) walking north at 1 m/s (its forecast), one vehicle per window on the lane y = 0,
    driving east from ``vehicle_start`` at ``vehicle_speed``."""
    B, dt = len(vehicle_start), 0.1
    obs = torch.stack([torch.zeros(30), -5.0 + dt * torch.arange(-29, 1)], -1).to(torch.float64)
    forecast = torch.stack([torch.zeros(5), -5.0 + torch.arange(1, 6)], -1).to(torch.float64)
    frames = dt * (torch.arange(80, dtype=torch.float64) - 29)
    vehicles = torch.stack([torch.stack([x + s * frames, y + 0 * frames], -1)
                            for (x, y), s in zip(vehicle_start, vehicle_speed, strict=True)])[:, None]       # [B, 1, 80, 2]
    w = Windows(observed=obs.expand(B, -1, -1), future=obs.new_zeros(B, 50, 2), scene=torch.arange(B),
                vehicles=vehicles, vehicle_mask=torch.ones(B, 1, dtype=torch.bool),
                index=pd.DataFrame({"clip": ["c"] * B}), scenes=pd.DataFrame({"clip": ["c"] * B}), dt=dt)
    return w, forecast.expand(B, -1, -1)


def test_waiting_stops_at_the_lane_edge_until_the_vehicle_has_passed():
    # 0: reaches x = 0 at t = 4.5 s, after the pedestrian enters the 2.05 m band (t = 3 s): it waits there until
    # then and walks on; 1: arrives at t = 2 s, before the pedestrian: no wait; 2: already past; 3: too slow
    w, forecast = crossing([(-9.0, 0.0), (-10.0, 0.0), (5.0, 0.0), (-0.2, 0.0)], [2.0, 5.0, 2.0, 0.1])
    pred = waiting(w, forecast, grid=[(2.05, 5.0), (2.05, 3.0), (6.0, 5.0)])
    waited = torch.tensor([[0.0, -4.0], [0.0, -3.0], [0.0, -2.0], [0.0, -2.0], [0.0, -1.5]], dtype=torch.float64)
    assert torch.allclose(pred[0, 0], waited, atol=1e-9)
    assert torch.allclose(pred[1, 0], forecast[0])                 # the vehicle arrives later than T = 3 s after now
    assert torch.allclose(pred[2, 0], forecast[0])                 # already inside a 6 m band: nothing to wait at
    for g in range(3):
        assert torch.allclose(pred[g, 1:], forecast[1:])


def test_fold_of_names_a_clip_in_no_fold():
    w = type("W", (), {"index": pd.DataFrame({"clip": ["a", "b", "c"]})})()
    assert fold_of(w, [["a"], ["b", "c"]]).tolist() == [0, 1, 1]
    with pytest.raises(ValueError, match="'c'"):
        fold_of(w, [["a"], ["b"]])
