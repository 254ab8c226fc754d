"""Simulation-based calibration of every prediction route at its full budget (issue 28): `osp-pyro validate sbc`
for osp, osp-smc and osp-csis on 500 prior-predictive windows, osp-nuts on 100, the deliberately wrong control
(osp's draws widened 1.5x), which must fail, and osp under the default fit's 8 scale classes. Writes docs/results/sbc.json, the rank histograms under
docs/figures/, and renders docs/results/sbc.md.

    PYTHONPATH=$PWD .venv/bin/python benchmarks/sbc.py [--only ROUTE[,ROUTE]] [--workers N]

``--only`` measures those runs again and keeps the others' records (osp-nuts takes most of the time); each
record keeps the commit it was measured at. ``--workers`` is passed to the osp-nuts run. ``--from KEY OUTPUT
COMMIT`` records a run measured elsewhere (the saved stdout of its `validate sbc ... --json`, at that commit).
"""
from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402

NAME = "sbc"
# (key, method, windows, control, params): the Must-show's budgets at the CLI's default parameters (the paper's
# anderson2020-ind, J = 1, which osp-nuts needs), and osp under the default fit (osp-pyro-dut, J = 8 scale
# classes: the only run that tests the scale class)
RUNS = [("osp", "osp", 500, None, None), ("osp-smc", "osp-smc", 500, None, None),
        ("osp-csis", "osp-csis", 500, None, None), ("osp-nuts", "osp-nuts", 100, None, None),
        ("control", "osp", 500, "wide", None), ("osp-dut", "osp", 500, None, "osp-pyro-dut")]
FLOOR = 0.001


def figure(key: str) -> Path:
    return common.ROOT / "docs" / "figures" / f"sbc_{key.replace('-', '_')}.png"


def label(run: dict) -> str:
    res = run["result"]
    name = f"{res['method']}, control {res['control']}" if res.get("control") else res["method"]
    return name + (f" ({res['params']})" if run.get("params") else "")


def measure(key: str, method: str, windows: int, control: str | None, params: str | None,
            workers: int | None) -> dict:
    args = ["validate", "sbc", "--method", method, "--windows", str(windows), "--json",
            "--figure", str(figure(key).relative_to(common.ROOT))]
    if control:
        args += ["--control", control]
    if params:
        args += ["--params", params]
    if workers and method == "osp-nuts":
        args += ["--workers", str(workers)]
    out = common.osp_pyro(args, capture=True)
    result = json.loads([ln for ln in out.splitlines() if ln.startswith("{")][-1])
    return {"key": key, "command": "osp-pyro " + shlex.join(args), "version": common.git_version(),
            "params": params, "result": result}


def render(data: dict) -> str:
    runs = data["runs"]
    stats = list(dict.fromkeys(k for r in runs for k in r["result"]["p_values"]))
    lines = ["Simulation-based calibration (Talts et al. 2018, `inference.lab.sbc`): windows drawn from the Pyro "
             "model's own prior predictive, each route run on each, and the truth ranked among 99 draws resampled "
             "by weight; a chi-square test of each statistic's rank histogram against uniform. A route passes when "
             f"every p-value is at least {FLOOR}; the control (every draw moved 1.5x away from the weighted mean, a "
             "posterior too wide) must fail.", "",
             "Measured by `benchmarks/sbc.py` on a "
             f"{data['cores']}-core machine, each run at the commit in its row:", "", "```bash",
             *[r["command"] for r in runs], "```", "",
             "| route | windows | K | " + " | ".join(f"p {s}" for s in stats) + " | min p | verdict | commit |",
             "|---|---|---|" + "---|" * len(stats) + "---|---|---|"]
    for r in runs:
        res = r["result"]
        ps = [res["p_values"].get(s) for s in stats]
        low = min(p for p in ps if p is not None)
        control = res.get("control")
        verdict = ("fails, as it must" if low < FLOOR else "passes: the test cannot see it") if control else \
            ("passes" if low >= FLOOR else "fails")
        lines.append(f"| {label(r)} | {res['windows']} | {res['samples']} | "
                     + " | ".join("–" if p is None else f"{p:.3g}" for p in ps)
                     + f" | {low:.3g} | {verdict} | `{r['version']}` |")
    lines += ["", "A dash: no such statistic for that route (`scale` needs J > 1 scale classes). Rank histograms, "
              "with the 99 % band of a uniform bin:", ""]
    lines += [f"![{label(r)}](../figures/{figure(r['key']).name})" for r in runs if figure(r["key"]).exists()]
    return "\n".join(lines + [""])


def min_p(data: dict | None) -> dict[str, float]:
    """route -> its SBC run's smallest p-value (controls left out), for the inference table."""
    if data is None:
        return {}
    return {r["result"]["method"]: min(r["result"]["p_values"].values()) for r in data["runs"]
            if not r["result"].get("control") and not r.get("params")}


def sentence(data: dict) -> str:
    """The README's line: every run's smallest p-value at its budget, and the control's verdict."""
    parts, control = [], None
    for r in data["runs"]:
        res = r["result"]
        low = min(res["p_values"].values())
        if res.get("control"):
            control = f"the control (a posterior {res['control']}r than the truth's) {low:.2g}"
        else:
            parts.append(f"`{res['method']}`{' under ' + r['params'] if r.get('params') else ''} {low:.3g} "
                         f"({res['windows']} windows)")
    passed = all(min(r["result"]["p_values"].values()) >= FLOOR for r in data["runs"] if not r["result"].get("control"))
    text = (f"Simulation-based calibration at the full budget ([its page](docs/results/sbc.md), `benchmarks/sbc.py`), "
            f"the smallest p-value of each route: {', '.join(parts)}: "
            + ("every one at least 0.001" if passed else "not every one at least 0.001"))
    return text + (f"; {control}, below 0.001 as it must be." if control else ".")


PAGES = {NAME: ("Simulation-based calibration", render)}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", help="comma-separated keys of RUNS to measure again (osp, osp-smc, osp-csis, "
                    "osp-nuts, control, osp-dut; default: all)")
    ap.add_argument("--workers", type=int, help="forked workers for the osp-nuts run")
    ap.add_argument("--from", dest="source", nargs=3, metavar=("KEY", "OUTPUT", "COMMIT"),
                    help="take run KEY from a saved `validate sbc ... --json` OUTPUT measured at COMMIT instead")
    args = ap.parse_args(argv)
    only = None if args.only is None else set(args.only.split(","))
    kept = {r["key"]: r for r in (common.read(NAME) or {}).get("runs", [])}
    if args.source is not None:
        key, output, commit = args.source
        method, windows, control, params = next((m, n, c, q) for k, m, n, c, q in RUNS if k == key)
        result = json.loads([ln for ln in Path(output).read_text().splitlines() if ln.startswith("{")][-1])
        if (result["method"], result["windows"], result.get("control")) != (method, windows, control):
            raise SystemExit(f"--from {output}: it is {result['method']} on {result['windows']} windows, not {key}")
        command = f"osp-pyro validate sbc --method {method} --windows {windows} --json" + (
            f" --control {control}" if control else "") + (f" --workers {result['workers']}" if result.get("workers")
                                                            else "")
        kept[key] = {"key": key, "command": command, "version": commit, "params": params, "result": result}
        only = set()
    def save():          # the stamp's version: the commit the page was assembled at (each run keeps its own)
        runs = [kept[k] for k, *_ in RUNS if k in kept]
        common.write(NAME, common.stamp([r["command"] for r in runs], {"runs": runs}))
    for key, method, windows, control, params in RUNS:
        if only is None or key in only:
            kept[key] = measure(key, method, windows, control, params, args.workers)
            save()
            print(f"{key} done", flush=True)
    save()
    from pages import render_all
    render_all()


if __name__ == "__main__":
    main()
