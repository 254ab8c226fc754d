"""Simulated parameter recovery by fit route: scenes drawn from known parameters
(``osp_pyro.simulate.SIMULATION_PARAMS``), fitted by each route, errors against the truth, means over seeds."""
from __future__ import annotations

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402

NAME = "recovery"
ARGS = ["recovery", "--sizes", "40,160,640", "--seeds", "0,1", "--json"]
METRICS = [("sigma_v_rel_err", "sigma_v rel. error"), ("u_rms", "u rms (0..6 m)"), ("u_rms_inner", "u rms (0..4 m)"),
           ("p_continue_rms", "P(continue) rms")]


def measure() -> dict:
    out = common.osp_pyro(ARGS, capture=True)
    result = json.loads(out.strip().splitlines()[-1])
    return common.stamp(["osp-pyro " + " ".join(ARGS)], {"rows": result["rows"], "sigma_x": result["sigma_x"]})


def render(data: dict) -> str:
    rows = data["rows"]
    keys = sorted({(r["size"], r["route"]) for r in rows}, key=lambda k: (k[0], k[1]))
    lines = ["| pedestrians | route | " + " | ".join(label for _, label in METRICS) + " | fit s |",
             "|---|---|" + "---|" * (len(METRICS) + 1)]
    for size, route in keys:
        mine = [r for r in rows if r["size"] == size and r["route"] == route]
        mean = {k: sum(r[k] for r in mine) / len(mine) for k, _ in METRICS + [("seconds", "")]}
        lines.append(f"| {size} | {route} | " + " | ".join(f"{mean[k]:.3f}" for k, _ in METRICS)
                     + f" | {mean['seconds']:.2f} |")
    seeds = sorted({r["seed"] for r in rows})
    return "\n".join([
        "Each route fits scenes simulated from known parameters (position noise "
        f"sigma_x = {data['sigma_x']} m, known to the fits); the errors are against the truth, means over "
        f"{len(seeds)} seeds. `u` is the influence $f_u$ at its nodes (the inner ones, 0..4 m, are the ones the "
        "data inform); P(continue) is the decision probability at the scenes' true candidate pairs.", "",
        common.provenance(data), "", *lines, ""])


PAGES = {NAME: ("Simulated recovery of the parameters", render)}

if __name__ == "__main__":
    common.write(NAME, measure())
    from pages import render_all
    render_all()
