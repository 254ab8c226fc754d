"""The inference lab's comparison table (issue 28): one row per prediction route (osp, osp-guide, osp-csis, osp-smc,
osp-nuts) on the same windows, from ``osp-pyro bench inference --json`` (``inference.lab.table``). Writes
docs/results/inference_table.json and renders docs/results/inference_table.md.

    PYTHONPATH=$PWD .venv/bin/python benchmarks/inference_table.py [--quick] [--from BENCH.json]

It runs the bench's table itself (``inference.cli.validate.inference_bench_setup``, the same windows and
settings) and saves the JSON and the page after every route; ``--from`` reads the last JSON line of a saved
``osp-pyro bench inference --json`` run instead.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402

NAME = "inference_table"
SETS = {"dut": "DUT windows (every 64th)", "simulated": "Prior-predictive windows"}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="the bench's --quick window set")
    ap.add_argument("--from", dest="source", type=Path, help="a saved `osp-pyro bench inference --json` output")
    ap.add_argument("--resume", metavar="WHY",
                    help="keep the rows of the committed JSON (an interrupted run: WHY, said on the page) and "
                         "measure the others")
    args = ap.parse_args(argv)
    from pages import render_all
    if args.source is not None:
        lines = [ln for ln in args.source.read_text().splitlines() if ln.strip().startswith("{")]
        data = json.loads(lines[-1])
        command = "osp-pyro bench inference --json" + (" --quick" if data.get("quick") else "")
        common.write(NAME, common.stamp([command], data))
        render_all()
        return
    # the same table as `osp-pyro bench inference --json`, saved after every route (a long run on a shared machine)
    from inference.cli.validate import inference_bench_setup
    from inference.lab.table import inference_table
    command = "PYTHONPATH=$PWD .venv/bin/python benchmarks/inference_table.py" + (" --quick" if args.quick else "")
    sets, params, settings = inference_bench_setup(args.quick)

    old = common.read(NAME) if args.resume else None
    keep = {(r["route"], r.get("budget", 100)): r for r in old["rows"]} if old else {}
    extra = {"resumed_from": old["version"], "rows_kept": len(keep), "resume_reason": args.resume} if old else {}

    def save(rows):
        # what a partial run misses is derived from its rows (``planned``), so no count is written
        common.write(NAME, common.stamp([command], {**extra, "rows": rows, "params": "anderson2020-ind",
                                                    "quick": args.quick}))
        render_all()
        print(f"{rows[-1]['route']} done", flush=True)
    inference_table(sets, params, **settings, on_row=save, keep=keep)


def fmt(value, spec: str) -> str:
    return "–" if value is None else format(value, spec)


def table(rows: list[dict], label=lambda r: f"`{r['route']}`", sbc_p: dict | None = None) -> list[str]:
    """The Markdown table of ``rows`` (the bench's row objects); ``sbc_p``: route -> its SBC run's smallest p-value
    (``benchmarks/sbc.py``), a column when given."""
    both = lambda r, m, spec: " / ".join(fmt(r.get(f"{m}_{h}"), spec) for h in ("1s", "5s"))   # noqa: E731
    sbc = sbc_p is not None
    lines = ["| route | K | windows | mean ESS | ESS / s | k-hat > 0.7 | log Z bias | log Z sd | energy 1 / 5 s (m) | "
             "NLL 1 / 5 s | cov50 1 / 5 s | cov90 1 / 5 s | s / window |" + (" SBC min p |" if sbc else ""),
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|" + ("---|" if sbc else "")]
    for r in rows:
        p = (sbc_p or {}).get(r["route"]) if r.get("budget", 100) == 100 else None
        lines.append(f"| {label(r)} | {r.get('budget', 100)} | {r['windows']} | {fmt(r['ess'], '.2f')} | "
                     f"{fmt(r['ess_per_s'], '.0f')} | {fmt(r['khat_over_07'], '.3f')} | {fmt(r['logz_bias'], '+.4f')} | "
                     f"{fmt(r['logz_sd'], '.4f')} | {both(r, 'energy', '.3f')} | {both(r, 'nll', '.2f')} | "
                     f"{both(r, 'cov50', '.3f')} | {both(r, 'cov90', '.3f')} | {fmt(r['seconds_per_window'], '.4f')} |"
                     + (f" {fmt(p, '.3g')} |" if sbc else ""))
    return lines


def planned(data: dict) -> list[tuple[str, int]]:
    """The (route, K) rows a full run gives: every route at K = 100, then the weighted ones at the best budget
    (an older JSON, before the best-budget rows, planned the first only)."""
    from inference.lab.table import BEST_BUDGET, TABLE_ROUTES
    rows = [(r, 100) for r in TABLE_ROUTES]
    if any(r.get("budget") for r in data["rows"]):
        rows += [(r, BEST_BUDGET) for r in TABLE_ROUTES if r != "osp-nuts"]
    return rows


def render(data: dict) -> str:
    """The table over both window sets, then each set's rows, the Must-show comparisons and the rows' notes."""
    import sbc
    rows = {r["route"]: r for r in data["rows"] if r.get("budget", 100) == 100}
    sbc_p = sbc.min_p(common.read(sbc.NAME)) or None
    lines = [
        "Every prediction route at K = 100, then each weighted route at its best budget (K = 1000, ten times the "
        "draws; `osp-nuts` has one budget, in the notes), on the same windows: every 64th DUT window and 500 "
        "windows from the model's prior predictive (`inference.lab.prior`), parameters "
        f"`{data['params']}`. Mean ESS is the importance weights' Kish ESS (for `osp-nuts` ArviZ's bulk ESS of "
        "its NUTS draws of v_29); k-hat > 0.7 the share of windows whose PSIS k-hat (ArviZ) is above 0.7; the "
        "log-evidence bias and sd are each route's log p(observed window) against one large-draw importance "
        "reference per window set (`inference.lab.evidence`), over seeds, on the first windows with a vehicle of "
        "each set; the energy score (m), the NLL (nats, the samples' KDE) and the share of windows whose truth "
        "lies in the 50 % / 90 % highest-density region (calibrated: 0.50 / 0.90) are at 1 s and 5 s ahead; time "
        "is the route's wall clock per window on a shared machine; SBC min p is the smallest p-value of the "
        "route's simulation-based calibration at its full budget ([its page](sbc.md), every one at least 0.001 to "
        "pass). A dash: the route gives no such figure (see the notes).", "",
        common.provenance(data), ""]
    done = {(r["route"], r.get("budget", 100)) for r in data["rows"]}
    missing = [f"`{route}` at K = {k}" for route, k in planned(data) if (route, k) not in done]
    if missing:
        lines += [f"**Partial run:** {len(done)} of {len(done) + len(missing)} rows measured (the script saves "
                  f"after every row; not measured: {', '.join(missing)}).", ""]
    if data.get("resumed_from"):
        lines += [f"**Resumed run:** the first {data['rows_kept']} rows were measured at commit "
                  f"`{data['resumed_from']}` before the run was interrupted ({data['resume_reason']}); the others "
                  "at the commit above.", ""]
    if data.get("quick"):
        lines += ["**Protocol of this run:** `--quick`, a smoke run on a small window set; not the table's "
                  "figures.", ""]
    lines += ["## Both window sets", ""] + table(data["rows"], sbc_p=sbc_p) + [""]
    for name, title in SETS.items():
        parts = [r[name] for r in data["rows"] if name in r]
        if parts:
            lines += [f"## {title}", ""] + table(parts) + [""]
    if "osp" in rows and "osp-csis" in rows:
        o, c = rows["osp"], rows["osp-csis"]
        lines += ["## The Must-show comparisons", "",
                  f"- `osp`'s log-evidence bias: {o['logz_bias']:+.4f} nats (the floor is 0.05 in absolute value).",
                  f"- `osp-csis` against `osp`: mean ESS {c['ess']:.2f} against {o['ess']:.2f}; time per window "
                  f"{c['seconds_per_window'] / o['seconds_per_window']:.2f}x `osp`'s (at most 2x asked).", ""]
    notes = [(r["route"], r["note"]) for r in data["rows"] if r.get("note")]
    nuts = next((part["nuts"] for r in data["rows"] for part in (r.get(name) for name in SETS)
                 if isinstance(part, dict) and part.get("nuts")), None)
    if nuts:
        notes.append(("osp-nuts", f"the first {nuts['windows_per_set']} window(s) of each set, "
                      f"{nuts.get('chains', 4)} chains of {nuts.get('num_samples', 500)} draws after "
                      f"{nuts.get('warmup', 500)} warm-up steps"))
    notes.append(("osp", "the first row: its time includes the process's first-call costs (imports, caches), "
                  "which the later rows do not pay"))
    if notes:
        lines += ["## Notes", ""] + [f"- `{route}`: {note}" for route, note in notes] + [""]
    return "\n".join(lines)


PAGES = {NAME: ("The inference routes compared", render)}


if __name__ == "__main__":
    main()
