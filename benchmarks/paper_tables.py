"""The paper's Tables I and II, reproduced behind ``--paper-compat`` (the original code's sampler heuristics and
its metric defect), beside the paper's own figures. About 3 minutes on 2 cores."""
from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402

NAME = "paper_tables"
ARGS = ["--method", "cv,osp,osp-av", "--params", "anderson2020-ind", "--paper-compat",
        "--subset", "all,single-vehicle"]
# Anderson et al. 2020, Tables I (inD-trained parameters on all of DUT) and II (single-vehicle scenes):
# E[d] and RMSE at 1..5 s as printed in the paper. These are the paper's figures, quoted, not measured here.
PAPER = {
    ("I", "osp"): ([0.22, 0.49, 0.78, 1.09, 1.41], [0.30, 0.64, 1.01, 1.37, 1.74]),
    ("I", "cv"): ([0.39, 0.84, 1.31, 1.81, 2.31], [0.38, 0.82, 1.28, 1.75, 2.22]),
    ("II", "osp"): ([0.23, 0.48, 0.74, 1.02, 1.29], [0.30, 0.63, 0.99, 1.34, 1.69]),
    ("II", "osp-av"): ([0.22, 0.47, 0.72, 0.98, 1.25], [0.29, 0.61, 0.95, 1.30, 1.64]),
}
SUBSET = {"I": "all", "II": "single-vehicle"}


def measure() -> dict:
    command, tables = common.evaluate(ARGS)
    return common.stamp([command], {"results": common.records(tables["results"])})


def by_horizon(results: list[dict], method: str, subset: str, metric: str) -> list[float]:
    rows = sorted((r for r in results if r["method"] == method and r["subset"] == subset),
                  key=lambda r: r["horizon_s"])
    return [r[metric] for r in rows]


def render(data: dict) -> str:
    lines = ["| rows | n | E[d] at 1..5 s (m) | RMSE at 1..5 s (m) |", "|---|---|---|---|"]
    gaps = {}
    for (table, method), (paper_ed, paper_rmse) in PAPER.items():
        subset = SUBSET[table]
        ed = by_horizon(data["results"], method, subset, "ed")
        rmse = by_horizon(data["results"], method, subset, "rmse")
        n = next(r["n"] for r in data["results"] if r["method"] == method and r["subset"] == subset)
        label = {"osp": "OSP", "cv": "CV", "osp-av": "OSP-AV"}[method]
        lines.append(f"| Table {table}, {label} (paper) | | {common.row(paper_ed, 2)} | {common.row(paper_rmse, 2)} |")
        lines.append(f"| Table {table}, {label} (here, {subset}) | {n:,} | {common.row(ed)} | {common.row(rmse)} |")
        gaps.setdefault(table, []).extend(abs(a - b) for a, b in zip(ed + rmse, paper_ed + paper_rmse))
    cv_ed = by_horizon(data["results"], "cv", "all", "ed")
    cv_rmse = by_horizon(data["results"], "cv", "all", "rmse")
    av = by_horizon(data["results"], "osp-av", "single-vehicle", "ed")
    osp = by_horizon(data["results"], "osp", "single-vehicle", "ed")
    return "\n".join([
        "`--paper-compat` runs the original code's sampler heuristics (`osp-compat`) **and** its metric defect: "
        "every single-sample method's weights sum to 2, which doubles the constant-velocity baseline's error. "
        "These are the paper's numbers, reproduced to show the code is the paper's; the correct measurement is "
        "in [correct metrics](correct_metrics.md).", "",
        common.provenance(data), "",
        *lines, "",
        f"Table I is within {max(gaps['I']):.3f} m of the paper at every horizon and metric, Table II within "
        f"{max(gaps['II']):.3f} m. Table II's finding holds here: given the vehicle's true future, OSP-AV is "
        + ("better than OSP at every horizon" if all(a < b for a, b in zip(av, osp)) else
           "not better than OSP at every horizon") + " on the single-vehicle scenes. So does the defect: CV's "
        "E[d] is " + ("above" if all(a > b for a, b in zip(cv_ed, cv_rmse)) else "not above") +
        " its RMSE at every horizon, which a deterministic predictor cannot do.", ""])


PAGES = {NAME: ("The paper's tables, reproduced", render)}

if __name__ == "__main__":
    common.write(NAME, measure())
    from pages import render_all
    render_all()
