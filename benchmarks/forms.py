"""What the model's forms measure (issue 26, item 4): every model option of the fit, in every protocol the issue
names, by OSP's energy and NLL at 5 s against OSP without vehicles on interacting windows, and its calibration.

A form is a set of fit options (``inference.fit.routes.fit_route``: the paper's random walk, class transients,
damped free steps, both, and with a preferred-speed drift and no yield; the vehicle-ahead rule chosen among three, `auto-scene`, which adapt then chooses on its place too). The protocols: DUT ``cv:4``, ``cv:scene`` and ``cv:scene-adapt`` (every ``DUT_EVERY``-th
window scored, named on the page), citr_dev ``cv:4`` (fitted there) and citr_dev ``adapt:P`` (P the form's fit on
all of DUT by ``osp-pyro fit``, adapted on one fold of citr_dev's clips and scoring another). Each run is
``osp-pyro evaluate --method osp-no-vehicles,osp --subset all,interacting --compare osp,osp-no-vehicles``: the gap
has a 95 % BCa interval over clips. Expensive (about 20 minutes a form on 2 cores): ``--forms a,b`` measures those
forms again and keeps the others' figures, each form stamped with its own commit (the JSON is written after every
run).
"""
from __future__ import annotations

import json
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402

NAME = "forms"
CITR = ["--data", "../shared/data/citr_dev/trajectories_filtered", "--format", "vci", "--fps", "29.97"]
DUT_EVERY = 4
# name -> (fit options as evaluate's --fit-options take them, the same as osp-pyro fit's flags)
FORMS = {
    "walk (the paper's, default)": ({}, []),
    "class transients": ({"transient": "class"}, ["--transient", "class"]),
    "damped free steps": ({"free_steps": "damped"}, ["--free-steps", "damped"]),
    "transients + damped": ({"transient": "class", "free_steps": "damped"},
                            ["--transient", "class", "--free-steps", "damped"]),
    "transients + damped + preferred speed + no yield": (
        {"transient": "class", "free_steps": "damped", "preferred_speed": True, "yield_form": "none"},
        ["--transient", "class", "--free-steps", "damped", "--preferred-speed", "--yield-form", "none"]),
    "transients + damped + free decay": (
        {"transient": "class", "free_steps": "damped", "transient_free_decay": True},
        ["--transient", "class", "--free-steps", "damped", "--transient-free-decay"]),
    "transients + damped + free decay + preferred speed + no yield": (
        {"transient": "class", "free_steps": "damped", "transient_free_decay": True, "preferred_speed": True,
         "yield_form": "none"},
        ["--transient", "class", "--free-steps", "damped", "--transient-free-decay", "--preferred-speed",
         "--yield-form", "none"]),
    "transients + damped + free decay + preferred speed + no yield + scene rule": (
        {"transient": "class", "free_steps": "damped", "transient_free_decay": True, "preferred_speed": True,
         "yield_form": "none", "ahead_rule": "auto-scene"},
        ["--transient", "class", "--free-steps", "damped", "--transient-free-decay", "--preferred-speed",
         "--yield-form", "none", "--ahead-rule", "auto-scene"]),
}
PROTOCOLS = ["DUT cv:4", "DUT cv:scene", "DUT cv:scene-adapt", "citr_dev cv:4", "citr_dev adapt:P"]
METHODS = ["--method", "osp-no-vehicles,osp", "--subset", "all,interacting", "--compare", "osp,osp-no-vehicles"]


def fit_on_dut(flags: list[str], out: Path) -> str:
    """P for ``adapt:P``: the form's default ``osp-pyro fit`` on all of DUT."""
    common.osp_pyro(["fit", *flags, "--out", str(out)], capture=True)       # its summary is not the page's
    return "osp-pyro fit " + " ".join([*flags, "--out", "P.json"])


def arguments(protocol: str, options: dict, params_file: Path | None) -> list[str]:
    fit = ["--fit-options", json.dumps(options)] if options else []
    if protocol.startswith("DUT"):
        return [*METHODS, "--params", protocol.split()[1], "--every", str(DUT_EVERY), *fit]
    if protocol == "citr_dev cv:4":
        return [*CITR, *METHODS, "--params", "cv:4", *fit]
    return [*CITR, *METHODS, "--params", f"adapt:{params_file}"]


def summarise(tables) -> dict:
    """OSP's figures of one run: coverage per subset, energy and NLL at 5 s, the gaps with their intervals."""
    res, cmp_ = common.records(tables["results"]), common.records(tables["compare"])
    from pages import cell, gap
    out = {}
    for subset in ("all", "interacting"):
        out[subset] = {"cov50": cell(res, "osp", subset, "cov50"), "cov90": cell(res, "osp", subset, "cov90"),
                       "energy_5s": cell(res, "osp", subset, "energy", 5.0),
                       "nll_5s": cell(res, "osp", subset, "nll", 5.0),
                       "energy_5s_no_vehicles": cell(res, "osp-no-vehicles", subset, "energy", 5.0),
                       "nll_5s_no_vehicles": cell(res, "osp-no-vehicles", subset, "nll", 5.0),
                       "energy_gap": list(gap(cmp_, "osp", "osp-no-vehicles", subset, "energy")[:3]),
                       "nll_gap": list(gap(cmp_, "osp", "osp-no-vehicles", subset, "nll")[:3])}
    return out


def measure(forms: list[str], protocols: list[str]) -> dict:
    """Measure ``forms`` in ``protocols``; each form keeps its own stamp (commands, commit), and the forms not
    measured now keep theirs from the committed JSON, so that a new form is measured without the others."""
    data = common.read(NAME) or {"forms": {}, "dut_every": DUT_EVERY}
    if data.get("dut_every") != DUT_EVERY:
        data = {"forms": {}, "dut_every": DUT_EVERY}
    with tempfile.TemporaryDirectory() as tmp:
        for form in forms:
            options, flags = FORMS[form]
            commands, runs, params_file = [], {}, None
            if "citr_dev adapt:P" in protocols:
                params_file = Path(tmp) / "P.json"
                commands.append(fit_on_dut(flags, params_file))
            for protocol in protocols:
                command, tables = common.evaluate(arguments(protocol, options, params_file))
                commands.append(command.replace(str(params_file), "P.json"))
                runs[protocol] = summarise(tables)
                # written after every run, so that a measurement stopped part way keeps (and shows) what it did
                data["forms"][form] = common.stamp(commands, {"runs": runs})
                # the file's own stamp (every results JSON has one): the last write's commit, every form's commands
                data = {**data, **common.stamp([c for f in data["forms"].values() for c in f["commands"]], {})}
                common.write(NAME, data)
                print(f"{form} / {protocol}: done", file=sys.stderr)
    return data


def render(data: dict) -> str:
    from pages import interval
    span = lambda v: f"{min(v):.3f}-{max(v):.3f}"
    ordered = lambda names, known: sorted(names, key=lambda n: known.index(n) if n in known else len(known))
    forms = ordered(data["forms"], list(FORMS))             # the JSON's keys are sorted: the page keeps FORMS' order
    out = ["Every form of the model that was fitted and predicted end to end, in every protocol of issue 26's item 4, "
           "on interacting windows (a vehicle in the pedestrian's candidate region on the true future): OSP's "
           "energy and NLL at 5 s against OSP without vehicles (the same fit, its vehicles removed), with 95 % BCa "
           "intervals over clips; a gap below zero means the vehicles help. Coverage at 1..5 s on all and "
           "interacting windows (calibrated: cov50 0.50, cov90 0.90). DUT protocols score every "
           f"{data['dut_every']}th pedestrian-window; citr_dev every window.", "",
           "| form | protocol | energy 5 s, osp / no vehicles (m) | osp - no vehicles, energy (m) | "
           "osp - no vehicles, NLL (nats) | cov50 all | cov50 interacting | cov90 all | cov90 interacting |",
           "|---|---|---|---|---|---|---|---|---|"]
    for form in forms:
        runs = data["forms"][form]["runs"]
        for protocol in ordered(runs, PROTOCOLS):
            i, a = runs[protocol]["interacting"], runs[protocol]["all"]
            out.append(f"| {form} | {protocol} | {i['energy_5s']:.3f} / {i['energy_5s_no_vehicles']:.3f} | "
                       f"{interval(*i['energy_gap'])} | {interval(*i['nll_gap'], digits=2)} | {span(a['cov50'])} | "
                       f"{span(i['cov50'])} | {span(a['cov90'])} | {span(i['cov90'])} |")
    for form in forms:
        out += ["", f"**{form}**: " + common.provenance(data["forms"][form])]
    return "\n".join(out) + "\n"


PAGES = {NAME: ("What the model's forms measure", render)}

if __name__ == "__main__":
    pick = lambda flag, every: sys.argv[sys.argv.index(flag) + 1].split(",") if flag in sys.argv else every
    measure(pick("--forms", list(FORMS)), PROTOCOLS)
    from pages import render_all
    render_all()
