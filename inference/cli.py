"""The ``osp-pyro`` command line.

Subcommands: ``data`` (dataset summary), ``evaluate`` (Table-I-style
metrics per method), ``predict`` (weighted samples to a file), ``fit``
(parameters to JSON), ``recovery`` (simulated parameter recovery by fit route),
``plot`` (figures), ``bench`` (speed; last line JSON).
Every subcommand is a thin wrapper: the work is in the modules it names.
"""
from __future__ import annotations

import argparse
import importlib
import json
import sys
import time
from pathlib import Path

BENCHES = {
    "data": "inference.bench:bench_data",
    "model": "inference.bench:bench_model",
    "fit": "inference.bench:bench_fit",
    "predict": "inference.bench:bench_predict",
    "svi": "inference.bench:bench_svi",
}


def call(target: str, *args, **kwargs):
    module, func = target.split(":")
    return getattr(importlib.import_module(module), func)(*args, **kwargs)


def add_data_args(p: argparse.ArgumentParser, required: bool = False) -> None:
    p.add_argument("--data", default=None, required=required,
                   help="dataset file or folder (default: the 10 Hz DUT copy under $OSP_DATA_DIR)")
    p.add_argument("--format", default=None, choices=["tt", "dut", "vci", "ind"],
                   help="tt (original 10 Hz), dut (native DUT, correct vehicle timing), vci (filtered CSV), ind")
    p.add_argument("--fps", type=float, default=None, help="native frame rate (vci format)")


def load_table(args):
    """The canonical table of ``--data`` (default: the 10 Hz DUT copy)."""
    from osp_pyro.data import dut_10hz_path, load
    path = Path(args.data) if args.data else dut_10hz_path()
    return load(path, args.format or "tt", args.fps)


def windows_of(table, quiet: bool = False):
    """The evaluation windows of a table, with what was excluded printed to stderr."""
    from osp_pyro.data import make_windows
    windows = make_windows(table)
    if not quiet and len(windows.exclusions):
        ex = windows.exclusions.groupby(["agent_type", "reason"])["n_agents"].sum()
        for (kind, reason), n in ex.items():
            print(f"excluded: {n} {kind}(s): {reason}", file=sys.stderr)
    return windows


def method_options(args, methods: list[str]) -> dict:
    """``--options`` (JSON) as a dict, checked against ``methods``: a key none of them reads is an error."""
    from .predict import check_options
    raw = getattr(args, "options", None)
    options = json.loads(raw) if raw else {}
    check_options(methods, options)
    return options


def load_windows(args, quiet: bool = False):
    """Windows of ``--data`` (default: the 10 Hz DUT copy)."""
    return windows_of(load_table(args), quiet)


def cmd_data(args) -> None:
    from osp_pyro.data import dut_10hz_path, load, make_windows
    t0 = time.perf_counter()
    path = Path(args.data) if args.data else dut_10hz_path()
    table = load(path, args.format or "tt", args.fps)
    windows = make_windows(table)
    seconds = time.perf_counter() - t0
    counts = table.groupby("agent_type")["agent_id"].size()
    agents = table.groupby(["clip", "agent_type"])["agent_id"].nunique().groupby("agent_type").sum()
    out = {"path": str(path), "format": args.format or "tt", "clips_loaded": int(table["clip"].nunique()),
           **{f"{k}s": int(v) for k, v in agents.items()}, **{f"{k}_rows": int(v) for k, v in counts.items()},
           **windows.summary(), "seconds": round(seconds, 3)}
    exclusions = [{"agent_type": r.agent_type, "n_agents": int(r.n_agents), "reason": r.reason}
                  for r in windows.exclusions.groupby(["agent_type", "reason"], as_index=False)["n_agents"].sum().itertuples()]
    for k, v in out.items():
        print(f"{k:42s} {v}")
    for e in exclusions:
        print(f"excluded: {e['n_agents']} {e['agent_type']}(s): {e['reason']}")
    if args.json:
        print(json.dumps({**out, "excluded": exclusions}))


def cmd_evaluate(args) -> None:
    from osp_pyro.params import get_params
    from .evaluate import evaluate, format_table
    from .predict import PredictConfig
    table = load_table(args)
    windows = all_windows = windows_of(table)
    if args.every > 1:
        # every N-th pedestrian-window is scored (the fits still see every track of their training clips)
        import torch
        windows = windows.select(torch.arange(0, len(windows), args.every))
        print(f"scoring every {args.every}th pedestrian-window: {len(windows)}")
    methods = [m.strip() for m in args.method.split(",") if m.strip()]
    options = method_options(args, methods)          # before any fit: a typo must not cost a cross-validation
    config = PredictConfig(n_samples=args.samples, seed=args.seed, paper_compat=args.paper_compat, options=options)
    subsets = [s.strip() for s in args.subset.split(",")]
    pair = [m.strip() for m in args.compare.split(",")] if args.compare else None
    if pair and (len(pair) != 2 or not set(pair) <= set(methods)):
        raise ValueError(f"--compare needs two of the --method names, got {args.compare!r}")
    if args.headroom and args.headroom not in methods:
        raise ValueError(f"--headroom needs one of the --method names, got {args.headroom!r}")
    per_window = {} if pair or args.headroom else None
    cv = bool(args.params and args.params.startswith("cv:"))
    from .crossval import clip_weights, cv_folds, folds
    # clip folds (balanced on all windows, always): the fits' with cv:K or cv:scene, and the headroom learners'
    # (those need clip folds, not the two scene types: four balanced ones unless cv:K gives them)
    fold_list = cv_folds(args.params, table, all_windows, args.seed) if cv else None
    headroom_folds = (fold_list if cv and args.params != "cv:scene" else
                      folds(clip_weights(table, all_windows), 4, args.seed)) if args.headroom else None
    if not cv and (args.fit_method != "block-descent" or args.use_all or args.fit_options):
        raise ValueError("--fit-method, --use-all and --fit-options need --params cv:K (parameters fitted here)")
    if cv:
        # Leave-clips-out: every window is predicted with parameters fitted on the other folds' clips, and the
        # baselines' own m / sigma_v are chosen per fold on those clips too (crossval.fold_config).
        from .crossval import crossval_params, evaluate_crossval
        from .routes import fold_summary
        k = len(fold_list)
        fit_options = json.loads(args.fit_options) if args.fit_options else {}
        by_clip = crossval_params(table, k, fold_list=fold_list, seed=args.seed, progress=not args.no_progress,
                                  fit_method=args.fit_method, use_all=args.use_all, **fit_options)
        fsum = fold_summary(by_clip)
        print(f"leave-clips-out fits ({args.fit_method}{', use_all' if args.use_all else ''}), per fold:")
        print(fsum.to_string(index=False))
        print(f"fit seconds: {fsum['fit_seconds'].sum():.1f} total over {len(fsum)} folds; pedestrians used per "
              f"fold: {fsum['pedestrians_used'].tolist()} of {fsum['pedestrians_total'].tolist()}")
        params = next(iter(by_clip.values()))          # the subsets' geometry settings (the same in every fold)
        df = evaluate_crossval(table, windows, methods, k, config, subsets, seed=args.seed,
                               chunk_size=args.chunk_size, progress=not args.no_progress, params_by_clip=by_clip,
                               fold_list=fold_list, per_window=per_window)
        # trailing columns only (the CSV_COLUMNS stay first): the fits behind the rows
        df = df.assign(fit_method=args.fit_method + ("+all" if args.use_all else ""),
                       fit_seconds=round(float(fsum["fit_seconds"].sum()), 3),
                       fit_pedestrians_used=float(fsum["pedestrians_used"].mean()),
                       fit_pedestrians_total=float(fsum["pedestrians_total"].mean()))
    else:
        random_walk = {"kalman-cv", "cv-gauss", "cv-recent-gauss"} & set(methods)
        if random_walk and "sigma_v" not in options:
            # One ML sigma_v from the observed frames of all windows (no future frame), so it does not depend on
            # chunks; the Gaussian baselines' spread comes from it too (baselines.gauss_sigma). cv-recent keeps
            # its default m here: choosing m, or fitting a spread to the errors, would use these windows' futures.
            from .baselines import tune
            config = tune("kalman-cv", windows, config)
            print(f"{', '.join(sorted(random_walk))}: sigma_v = {config.options['sigma_v']:.4f} m/s per step "
                  f"(ML on the observed frames)")
        params = get_params(args.params) if args.params else None
        df = evaluate(windows, methods, params, config, subsets=subsets, chunk_size=args.chunk_size,
                      progress=not args.no_progress, per_window=per_window)
    print(format_table(df))
    if args.paper_compat:
        print("note: --paper-compat reproduces the original evaluation defect (single-sample weights sum to 2)")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    df.to_csv(out, index=False)
    print(f"wrote {out}")
    if per_window is not None:
        from .subsets import subset_mask
        masks = {s: subset_mask(windows, s, params) for s in subsets}       # once, for --compare and --headroom
    if pair:
        from .evaluate import compare
        gap = compare(per_window, pair[0], pair[1], windows, masks, seed=args.seed)
        print(f"{pair[0]} - {pair[1]}, same windows; 95 % intervals: bootstrap over clips (2000 draws)")
        print(gap.to_string(index=False, float_format=lambda x: f"{x:.4f}"))
        gap_out = out.with_name(out.stem + ".compare.csv")
        gap.to_csv(gap_out, index=False)
        print(f"wrote {gap_out}")
    if args.headroom:
        from .headroom import fold_of, headroom
        room = headroom(windows, per_window[args.headroom].mean_pred, fold_of(windows, headroom_folds), masks,
                        seed=args.seed)
        print(f"headroom of {args.headroom}'s weighted-mean forecast: mean distance (m) by reading; learned "
              f"corrections trained on {len(headroom_folds) - 2} other folds' clips and stopped early on one more "
              f"(inference.headroom)")
        print(room.pivot_table(index=["subset", "reading"], columns="horizon_s", values="ed", sort=False)
              .to_string(float_format=lambda x: f"{x:.3f}"))
        room_out = out.with_name(out.stem + ".headroom.csv")
        room.to_csv(room_out, index=False)
        print(f"wrote {room_out}")


def cmd_bench(args) -> None:
    result = call(BENCHES[args.what], args)
    for k, v in result.items():
        print(f"{k:36s} {v}")
    print(json.dumps(result))


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="osp-pyro", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("data", help="summarise a dataset: clips, agents, windows, exclusions")
    add_data_args(p)
    p.add_argument("--json", action="store_true", help="print one JSON object last")
    p.set_defaults(func=cmd_data)

    p = sub.add_parser("evaluate", help="metrics at 1..5 s for one or more methods (CSV)")
    add_data_args(p)
    p.add_argument("--method", default="cv", help="comma-separated: cv, cv-recent, cv-gauss, cv-recent-gauss, "
                   "kalman-cv, osp, osp-av, osp-no-vehicles, osp-guide")
    p.add_argument("--params", default=None,
                   help="anderson2020-ind | anderson2020-dut | FILE.json | cv:K (leave-clips-out, K >= 2 folds, "
                        "fitted here) | cv:scene (leave-scene-type-out: each scene type fitted on the others)")
    p.add_argument("--paper-compat", action="store_true",
                   help="reproduce the original code: its sampler heuristics and its metric defect")
    p.add_argument("--subset", default="all", help="comma-separated: all, interacting, non-interacting, single-vehicle (Table II: one moving vehicle in the scene)")
    p.add_argument("--samples", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--options", default=None, help='method options as JSON, e.g. \'{"m": 10}\'')
    p.add_argument("--chunk-size", type=int, default=2048)
    p.add_argument("--every", type=int, default=1, help="score every N-th pedestrian-window only (default 1: all)")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--compare", default=None,
                   help="A,B: paired gap A - B of E[d] and RMSE per subset and horizon, 95 %% bootstrap over clips")
    p.add_argument("--headroom", default=None, metavar="METHOD",
                   help="how much of METHOD's forecast error is predictable: learned corrections on held-out "
                        "clips, speed / heading oracles and a wait-for-the-vehicle rule (inference.headroom)")
    p.add_argument("--fit-method", default="block-descent", choices=["block-descent", "svi-map", "svi-normal"],
                   help="with --params cv:K: how each fold is fitted (block descent, or Pyro SVI MAP / mean field)")
    p.add_argument("--use-all", action="store_true",
                   help="with an SVI --fit-method: also fit on pedestrians with several candidate vehicles")
    p.add_argument("--fit-options", default=None, help='with --params cv:K: fit options as JSON, e.g. \'{"epochs": 30}\'')
    p.add_argument("--out", default="outputs/results.csv")
    p.set_defaults(func=cmd_evaluate)

    p = sub.add_parser("predict", help="weighted future samples for every pedestrian-window")
    add_data_args(p)
    p.add_argument("--params", default=None, help="preset or JSON (default: fitted on the embedded scene)")
    p.add_argument("--method", default="osp")
    p.add_argument("--samples", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--paper-compat", action="store_true")
    p.add_argument("--options", default=None, help='method options as JSON, e.g. \'{"refine_fraction": 0}\'')
    p.add_argument("--out", default=None, help="predictions.parquet or .csv (default outputs/predictions.csv)")
    p.set_defaults(func=lambda a: call("inference.predict_cmd:cmd_predict", a))

    p = sub.add_parser("fit", help="fit u, beta, sigma_v and write them as JSON")
    add_data_args(p)
    p.add_argument("--method", default="block-descent", choices=["block-descent", "svi-map", "svi-normal"])
    p.add_argument("--clips", default=None, help="comma-separated clip names to fit on (default: all)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--restarts", type=int, default=None)
    p.add_argument("--use-all", action="store_true",
                   help="svi-map / svi-normal: also fit on pedestrians with several candidate vehicles at a step")
    p.add_argument("--out", default="outputs/params.json")
    p.set_defaults(func=lambda a: call("inference.fit_cmd:cmd_fit", a))

    p = sub.add_parser("recovery", help="simulated parameter recovery: block descent vs SVI, errors vs data size")
    p.add_argument("--sizes", default="40,160,640", help="comma-separated numbers of simulated pedestrians")
    p.add_argument("--seeds", default="0", help="comma-separated scene seeds (one scene per size and seed)")
    p.add_argument("--routes", default="block-descent,svi-map,svi-normal")
    p.add_argument("--sigma-x", type=float, default=0.01, help="position noise of the simulation (known to the fits)")
    p.add_argument("--use-all", action="store_true", help="SVI routes also fit pedestrians with several candidates")
    p.add_argument("--fit-options", default=None, help='per route, e.g. \'{"svi-map": {"epochs": 30}}\'')
    p.add_argument("--json", action="store_true", help="print one JSON object last")
    p.set_defaults(func=lambda a: call("inference.recovery:cmd_recovery", a))

    p = sub.add_parser("plot", help="figures to PNG files")
    p.add_argument("what", nargs="?", default="all")
    add_data_args(p)
    p.add_argument("--params", default=None)
    p.add_argument("--out", default="outputs/figures")
    p.set_defaults(func=lambda a: call("inference.plot_cmd:cmd_plot", a))

    p = sub.add_parser("bench", help="speed benchmarks; the last line printed is one JSON object")
    p.add_argument("what", choices=sorted(BENCHES))
    p.add_argument("--json", action="store_true", help="(the JSON line is always printed last)")
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's choice)")
    p.add_argument("--quick", action="store_true", help="a small subset, for smoke tests")
    p.add_argument("--workers", type=int, default=None,
                   help="bench predict: worker processes (default: one per core)")
    p.set_defaults(func=cmd_bench)
    return parser


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    from osp_pyro.data import DataError
    try:
        args.func(args)
    except (DataError, ValueError, FileNotFoundError) as e:
        print(f"osp-pyro {args.command}: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
