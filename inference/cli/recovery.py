"""``osp-pyro recovery``: simulated parameter recovery by fit route (``inference.evaluation.recovery``)."""
from __future__ import annotations

import json
import time

import pandas as pd

from inference.evaluation.recovery import recovery, summary, truth_params
from inference.util.threads import torch_threads


def cmd_recovery(args) -> None:
    sizes, seeds, routes, fit_options = args.sizes, args.seeds, args.routes, args.fit_options or {}
    t0 = time.perf_counter()
    with torch_threads(1):
        df = recovery(sizes, seeds, routes, sigma_x=args.sigma_x, use_all=args.use_all, fit_options=fit_options,
                      progress=False)
    seconds = time.perf_counter() - t0
    truth = truth_params(args.sigma_x)
    print(f"simulated recovery, truth = osp_pyro.simulate.SIMULATION_PARAMS with sigma_x = {truth.sigma_x} m "
          f"(sigma_v = {truth.sigma_v}); sizes {sizes} pedestrians, seeds {seeds}; means over seeds")
    with pd.option_context("display.width", 200, "display.max_columns", 20):
        print(summary(df).round(4).to_string(index=False))
    print(f"({seconds:.1f} s)")
    if args.json:
        print(json.dumps({"sizes": sizes, "seeds": seeds, "routes": routes, "sigma_x": truth.sigma_x,
                          "use_all": args.use_all, "seconds": round(seconds, 3),
                          "rows": json.loads(df.to_json(orient="records"))}))
