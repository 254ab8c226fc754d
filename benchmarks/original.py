"""Time the original OSP code (github.com/umautobots/osp, commit d055f1c) per pedestrian-window, one thread.

``python benchmarks/original.py CHECKOUT [--every N] [--data DIR]`` prints one JSON line. CHECKOUT is a copy of
that repository (``git clone https://github.com/umautobots/osp``); it is copied to a temporary directory and set
up there, so the checkout is never changed:

* two lines of Python 3.7 syntax (``return (*a), b``) become ``return (*a, b)``;
* numpy 2's removed aliases (``np.int`` ...) and pandas 2's removed ``DataFrame.append`` are shimmed in the
  process that runs it; nothing else of the original is touched.

It predicts every ``N``-th scene window of its own DUT 10 Hz reader (``utils.tt_dataset``) on the project's 10 Hz
DUT files (``osp_pyro.data.dut_10hz_path``), with the original's OSP and its ``ind-train`` parameters, and times
``ss_model.predict.predict`` alone (CPU and wall), as ``osp-pyro bench predict`` times the sampler alone.
``osp-pyro bench predict --original CHECKOUT`` runs it beside the bench, in the same sitting. This script stays
outside the package: it sets up somebody else's code.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

SYNTAX = {"baselines/velocity_model.py": "return (*ut.single_prediction2probabilistic_format(xy_hat)), "
                                         "{'duration': time()-t0}",
          "misc/sf_predictions.py": "return (*ut.single_prediction2probabilistic_format(merged_preds)), "
                                    "{'duration': td}"}
N_OBS, N_PRED = 30, 50

# runs inside the copied checkout, one thread (the bench's figure is per core)
RUNNER = r'''
import json, os, sys, time
import numpy as np
for name, t in (("int", int), ("float", float), ("bool", bool), ("object", object)):
    if not hasattr(np, name):
        setattr(np, name, t)
import pandas as pd
if not hasattr(pd.DataFrame, "append"):
    pd.DataFrame.append = lambda self, other, **k: pd.concat([self, other], **k)
sys.path.insert(0, os.getcwd())
import utils.tt_dataset as tt
from ss_model import predict, predict_utils
every, data_dir, n_obs, n_pred = int(sys.argv[1]), sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
dataset = tt.process_data2datasets(data_dir, n_obs, n_pred, dataset_id2file_id_list={0: range(0, 35)},
                                   valid_ids_kwargs=dict(exist_any_type=(tt.AgentType.ped,)))
params = predict_utils.make_parameters_ind_train()
n_ped = n_win = 0
cpu = wall = 0.0
for i in range(0, len(dataset), every):
    ped_xy, vic_xy, dataset_id, datafile_id = dataset.get_df(i)
    c, w = time.process_time(), time.perf_counter()
    predict.predict(ped_xy[:n_obs], vic_xy[:n_obs], dataset_id, datafile_id, n_steps=n_pred, parameters=params)
    cpu += time.process_time() - c
    wall += time.perf_counter() - w
    n_ped += ped_xy.shape[1]
    n_win += 1
print(json.dumps({"every": every, "scene_windows": n_win, "scene_windows_total": int(len(dataset)),
                  "pedestrian_windows": n_ped, "cpu_seconds": round(cpu, 3), "wall_seconds": round(wall, 3)}))
'''


def set_up(checkout: Path, into: Path) -> Path:
    """A copy of ``checkout`` in ``into`` with the two Python 3.7 lines rewritten; raises if it is not the original."""
    if not (checkout / "ss_model" / "predict.py").is_file():
        raise ValueError(f"{checkout}: not a checkout of umautobots/osp (no ss_model/predict.py)")
    copy = into / "osp"
    shutil.copytree(checkout, copy, ignore=shutil.ignore_patterns(".git"))
    for rel, line in SYNTAX.items():
        path = copy / rel
        text = path.read_text()
        if line in text:                 # a checkout already mended (or another version) is taken as it is
            head, tail = line.split(")), ", 1)
            path.write_text(text.replace(line, f"{head}), {tail})"))
    return copy


def measure(checkout: Path, every: int = 10, data: Path | None = None) -> dict:
    """The original's CPU and wall seconds on every ``every``-th DUT scene window, and per pedestrian-window (ms)."""
    if data is None:
        from osp_pyro.data import dut_10hz_path
        data = dut_10hz_path()
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
    with tempfile.TemporaryDirectory() as tmp:
        copy = set_up(Path(checkout).resolve(), Path(tmp))
        out = subprocess.run([sys.executable, "-c", RUNNER, str(every), str(Path(data).resolve()), str(N_OBS),
                              str(N_PRED)], cwd=copy, env=env, capture_output=True, text=True)
    if out.returncode:
        raise RuntimeError(f"the original code failed (exit {out.returncode}): {out.stderr.strip()[-2000:]}")
    res = json.loads(out.stdout.strip().splitlines()[-1])
    n = max(res["pedestrian_windows"], 1)
    return {**res, "ms_per_pedestrian_window_cpu": round(1e3 * res["cpu_seconds"] / n, 4),
            "ms_per_pedestrian_window_wall": round(1e3 * res["wall_seconds"] / n, 4)}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkout", type=Path, help="a copy of github.com/umautobots/osp")
    ap.add_argument("--every", type=int, default=10, help="every N-th scene window (default 10)")
    ap.add_argument("--data", type=Path, help="the DUT 10 Hz tt-format directory (default: the project's)")
    args = ap.parse_args(argv)
    print(json.dumps(measure(args.checkout, args.every, args.data)))


if __name__ == "__main__":
    main()
