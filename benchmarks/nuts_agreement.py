"""osp against the NUTS reference (issue 28 Must-show): on every 64th DUT window with a vehicle (the first 20),
anderson2020-ind, osp's posterior mean and sd of v_29 against NUTS's (4 chains) in combined MC standard errors
(``inference.lab.agreement``). Writes docs/results/nuts_agreement.json after every window.

    PYTHONPATH=$PWD .venv/bin/python benchmarks/nuts_agreement.py [--windows 20] [--samples 500] [--warmup 500]
        [--workers 1] [--first N [--last M] --part PART.json]
    PYTHONPATH=$PWD .venv/bin/python benchmarks/nuts_agreement.py --merge PART.json ...
    PYTHONPATH=$PWD .venv/bin/python benchmarks/nuts_agreement.py --rerun-unconverged 4 [--workers 4]

``--rerun-unconverged F`` runs the results' windows whose chains miss NUTS's own convergence rule
(``inference.lab.agreement.converged``: R-hat < 1.01 and bulk ESS >= 400; never osp's figures) again with F times
the draws, same seeds and warm-up, and replaces their rows; ``--merge`` does the same with a part run apart at
F times the draws (``--samples``), only over windows that miss the rule.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402

NAME = "nuts_agreement"


def dut_windows(n: int):
    """The first ``n`` of every 64th DUT window with a vehicle."""
    from osp_pyro.data import dut_10hz_path, load, make_windows
    dut = make_windows(load(dut_10hz_path(), "tt"))
    with_vehicle = dut.with_vehicle.nonzero().squeeze(-1)
    return dut.select(with_vehicle[::64][:n])


def main(argv=None) -> None:
    from inference.lab.agreement import nuts_agreement
    from osp_pyro.params import get_params
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--windows", type=int, default=20)
    ap.add_argument("--samples", type=int, default=500)
    ap.add_argument("--warmup", type=int, default=500)
    ap.add_argument("--workers", type=int, default=1, help="forked processes for each window's chains (the same "
                    "draws)")
    ap.add_argument("--first", type=int, default=0, help="start at this window of the set (a part of a run)")
    ap.add_argument("--last", type=int, help="stop before this window of the set (a part of a run)")
    ap.add_argument("--part", help="write this part's JSON here instead of the results page's")
    ap.add_argument("--merge", nargs="+", metavar="PART", help="merge parts' rows into the results JSON, no run")
    ap.add_argument("--rerun-unconverged", type=int, metavar="F", help="rerun the results' unconverged windows "
                    "with F times the draws")
    args = ap.parse_args(argv)
    if args.merge:
        return merge(args.merge)
    if args.rerun_unconverged:
        return rerun(args.rerun_unconverged, args.workers, argv)
    windows = dut_windows(args.windows)
    command = "PYTHONPATH=$PWD .venv/bin/python benchmarks/nuts_agreement.py " + " ".join(
        argv if argv is not None else sys.argv[1:])

    def save(rows):
        rows = [{**r, "clip": str(windows.index["clip"].iloc[r["window"]]),
                 "agent_id": int(windows.index["agent_id"].iloc[r["window"]]),
                 "start_frame": int(windows.index["start_frame"].iloc[r["window"]])} for r in rows]
        data = common.stamp([command], settings(args, len(windows), rows))
        if args.part:
            Path(args.part).write_text(json.dumps(data, indent=1, sort_keys=True) + "\n")
        else:
            common.write(NAME, data)
    torch.set_num_threads(1)
    nuts_agreement(windows, get_params("anderson2020-ind"), num_samples=args.samples, warmup=args.warmup,
                   on_row=save, workers=args.workers, first=args.first,
                   only=range(args.first, args.last) if args.last is not None else None)


def settings(args, planned: int, rows: list[dict]) -> dict:
    """The JSON's numbers: the run's settings and the summary of ``rows``."""
    from inference.nuts.kernel import HOPS, MAX_TREE_DEPTH, TARGET_ACCEPT
    return {"params": "anderson2020-ind", "chains": 4, "samples": args.samples, "warmup": args.warmup,
            "target_accept": TARGET_ACCEPT, "max_tree_depth": MAX_TREE_DEPTH, "hops": HOPS, "windows_planned": planned,
            **summary(rows)}


def summary(rows: list[dict]) -> dict:
    return {"nuts_seconds": round(sum(r["nuts_seconds"] for r in rows), 1), "windows_done": len(rows),
            "agree": sum(r["agree"] for r in rows), "rhat_ok": sum(r["rhat_ok"] for r in rows),
            "max_z_mean": max(max(r["z_mean"]) for r in rows), "max_z_sd": max(max(r["z_sd"]) for r in rows),
            "rows": rows}


def merge(parts: list[str]) -> None:
    """The results JSON with the rows of ``parts`` (runs with ``--first``, same settings) added by window; a window
    in both must have the same row (the same seed), NUTS's time aside. A part run with F times the results' draws
    (``--samples``) is a rerun computed apart: merged after the others, only over windows whose row misses the
    convergence rule, as ``--rerun-unconverged F`` would have replaced them."""
    data = common.read(NAME)
    rows = {r["window"]: r for r in data["rows"]}
    commands = list(data["commands"])
    loaded = [(path, json.loads(Path(path).read_text())) for path in parts]
    reruns = [(path, part) for path, part in loaded if part["samples"] != data["samples"]]
    for path, part in [x for x in loaded if x not in reruns]:
        if any(part[k] != data[k] for k in ("samples", "warmup", "windows_planned", "version")):
            raise ValueError(f"{path}: another run's settings or commit; not merged")
        for r in part["rows"]:
            old = rows.setdefault(r["window"], r)
            strip = lambda x: {k: v for k, v in x.items() if k != "nuts_seconds"}  # noqa: E731
            if strip(old) != strip(r):
                raise ValueError(f"{path}: window {r['window']} differs from the results' row")
        commands += part["commands"]
    grouped: dict[tuple, dict] = {}              # one entry per factor and commit, as one --rerun-unconverged run
    for path, part in reruns:
        commands += part["commands"]
        entry = merge_rerun(path, part, data, rows)
        key = (entry["factor"], entry["version"])
        if key in grouped:
            grouped[key]["windows"] = sorted(grouped[key]["windows"] + entry["windows"])
        else:
            grouped[key] = entry
    data["reruns"] = data.get("reruns", []) + list(grouped.values())
    data.update(summary([rows[b] for b in sorted(rows)]), commands=commands)
    common.write(NAME, data)
    from pages import render_all
    render_all()


def merge_rerun(path: str, part: dict, data: dict, rows: dict) -> dict:
    """Replace ``rows``' unconverged windows by the rerun part's (``merge``); its entry of the JSON's reruns."""
    from inference.lab.agreement import converged
    factor = part["samples"] // data["samples"]
    if (factor < 2 or part["samples"] != factor * data["samples"]
            or any(part[k] != data[k] for k in ("warmup", "windows_planned", "version"))):
        raise ValueError(f"{path}: not a rerun of these results (F x their draws, same warm-up and commit)")
    for r in part["rows"]:
        old = rows.get(r["window"])
        if old is None or converged(old):
            raise ValueError(f"{path}: window {r['window']} has no unconverged row to rerun")
        rows[r["window"]] = {**old, **r, "samples": part["samples"], "rerun": True}
    return {"factor": factor, "windows": [r["window"] for r in part["rows"]], "samples": part["samples"],
            "version": part["version"]}


def rerun(factor: int, workers: int, argv) -> None:
    """The results' windows that miss the convergence rule, run again at ``factor`` x the draws (module docstring)."""
    from inference.lab.agreement import converged, nuts_agreement
    from osp_pyro.params import get_params
    data = common.read(NAME)
    todo = [r["window"] for r in data["rows"] if not converged(r)]
    if not todo:
        return
    windows = dut_windows(data["windows_planned"])
    samples = data["samples"] * factor
    torch.set_num_threads(1)
    new = nuts_agreement(windows, get_params("anderson2020-ind"), num_samples=samples, warmup=data["warmup"],
                         workers=workers, only=todo)
    by_window = {r["window"]: r for r in data["rows"]}
    for r in new:
        by_window[r["window"]] = {**by_window[r["window"]], **r, "samples": samples, "rerun": True}
    command = "PYTHONPATH=$PWD .venv/bin/python benchmarks/nuts_agreement.py " + " ".join(
        argv if argv is not None else sys.argv[1:])
    data.update(summary([by_window[b] for b in sorted(by_window)]), commands=data["commands"] + [command],
                reruns=data.get("reruns", []) + [{"factor": factor, "windows": todo, "samples": samples,
                                                   "version": common.git_version()}])
    common.write(NAME, data)
    from pages import render_all
    render_all()


def render(data: dict) -> str:
    """The agreement table: each window's largest |z| of the mean and sd of v_29, R-hat, osp's ESS."""
    lines = [
        "osp's posterior mean and sd of v at the last observed step against Pyro NUTS's (4 chains, the discrete "
        "sites summed out: `inference.nuts.kernel`), in combined Monte Carlo standard errors, on single DUT windows "
        f"with a vehicle, parameters `{data['params']}`, {data['samples']} draws after {data['warmup']} warm-up "
        "steps per chain" + (f" (identity mass matrix in the q = 1 posterior's whitened coordinates, target "
                             f"acceptance {data['target_accept']}, tree depth at most {data['max_tree_depth']}"
                             + (f", {data['hops']} mode-hop Metropolis moves between the q = 1 and gain-h "
                                "whitenings after each transition" if data.get("hops") else "") + "; "
                             f"NUTS's wall time {data['nuts_seconds']:.0f} s in all, on a shared machine)"
                             if "target_accept" in data else "") +
        ". R-hat is ArviZ's rank-normalised split R-hat (the larger of bulk and folded). "
        "The Must-show asks |z| <= 3 with R-hat < 1.01 on 20 windows.", "",
        common.provenance(data), "",
        f"Windows done: {data['windows_done']} of {data['windows_planned']}; within 3 MC standard errors: "
        f"{data['agree']}; R-hat < 1.01: {data['rhat_ok']}; largest |z|: mean {data['max_z_mean']:.2f}, "
        f"sd {data['max_z_sd']:.2f}." + "".join(
            f" Windows {', '.join(map(str, r['windows']))} missed NUTS's own convergence rule (R-hat < 1.01 and "
            f"bulk ESS >= 400, never osp's figures) and were run again with {r['samples']} draws per chain, same "
            f"seeds, at commit `{r['version']}` (`--rerun-unconverged {r['factor']}`, or a part with {r['factor']}x "
            "the draws merged by `--merge`); their rows are the longer runs'." for r in data.get("reruns", [])), "",
        "| clip | agent | start frame | max z mean | max z sd | max R-hat | NUTS bulk ESS | osp ESS | agree |",
        "|---|---|---|---|---|---|---|---|---|"]
    for r in data["rows"]:
        lines.append(f"| {r['clip']} | {r['agent_id']} | {r['start_frame']} | {max(r['z_mean']):.2f} | "
                     f"{max(r['z_sd']):.2f} | {max(r['nuts_rhat']):.3f} | {min(r['nuts_ess_bulk']):.0f} | "
                     f"{r['osp_ess']:.0f} | {r['agree']} |")
    return "\n".join(lines + [""])


PAGES = {NAME: ("osp against NUTS", render)}


if __name__ == "__main__":
    main()
