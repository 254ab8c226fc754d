"""``osp-pyro predict``: weighted future samples of every pedestrian-window, as one long table.

Output (CSV or Parquet, by the extension of ``--out``; default ``outputs/predictions.csv``), one row
per pedestrian-window x sample x predicted step:

=============  =====================================================================================
clip           clip name of the window
start_frame    first (10 Hz) frame of the window; the observed frames are start_frame .. +n_obs-1
agent_id       the pedestrian
sample         sample index k = 0..K-1 (K = 1 for deterministic methods such as ``cv``)
weight         normalised importance weight of the sample (sums to 1 over the samples of a window)
ess            effective sample size of the window's weights, 1 / sum_k w_k^2
step           predicted step s = 1..n_pred
frame          start_frame + n_obs - 1 + step
t              s dt: seconds after the last observed frame
x, y           predicted position, m, in the canonical frame of the data table (y up)
=============  =====================================================================================

With no ``--data`` it runs on the embedded simulated scene (``osp_pyro.simulate.embedded_scene()``)
with the parameters that scene was simulated with (unless ``--params`` is given). With ``--data`` and
no ``--params`` it uses the ``anderson2020-ind`` preset and says so. ``--options`` passes the method's options
(JSON), as ``evaluate --options`` does.
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pandas as pd
import torch
from tqdm.auto import tqdm

from inference.cli.args import check_writable, load_table, method_options, windows_of
from inference.util.atomic import atomic_path

COLUMNS = ["clip", "start_frame", "agent_id", "sample", "weight", "ess", "step", "frame", "t", "x", "y"]
DEFAULT_OUT = Path("outputs") / "predictions.csv"


def long_table(windows, pred) -> pd.DataFrame:
    """The prediction of one chunk of windows as rows of ``COLUMNS``."""
    B, K, S, _ = pred.samples.shape
    w = pred.weights.to(torch.float64)
    ess = pred.ess if pred.ess is not None else 1.0 / (w * w).sum(-1)
    n = B * K * S
    rep_b = lambda a: np.repeat(np.asarray(a), K * S)
    step = np.tile(np.arange(1, S + 1), B * K)
    start = windows.index["start_frame"].to_numpy()
    xy = pred.samples.reshape(n, 2).numpy()            # the sampler's dtype (float32 by default)
    return pd.DataFrame({
        "clip": rep_b(windows.index["clip"].to_numpy()),
        "start_frame": rep_b(start),
        "agent_id": rep_b(windows.index["agent_id"].to_numpy()),
        "sample": np.tile(np.repeat(np.arange(K), S), B),
        "weight": np.repeat(w.reshape(-1).numpy(), S),
        "ess": rep_b(ess.to(torch.float64).numpy()),
        "step": step,
        "frame": rep_b(start) + windows.n_obs - 1 + step,
        "t": np.round(step * windows.dt, 6),
        "x": xy[:, 0],
        "y": xy[:, 1],
    }, columns=COLUMNS)


class TableWriter:
    """Append chunks to a CSV or a Parquet file (pyarrow's writers when available: pandas' CSV writer
    is ~30x slower on these tables)."""

    def __init__(self, path: Path, suffix: str):
        self.path, self.suffix, self.first, self.writer = path, suffix, True, None
        try:
            import pyarrow  # noqa: F401
            self.arrow = True
        except ImportError:
            if suffix == ".parquet":
                raise ValueError("writing Parquet needs pyarrow (pip install osp-pyro[parquet])") from None
            self.arrow = False

    def write(self, df: pd.DataFrame) -> None:
        if not self.arrow:
            df.to_csv(self.path, mode="w" if self.first else "a", header=self.first, index=False, float_format="%.7g")
            self.first = False
            return
        import pyarrow as pa
        table = pa.Table.from_pandas(df, preserve_index=False)
        if self.writer is None:
            if self.suffix == ".csv":
                import pyarrow.csv as pacsv
                self.writer = pacsv.CSVWriter(str(self.path), table.schema)
            else:
                import pyarrow.parquet as pq
                self.writer = pq.ParquetWriter(str(self.path), table.schema)
        self.writer.write_table(table)
        self.first = False

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()


def cmd_predict(args) -> None:
    from osp_pyro.params import get_params
    from inference.types import PredictConfig
    from inference.evaluation.methods import get_predictor
    out = check_writable(Path(args.out) if getattr(args, "out", None) else DEFAULT_OUT)
    if out.suffix not in (".csv", ".parquet"):
        raise ValueError(f"--out must end in .csv or .parquet, got {out}")
    method = getattr(args, "method", None) or "osp"
    options = method_options(args, [method])
    if getattr(args, "data", None):
        windows = windows_of(load_table(args)[2])
        if args.params:
            params = get_params(args.params)
        else:
            params = get_params("anderson2020-ind")
            print("no --params: using the anderson2020-ind preset", file=sys.stderr)
        source = str(args.data)
    else:
        from osp_pyro.data import make_windows
        from osp_pyro.simulate import embedded_scene
        scene = embedded_scene()
        windows = make_windows(scene.table)
        params = get_params(args.params) if getattr(args, "params", None) else scene.params
        source = "the embedded simulated scene (osp_pyro.simulate.embedded_scene())"
    params.check_dt(windows.dt, "the data")
    config = PredictConfig(n_samples=getattr(args, "samples", 100), seed=getattr(args, "seed", 0),
                           paper_compat=bool(getattr(args, "paper_compat", False)), options=options)
    predictor, cfg, needs_params = get_predictor(method, config)
    chunk = 512
    n_rows, collapsed = 0, 0
    with atomic_path(out) as tmp:           # an interrupted run leaves no partial file and keeps an earlier one
        writer = TableWriter(tmp, out.suffix)
        try:
            for c in tqdm(list(windows.chunks(chunk)), desc="predict", unit="chunk", file=sys.stderr):
                pred = predictor(c, params if needs_params else None, cfg)
                df = long_table(c, pred)
                writer.write(df)
                n_rows += len(df)
                collapsed += int(pred.info.get("collapsed", 0))
        finally:
            writer.close()
    print(f"predicted {len(windows)} pedestrian-windows of {source} "
          f"({cfg.n_samples if needs_params else 1} samples x {windows.n_pred} steps each)")
    print(f"weights collapsed (ESS below 5 % of K) in {collapsed} pedestrian-windows"
          + ("; their rows carry the low ess" if collapsed else ""))
    print(f"wrote {n_rows} rows to {out.resolve()}")
