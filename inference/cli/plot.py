"""``osp-pyro plot risk|influence|prediction|decisions|ess|calibration|all``: figures as PNG files.

Each figure is drawn by ``osp_pyro.plots`` and written to ``--out`` (default ``outputs/figures``) as
``<name>.png``; every written path is printed.

Data and parameters
-------------------
* no ``--data``: the embedded simulated scene (``osp_pyro.simulate.embedded_scene()``, no dataset file
  and no image from one), with the parameters it was simulated with unless ``--params`` is given;
  no background image.
* ``--data`` (``--format``, ``--fps``): that dataset (e.g. one DUT clip,
  ``../shared/data/osp_sample_data/tt_format/10hz/dut/intersection_05.txt``, or
  ``../shared/data/dut --format dut``); parameters ``--params`` or the ``anderson2020-ind`` preset (as
  ``osp-pyro predict``). The prediction figure is drawn over the clip's background when the clip has one
  (``<data root>/dut/data/backgrounds``, the data root found above ``--data`` or ``$OSP_DATA_DIR``).

What each figure shows
----------------------
``risk``         -f_beta over (tau, d) with the decision contour P(yield) = 0.5 (paper Fig. 3 left).
``influence``    f_u and a yielding pedestrian's velocity for 1 m/s toward the path (Fig. 3 right).
``prediction``   OSP's predicted densities at 3 s and 5 s for one pedestrian-window (Fig. 4). The window:
                 among those where a vehicle has the pedestrian in its candidate set during the true
                 future (``inference.evaluation.subsets.interacting``), the one whose 5 s prediction is the most
                 spread out (weighted sd), i.e. where the yield decision matters most.
``decisions``    posterior attention P(r_t = i) and yield P(q_t = 0) over the whole track of that window's
                 pedestrian (``decision_marginals``; for a simulated scene with the true decisions).
``ess``          importance-sampling ESS over the pedestrian-windows (at most ``MAX_WINDOWS``, evenly spaced).
``calibration``  HDR coverage at 1, 3 and 5 s over the same windows.
"""
from __future__ import annotations

import sys
import time
from functools import cached_property
from pathlib import Path

import numpy as np
import pandas as pd
import torch

FIGURES = ("risk", "influence", "prediction", "decisions", "ess", "calibration")
DEFAULT_OUT = Path("outputs") / "figures"
N_SAMPLES = 100
DECISION_SAMPLES = 2000    # the sampler's draws of v for the decisions figure (one whole track)
MAX_WINDOWS = 2000          # ESS / calibration windows (evenly spaced) on large datasets
DPI = 200


def track_arrays(table: pd.DataFrame, clip: str, agent_id: int, dt: float = 0.1):
    """One pedestrian's whole track and its clip's vehicles at the same frames.

    Returns (frames [T], observed [T, 2], vehicles [V, T, 2], velocities [V, T, 2], present [V, T], vehicle ids).
    Velocities are ``geometry.vehicle_velocities`` on each vehicle's own track (as ``inference.fit``).
    """
    from osp_pyro.geometry import vehicle_velocities
    ct = table[table["clip"] == clip]
    ped = ct[(ct["agent_id"] == agent_id) & (ct["agent_type"] == "pedestrian")].sort_values("frame")
    frames = ped["frame"].to_numpy()
    obs = ped[["x", "y"]].to_numpy(np.float64)
    vids = sorted(ct.loc[ct["agent_type"] == "vehicle", "agent_id"].unique())
    V, T = len(vids), len(frames)
    pos = np.zeros((V, T, 2))
    vel = np.zeros((V, T, 2))
    present = np.zeros((V, T), dtype=bool)
    for i, vid in enumerate(vids):
        vt = ct[ct["agent_id"] == vid].sort_values("frame")
        vp = torch.tensor(vt[["x", "y"]].to_numpy(np.float64))
        vv = vehicle_velocities(vp, dt).numpy() if len(vt) > 1 else np.zeros((len(vt), 2))
        idx = pd.Index(vt["frame"].to_numpy())
        loc = idx.get_indexer(frames)
        ok = loc >= 0
        pos[i, ok] = vp.numpy()[loc[ok]]
        vel[i, ok] = vv[loc[ok]]
        present[i, ok] = True
    return frames, obs, pos, vel, present, vids


# ----------------------------------------------------------------------------------------------
# What the figures are drawn from
# ----------------------------------------------------------------------------------------------

class PlotContext:
    """Loads the data, parameters and predictions once, lazily, for all figures of one command."""

    def __init__(self, args):
        from osp_pyro.params import get_params
        self.args = args
        self.latent = None
        if args.data:
            from inference.cli.args import load_table
            self.path, _, self.table = load_table(args)
            if args.params:
                self.params = get_params(args.params)
            else:
                self.params = get_params("anderson2020-ind")
                print("no --params: using the anderson2020-ind preset", file=sys.stderr)
            self.source = self.path.name
        else:
            from osp_pyro.simulate import embedded_scene
            scene = embedded_scene()
            self.path = None
            self.table = scene.table
            self.latent = scene.latent
            self.params = get_params(args.params) if args.params else scene.params
            self.source = "embedded simulated scene"

    @cached_property
    def windows(self):
        from osp_pyro.data import make_windows
        return make_windows(self.table)

    @cached_property
    def subset(self):
        """Windows for ESS and calibration: all, or MAX_WINDOWS evenly spaced."""
        w = self.windows
        if len(w) <= MAX_WINDOWS:
            return w
        return w.select(torch.from_numpy(np.linspace(0, len(w) - 1, MAX_WINDOWS).round().astype(np.int64)))

    def predict(self, windows):
        from inference.sampling import predict_osp
        from inference.types import PredictConfig
        return predict_osp(windows, self.params, PredictConfig(n_samples=N_SAMPLES, seed=0))

    @cached_property
    def subset_prediction(self):
        return self.predict(self.subset)

    @cached_property
    def chosen(self) -> int:
        """Row of ``subset``: interacting in its true future, most spread-out 5 s prediction."""
        from inference.evaluation.subsets import interacting
        w = self.subset
        ok = interacting(w, self.params)
        if not ok.any():
            ok = w.with_vehicle
        if not ok.any():
            ok = torch.ones(len(w), dtype=torch.bool)
        pred = self.subset_prediction
        x = pred.samples[:, :, -1].to(torch.float64)
        wt = pred.weights.to(torch.float64)[..., None]
        mean = (wt * x).sum(1, keepdim=True)
        sd = (wt * (x - mean) ** 2).sum(1).sum(-1).sqrt()
        return int(torch.where(ok, sd, torch.full_like(sd, -1.0)).argmax())

    def background(self, clip: str):
        """(image, extent) of a DUT clip, or None (simulated scenes, other datasets, missing files)."""
        if self.path is None:
            return None
        from osp_pyro.data import data_root
        from osp_pyro.data.background import load_background
        roots = [p for p in [self.path, *self.path.resolve().parents] if (p / "dut" / "data" / "backgrounds").is_dir()
                 or (p / "data" / "backgrounds").is_dir()]
        for root in [*roots[:1], data_root()]:
            try:
                return load_background(root, clip)
            except FileNotFoundError:
                continue
        print(f"no background image for clip {clip}: drawn without", file=sys.stderr)
        return None


# ----------------------------------------------------------------------------------------------
# The figures
# ----------------------------------------------------------------------------------------------

def _params_label(ctx: PlotContext) -> str:
    given = getattr(ctx.args, "params", None)
    if given:
        return Path(given).name
    return "anderson2020-ind" if ctx.path is not None else "simulation ground truth"


def fig_risk(ctx: PlotContext):
    from osp_pyro.plots import plot_risk
    return plot_risk(ctx.params, title=f"learned risk of yielding, {_params_label(ctx)}")


def fig_influence(ctx: PlotContext):
    from osp_pyro.plots import plot_influence
    return plot_influence(ctx.params, title=f"vehicle influence, {_params_label(ctx)}")


def fig_prediction(ctx: PlotContext):
    from osp_pyro.plots import plot_prediction
    w, pred, i = ctx.subset, ctx.subset_prediction, ctx.chosen
    veh, vmask = w.vehicle_tracks()
    row = w.index.iloc[i]
    return plot_prediction(pred.samples[i], pred.weights[i], w.observed[i], w.future[i], veh[i],
                           background=ctx.background(row["clip"]), vehicle_mask=vmask[i], dt=w.dt,
                           title=f"OSP prediction: {row['clip']}, pedestrian {row['agent_id']}, "
                                 f"frames {row['start_frame']}-{row['start_frame'] + w.n_obs + w.n_pred - 1}")


def fig_decisions(ctx: PlotContext):
    from inference.sampling.sampler import track_decisions
    from osp_pyro.plots import plot_decisions
    row = ctx.subset.index.iloc[ctx.chosen]
    frames, obs, pos, vel, present, vids = track_arrays(ctx.table, row["clip"], int(row["agent_id"]), ctx.params.dt)
    dm = track_decisions(*(torch.as_tensor(a)[None] for a in (obs, pos, vel, present)), ctx.params,
                         n_samples=DECISION_SAMPLES)
    true_yield = None
    if ctx.latent is not None:
        lat = ctx.latent[(ctx.latent["clip"] == row["clip"]) & (ctx.latent["agent_id"] == row["agent_id"])]
        q = lat.set_index("frame").loc[frames[1:], "q"].to_numpy()
        true_yield = (q == 0).astype(float)
    p_attention, p_yield = dm.p_attention[0].numpy(), dm.p_yield[0].numpy()
    keep = p_attention.max(0) > 1e-3                           # vehicles that ever hold the attention
    if not keep.any():
        keep[:] = True
    t0 = frames[0] * ctx.params.dt
    start = (int(row["start_frame"]) + ctx.subset.n_obs - 1) * ctx.params.dt - t0
    return plot_decisions(p_attention[:, keep], p_yield, ctx.params.dt,
                          vehicle_labels=[f"vehicle {v}" for v, k in zip(vids, keep, strict=True) if k],
                          true_yield=true_yield, split=start,
                          title=f"posterior decisions, {row['clip']} pedestrian {row['agent_id']} "
                                f"(ESS {float(dm.ess[0]):.0f} of {DECISION_SAMPLES})")


def fig_ess(ctx: PlotContext):
    from osp_pyro.plots import plot_ess
    pred = ctx.subset_prediction
    return plot_ess(pred.ess, N_SAMPLES, title=f"OSP importance weights ({ctx.source})")


def fig_calibration(ctx: PlotContext):
    from osp_pyro.plots import plot_calibration
    pred = ctx.subset_prediction
    return plot_calibration(pred.samples, pred.weights, ctx.subset.future, steps=(10, 30, 50), dt=ctx.subset.dt,
                            title=f"OSP calibration ({ctx.source})")


DRAW = {"risk": fig_risk, "influence": fig_influence, "prediction": fig_prediction, "decisions": fig_decisions,
        "ess": fig_ess, "calibration": fig_calibration}


def figure_paths(names: list[str], out: Path) -> dict[str, Path]:
    """Where each figure goes: ``out/<name>.png`` in the folder ``out``, or ``out`` itself, X.png, for one
    figure; each checked before any work (writable, and replacing only an earlier PNG)."""
    from inference.cli.args import check_output
    if out.suffix.lower() == ".png":
        if len(names) > 1:
            raise ValueError(f"--out {out}: one PNG file holds one figure, not {len(names)}; give a folder")
        paths = {names[0]: out}
    else:
        if out.exists() and not out.is_dir():
            raise ValueError(f"--out {out}: a file, not a folder (for one figure, name it X.png)")
        paths = {n: out / f"{n}.png" for n in names}
    for path in paths.values():
        check_output(path, "png")
    return paths


def cmd_plot(args) -> list[Path]:
    from inference.util.atomic import atomic_path
    what = args.what or "all"
    names = list(FIGURES) if what == "all" else [w.strip() for w in what.split(",") if w.strip()]
    unknown = [n for n in names if n not in DRAW]
    if unknown:
        raise ValueError(f"unknown figure(s) {unknown}; expected one of {list(FIGURES)} or 'all'")
    paths = figure_paths(names, Path(args.out or DEFAULT_OUT))
    ctx = PlotContext(args)
    written = []
    for name, path in paths.items():
        t0 = time.perf_counter()
        fig, _ = DRAW[name](ctx)
        with atomic_path(path) as tmp:
            fig.savefig(tmp, dpi=DPI, bbox_inches="tight", pad_inches=0.05, format="png")
        written.append(path)
        print(f"{path}  ({time.perf_counter() - t0:.1f} s)")
    return written
