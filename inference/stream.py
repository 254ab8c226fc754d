"""Streaming: one particle filter per live pedestrian, updated once per frame (``osp-pyro predict --stream``).

``Stream.update(rows)`` takes one 10 Hz frame of a canonical table (``osp_pyro.data``: clip, frame, agent_id,
agent_type, x, y). Each pedestrian keeps its particles (``inference.smc.filter.Particles``: decision paths with
the exact Kalman moments of v); a pedestrian seen at the previous frame and at this one is advanced by one filter
step (the vehicles seen at both frames are its candidates, as the model reads them: positions at t-1, velocities
(y_t - y_{t-1}) / dt); one who appears starts a filter (v_0 ~ N(0, V0^2 I), the classes' prior pi: the
vehicle-ahead covariate needs the 3 s that a new track does not have); one who is missing from a frame is
dropped (a track that reappears starts again). A frame that is not the previous one plus one ends every filter.

``Stream.forecast()`` emits, at the last frame, the Dataset of ``inference.prediction.forecast`` for the
pedestrians that have the 3 s of a live window (``osp_pyro.data.make_live_windows`` on the last 30 frames: the
same windows, index, vehicles and forward noise as ``forecast(table, at=frame)``): the filter's draws of v_29
(its whole track behind them, not only the window's 3 s) moved forward by the osp sampler's forward sampling,
their importance weights, and the decisions of the window's steps given each draw. Its p_scale is the weighted
share of the particles' classes (the classes carry the whole track).
"""
from __future__ import annotations

from collections import deque
from collections.abc import Iterator
from typing import NamedTuple

import numpy as np
import pandas as pd
import torch

from inference.evaluation.methods import check_model_parts
from inference.prediction.forecast import position_dtype, to_dataset
from inference.sampling.context import make_context
from inference.sampling.forward import forward
from inference.sampling.vehicles import Vehicles
from inference.smc.filter import DTYPE, Particles, step_inputs
from inference.smc.route import decisions
from inference.types import PredictConfig, Prediction
from inference.util.noise import window_keys
from inference.util.threads import torch_threads
from osp_pyro.data import make_live_windows
from osp_pyro.params import OSPParams

METHOD = "osp-smc"


class Frame(NamedTuple):
    """One frame of one clip as arrays (what ``Stream.update`` reads), with its table rows (for the live windows)."""
    clip: object
    frame: int
    ids: np.ndarray       # [N] int64 agent_id
    is_ped: np.ndarray    # [N] bool
    is_veh: np.ndarray    # [N] bool
    xy: np.ndarray        # [N, 2] float64
    rows: pd.DataFrame

    @classmethod
    def of(cls, rows: pd.DataFrame) -> Frame:
        """The frame of table rows (a ValueError unless they are one frame of one clip with the table's columns)."""
        missing = {"clip", "frame", "agent_id", "agent_type", "x", "y"} - set(rows.columns)
        if missing:
            raise ValueError(f"Stream.update: rows lack the columns {sorted(missing)}")
        frames, clips = rows["frame"].unique(), rows["clip"].unique()
        if len(frames) != 1 or len(clips) != 1:
            raise ValueError(f"Stream.update: rows must be one frame of one clip, got frames {list(frames)[:5]} "
                             f"of clips {list(clips)[:5]}")
        kind = rows["agent_type"].to_numpy(str)
        return cls(clips[0], int(frames[0]), rows["agent_id"].to_numpy(np.int64), kind == "pedestrian",
                   kind == "vehicle", rows[["x", "y"]].to_numpy(np.float64), rows)


class Stream:
    """Live filters of the pedestrians of one clip (module docstring)."""

    def __init__(self, params: OSPParams, config: PredictConfig = PredictConfig(), n_obs: int = 30,
                 n_pred: int = 50):
        check_model_parts(METHOD, params.parts)      # osp-smc's filters: a part they lack would vanish unsaid
        self.params, self.config, self.n_obs, self.n_pred = params, config, n_obs, n_pred
        self.ctx = make_context(params, config, n_obs, n_pred)
        self.reset()

    def reset(self) -> None:
        """End every filter (a gap in the frames, another clip)."""
        self.state: Particles | None = None
        self.agents = np.zeros(0, dtype=np.int64)       # agent_id of each row of ``state``
        self.pos = torch.zeros(0, 2, dtype=DTYPE)        # their positions at the last frame
        self.vehicles: dict[int, np.ndarray] = {}        # vehicle id -> position at the last frame
        self.frame: int | None = None
        self.clip = None
        self.recent: deque = deque(maxlen=self.n_obs)     # the last n_obs frames' rows (for the live windows)
        self.next_uid = 0

    def update(self, rows: pd.DataFrame | Frame) -> None:
        """Advance every pedestrian by one frame: ``rows`` are all agents at one frame of one clip (table rows,
        or their ``Frame``)."""
        fr = rows if isinstance(rows, Frame) else Frame.of(rows)
        if self.frame is not None and (fr.frame != self.frame + 1 or fr.clip != self.clip):
            self.reset()
        ids, xy = fr.ids[fr.is_ped], torch.as_tensor(fr.xy[fr.is_ped])
        vehicles = dict(zip(fr.ids[fr.is_veh].tolist(), fr.xy[fr.is_veh]))
        with torch_threads(1), torch.inference_mode():
            if self.state is not None and len(self.agents):
                self._step(ids, xy, vehicles)
            self._start(ids, xy, fr.clip, fr.frame)
        self.vehicles, self.frame, self.clip = vehicles, fr.frame, fr.clip
        self.recent.append(fr.rows)

    def _step(self, ids: np.ndarray, xy: torch.Tensor, vehicles: dict) -> None:
        """The rows seen now: one filter step; the others dropped."""
        here = np.isin(self.agents, ids)
        rows = torch.as_tensor(np.flatnonzero(here))
        if len(rows) < len(self.agents):
            self.state, self.agents, self.pos = self.state.select(rows), self.agents[here], self.pos[rows]
        if not len(rows):
            return
        now = xy[torch.as_tensor(pd.Index(ids).get_indexer(self.agents))]
        both = sorted(set(self.vehicles) & set(vehicles))
        P, V = len(rows), len(both)
        y = torch.as_tensor(np.array([self.vehicles[i] for i in both]).reshape(V, 2)).expand(P, V, 2)
        y_next = torch.as_tensor(np.array([vehicles[i] for i in both]).reshape(V, 2)).expand(P, V, 2)
        self.state.step(step_inputs(self.pos, now, y, y_next, torch.ones(P, V, dtype=torch.bool), self.params))
        self.pos = now

    def _start(self, ids: np.ndarray, xy: torch.Tensor, clip, frame: int) -> None:
        """A filter for every pedestrian seen now that has none."""
        new = ~np.isin(ids, self.agents)
        if not new.any():
            return
        n = int(new.sum())
        index = pd.DataFrame({"clip": clip, "start_frame": frame, "agent_id": ids[new]})
        uid = torch.arange(self.next_uid, self.next_uid + n)
        self.next_uid += n
        log_prior = self.params.scale_prior().log().to(DTYPE).expand(n, self.params.n_scales)
        column = 0 if self.state is None else self.state.column
        part = Particles.new(self.params, self.config.seed, uid, window_keys(index), self.config.n_samples,
                             log_prior, column)
        if self.state is None:
            self.state = part
        else:
            self.state.add(part)
        self.agents = np.concatenate([self.agents, ids[new]])
        self.pos = torch.cat([self.pos, xy[torch.as_tensor(np.flatnonzero(new))]])

    def forecast(self):
        """The forecast at the last frame (module docstring): an ``xarray.Dataset``, window dim 0 when no
        pedestrian has 3 s yet."""
        table = pd.concat(list(self.recent), ignore_index=True) if self.recent else None
        if table is None or not self._has_window(table):
            return empty_forecast(self.config.n_samples, self.n_pred, self.n_obs, self.params.dt)
        windows = make_live_windows(table, at=self.frame, n_obs=self.n_obs, n_pred=self.n_pred,
                                    min_vehicle_speed=self.params.min_vehicle_speed)
        with torch_threads(1), torch.inference_mode():
            pred = self._predict(windows)
        return to_dataset(windows, pred, method=METHOD, dtype=position_dtype(windows))

    def _has_window(self, table: pd.DataFrame) -> bool:
        """Whether some pedestrian is in all of the last n_obs frames (then there is a live window)."""
        peds = table[table["agent_type"] == "pedestrian"]
        if len(self.recent) < self.n_obs:
            return False
        return bool((peds.groupby("agent_id")["frame"].nunique() >= self.n_obs).any())

    def _predict(self, windows) -> Prediction:
        rows = torch.as_tensor(pd.Index(self.agents).get_indexer(windows.index["agent_id"].to_numpy(np.int64)))
        d = self.state.select(rows).finish()
        L = self.state.column
        v = d.v[:, :, L - self.n_obs + 1:]                                             # [B, K, n_obs, 2] the window's
        origin = windows.observed[:, -1].to(DTYPE)
        veh = Vehicles.of(windows, self.config.vehicles, self.params.min_vehicle_speed, origin)
        K = self.config.n_samples
        bank_rows = self.ctx.bank.bank.rows(window_keys(windows.index), K)
        w = d.weights
        centre = (w[..., None] * v[:, :, -1]).sum(1)
        scale = torch.tensor(self.params.free_scales, dtype=DTYPE)[d.scale] if self.params.n_scales > 1 else None
        samples, _ = forward(self.ctx, origin, v[:, :, -1], veh, bank_rows, self.n_obs, self.n_pred, centre, None,
                             scale)
        pred = Prediction(samples, w, d.ess, None, {}, d.log_weights)
        m = decisions(windows, self.params, self.config, d._replace(v=v),
                      self.params.scale_prior().log().to(DTYPE).expand(len(windows), self.params.n_scales))
        share = torch.zeros(len(windows), self.params.n_scales, dtype=DTYPE).scatter_add_(1, d.scale, w)
        pred.p_attention, pred.p_none, pred.p_yield, pred.p_scale = m.p_attention, m.p_none, m.p_yield, share
        return pred


def empty_forecast(K: int, n_pred: int, n_obs: int, dt: float):
    """The forecast Dataset with no window (a frame at which no pedestrian has 3 s yet)."""
    import xarray as xr
    z = lambda *shape: np.zeros(shape)                                                   # noqa: E731
    data = {"samples": (("window", "sample", "step", "xy"), z(0, K, n_pred, 2).astype(np.float32)),
            "weight": (("window", "sample"), z(0, K)), "log_weight": (("window", "sample"), z(0, K)),
            "ess": (("window",), z(0)), "proposal_ess": (("window",), z(0))}
    coords = {"clip": ("window", np.zeros(0, dtype=object)), "start_frame": ("window", np.zeros(0, np.int64)),
              "agent_id": ("window", np.zeros(0, np.int64)), "step": np.arange(1, n_pred + 1),
              "t": ("step", np.arange(1, n_pred + 1) * dt), "xy": ["x", "y"]}
    return xr.Dataset(data, coords=coords, attrs={"method": METHOD, "n_obs": n_obs, "dt": dt})


def frames_of(table: pd.DataFrame) -> Iterator[Frame]:
    """Every frame of each clip of a canonical table, in clip and frame order (the columns read once per clip)."""
    for clip, ct in table.groupby("clip", sort=True):
        ct = ct.sort_values("frame", kind="stable")
        frame = ct["frame"].to_numpy(np.int64)
        ids, kind = ct["agent_id"].to_numpy(np.int64), ct["agent_type"].to_numpy(str)
        xy = ct[["x", "y"]].to_numpy(np.float64)
        cuts = np.flatnonzero(np.diff(frame)) + 1
        for a, b in zip(np.r_[0, cuts], np.r_[cuts, len(ct)]):
            yield Frame(clip, int(frame[a]), ids[a:b], kind[a:b] == "pedestrian", kind[a:b] == "vehicle", xy[a:b],
                        ct.iloc[a:b])


def replay(table: pd.DataFrame, params: OSPParams, config: PredictConfig = PredictConfig()) -> Iterator[tuple]:
    """(clip, frame, forecast Dataset) at every frame of ``table``, fed to a ``Stream`` frame by frame."""
    stream = Stream(params, config)
    for rows in frames_of(table):
        stream.update(rows)
        yield stream.clip, stream.frame, stream.forecast()




def write_stream(table: pd.DataFrame, params: OSPParams, config: PredictConfig, out, progress=None) -> dict:
    """Replay ``table`` frame by frame and write every frame's forecast to the zarr store ``out``, one group per
    frame, ``{clip}/{frame:06d}`` (``xr.open_zarr(out, group=...)``; frames differ in their vehicle slots, so they
    are not one array), atomically (a temporary path renamed at the end); ``progress()`` after each frame.
    Returns counts for the report."""
    import zarr

    from inference.util.atomic import atomic_path
    counts = {"frames": 0, "windows": 0, "samples": config.n_samples, "collapsed": 0}
    with atomic_path(out) as tmp:
        zarr.open_group(str(tmp), mode="w", zarr_format=2)
        for clip, frame, ds in replay(table, params, config):
            ds.to_zarr(tmp, group=f"{clip}/{frame:06d}", mode="w", zarr_format=2, consolidated=False)
            counts["frames"] += 1
            counts["windows"] += ds.sizes["window"]
            counts["collapsed"] += int((ds["ess"] < 0.05 * config.n_samples).sum())
            if progress:
                progress()
        zarr.consolidate_metadata(str(tmp), zarr_format=2)
    return counts


def bench(table: pd.DataFrame, params: OSPParams, config: PredictConfig = PredictConfig(),
          forecast_every: int = 10) -> dict:
    """Time ``Stream.update`` over every frame of ``table`` (the frames' arrays built beforehand, untimed), one
    torch thread: ms per pedestrian-frame (each pedestrian present at a frame) of this process's CPU time (the
    cost on one core; a loaded machine stretches the wall time beside it, not the CPU time), and of
    ``forecast`` at every ``forecast_every``-th frame, per forecast window."""
    import time
    frames = list(frames_of(table))
    stream = Stream(params, config)
    cpu = {"update": 0.0, "forecast": 0.0}
    wall = 0.0
    ped_frames = windows = 0
    for i, fr in enumerate(frames):
        c0, t0 = time.process_time(), time.perf_counter()
        stream.update(fr)
        cpu["update"] += time.process_time() - c0
        wall += time.perf_counter() - t0
        ped_frames += int(fr.is_ped.sum())
        if forecast_every and i % forecast_every == forecast_every - 1:
            c0 = time.process_time()
            windows += stream.forecast().sizes["window"]
            cpu["forecast"] += time.process_time() - c0
    return {"ms_per_pedestrian_frame": round(1000 * cpu["update"] / max(ped_frames, 1), 4),
            "wall_ms_per_pedestrian_frame": round(1000 * wall / max(ped_frames, 1), 4),
            "pedestrian_frames": ped_frames, "frames": len(frames), "update_cpu_seconds": round(cpu["update"], 3),
            "ms_per_forecast_window": round(1000 * cpu["forecast"] / max(windows, 1), 3),
            "forecast_windows": windows, "samples": config.n_samples, "threads": 1, "clock": "process_time"}


__all__ = ["METHOD", "Frame", "Stream", "bench", "empty_forecast", "frames_of", "replay", "write_stream"]
