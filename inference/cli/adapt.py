"""``osp-pyro adapt``: a parameter file at a new place, learned from that place's own tracks.

``cmd_adapt(args)`` loads ``--params`` (a file with a population: ``osp-pyro fit``) and ``--data``, refuses both
before any work if they cannot be used (no population; no pedestrian track long enough for a window), fits the new
place's own class table (``inference.fit.place.adapt``; with ``refit=False`` only its effects, the population fixed)
and writes ``--out`` atomically: an ordinary parameter file that ``predict`` and ``evaluate`` take.
"""
from __future__ import annotations

import time
from pathlib import Path


def cmd_adapt(args) -> None:
    from inference.cli.args import check_output, load_table
    from inference.fit.place import adapt
    from inference.util.atomic import atomic_path
    from osp_pyro.params import get_params
    from osp_pyro.place import population_of
    t0 = time.perf_counter()
    out = check_output(Path(args.out), "json:sigma_v", inputs=[args.data, args.params])   # never an input
    params = get_params(args.params)
    if population_of(params) is None:
        raise ValueError(f"--params {args.params}: these parameters have no population (an older file, or fitted "
                         "with --no-places): adapt needs one; fit them again with `osp-pyro fit`")
    path, fmt, table = load_table(args)
    res = adapt(params, table, site=args.site, seed=args.seed)
    q = res.params.replace(extra={**res.params.extra, "adapt": {**res.record, "data": str(path), "format": fmt,
                                                                   "from": str(args.params)}})
    with atomic_path(out) as tmp:
        q.to_json(tmp)
    eff = q.place["effect"]
    what = (f"its own class table, sigma_v {q.sigma_v:.4f} m/s, sigma_x {q.sigma_x:.4f} m" if res.record.get("refit")
            else f"log scale {eff['log_scale']:+.3f} (sd {eff['log_scale_sd']:.3f}), logit shift "
                 f"{[round(x, 2) for x in eff['logits']]}")
    print(f"adapted to place {res.record['site']!r} on {res.record['windows']} pedestrian-windows of "
          f"{len(res.record['clips'])} clip(s): {what}")
    print(f"wrote {out} ({time.perf_counter() - t0:.1f} s)")


def bench_adapt(args) -> dict:
    """``osp-pyro bench adapt``: ``adapt`` on DUT's intersection clips (10 Hz copy), from a population fitted on the
    roundabout clips before the clock, its classes' rule chosen as the default fit chooses it (``OSP_BENCH_PARAMS``:
    a parameter file with a population instead). The clock covers what ``osp-pyro adapt`` does: load the clips, make
    the windows, fit the place, build its table."""
    import os

    import torch

    from inference.evaluation.crossval import scene_type
    from inference.fit import DEFAULT_AHEAD_RULE, DEFAULT_CLASSES
    from inference.fit.place import adapt, fit_population
    from inference.fit.scales import class_step
    from osp_pyro.data import dut_10hz_path, load, select_clips
    from osp_pyro.params import get_params
    if args.threads:
        torch.set_num_threads(args.threads)
    path = dut_10hz_path()
    if os.environ.get("OSP_BENCH_PARAMS"):
        params = get_params(os.environ["OSP_BENCH_PARAMS"])
    else:
        table = load(path, "tt")
        rb = [c for c in sorted(table["clip"].unique()) if scene_type(c) == "roundabout"]
        # the classes as the default fit's route chooses them (its rule by training loss, recorded: adapt then
        # chooses the place's rule the same way, inference.fit.place.fitted_rule_choice)
        sf = class_step(select_clips(table, rb), get_params("anderson2020-dut"), DEFAULT_CLASSES, DEFAULT_AHEAD_RULE)
        base = sf.params.replace(extra={**sf.params.extra, "scale_classes": sf.record})
        params = fit_population(select_clips(table, rb), base).params
    t0 = time.perf_counter()
    table = load(path, "tt")
    clips = [c for c in sorted(table["clip"].unique()) if scene_type(c) == "intersection"]
    if args.quick:
        clips = clips[:4]
    res = adapt(params, select_clips(table, clips))
    seconds = time.perf_counter() - t0
    return {"bench": "adapt", "seconds": round(seconds, 3), "clips": len(clips), "windows": res.record["windows"],
            "every": res.record["every"], "iters": res.record["iters"], "adapt_seconds": res.seconds,
            "threads": torch.get_num_threads()}
