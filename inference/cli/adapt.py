"""``osp-pyro adapt``: a parameter file at a new place, learned from that place's own tracks.

``cmd_adapt(args)`` loads ``--params`` (a file with a population: ``osp-pyro fit``) and ``--data``, refuses both
before any work if they cannot be used (no population; no pedestrian track long enough for a window), fits only the
new place's posterior with the population fixed (``inference.fit.place.adapt``) and writes ``--out`` atomically:
an ordinary parameter file that ``predict`` and ``evaluate`` take.
"""
from __future__ import annotations

import time
from pathlib import Path


def cmd_adapt(args) -> None:
    from inference.cli.args import check_writable, load_table
    from inference.fit.place import adapt
    from inference.util.atomic import atomic_path
    from osp_pyro.params import get_params
    from osp_pyro.place import population_of
    t0 = time.perf_counter()
    out = check_writable(Path(args.out))
    params = get_params(args.params)
    if population_of(params) is None:
        raise ValueError(f"--params {args.params}: these parameters have no population (an older file, or fitted "
                         "without the place level): adapt needs one; fit them again with `osp-pyro fit`")
    path, fmt, table = load_table(args)
    res = adapt(params, table, site=getattr(args, "site", None), seed=int(getattr(args, "seed", 0) or 0))
    q = res.params.replace(extra={**res.params.extra, "adapt": {**res.record, "data": str(path), "format": fmt,
                                                                   "from": str(args.params)}})
    with atomic_path(out) as tmp:
        q.to_json(tmp)
    eff = q.place["effect"]
    print(f"adapted to place {res.record['site']!r} on {res.record['windows']} pedestrian-windows of "
          f"{len(res.record['clips'])} clip(s): log scale {eff['log_scale']:+.3f} (sd {eff['log_scale_sd']:.3f}), "
          f"logit shift {[round(x, 2) for x in eff['logits']]}")
    print(f"wrote {out} ({time.perf_counter() - t0:.1f} s)")
