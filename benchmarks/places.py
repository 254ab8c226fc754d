"""New places: leave-scene-type-out (``--params cv:scene``: fitted on the intersection clips and scored on the
roundabouts, and the reverse) and the same adapted (``--params cv:scene-adapt``: the population fitted on the
other scene type, adapted on one fold of the scored type's clips, scored on another fold), on the issue's four
subsets, with OSP's gaps to every other method (95 % BCa intervals over clips) and a calibration figure per
protocol. Expensive: the default fits and five methods on every DUT pedestrian-window, twice; ``--every N``
scores every N-th window only, and ``--quick`` measures the cheaper protocol of ``dut_cv4.py --quick``, both
named on the page."""
from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402

NAME = "places"
METHODS = ["cv-gauss", "cv-recent-gauss", "kalman-cv", "osp-no-vehicles", "osp"]
SUBSETS = ["all", "interacting", "intersection", "roundabout"]
PROTOCOLS = ["cv:scene", "cv:scene-adapt"]
OTHERS = ["cv-recent-gauss", "kalman-cv", "osp-no-vehicles"]
QUICK = ["--fit-method", "block-descent", "--fit-options", '{"scale_classes": 1}', "--every", "10"]   # as dut_cv4


def figure(protocol: str) -> Path:
    return common.ROOT / "docs" / "figures" / f"calibration_{protocol.replace(':', '_').replace('-', '_')}.png"


def arguments(protocol: str) -> list[str]:
    return ["--method", ",".join(METHODS), "--params", protocol, "--subset", ",".join(SUBSETS),
            "--compare", ",".join(["osp", *OTHERS]), "--calibration", str(figure(protocol).relative_to(common.ROOT))]


def measure(extra: list[str]) -> dict:
    commands, runs = [], {}
    for protocol in PROTOCOLS:
        command, tables = common.evaluate(arguments(protocol) + extra)
        commands.append(command)
        runs[protocol] = {"results": common.records(tables["results"]), "compare": common.records(tables["compare"])}
    return common.stamp(commands, {"runs": runs})


def present(run: dict) -> list[str]:
    return [s for s in SUBSETS if any(r["subset"] == s for r in run["results"])]


def summary(data: dict) -> list[str]:
    """OSP per protocol and subset: its coverage over 1..5 s, its energy at 5 s against the best probabilistic
    baseline, and its gap to OSP without vehicles (the README's block and the page's first table)."""
    from pages import cell, gap, interval
    out = ["| protocol | subset | OSP cov50, 1..5 s | OSP cov90, 1..5 s | energy 5 s: OSP / best baseline (m) | "
           "OSP - no vehicles, energy 5 s (m) |", "|---|---|---|---|---|---|"]
    for protocol, run in data["runs"].items():
        res = run["results"]
        for subset in present(run):
            c50, c90 = cell(res, "osp", subset, "cov50"), cell(res, "osp", subset, "cov90")
            best = min(METHODS[:-2], key=lambda m: cell(res, m, subset, "energy", 5.0))
            veh = interval(*gap(run["compare"], "osp", "osp-no-vehicles", subset, "energy")[:3])
            out.append(f"| `{protocol}` | {subset} | {min(c50):.3f}-{max(c50):.3f} | {min(c90):.3f}-{max(c90):.3f} | "
                       f"{cell(res, 'osp', subset, 'energy', 5.0):.3f} / {cell(res, best, subset, 'energy', 5.0):.3f}"
                       f" ({best}) | {veh} |")
    return out


def render(data: dict) -> str:
    from pages import predictive_tables, protocol_note
    if "runs" not in data:          # an older JSON of cv:scene alone
        data = {**data, "runs": {"cv:scene": {"results": data["results"], "compare": data["compare"]}}}
    out = ["`--params cv:scene` fits on one scene type and scores the other: the intersection clips predict the "
           "roundabouts and the roundabout clips the intersections, each scored type an unseen place of the "
           "population. `--params cv:scene-adapt` fits the population on the other type, adapts it on one fold of "
           "the scored type's clips (`osp-pyro adapt`) and scores another fold, so no scored window comes from a "
           "clip used to adapt. Calibrated: cov50 0.50, cov90 0.90; `intersection` and `roundabout` score each "
           "scene type on its own.", "", common.provenance(data), "",
           protocol_note(data).replace("dut_cv4.py", "places.py"), "", *summary(data), ""]
    for protocol, run in data["runs"].items():
        fig = figure(protocol)
        out += [f"## `{protocol}`", "", *predictive_tables(run, METHODS, present(run))]
        if fig.exists():
            out += [f"![calibration under {protocol}](../figures/{fig.name})", ""]
    return "\n".join(out)


PAGES = {NAME: ("New places", render)}

if __name__ == "__main__":
    extra = QUICK if "--quick" in sys.argv else []
    if "--every" in sys.argv:
        extra = extra + ["--every", sys.argv[sys.argv.index("--every") + 1]]
    common.write(NAME, measure(extra))
    from pages import render_all
    render_all()
