"""The ``osp-pyro`` command line.

Subcommands: ``data`` (dataset summary), ``evaluate`` (Table-I-style metrics per method), ``predict``
(weighted samples to a file), ``fit`` (parameters to JSON), ``recovery`` (simulated parameter recovery by fit
route), ``plot`` (figures), ``bench`` (speed; last line JSON), ``validate`` (SBC and evidence of a route; last line
JSON). Every subcommand is a thin wrapper over the
``inference`` package, imported lazily so that ``--help`` and argument errors come at once. Each receives
its typed configuration (``inference.cli.config``: one dataclass per command, every default there). Errors in
the input, a full disk or another failed write are one line on stderr and exit 2; Ctrl-C is one line and exit
130, SIGTERM the same and exit 143 (an earlier output kept, no temporary path left).
"""
from __future__ import annotations

import argparse
import atexit
import errno
import gc
import importlib
import logging
import os
import signal
import sys
from contextlib import contextmanager

from inference.cli.args import (
    add_data_args,
    comma_list,
    int_list,
    json_object,
    positive_float,
    positive_int,
    samples,
    seed,
)
from inference.cli.config import COMMANDS, defaults, parse
from inference.fit import AHEAD_RULE_CHOICES, FIT_METHODS, FREE_STEPS, TRANSIENT_AXES, TRANSIENTS, YIELD_FORMS

BENCHES = ["data", "model", "fit", "predict", "predict-e2e", "svi", "inference", "adapt", "stream"]


def run(target: str):
    """A subcommand's ``cmd_*`` function by "module:function", imported only when it runs, called with the
    command's typed configuration (``inference.cli.config``)."""
    def call(namespace):
        module, func = target.split(":")
        return getattr(importlib.import_module(module), func)(parse(COMMANDS[namespace.command], namespace))
    call.module = target.split(":")[0]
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


def version() -> str:
    from importlib.metadata import PackageNotFoundError
    from importlib.metadata import version as installed
    try:
        return installed("osp-pyro")
    except PackageNotFoundError:
        return "unknown (not installed: pip install -e .)"


class VersionAction(argparse.Action):
    """``--version``: the installed version, looked up only when asked (importlib.metadata costs every command
    tens of milliseconds of start-up otherwise)."""

    def __init__(self, option_strings, dest=argparse.SUPPRESS, default=argparse.SUPPRESS, help=None):
        super().__init__(option_strings, dest, nargs=0, default=default,
                         help=help or "show the program's version number and exit")

    def __call__(self, parser, namespace, values, option_string=None):
        print(f"osp-pyro {version()}")               # on stdout, as argparse's version action
        parser.exit()


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="osp-pyro", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action=VersionAction)
    sub = parser.add_subparsers(dest="command", required=True, parser_class=Parser)
    for add in (add_data, add_evaluate, add_predict, add_fit, add_recovery, add_plot, add_bench,
                add_validate, add_adapt):
        p = add(sub)
        p.set_defaults(**defaults(COMMANDS[p.prog.split()[-1]]))       # the one place of every default
    return parser


def add_data(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("data", help="summarise a dataset: clips, agents, windows (or live windows), exclusions")
    add_data_args(p)
    p.add_argument("--json", action="store_true", help="print one JSON object last")
    p.set_defaults(func=run("inference.cli.data:cmd_data"))
    return p


def add_prediction_args(p: argparse.ArgumentParser) -> None:
    """The sampler's flags, shared by evaluate and predict."""
    p.add_argument("--samples", type=samples, metavar="K",
                   help="samples per pedestrian-window, K (1..16384; default %(default)s)")
    p.add_argument("--seed", type=seed, help="seed of the keyed noise, 0 <= seed < 2**63 (default %(default)s): the "
                                             "same seed gives the same samples whatever the batching")
    p.add_argument("--paper-compat", action="store_true",
                   help="reproduce the original code: its sampler heuristics (and, in evaluate, its metric defect)")
    p.add_argument("--options", type=json_object, help='method options as JSON, e.g. \'{"refine_fraction": 0}\'')
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_scheduler_arg(p)


def add_evaluate(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("evaluate", help="metrics at 1..5 s for one or more methods (CSV or Parquet)")
    add_data_args(p)
    p.add_argument("--method", type=comma_list,
                   help="comma-separated: cv, cv-recent, cv-gauss, cv-recent-gauss, kalman-cv, osp, osp-av, "
                        "osp-no-vehicles, osp-compat, osp-guide")
    p.add_argument("--params",
                   help="anderson2020-ind | anderson2020-dut | FILE.json | cv:K (leave-clips-out, K >= 2 folds, "
                        "fitted here) | cv:scene (leave-scene-type-out: each scene type fitted on the others) | "
                        "cv:scene-adapt (cv:scene, adapted on one fold of the scored type) | adapt:FILE.json (FILE's "
                        "population adapted on one fold of the data's clips, scored on another)")
    p.add_argument("--subset", type=comma_list,
                   help="comma-separated: all, interacting, non-interacting, intersection, roundabout, single-vehicle (Table II: one moving "
                        "vehicle in the scene)")
    add_prediction_args(p)
    p.add_argument("--chunk-size", type=positive_int)
    p.add_argument("--every", type=positive_int, help="score every N-th pedestrian-window only (default 1: all)")
    p.add_argument("--compare", type=comma_list,
                   help="A,B[,C..]: paired gaps A - B (and A - C ..) of E[d], RMSE, energy and NLL per subset and "
                        "horizon, 95 %% bootstrap over clips (n/a with fewer than 5 clips)")
    p.add_argument("--calibration", metavar="PNG",
                   help="also write every method's HDR coverage at nominal levels 0.05..0.99 (<out>.calibration.csv) "
                        "and its calibration curves to PNG")
    p.add_argument("--by-clip", action="store_true",
                   help="also write every method's energy, cov50 and cov90 on each clip's windows alone "
                        "(<out>.clips.csv)")
    p.add_argument("--headroom", metavar="METHOD",
                   help="how much of METHOD's forecast error is predictable: learned corrections on held-out "
                        "clips, speed / heading oracles and a wait-for-the-vehicle rule (inference.evaluation.headroom)")
    p.add_argument("--fit-method", choices=FIT_METHODS,
                   help="with --params cv:K: how each fold is fitted (default %(default)s: Pyro SVI MAP; "
                        "block-descent: the paper's; svi-normal: mean field)")
    p.add_argument("--use-all", action="store_true",
                   help="with an SVI --fit-method: also fit on pedestrians with several candidate vehicles")
    p.add_argument("--fit-options", type=json_object,
                   help='with --params cv:K: fit options as JSON, e.g. \'{"epochs": 30}\'')
    p.add_argument("--out", help="X.csv or X.parquet (default %(default)s); --compare, --headroom, "
                                 "--calibration and --by-clip write beside it (X.compare.csv ...)")
    p.set_defaults(func=run("inference.cli.evaluate:cmd_evaluate"))
    return p


def add_predict(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("predict", help="weighted future samples for every pedestrian-window")
    add_data_args(p, default="the embedded simulated scene, osp_pyro.simulate.embedded_scene()")
    p.add_argument("--params", help="preset or JSON (default: the embedded scene's own parameters without --data, "
                                    "the anderson2020-ind preset with it)")
    p.add_argument("--method", help="one of cv, cv-recent, cv-gauss, cv-recent-gauss, kalman-cv, osp, osp-av (the "
                                    "vehicles' given future: --vehicle-future), osp-no-vehicles, osp-compat, "
                                    "osp-guide (default %(default)s)")
    add_prediction_args(p)
    p.add_argument("--at", metavar="last|FRAME",
                   help="predict live from the 30 frames ending at this 10 Hz frame (last: each clip's last frame)")
    p.add_argument("--vehicle-future", metavar="FILE",
                   help="with --at: the vehicles' positions over the next 50 frames (table format; the AV "
                        "scenario: method osp becomes osp-av, and says so)")
    p.add_argument("--workers", type=positive_int,
                   help="forked processes predicting whole batches (osp methods; default: one per core)")
    p.add_argument("--stream", action="store_true",
                   help="replay --data frame by frame through live filters (osp-smc, inference.stream): every "
                        "frame's forecast, a group {clip}/{frame:06d} of one .zarr store")
    p.add_argument("--out", help="X.zarr (an xarray Dataset), X.parquet or X.csv (a long table); default %(default)s")
    p.set_defaults(func=run("inference.cli.predict:cmd_predict"))
    return p


def add_fit(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("fit", help="fit u, beta, sigma_v and write them as JSON")
    add_data_args(p)
    p.add_argument("--method", choices=FIT_METHODS, help="fit route (default %(default)s; block-descent: the paper's)")
    p.add_argument("--clips", type=comma_list, help="comma-separated clip names to fit on (default: all)")
    p.add_argument("--seed", type=seed)
    p.add_argument("--restarts", type=positive_int, help="block descent: restarts (default %(default)s)")
    p.add_argument("--scale-classes", type=positive_int,
                   help="J per-window scale classes of the velocity random walk, fitted after the route "
                        "(default %(default)s; 1: the paper's single random walk)")
    p.add_argument("--use-all", action="store_true",
                   help="svi-map / svi-normal: also fit on pedestrians with several candidate vehicles at a step")
    p.add_argument("--places", action=argparse.BooleanOptionalAction,
                   help="also fit the place level's population over the sites and clips, what osp-pyro adapt, "
                        "--params adapt:FILE and a new place need (default on; --no-places: the route's table only)")
    p.add_argument("--transient", choices=list(TRANSIENTS),
                   help="a decaying transient of the desired velocity, fitted with the scale classes: one shared by "
                        "every class or one per class (default %(default)s: the paper's random walk alone)")
    p.add_argument("--free-steps", choices=FREE_STEPS,
                   help="the predicted steps' velocity: the random walk or damped toward the last observed one, "
                        "its damping fitted with the scale classes (default %(default)s)")
    p.add_argument("--preferred-speed", action="store_true",
                   help="the predicted steps' velocity drifts toward a fitted preferred walking speed along the "
                        "observed heading (pedestrians slowed by a vehicle resume walking)")
    p.add_argument("--yield-form", choices=YIELD_FORMS,
                   help="scale: the paper's yield, the step scaled by f_u; none: no yield (f_u = 1 after the fit), the "
                        "vehicles enter through the scale classes' prior only (default %(default)s)")
    p.add_argument("--inline-prior", action="store_true",
                   help="a third prior table of the scale classes for a vehicle ahead moving along the walking line "
                        "(the place level does not take it: no population is written)")
    p.add_argument("--transient-axes", choices=TRANSIENT_AXES,
                   help="isotropic: the transient's one sd on both axes; heading: its sd x b along the observed "
                        "heading and / b across it, b fitted per class (needs --transient; the place level does not "
                        "take it: no population is written) (default %(default)s)")
    p.add_argument("--transient-free-decay", action="store_true",
                   help="each class's transient decays at a fitted rate of its own once the forecast starts, not at "
                        "its observed one (needs --transient class)")
    p.add_argument("--adapt-clip-spread", action="store_true",
                   help="osp-pyro adapt and --params adapt:FILE then predict a new clip at the place over the spread "
                        "of the place's clips around its refitted table (learned there; needs the place level)")
    p.add_argument("--ahead-rule", choices=AHEAD_RULE_CHOICES,
                   help="what the scale classes' second prior table calls a vehicle ahead: auto, the rule of the lower "
                        "training loss of toward and near; auto-scene, of toward, near and scene (a moving vehicle "
                        "anywhere in the scene), and then adapt chooses its place's rule the same way "
                        "(default %(default)s)")
    p.add_argument("--adapt-ahead-rule", choices=AHEAD_RULE_CHOICES,
                   help="osp-pyro adapt and --params adapt:FILE refit the place's class table with this vehicle "
                        "context (auto-scene: the lowest training loss on the place's tracks of toward, near and scene, "
                        "a moving vehicle anywhere in the scene; default: the file's own rule)")
    p.add_argument("--out", help="JSON file (default %(default)s)")
    p.set_defaults(func=run("inference.cli.fit:cmd_fit"))
    return p



def add_adapt(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("adapt", help="adapt fitted parameters to a new place from its tracks (population fixed)")
    add_data_args(p)
    p.add_argument("--params", required=True, help="a parameter file with a population (osp-pyro fit)")
    p.add_argument("--site", help="the new place's name (default: the data's site)")
    p.add_argument("--seed", type=seed, help="seed (default %(default)s)")
    p.add_argument("--out", required=True, help="the adapted parameter file (JSON)")
    p.set_defaults(func=run("inference.cli.adapt:cmd_adapt"))
    return p


def add_recovery(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("recovery", help="simulated parameter recovery: block descent vs SVI, errors vs data size")
    p.add_argument("--sizes", type=int_list, help="comma-separated numbers of simulated pedestrians")
    p.add_argument("--seeds", type=int_list, help="comma-separated scene seeds (one scene per size and seed)")
    p.add_argument("--routes", type=comma_list)
    p.add_argument("--sigma-x", type=positive_float, help="position noise of the simulation (known to the fits)")
    p.add_argument("--use-all", action="store_true", help="SVI routes also fit pedestrians with several candidates")
    p.add_argument("--fit-options", type=json_object, help='per route, e.g. \'{"svi-map": {"epochs": 30}}\'')
    p.add_argument("--json", action="store_true", help="print one JSON object last")
    p.set_defaults(func=run("inference.cli.recovery:cmd_recovery"))
    return p


def add_plot(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("plot", help="figures to PNG files")
    p.add_argument("what", nargs="?", help="a figure name, comma-separated names or all (default %(default)s)")
    add_data_args(p, default="the embedded simulated scene, osp_pyro.simulate.embedded_scene()")
    p.add_argument("--params")
    p.add_argument("--out", help="a folder (default %(default)s), or X.png for one figure")
    p.set_defaults(func=run("inference.cli.plot:cmd_plot"))
    return p


def add_bench(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("bench", help="speed benchmarks; the last line printed is one JSON object")
    p.add_argument("what", choices=BENCHES)
    p.add_argument("--json", action="store_true", help="(the JSON line is always printed last)")
    p.add_argument("--threads", type=positive_int, help="torch threads (default: torch's choice)")
    p.add_argument("--quick", action="store_true", help="a small subset, for smoke tests")
    p.add_argument("--workers", type=positive_int, help="bench predict: worker processes (default: one per core)")
    p.add_argument("--params", help="bench predict / predict-e2e: the parameters timed (default "
                   "osp-pyro-dut, the default fit; anderson2020-ind: the paper's one walk; or FILE.json)")
    p.add_argument("--kernel", choices=("fused", "torch"), default="fused", help="bench predict: the sampler's fused "
                   "C++ kernels (default, where built) or the torch code they replace (inference.util.kernels)")
    p.add_argument("--original", metavar="CHECKOUT", help="bench predict: also time the original code (a copy of "
                   "github.com/umautobots/osp) in the same sitting, one thread, by benchmarks/original.py")
    p.add_argument("--original-every", type=positive_int, default=10, metavar="N",
                   help="--original: every N-th DUT scene window (default %(default)s)")
    add_scheduler_arg(p)
    p.set_defaults(func=run("inference.cli.bench:cmd_bench"))
    return p


def add_validate(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("validate", help="validate a prediction route: simulation-based calibration (SBC), evidence")
    p.add_argument("what", choices=["sbc", "evidence", "csis-train"],
                   help="csis-train: train osp-csis's network for --params and save it beside them")
    p.add_argument("--method", help="the route (default %(default)s)")
    p.add_argument("--windows", type=positive_int,
                   help="sbc: windows from the model's prior predictive (default 500); evidence: windows with a "
                        "vehicle per set, simulated and DUT (default 8)")
    p.add_argument("--params", help="preset or JSON (default %(default)s)")
    p.add_argument("--samples", type=samples, metavar="K", help="the route's draws per window (default %(default)s)")
    p.add_argument("--seed", type=seed, help="seed (default %(default)s)")
    p.add_argument("--control", choices=["wide"],
                   help="wide: every draw moved 1.5x away from the weighted mean (a wrong route SBC must fail)")
    p.add_argument("--scenes", choices=["vehicles", "none"],
                   help="none: no vehicle (the model is linear-Gaussian and osp's proposal exact)")
    p.add_argument("--figure", metavar="PNG", help="write the rank histograms here")
    p.add_argument("--workers", type=positive_int, help="sbc --method osp-nuts: forked processes for the windows "
                   "(default: one per core; the same draws whatever their number)")
    p.add_argument("--seeds", type=positive_int, help="evidence: seeds of the route (default %(default)s)")
    p.add_argument("--reference", type=positive_int, help="evidence: draws of the reference estimate (default %(default)s)")
    p.add_argument("--steps", type=positive_int, help="csis-train: Adam steps (default %(default)s)")
    p.add_argument("--json", action="store_true", help="print one JSON object last")
    p.set_defaults(func=run("inference.cli.validate:cmd_validate"))
    return p


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised where the program is, so that it unwinds as Ctrl-C does (temporary outputs removed)."""


def on_sigterm(signum, frame):
    raise Terminated()


def write_failure(e: OSError, out) -> str:
    """A failed write in one line: the path, and for a full disk the free space there."""
    import shutil
    from pathlib import Path
    path = out or e.filename or "the output"          # --out, not the temporary path beside it (removed)
    text = f"{e.strerror or e}".strip()
    if e.errno in (errno.ENOSPC, errno.EDQUOT) or "No space left" in str(e):
        near = next((p for p in [Path(path), *Path(path).parents] if p.exists()), Path("."))
        free = shutil.disk_usage(near).free
        text = f"no space left on the device writing {path} ({free / 2 ** 20:.1f} MiB free there); free some " \
               "space or write elsewhere (--out)"
        return text
    return f"{path}: {text}"


@contextmanager
def command_session():
    """While a command runs: SIGTERM unwinds like Ctrl-C, and the library's notes (``logging`` under
    ``inference``: collapsed weights, ESS ...) are lines on stderr; both restored after (``main`` may be called
    in-process, by tests)."""
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("%(message)s"))
    logger = logging.getLogger("inference")
    saved = logger.handlers[:], logger.level, logger.propagate
    logger.handlers[:], logger.propagate = [handler], False
    logger.setLevel(logging.INFO)
    old = signal.signal(signal.SIGTERM, on_sigterm)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)
        logger.handlers[:], logger.propagate = saved[0], saved[2]
        logger.setLevel(saved[1])


def main(argv=None) -> int:
    """Run the command of ``argv``; its exit code. ``argv`` None: this process's own command line (the ``osp-pyro``
    script), and the process ends with the command (``one_command_process``, ``end_process``)."""
    args = build_parser().parse_args(argv)
    with command_session():
        code = run_command(args, one_command=argv is None)
    if argv is None:
        end_process(code)
    return code


def end_process(code: int) -> None:
    """End this process now with exit status ``code``: its exit handlers run (``atexit``: logging, the forked
    workers, temporary files) and its streams are flushed, but the interpreter does not tear down every module
    (torch's alone take a few tenths of a second). Every output is complete by now: written, closed and renamed
    into place before the command returned."""
    atexit._run_exitfuncs()                  # what os._exit would skip (the interpreter runs these at exit too)
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):        # a closed pipe (osp-pyro ... | head): status 120, as Python's own exit
            code = code or 120
    os._exit(code)


def one_command_process(module: str) -> None:
    """Import the model (``osp_pyro``: torch, pyro, pandas) and the command's ``module`` with Python's cyclic
    garbage collector off, then freeze what they made, and freeze everything at exit: for a process that runs
    one command and ends.

    Importing torch makes about a million objects, and every full collection walks them all: during the imports
    that is a few tenths of a second, after them every full collection again (in forked workers, copying the
    pages it touches), and at exit the interpreter's final collections cost more than half a second of CPU.
    Frozen objects are never collected: only garbage made before the freeze could leak, and the process ends
    soon."""
    gc.disable()
    try:
        importlib.import_module("osp_pyro")
        importlib.import_module(module)
    finally:
        gc.freeze()
        gc.enable()
        atexit.register(gc.freeze)


def run_command(args, one_command: bool = False) -> int:
    """``args.func(args)``, every expected failure one line on stderr: exit 2 (bad input, a failed write),
    130 (Ctrl-C), 143 (SIGTERM). ``one_command``: this process ends with the command (``one_command_process``)."""
    try:
        from inference.util.resources import reuse_freed_memory
        if one_command:
            one_command_process(args.func.module)   # inside the try, as the next line: Ctrl-C while torch loads
        from osp_pyro.data import DataError  # inside the try: Ctrl-C while torch loads is handled too
        reuse_freed_memory()
        try:
            args.func(args)
        except (DataError, ValueError, FileNotFoundError, IsADirectoryError, NotADirectoryError,
                PermissionError) as e:
            print(f"osp-pyro {args.command}: error: {e}", file=sys.stderr)
            return 2
        except OSError as e:                          # a full disk, a vanished folder ...: one line
            print(f"osp-pyro {args.command}: error: {write_failure(e, vars(args).get('out'))}", file=sys.stderr)
            return 2
    except Terminated:
        print(f"osp-pyro {args.command}: terminated (SIGTERM; no output written, an earlier one kept)", file=sys.stderr)
        return 143
    except KeyboardInterrupt:
        print(f"osp-pyro {args.command}: interrupted (no output written)", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
