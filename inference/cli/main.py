"""The ``osp-pyro`` command line.

Subcommands: ``data`` (dataset summary), ``evaluate`` (Table-I-style metrics per method), ``predict``
(weighted samples to a file), ``fit`` (parameters to JSON), ``recovery`` (simulated parameter recovery by fit
route), ``plot`` (figures), ``bench`` (speed; last line JSON). Every subcommand is a thin wrapper over the
``inference`` package, imported lazily so that ``--help`` and argument errors come at once. Errors in the
input are one line on stderr and exit 2; Ctrl-C is one line and exit 130.
"""
from __future__ import annotations

import argparse
import importlib
import sys

from inference.cli.args import (add_data_args, comma_list, int_list, json_object, positive_float, positive_int,
                                seed)

from inference.fit import DEFAULT_CLASSES, DEFAULT_FIT_METHOD, FIT_METHODS
BENCHES = ["data", "model", "fit", "predict", "predict-e2e", "svi", "adapt"]


def run(target: str):
    """A subcommand's ``cmd_*`` function by "module:function", imported only when it runs."""
    def call(args):
        module, func = target.split(":")
        return getattr(importlib.import_module(module), func)(args)
    return call


def scheduler(text: str) -> str:
    """``--scheduler``: ``local:N`` (N >= 1) or a scheduler address such as ``tcp://host:8786``."""
    if text.startswith("local:"):
        positive_int(text.removeprefix("local:"))
    elif "://" not in text:
        raise argparse.ArgumentTypeError(f"{text!r}: expected local:N or a scheduler address (tcp://host:8786)")
    return text


def add_scheduler_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scheduler", type=scheduler, default=None, metavar="ADDRESS|local:N",
                   help="run the shards on a Dask cluster: a running scheduler (tcp://host:8786) or local:N, N "
                        "worker processes here (pip install 'osp-pyro[distributed]'); the same numbers as without")


class Parser(argparse.ArgumentParser):
    """argparse with one-line errors (``osp-pyro evaluate: error: argument --samples: ...``), exit 2."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="osp-pyro", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, parser_class=Parser)

    p = sub.add_parser("data", help="summarise a dataset: clips, agents, windows, exclusions")
    add_data_args(p)
    p.add_argument("--json", action="store_true", help="print one JSON object last")
    p.set_defaults(func=run("inference.cli.data:cmd_data"))

    p = sub.add_parser("evaluate", help="metrics at 1..5 s for one or more methods (CSV)")
    add_data_args(p)
    p.add_argument("--method", type=comma_list, default=["cv"],
                   help="comma-separated: cv, cv-recent, cv-gauss, cv-recent-gauss, kalman-cv, osp, osp-av, "
                        "osp-no-vehicles, osp-compat, osp-guide")
    p.add_argument("--params", default=None,
                   help="anderson2020-ind | anderson2020-dut | FILE.json | cv:K (leave-clips-out, K >= 2 folds, "
                        "fitted here) | cv:scene (leave-scene-type-out: each scene type fitted on the others)")
    p.add_argument("--paper-compat", action="store_true",
                   help="reproduce the original code: its sampler heuristics and its metric defect")
    p.add_argument("--subset", type=comma_list, default=["all"],
                   help="comma-separated: all, interacting, non-interacting, intersection, roundabout, single-vehicle (Table II: one moving "
                        "vehicle in the scene)")
    p.add_argument("--samples", type=positive_int, default=100)
    p.add_argument("--seed", type=seed, default=0)
    p.add_argument("--options", type=json_object, default=None, help='method options as JSON, e.g. \'{"m": 10}\'')
    p.add_argument("--chunk-size", type=positive_int, default=2048)
    p.add_argument("--every", type=positive_int, default=1,
                   help="score every N-th pedestrian-window only (default 1: all)")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--compare", type=comma_list, default=None,
                   help="A,B[,C..]: paired gaps A - B (and A - C ..) of E[d], RMSE, energy and NLL per subset and "
                        "horizon, 95 %% bootstrap over clips")
    p.add_argument("--calibration", default=None, metavar="PNG",
                   help="also write every method's HDR coverage at nominal levels 0.05..0.99 (<out>.calibration.csv) "
                        "and its calibration curves to PNG")
    p.add_argument("--headroom", default=None, metavar="METHOD",
                   help="how much of METHOD's forecast error is predictable: learned corrections on held-out "
                        "clips, speed / heading oracles and a wait-for-the-vehicle rule (inference.evaluation.headroom)")
    p.add_argument("--fit-method", default=DEFAULT_FIT_METHOD, choices=FIT_METHODS,
                   help="with --params cv:K: how each fold is fitted (default %(default)s: Pyro SVI MAP; "
                        "block-descent: the paper's; svi-normal: mean field)")
    p.add_argument("--use-all", action="store_true",
                   help="with an SVI --fit-method: also fit on pedestrians with several candidate vehicles")
    p.add_argument("--fit-options", type=json_object, default=None,
                   help='with --params cv:K: fit options as JSON, e.g. \'{"epochs": 30}\'')
    p.add_argument("--out", default="outputs/results.csv")
    add_scheduler_arg(p)
    p.set_defaults(func=run("inference.cli.evaluate:cmd_evaluate"))

    p = sub.add_parser("predict", help="weighted future samples for every pedestrian-window")
    add_data_args(p, default="the embedded simulated scene, osp_pyro.simulate.embedded_scene()")
    p.add_argument("--params", default=None, help="preset or JSON (default: the embedded scene's own parameters "
                                                  "without --data, the anderson2020-ind preset with it)")
    p.add_argument("--method", default="osp")
    p.add_argument("--samples", type=positive_int, default=100)
    p.add_argument("--seed", type=seed, default=0)
    p.add_argument("--paper-compat", action="store_true")
    p.add_argument("--options", type=json_object, default=None,
                   help='method options as JSON, e.g. \'{"refine_fraction": 0}\'')
    p.add_argument("--at", default=None, metavar="last|FRAME",
                   help="predict live from the 30 frames ending at this 10 Hz frame (last: each clip's last frame)")
    p.add_argument("--vehicle-future", default=None, metavar="FILE",
                   help="with --at: the vehicles' positions over the next 50 frames (table format; the AV scenario)")
    p.add_argument("--workers", type=positive_int, default=None,
                   help="forked processes predicting whole batches (osp methods; default: one per core)")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--out", default=None,
                   help="X.zarr (an xarray Dataset), X.parquet or X.csv (a long table); default outputs/predictions.zarr")
    add_scheduler_arg(p)
    p.set_defaults(func=run("inference.cli.predict:cmd_predict"))

    p = sub.add_parser("fit", help="fit u, beta, sigma_v and write them as JSON")
    add_data_args(p)
    p.add_argument("--method", default=DEFAULT_FIT_METHOD, choices=FIT_METHODS,
                   help="fit route (default %(default)s; block-descent: the paper's)")
    p.add_argument("--clips", type=comma_list, default=None, help="comma-separated clip names to fit on (default: all)")
    p.add_argument("--seed", type=seed, default=0)
    p.add_argument("--restarts", type=positive_int, default=None, help="block descent: restarts (default 5)")
    p.add_argument("--scale-classes", type=positive_int, default=DEFAULT_CLASSES,
                   help="J per-window scale classes of the velocity random walk, fitted after the route "
                        "(default %(default)s; 1: the paper's single random walk)")
    p.add_argument("--use-all", action="store_true",
                   help="svi-map / svi-normal: also fit on pedestrians with several candidate vehicles at a step")
    p.add_argument("--out", default="outputs/params.json")
    p.set_defaults(func=run("inference.cli.fit:cmd_fit"))

    p = sub.add_parser("adapt", help="adapt fitted parameters to a new place from its tracks (population fixed)")
    add_data_args(p)
    p.add_argument("--params", required=True, help="a parameter file with a population (osp-pyro fit)")
    p.add_argument("--site", default=None, help="the new place's name (default: the data's site)")
    p.add_argument("--seed", type=seed, default=0)
    p.add_argument("--out", required=True)
    p.set_defaults(func=run("inference.cli.adapt:cmd_adapt"))

    p = sub.add_parser("recovery", help="simulated parameter recovery: block descent vs SVI, errors vs data size")
    p.add_argument("--sizes", type=int_list, default=[40, 160, 640],
                   help="comma-separated numbers of simulated pedestrians")
    p.add_argument("--seeds", type=int_list, default=[0], help="comma-separated scene seeds (one scene per size and seed)")
    p.add_argument("--routes", type=comma_list, default=FIT_METHODS)
    p.add_argument("--sigma-x", type=positive_float, default=0.01,
                   help="position noise of the simulation (known to the fits)")
    p.add_argument("--use-all", action="store_true", help="SVI routes also fit pedestrians with several candidates")
    p.add_argument("--fit-options", type=json_object, default=None,
                   help='per route, e.g. \'{"svi-map": {"epochs": 30}}\'')
    p.add_argument("--json", action="store_true", help="print one JSON object last")
    p.set_defaults(func=run("inference.cli.recovery:cmd_recovery"))

    p = sub.add_parser("plot", help="figures to PNG files")
    p.add_argument("what", nargs="?", default="all")
    add_data_args(p, default="the embedded simulated scene, osp_pyro.simulate.embedded_scene()")
    p.add_argument("--params", default=None)
    p.add_argument("--out", default="outputs/figures")
    p.set_defaults(func=run("inference.cli.plot:cmd_plot"))

    p = sub.add_parser("bench", help="speed benchmarks; the last line printed is one JSON object")
    p.add_argument("what", choices=BENCHES)
    p.add_argument("--json", action="store_true", help="(the JSON line is always printed last)")
    p.add_argument("--threads", type=positive_int, default=None, help="torch threads (default: torch's choice)")
    p.add_argument("--quick", action="store_true", help="a small subset, for smoke tests")
    p.add_argument("--workers", type=positive_int, default=None,
                   help="bench predict: worker processes (default: one per core)")
    add_scheduler_arg(p)
    p.set_defaults(func=run("inference.cli.bench:cmd_bench"))
    return parser


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        from osp_pyro.data import DataError           # inside the try: Ctrl-C while torch loads is handled too
        from inference.util.resources import reuse_freed_memory
        reuse_freed_memory()
        try:
            args.func(args)
        except (DataError, ValueError, FileNotFoundError, IsADirectoryError, NotADirectoryError,
                PermissionError) as e:
            print(f"osp-pyro {args.command}: error: {e}", file=sys.stderr)
            return 2
    except KeyboardInterrupt:
        print(f"osp-pyro {args.command}: interrupted (no output written)", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
