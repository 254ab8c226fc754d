"""The correct-metric evaluation on all of DUT under 4-fold leave-clips-out cross-validation (``--params
cv:4``: every fold predicted with parameters fitted by the default route on the other folds' clips only).

One run feeds four pages: the headline (also the README's table), correct metrics, the ablation (do the
vehicles help?) and the predictive distribution (proper scores, calibration). Expensive: four default fits
and seven methods on every DUT pedestrian-window: the longest of the results scripts.
"""
from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402

NAME = "dut_cv4"
METHODS = ["cv", "cv-gauss", "cv-recent-gauss", "kalman-cv", "osp-no-vehicles", "osp", "osp-av"]
ARGS = ["--method", ",".join(METHODS), "--params", "cv:4",
        "--subset", "all,interacting,non-interacting,single-vehicle",
        "--compare", "osp,cv,cv-recent-gauss,kalman-cv,osp-no-vehicles"]


# ``--quick``: the same methods, subsets and comparisons on every 10th pedestrian-window, each fold fitted with
# the paper's model (one random walk) by the paper's block descent, which is minutes instead of hours. The pages
# say so (``pages.protocol_note``); a full run overwrites the JSON.
QUICK = ["--fit-method", "block-descent", "--fit-options", '{"scale_classes": 1}', "--every", "10"]


def measure(quick: bool = False) -> dict:
    command, tables = common.evaluate(ARGS + (QUICK if quick else []))
    return common.stamp([command], {"results": common.records(tables["results"]),
                                    "compare": common.records(tables["compare"])})


if __name__ == "__main__":
    common.write(NAME, measure(quick="--quick" in sys.argv))
    from pages import render_all
    render_all()
