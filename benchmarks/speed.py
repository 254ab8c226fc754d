"""Speed of the sampler: ``osp-pyro bench predict`` (all DUT pedestrian-windows x 100 samples x 50 steps),
with the default workers (one per core) and with one, alternately, so that the ratio is measured in one
sitting (a shared machine's speed varies by a third from hour to hour: read the ratios, not the seconds); and
``osp-pyro bench predict-e2e`` (``osp-pyro predict`` on the same windows to a zarr store, beside its own run of
``bench predict``) in the same rounds."""
from __future__ import annotations

import json
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402

NAME = "speed"
SETTINGS = {"default workers": ["bench", "predict", "--json"],
            "one worker": ["bench", "predict", "--workers", "1", "--json"],
            # the torch code the fused kernels replace (inference.util.kernels), timed in the same rounds
            "one worker, torch path": ["bench", "predict", "--workers", "1", "--kernel", "torch", "--json"],
            "end to end": ["bench", "predict-e2e", "--json"]}
ROUNDS = 2
ORIGINAL_MS = 5.6      # the original code per pedestrian-window on one core, measured side by side (issue 25)


def bench(args: list[str]) -> dict:
    out = common.osp_pyro(args, capture=True)
    return json.loads(out.strip().splitlines()[-1])


def measure() -> dict:
    runs = []
    for round_ in range(ROUNDS):
        for setting, args in SETTINGS.items():
            runs.append({"setting": setting, "round": round_, "load_before": os.getloadavg()[0],
                         "bench": bench(args)})
    commands = ["osp-pyro " + " ".join(args) for args in SETTINGS.values()]
    return common.stamp(commands, {"runs": runs})


def render(data: dict) -> str:
    lines = ["| setting | round | wall seconds | CPU seconds (all processes) | load average before |",
             "|---|---|---|---|---|"]
    for run in data["runs"]:
        cpu = run["bench"].get("cpu_seconds")
        lines.append(f"| {run['setting']} | {run['round'] + 1} | {run['bench']['seconds']:.2f} | "
                     f"{'–' if cpu is None else f'{cpu:.2f}'} | {run['load_before']:.1f} |")
    seconds = {s: [r["bench"]["seconds"] for r in data["runs"] if r["setting"] == s] for s in SETTINGS}   # [] if not run
    ratios = [one / default for one, default in zip(seconds["one worker"], seconds["default workers"])]
    fused = [t / f for t, f in zip(seconds["one worker, torch path"], seconds["one worker"])]
    per_core = [r["bench"] for r in data["runs"] if r["setting"] == "one worker"]
    core_line = ("One worker, per pedestrian-window and core: " + ", ".join(
        f"{b['ms_per_window_per_core']:.3f} ms ({ORIGINAL_MS / b['ms_per_window_per_core']:.0f}x the original's "
        f"{ORIGINAL_MS} ms, kernel `{b.get('kernel', '?')}`)" for b in per_core) + "; the torch path over the fused "
        "kernels, one worker, per round: " + ", ".join(f"{r:.2f}x" for r in fused) + ".")
    e2e = [r["bench"] for r in data["runs"] if r["setting"] == "end to end"]
    e2e_line = ("End to end over its own `bench predict` (default workers, the same command), per round: "
                + ", ".join(f"{e['ratio']:.2f}x wall ({e['seconds']:.2f} s / {e['bench_seconds']:.2f} s)"
                            + (f", {e['cpu_ratio']:.2f}x CPU" if "cpu_ratio" in e else "") for e in e2e) + "."
                if e2e else "")
    keys = sorted(set(data["runs"][0]["bench"]) - {"seconds", "cpu_seconds"})
    busy = min(r["load_before"] for r in data["runs"]) > data["cores"]
    caveat = (f"The load average was above the machine's {data['cores']} cores before every run: the wall-clock "
              "seconds and their ratios measure the machine's contention more than the code. Re-run "
              "`benchmarks/speed.py` on a quiet machine before reading them as the sampler's speed." if busy else "")
    return "\n".join([
        "`bench predict` times the sampler alone on all DUT pedestrian-windows x 100 samples x 50 steps "
        "(weights, ESS and the forward samples; the bank and proposals built before the clock), with the "
        "default workers (one forked process per core) and with one, alternately; `bench predict-e2e` runs "
        "`osp-pyro predict` on the same windows to a zarr store (loading, windows, sampling, decisions, "
        "writing) beside its own run of `bench predict`. The machine is shared: the load average before each "
        "run is given, and the ratio of a pair is the figure to read.", "",
        common.provenance(data), "", *lines, "",
        "One worker over the default, wall clock, per round: " + ", ".join(f"{r:.2f}x" for r in ratios) + ".",
        "", core_line, "", *([e2e_line, ""] if e2e_line else []), caveat, "",
        "The bench's JSON line also reports: " + ", ".join(f"`{k}`" for k in keys) + ".", ""])


PAGES = {NAME: ("Speed", render)}

if __name__ == "__main__":
    common.write(NAME, measure())
    from pages import render_all
    render_all()
