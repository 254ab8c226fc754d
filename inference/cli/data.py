"""``osp-pyro data``: what a dataset holds (clips, agents, windows) and what was excluded. A table too short for
an evaluation window (a live table: the last few seconds) is summarised by its live windows at each clip's
last frame instead, as ``predict --at last`` would predict them."""
from __future__ import annotations

import json
import time

from inference.cli.args import load_table


def cmd_data(args) -> None:
    from osp_pyro.data import NoWindows, make_live_windows, make_windows
    t0 = time.perf_counter()
    path, fmt, table = load_table(args)
    try:
        windows, kind = make_windows(table), "evaluation"
    except NoWindows as e:
        windows, kind = make_live_windows(table, at="last"), "live"
        print(f"note: {e}; summarising the live windows at each clip's last frame (predict --at last)")
    seconds = time.perf_counter() - t0
    counts = table.groupby("agent_type")["agent_id"].size()
    agents = table.groupby(["clip", "agent_type"])["agent_id"].nunique().groupby("agent_type").sum()
    out = {"path": str(path), "format": fmt, "clips_loaded": int(table["clip"].nunique()),
           **{f"{k}s": int(v) for k, v in agents.items()}, **{f"{k}_rows": int(v) for k, v in counts.items()},
           "windows_kind": kind, **windows.summary(), "seconds": round(seconds, 3)}
    exclusions = [{"agent_type": r.agent_type, "n_agents": int(r.n_agents), "reason": r.reason}
                  for r in windows.exclusions.groupby(["agent_type", "reason"], as_index=False)["n_agents"].sum().itertuples()]
    for k, v in out.items():
        print(f"{k:42s} {v}")
    for e in exclusions:
        print(f"excluded: {e['n_agents']} {e['agent_type']}(s): {e['reason']}")
    if args.json:
        print(json.dumps({**out, "excluded": exclusions}))
