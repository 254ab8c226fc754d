"""The published parameter sets (no fitting) under the correct metrics: OSP with the inD and the DUT presets,
with this project's sampler and with the original one (``osp-compat``), against CV, on all of DUT."""
from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402

NAME = "presets"
RUNS = [["--method", "cv,osp,osp-compat", "--params", "anderson2020-ind", "--subset", "all,interacting"],
        ["--method", "osp", "--params", "anderson2020-dut", "--subset", "all,interacting"]]


def measure() -> dict:
    commands, results = [], []
    for args in RUNS:
        command, tables = common.evaluate(args)
        params = args[args.index("--params") + 1]
        commands.append(command)
        results += [{**r, "params": params} for r in common.records(tables["results"])]
    return common.stamp(commands, {"results": results})


if __name__ == "__main__":
    common.write(NAME, measure())
    from pages import render_all
    render_all()
