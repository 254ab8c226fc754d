"""The results pages: which script's JSON each page renders from, and the renderers shared by several pages.

``render_all()`` writes every page of ``docs/results/`` and the README's generated blocks from the committed
JSON; ``tests/test_docs.py`` checks that the committed files equal what it writes.
"""
from __future__ import annotations

import re
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402

HORIZONS = [1.0, 2.0, 3.0, 4.0, 5.0]
LABEL = {"cv": "CV (the paper's)", "cv-gauss": "CV + Gaussian", "cv-recent": "cv-recent",
         "cv-recent-gauss": "cv-recent + Gaussian", "kalman-cv": "kalman-cv", "osp-no-vehicles": "OSP, no vehicles",
         "osp": "**OSP**", "osp-av": "OSP-AV (true vehicle future)", "osp-compat": "OSP, original sampler"}
PROBABILISTIC = ["cv-gauss", "cv-recent-gauss", "kalman-cv", "osp-no-vehicles", "osp"]


def cell(results, method, subset, metric, horizon=None, **match):
    rows = [r for r in results if r["method"] == method and r["subset"] == subset
            and all(r.get(k) == v for k, v in match.items())]
    if horizon is not None:
        return next(r[metric] for r in rows if r["horizon_s"] == horizon)
    return [next(r[metric] for r in rows if r["horizon_s"] == h) for h in HORIZONS]


def n_of(results, subset):
    return next(r["n"] for r in results if r["subset"] == subset)


def gap(compare, a, b, subset, metric, horizon=5.0):
    row = next(r for r in compare if r["a"] == a and r["b"] == b and r["subset"] == subset
               and r["horizon_s"] == horizon)
    return row[f"{metric}_gap"], row[f"{metric}_gap_lo"], row[f"{metric}_gap_hi"], row


def interval(value, lo, hi, digits=3):
    return f"{value:+.{digits}f} [{lo:+.{digits}f}, {hi:+.{digits}f}]"


def methods_in(results):
    seen = []
    for r in results:
        if r["method"] not in seen:
            seen.append(r["method"])
    return seen


# -- dut_cv4: the headline, correct metrics, the ablation, the predictive distribution ---------------------------

def protocol_note(data) -> str:
    """What the stamped command measured, when it is not the default fit on every window: said on every page
    and in the README, so that a quick run is never read as the default model's figures."""
    command = data["commands"][0]
    notes = []
    if "--fit-method block-descent" in command:
        notes.append("each fold fitted by the paper's block descent, not the default SVI-MAP route")
    if '"scale_classes": 1' in command:
        notes.append("the paper's model with one random walk, not the default scale classes")
    every = re.search(r"--every (\d+)", command)
    if every and every.group(1) != "1":
        notes.append(f"scored on every {every.group(1)}th pedestrian-window only")
    if not notes:
        return ""
    if len(notes) == 1 and every:        # the default model on a subsample of the windows
        return ("**Protocol of this run:** " + notes[0] + " (the default model and fit). Every window: "
                "`.venv/bin/python benchmarks/dut_cv4.py` without `--every`.")
    return ("**Protocol of this run:** " + "; ".join(notes) + ". The default model's figures come from "
            "`.venv/bin/python benchmarks/dut_cv4.py` without `--quick`.")


def headline_table(data) -> list[str]:
    """One row per method at 5 s on all and interacting windows: the point forecast's error (the distance of
    the samples' weighted mean; for CV its one path), the paper's E[d], and the scores of the whole predictive
    (energy, NLL, cov50, cov90). Shared by the README and the headline page."""
    res = data["results"]

    def both(m, metric, f):
        return f"{cell(res, m, 'all', metric, 5.0):{f}} / {cell(res, m, 'interacting', metric, 5.0):{f}}"

    lines = ["| method | mean path's error (m) | E[d] (m) | energy (m) | NLL (nats) | cov50 | cov90 |",
             "|---|---|---|---|---|---|---|"]
    for m in [m for m in ["cv", "cv-gauss", "cv-recent-gauss", "kalman-cv", "osp"] if m in methods_in(res)]:
        point = m == "cv"
        cov = ["0 / 0 (a point)" if point else both(m, metric, ".3f") for metric in ("cov50", "cov90")]
        lines.append(f"| {LABEL[m]} | {both(m, 'mean_d', '.3f')} | {both(m, 'ed', '.3f')} | "
                     f"{both(m, 'energy', '.3f')} | {both(m, 'nll', '.0f' if point else '.2f')} | {cov[0]} | {cov[1]} |")
    return lines


def headline_sentence(data) -> str:
    res, cmp_ = data["results"], data["compare"]
    at5 = lambda m, metric, s="all": cell(res, m, s, metric, 5.0)                      # noqa: E731
    baselines = [m for m in ["cv-gauss", "cv-recent-gauss", "kalman-cv"] if m in methods_in(res)]
    best = min(baselines, key=lambda m: at5(m, "energy"))
    text = (f"At 5 s on all {n_of(res, 'all'):,} pedestrian-windows ({n_of(res, 'interacting'):,} interacting), "
            f"OSP's mean path is {at5('osp', 'mean_d'):.3f} m from the truth against CV's "
            f"{at5('cv', 'mean_d'):.3f} m ({at5('osp', 'mean_d', 'interacting'):.3f} against "
            f"{at5('cv', 'mean_d', 'interacting'):.3f} m on interacting windows). As a distribution, its energy "
            f"score is {at5('osp', 'energy'):.3f} m against {at5(best, 'energy'):.3f} m for the best probabilistic "
            f"baseline, {best}")
    if any(r["b"] == best for r in cmp_):
        e, lo, hi, row = gap(cmp_, "osp", best, "all", "energy")
        text += (f" (gap {interval(e, lo, hi)} m, 95 % BCa interval over clips; OSP lower in "
                 f"{row['clips_a_better_energy']} of {row['clips']} clips)")
    return text + (". E[d] rewards a forecast for collapsing to a point ([metrics](docs/metrics.md)): CV's one "
                   f"path scores {at5('cv', 'ed'):.3f} m on it and OSP's samples {at5('osp', 'ed'):.3f} m.")


def render_headline(data) -> str:
    return "\n".join([
        "The correct metrics, leave-clips-out (`--params cv:4`: each of 4 folds of clips predicted with "
        "parameters fitted on the other three), at 5 s, all / interacting windows. The point forecast's error "
        "(the distance of the samples' weighted mean), the paper's E[d], and the scores of the whole predictive "
        "distribution: energy, NLL and the coverage of its 50 % and 90 % regions ([metrics](../metrics.md)).", "",
        common.provenance(data), "", protocol_note(data), "", *headline_table(data), "",
        headline_sentence(data).replace("(docs/metrics.md)", "(../metrics.md)"), ""])


def render_correct_metrics(data) -> str:
    res, cmp_ = data["results"], data["compare"]
    out = ["Every method under the correct metrics, leave-clips-out (`--params cv:4`). E[d] and RMSE in m at "
           "1..5 s; ADE / FDE of the weighted mean; minADE / minFDE the best of the 100 samples.", "",
           common.provenance(data), "", protocol_note(data), ""]
    for subset in ["all", "interacting", "non-interacting", "single-vehicle"]:
        out += [f"**{subset}** ({n_of(res, subset):,} pedestrian-windows)", "",
                "| method | E[d] 1..5 s | RMSE 1..5 s | ADE / FDE | minADE / minFDE |", "|---|---|---|---|---|"]
        for m in methods_in(res):
            ade, fde, min_ade, min_fde = (cell(res, m, subset, k, 5.0) for k in ("ade", "fde", "min_ade", "min_fde"))
            out.append(f"| {LABEL[m]} | {common.row(cell(res, m, subset, 'ed'))} | "
                       f"{common.row(cell(res, m, subset, 'rmse'))} | {ade:.3f} / {fde:.3f} | "
                       f"{min_ade:.3f} / {min_fde:.3f} |")
        out.append("")
    out += ["OSP minus CV, E[d] (m), 95 % bootstrap intervals over clips:", "",
            "| subset | 1 s | 2 s | 3 s | 4 s | 5 s |", "|---|---|---|---|---|---|"]
    for subset in ["all", "interacting"]:
        out.append(f"| {subset} | " + " | ".join(interval(*gap(cmp_, "osp", "cv", subset, "ed", h)[:3])
                                                  for h in HORIZONS) + " |")
    return "\n".join(out + ["", headline_sentence(data).replace("(docs/metrics.md)", "(../metrics.md)"), ""])


def render_ablation(data) -> str:
    res, cmp_ = data["results"], data["compare"]
    out = ["Do the vehicles help? `osp` against `osp-no-vehicles`: the same sampler, parameters and windows with "
           "every vehicle removed, and `osp-av`, given the vehicles' true future. Leave-clips-out "
           "(`--params cv:4`).", "", common.provenance(data), "", protocol_note(data), "",
           "| subset (n) | method | E[d] 1..5 s | RMSE 1..5 s | NLL 1..5 s |", "|---|---|---|---|---|"]
    for subset in ["all", "interacting", "non-interacting", "single-vehicle"]:
        for m in ["osp-no-vehicles", "osp", "osp-av"]:
            out.append(f"| {subset} ({n_of(res, subset):,}) | {LABEL[m]} | {common.row(cell(res, m, subset, 'ed'))} "
                       f"| {common.row(cell(res, m, subset, 'rmse'))} | {common.row(cell(res, m, subset, 'nll'), 2)} |")
    out += ["", "OSP minus OSP without vehicles at 5 s, 95 % bootstrap intervals over clips (BCa for energy and NLL):",
            "", "| subset | E[d] (m) | energy (m) | NLL (nats) | clips where OSP has the lower E[d] |",
            "|---|---|---|---|---|"]
    for subset in ["all", "interacting"]:
        ed = gap(cmp_, "osp", "osp-no-vehicles", subset, "ed")
        out.append(f"| {subset} | {interval(*ed[:3])} | "
                   f"{interval(*gap(cmp_, 'osp', 'osp-no-vehicles', subset, 'energy')[:3])} | "
                   f"{interval(*gap(cmp_, 'osp', 'osp-no-vehicles', subset, 'nll')[:3], digits=2)} | "
                   f"{ed[3]['clips_a_better']} of {ed[3]['clips']} |")
    def verdict(metric):
        lo, hi = gap(cmp_, "osp", "osp-no-vehicles", "interacting", metric)[1:3]
        if hi < 0:
            return "lower with the vehicles, and the interval excludes zero"
        if lo > 0:
            return "higher with the vehicles (they hurt), and the interval excludes zero"
        return "not significantly different across clips (the interval includes zero)"
    return "\n".join(out + ["", f"On interacting windows at 5 s, OSP's E[d] is {verdict('ed')}; its energy score "
                                 f"is {verdict('energy')}; its NLL is {verdict('nll')}.", ""])


def predictive_tables(data, methods, subsets) -> list[str]:
    res = data["results"]
    out = []
    for subset in subsets:
        out += [f"**{subset}** ({n_of(res, subset):,} pedestrian-windows), at 1..5 s", "",
                "| method | energy (m) | cov50 | cov90 | NLL (nats) | mean_d (m) |", "|---|---|---|---|---|---|"]
        for m in methods:
            out.append(f"| {LABEL[m]} | {common.row(cell(res, m, subset, 'energy'))} | "
                       f"{common.row(cell(res, m, subset, 'cov50'))} | {common.row(cell(res, m, subset, 'cov90'))} | "
                       f"{common.row(cell(res, m, subset, 'nll'), 2)} | {common.row(cell(res, m, subset, 'mean_d'))} |")
        out.append("")
    if "compare" in data:
        others = [r["b"] for r in data["compare"] if r["subset"] == subsets[0] and r["horizon_s"] == 5.0]
        out += ["OSP minus each other method at 5 s, 95 % BCa intervals over clips:", "",
                "| subset | other | energy (m) | NLL (nats) | clips where OSP has the lower energy |",
                "|---|---|---|---|---|"]
        for subset in subsets:
            for b in others:
                en = gap(data["compare"], "osp", b, subset, "energy")
                out.append(f"| {subset} | {b} | {interval(*en[:3])} | "
                           f"{interval(*gap(data['compare'], 'osp', b, subset, 'nll')[:3], digits=2)} | "
                           f"{en[3]['clips_a_better_energy']} of {en[3]['clips']} |")
        out.append("")
    return out


def render_predictive(data) -> str:
    return "\n".join([
        "The whole predictive distribution, leave-clips-out (`--params cv:4`): the energy score and the NLL "
        "(proper scores), the coverage of the 50 % and 90 % highest-density regions (calibrated: 0.50 and "
        "0.90) and `mean_d`, the distance of the samples' weighted mean. `cv-gauss` and `cv-recent-gauss` are "
        "the point forecasts plus an isotropic Gaussian whose sd per step is fitted on the training clips; "
        "`kalman-cv` samples its own posterior predictive.", "",
        common.provenance(data), "", protocol_note(data), "",
        *predictive_tables(data, PROBABILISTIC, ["all", "interacting"])])


# -- presets: the published parameter sets under correct metrics --------------------------------------------------

def render_presets(data) -> str:
    res = data["results"]
    out = ["The original code's parameter sets (no fitting here) under the correct metrics, with this "
           "project's sampler (`osp`, the posterior predictive) and the original one (`osp-compat`), against CV. "
           "The mean path's error is the distance of the samples' weighted mean to the truth.", "",
           common.provenance(data), "",
           "| subset (n) | method | parameters | E[d] 1..5 s | RMSE 1..5 s | mean path's error 5 s | energy 5 s | "
           "NLL 5 s |", "|---|---|---|---|---|---|---|---|"]
    for subset in ["all", "interacting"]:
        for r in [r for r in res if r["subset"] == subset and r["horizon_s"] == 5.0]:
            m, p = r["method"], r["params"]
            out.append(f"| {subset} ({r['n']:,}) | {LABEL[m]} | {'–' if m == 'cv' else p} | "
                       f"{common.row(cell(res, m, subset, 'ed', params=p))} | "
                       f"{common.row(cell(res, m, subset, 'rmse', params=p))} | {r['mean_d']:.3f} | "
                       f"{r['energy']:.3f} | {r['nll']:.2f} |")
    at5 = lambda m, metric: cell(res, m, "all", metric, 5.0, params="anderson2020-ind")      # noqa: E731
    than = lambda a, b: "worse than" if a > b else "better than"                              # noqa: E731
    cv, compat, osp = at5("cv", "ed"), at5("osp-compat", "ed"), at5("osp", "mean_d")
    return "\n".join(out + ["", f"On all windows at 5 s with the inD preset, the original sampler (the paper's "
                                 f"OSP) has E[d] {compat:.3f} m, {than(compat, cv)} CV's {cv:.3f} m once the "
                                 f"metric is correct; with this project's sampler the mean path is {osp:.3f} m from "
                                 f"the truth, {than(osp, cv)} CV.", ""])


# -- the registry ------------------------------------------------------------------------------------------------

def registry() -> dict:
    """script (JSON name) -> {page: (title, render)}."""
    import forms
    import inference_table
    import nuts_agreement
    import paper_tables
    import places
    import recovery
    import sbc
    import speed
    return {
        paper_tables.NAME: paper_tables.PAGES,
        "presets": {"presets": ("The published parameters, measured correctly", render_presets)},
        "dut_cv4": {"headline": ("Headline: OSP against CV", render_headline),
                    "correct_metrics": ("Correct metrics", render_correct_metrics),
                    "ablation": ("The ablation: do the vehicles help?", render_ablation),
                    "predictive": ("The predictive distribution", render_predictive)},
        places.NAME: places.PAGES,
        forms.NAME: forms.PAGES,
        recovery.NAME: recovery.PAGES,
        speed.NAME: speed.PAGES,
        nuts_agreement.NAME: nuts_agreement.PAGES,
        inference_table.NAME: inference_table.PAGES,
        sbc.NAME: sbc.PAGES,
    }


README_START, README_END = "<!-- headline: benchmarks/pages.py writes this table from docs/results/dut_cv4.json -->", \
    "<!-- headline end -->"
INFERENCE_START, INFERENCE_END = \
    "<!-- inference: benchmarks/pages.py writes this table from docs/results/inference_table.json -->", \
    "<!-- inference end -->"


def headline_body() -> list[str]:
    """The README's headline block: ``dut_cv4.json``'s table, its sentence and provenance."""
    data = common.read("dut_cv4")
    return (["Not yet measured: run `.venv/bin/python benchmarks/dut_cv4.py`."] if data is None else
            [*headline_table(data), "", headline_sentence(data), protocol_note(data),
             f"(`benchmarks/dut_cv4.py` at commit `{data['version']}`; the command is on the results page.)"])


def inference_body() -> list[str]:
    """The README's inference block: ``inference_table.json``'s rows over both window sets."""
    import inference_table
    data = common.read(inference_table.NAME)
    if data is None:
        return ["Not yet measured: run `PYTHONPATH=$PWD .venv/bin/python benchmarks/inference_table.py`."]
    import sbc
    sbc_data = common.read(sbc.NAME)
    return [*inference_table.table(data["rows"], sbc_p=sbc.min_p(sbc_data)), "",
            f"(`benchmarks/inference_table.py` at commit `{data['version']}`, parameters `{data['params']}`; the "
            "windows, the columns and the command are on [the results page](docs/results/inference_table.md).)",
            *([] if sbc_data is None else ["", sbc.sentence(sbc_data)])]


PLACES_START, PLACES_END = "<!-- places: benchmarks/pages.py writes this table from docs/results/places.json -->", \
    "<!-- places end -->"


def places_body() -> list[str]:
    """The README's new-places block: ``places.json``'s summary of OSP per protocol and subset."""
    import places
    data = common.read(places.NAME)
    if data is None or "runs" not in data:
        return ["Not yet measured with both protocols: run `.venv/bin/python benchmarks/places.py`."]
    return [*places.summary(data), "", protocol_note(data).replace("dut_cv4.py", "places.py"),
            f"(`benchmarks/places.py` at commit `{data['version']}`; every method's table, the BCa intervals and the "
            "calibration figures are on [the results page](docs/results/places.md).)"]


README_BLOCKS = ((README_START, README_END, headline_body), (INFERENCE_START, INFERENCE_END, inference_body),
                 (PLACES_START, PLACES_END, places_body))


def block_pattern(start: str, end: str) -> re.Pattern:
    return re.compile(re.escape(start) + ".*?" + re.escape(end), re.S)


def readme_blocks(readme: str) -> str:
    """The README with its generated blocks (the headline, the inference table) re-rendered from their JSON."""
    for start, end, body in README_BLOCKS:
        found = block_pattern(start, end).search(readme)
        if found:
            readme = readme[:found.start()] + "\n".join([start, "", *body(), "", end]) + readme[found.end():]
    return readme


def without_blocks(text: str) -> str:
    """``text`` without the README's generated blocks (their figures are measured, not hand-written)."""
    for start, end, _ in README_BLOCKS:
        text = block_pattern(start, end).sub("", text)
    return text


def rendered() -> dict[Path, str]:
    """Every generated file and its text: the results pages and the README (its generated blocks re-rendered)."""
    texts = {}
    for json_name, pages in registry().items():
        texts.update(common.page_texts(pages, json_name))
    readme = common.ROOT / "README.md"
    texts[readme] = readme_blocks(readme.read_text())
    return texts


def render_all() -> list[Path]:
    """Write every generated file (only those whose text changed)."""
    written = []
    for path, text in rendered().items():
        if not path.exists() or path.read_text() != text:
            path.write_text(text)
            written.append(path)
    return written
