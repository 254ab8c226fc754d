"""New places: leave-scene-type-out (``--params cv:scene``: fitted on the intersection clips and scored on the
roundabouts, and the reverse), against the same methods under cv:4 (``dut_cv4.py``). Expensive: two default
fits and five methods on every DUT pedestrian-window."""
from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402

NAME = "places"
METHODS = ["cv-gauss", "cv-recent-gauss", "kalman-cv", "osp-no-vehicles", "osp"]
ARGS = ["--method", ",".join(METHODS), "--params", "cv:scene", "--subset", "all,interacting",
        "--compare", "osp,cv-recent-gauss,osp-no-vehicles"]


def measure() -> dict:
    command, tables = common.evaluate(ARGS)
    return common.stamp([command], {"results": common.records(tables["results"]),
                                    "compare": common.records(tables["compare"])})


def render(data: dict) -> str:
    from pages import predictive_tables
    return "\n".join([
        "`--params cv:scene` fits on one scene type and scores the other: the intersection clips predict "
        "the roundabouts and the roundabout clips the intersections. Set against the same methods under "
        "cv:4 ([the predictive distribution](predictive.md)), it says how the model carries to a kind of "
        "place it was not fitted on.", "",
        common.provenance(data), "", *predictive_tables(data, METHODS, ["all", "interacting"]), ""])


PAGES = {NAME: ("New places", render)}

if __name__ == "__main__":
    common.write(NAME, measure())
    from pages import render_all
    render_all()
