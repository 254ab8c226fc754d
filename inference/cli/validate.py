"""``osp-pyro validate sbc``: simulation-based calibration of a prediction route (``inference.lab.sbc``);
``osp-pyro validate evidence``: osp's log-evidence against a large reference (``inference.lab.evidence``).

Prints one line per statistic (its p-value and the rank histogram's counts), and with ``--json`` one JSON object
last: ``{"p_values": {statistic: p}, "min_p": .., "windows": .., ...}``. ``--figure F.png``: the rank histograms.
"""
from __future__ import annotations

import json
import os
from pathlib import Path

from inference.cli.args import check_writable


def cmd_validate(args) -> None:
    {"evidence": validate_evidence, "csis-train": validate_csis_train}.get(args.what, validate_sbc)(args)


def validate_csis_train(args) -> None:
    """``validate csis-train``: train ``osp-csis``'s network for ``--params`` (``inference.lab.csis``) on every
    5th DUT window with a vehicle (``--windows N``: every N-th) and save it beside the parameters."""
    from inference.lab.csis import train_and_save
    info = train_and_save(args.params, every=args.windows or 5, steps=args.steps, seed=args.seed)
    print(f"osp-csis network for {args.params}: {info['weights']} weights, {info['windows']} simulated windows with "
          f"a candidate step, CSIS loss {info['loss_before']:.2f} -> {info['loss_after']:.2f} nats per window, "
          f"{info['seconds']} s; saved to {info['path']}")
    if args.json:
        print(json.dumps(info))


def validate_evidence(args) -> None:
    """``validate evidence``: osp's log p(observed window) against the reference (``inference.lab.evidence``) on
    the first ``--windows`` prior-predictive windows with a vehicle and as many of every 64th DUT window with one,
    over ``--seeds`` seeds of the route; one line per set and the JSON ``{"rows": [...]}`` with ``--json``."""
    import torch

    from inference.lab.evidence import evidence_bias
    from inference.lab.prior import prior_windows
    from inference.types import PredictConfig
    from osp_pyro.data import dut_10hz_path, load, make_windows
    from osp_pyro.params import get_params
    params = get_params(args.params)
    n = args.windows or 8
    sim, _ = prior_windows(params, 4 * n, seed=args.seed)
    dut = make_windows(load(dut_10hz_path(), "tt"))
    dut = dut.select(torch.arange(0, len(dut), 64))
    rows = []
    for name, w in (("simulated", sim), ("dut", dut)):
        w = w.select(w.with_vehicle.nonzero().squeeze(-1)[:n])
        r = evidence_bias(w, params, range(args.seeds), args.reference, PredictConfig(n_samples=args.samples))
        rows.append({"windows_from": name, **{k: r[k] for k in ("windows", "seeds", "logz_bias", "logz_sd")},
                     "bias": [float(x) for x in r["bias"]], "sd": [float(x) for x in r["sd"]],
                     "reference_ess": [float(x) for x in r["reference_ess"]]})
        print(f"{name}: {r['windows']} windows with a vehicle, {r['seeds']} seeds, reference {args.reference} draws: "
              f"log Z bias {r['logz_bias']:+.4f}, sd {r['logz_sd']:.4f}; per window bias "
              + " ".join(f"{x:+.3f}" for x in rows[-1]["bias"]))
    if args.json:
        print(json.dumps({"rows": rows, "params": args.params, "samples": args.samples}))


def validate_sbc(args) -> None:
    from inference.lab.sbc import rank_figure, run_sbc
    from inference.types import PredictConfig
    from inference.util.atomic import atomic_path
    from osp_pyro.params import get_params

    figure = check_writable(Path(args.figure), "--figure") if args.figure else None
    if figure is not None and figure.suffix.lower() != ".png":
        raise ValueError(f"--figure {args.figure}: expected a .png file name")
    if args.workers is not None and args.method != "osp-nuts":
        raise ValueError(f"validate sbc --workers: only osp-nuts runs its windows in worker processes, not "
                         f"{args.method}")
    params = get_params(args.params)
    config = PredictConfig(n_samples=args.samples, seed=args.seed)
    args.windows = args.windows or 500
    workers = args.workers or os.cpu_count() or 1
    result = run_sbc(params, args.windows, seed=args.seed, method=args.method, control=args.control,
                     config=config, scenes=args.scenes, workers=workers)
    info = result.info
    print(f"SBC {args.method}{' (control ' + args.control + ')' if args.control else ''}: {args.windows} windows "
          f"from the model's prior predictive (scenes: {args.scenes}), params {args.params}, K = {args.samples}, "
          f"ranks among {result.draws} resampled draws, {result.n_bins} bins; mean ESS {info['ess_mean']:.1f}, "
          f"{info['refined']} windows on a gain-h proposal, {info['seconds']:.1f} s")
    for name, p in result.p_values.items():
        print(f"  {name:7s} chi-square p = {p:.3g}")
    for name in info["constant"]:
        print(f"  {name:7s} no test: every true value and draw is the same")
    for label, part in info["by_ess"].items():
        ps = ", ".join(f"{k} {p:.2g}" for k, p in part["p_values"].items())
        print(f"  windows with {label} ({part['windows']}): {ps}")
    if figure is not None:
        with atomic_path(figure) as tmp:
            rank_figure(result, tmp)
        print(f"rank histograms: {figure}")
    if args.json:
        print(json.dumps({**info, "params": args.params, "n_bins": result.n_bins, "rank_draws": result.draws,
                          "min_p": min(result.p_values.values()), "p_values": result.p_values}))


def bench_inference(args) -> dict:
    """``osp-pyro bench inference``: the routes' comparison table (``inference.lab.table``) on every 64th DUT window
    and 500 prior-predictive windows (``--quick``: every 640th, 50, evidence on 2 windows x 3 seeds against a
    20,000-draw reference), osp-nuts on the first window of each set (``table.NUTS_FULL``; ``--quick`` 2 short
    chains), anderson2020-ind parameters. ``{"rows": [...]}``."""
    from inference.lab.table import inference_table
    sets, params, settings = inference_bench_setup(args.quick)
    rows = inference_table(sets, params, **settings)
    return {"rows": rows, "params": "anderson2020-ind", "quick": args.quick}


def inference_bench_setup(quick: bool) -> tuple[dict, object, dict]:
    """(window sets, parameters, ``inference_table`` settings) of ``bench inference`` (``benchmarks/
    inference_table.py`` runs the same table, saving each row as it is done)."""
    import torch

    from inference.lab.prior import prior_windows
    from inference.lab.table import NUTS_FULL, NUTS_QUICK
    from osp_pyro.data import dut_10hz_path, load, make_windows
    from osp_pyro.params import get_params
    params = get_params("anderson2020-ind")
    dut = make_windows(load(dut_10hz_path(), "tt"))
    dut = dut.select(torch.arange(0, len(dut), 640 if quick else 64))
    sim, _ = prior_windows(params, 50 if quick else 500, seed=0)
    settings = {"n_evidence": 2 if quick else 8, "evidence_seeds": 3 if quick else 10,
                "n_reference": 20_000 if quick else 100_000, "nuts": NUTS_QUICK if quick else NUTS_FULL}
    return {"dut": dut, "simulated": sim}, params, settings
