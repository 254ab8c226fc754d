"""New places: leave-scene-type-out (``--params cv:scene``: fitted on the intersection clips and scored on the
roundabouts, and the reverse), against the same methods under cv:4 (``dut_cv4.py``). Expensive: two default
fits and five methods on every DUT pedestrian-window; ``--quick`` measures the cheaper protocol of
``dut_cv4.py --quick``, named on the page."""
from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402

NAME = "places"
METHODS = ["cv-gauss", "cv-recent-gauss", "kalman-cv", "osp-no-vehicles", "osp"]
ARGS = ["--method", ",".join(METHODS), "--params", "cv:scene", "--subset", "all,interacting",
        "--compare", "osp,cv-recent-gauss,osp-no-vehicles"]


QUICK = ["--fit-method", "block-descent", "--fit-options", '{"scale_classes": 1}', "--every", "10"]   # as dut_cv4


def measure(quick: bool = False) -> dict:
    command, tables = common.evaluate(ARGS + (QUICK if quick else []))
    return common.stamp([command], {"results": common.records(tables["results"]),
                                    "compare": common.records(tables["compare"])})


def render(data: dict) -> str:
    from pages import predictive_tables, protocol_note
    return "\n".join([
        "`--params cv:scene` fits on one scene type and scores the other: the intersection clips predict "
        "the roundabouts and the roundabout clips the intersections. Set against the same methods under "
        "cv:4 ([the predictive distribution](predictive.md)), it says how the model carries to a kind of "
        "place it was not fitted on.", "",
        common.provenance(data), "", protocol_note(data).replace("dut_cv4.py", "places.py"), "",
        *predictive_tables(data, METHODS, ["all", "interacting"]), ""])


PAGES = {NAME: ("New places", render)}

if __name__ == "__main__":
    common.write(NAME, measure(quick="--quick" in sys.argv))
    from pages import render_all
    render_all()
