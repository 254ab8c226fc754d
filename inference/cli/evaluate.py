"""``osp-pyro evaluate``: runs ``inference.evaluation.experiment.run_experiment`` and prints / writes its tables.

``--scheduler ADDRESS | local:N``: each method's windows are scored shard by shard on a Dask cluster
(``inference.evaluation.distributed.ShardedRunner``); fits, tuning and every reduction stay here, so the
tables are the same."""
from __future__ import annotations

import sys
from contextlib import nullcontext
from pathlib import Path

from inference.cli.args import check_output, check_scheduler, load_table, method_options, predict_config, windows_of
from inference.util.atomic import atomic_path

OUT_SUFFIXES = (".csv", ".parquet")


def outputs(args) -> dict[str, Path]:
    """Every file this run writes, by what it holds: the results at ``--out`` and what ``--compare``,
    ``--headroom``, ``--calibration`` and ``--by-clip`` add beside it, in ``--out``'s format."""
    out = Path(args.out)
    beside = lambda name: out.with_name(f"{out.stem}.{name}{out.suffix}")
    paths = {"results": out}
    if args.compare:
        paths["compare"] = beside("compare")
    if args.headroom:
        paths["headroom"] = beside("headroom")
    if args.calibration:
        paths["calibration"] = beside("calibration")
        paths["figure"] = Path(args.calibration)
    if args.by_clip:
        paths["clips"] = beside("clips")
    return paths


def check_outputs(args) -> dict[str, Path]:
    """Each output writable, none an input, and none replacing anything but an earlier output of its kind."""
    out = Path(args.out)
    if out.suffix not in OUT_SUFFIXES:
        raise ValueError(f"--out {out}: expected a .csv or .parquet path (the results table)")
    paths = outputs(args)
    inputs = [args.data, args.params if args.params and Path(args.params).exists() else None]
    first = {"results": "method", "compare": "a", "headroom": "subset", "calibration": "method", "clips": "method"}
    for name, path in paths.items():
        kind = "png" if name == "figure" else "parquet" if out.suffix == ".parquet" else f"csv:{first[name]}"
        check_output(path, kind, inputs, what="--calibration" if name == "figure" else "--out")
    return paths


def write_table(df, path: Path) -> None:
    with atomic_path(path) as tmp:
        if path.suffix == ".parquet":
            df.to_parquet(tmp, index=False)
        else:
            df.to_csv(tmp, index=False)


def cmd_evaluate(args) -> None:
    from inference.evaluation.evaluate import format_comparison, format_table
    from inference.evaluation.experiment import FitSettings, ParamsSpec, run_experiment
    from osp_pyro.params import get_params
    # before any work: a typo, a bad value or an unwritable --out must not cost a long cv:K run
    paths = check_outputs(args)
    method_options(args, args.method)
    config = predict_config(args, args.options or {})
    check_scheduler(args.scheduler)
    spec = ParamsSpec.parse(args.params)
    if spec.source:
        get_params(spec.source)                       # a bad parameter file is refused before the data loads
    data_path, fmt, table = load_table(args)
    windows = windows_of(table)
    fit = FitSettings(args.fit_method, args.use_all, args.fit_options or {})
    with cluster(args, data_path, fmt, windows) as runner:
        res = run_experiment(table, windows, args.method, args.params, config, args.subset, fit=fit,
                             every=args.every, compare_pair=tuple(args.compare) if args.compare else None,
                             headroom_of=args.headroom, chunk_size=args.chunk_size, progress=not args.no_progress,
                             runner=runner, coverage=bool(args.calibration), by_clip=args.by_clip)
    for note in res.notes:
        print(note)
    if res.folds is not None:
        print(f"cross-validated fits ({args.params}, {args.fit_method}{', use_all' if args.use_all else ''}), per fold:")
        print(res.folds.to_string(index=False))
        print(f"fit seconds: {res.folds['fit_seconds'].sum():.1f} total over {len(res.folds)} folds; pedestrians "
              f"used per fold: {res.folds['pedestrians_used'].tolist()} of {res.folds['pedestrians_total'].tolist()}")
    print(format_table(res.results))
    if args.paper_compat:
        print("note: --paper-compat reproduces the original evaluation defect (single-sample weights sum to 2)")
    written = [(paths["results"], res.results)]
    if res.comparison is not None:
        print(format_comparison(res.comparison, args.compare))
        written.append((paths["compare"], res.comparison))
    if res.headroom is not None:
        print(f"headroom of {args.headroom}'s weighted-mean forecast: mean distance (m) by reading; learned "
              f"corrections trained on the other folds' clips and stopped early on one more (inference.evaluation.headroom)")
        print(res.headroom.pivot_table(index=["subset", "reading"], columns="horizon_s", values="ed", sort=False)
              .to_string(float_format=lambda x: f"{x:.3f}"))
        written.append((paths["headroom"], res.headroom))
    if res.coverage is not None:
        written.append((paths["calibration"], res.coverage))
    if res.clips is not None:
        written.append((paths["clips"], res.clips))
    for path, df in written:
        write_table(df, path)
        print(f"wrote {path}")
    if res.coverage is not None:
        fig = calibration_figure(res.coverage, f"{args.params or 'given parameters'}")
        with atomic_path(paths["figure"]) as tmp:
            fig.savefig(tmp, dpi=150, format="png")
        print(f"wrote {args.calibration}")
    sys.stdout.flush()


def calibration_figure(coverage, label: str, horizons=(1.0, 3.0, 5.0)):
    """Coverage against nominal HDR level: a panel per (subset, horizon), a curve per method."""
    import numpy as np
    from matplotlib.figure import Figure

    from osp_pyro.plots import plot_coverage
    subsets = list(dict.fromkeys(coverage["subset"]))
    fig = Figure(figsize=(3.2 * len(horizons), 3.3 * len(subsets)), layout="constrained")
    axes = np.atleast_2d(fig.subplots(len(subsets), len(horizons), squeeze=False))
    for i, subset in enumerate(subsets):
        for j, h in enumerate(horizons):
            part = coverage[(coverage["subset"] == subset) & (coverage["horizon_s"] == h)]
            curves = {m: g.sort_values("level") for m, g in part.groupby("method", sort=False)}
            levels = next(iter(curves.values()))["level"].to_numpy()
            plot_coverage({m: g["coverage"].to_numpy() for m, g in curves.items()}, levels, ax=axes[i, j],
                          title=f"{subset}, t + {h:g} s ({label})", n_windows=int(part["n"].iloc[0]))
    return fig


def cluster(args, data_path, fmt, windows):
    """With ``--scheduler``: a context giving the runner that scores shards on that cluster; else None."""
    if not args.scheduler:
        return nullcontext(None)
    from inference.evaluation.distributed import Source, sharded_runner
    return sharded_runner(args.scheduler, Source(str(Path(data_path).resolve()), fmt, args.fps), windows)
