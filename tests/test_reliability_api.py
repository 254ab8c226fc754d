"""Reliability, round two, the Python API (issue 27): every entry taking a table checks it as ``load`` does (one
``validate``), and every public entry refuses a bad argument with a TypeError or ValueError naming it, before any
work. Property tests: whatever DataFrame ``make_windows`` is given, it returns Windows or raises one of those."""
from __future__ import annotations

import json
import re

import numpy as np
import pandas as pd
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from inference import PredictConfig, forecast, predict
from osp_pyro.data import DataError, Windows, load, make_live_windows, make_windows, validate
from osp_pyro.data.table import CORE_COLUMNS
from osp_pyro.params import OSPParams, get_params


def scene_table(n_frames: int = 100, vehicle_frames=None) -> pd.DataFrame:
    """Clip c: pedestrian 0 walking (frames 0..n-1), vehicle 1 driving at 5 m/s (``vehicle_frames``, default all)."""
    vf = range(n_frames) if vehicle_frames is None else vehicle_frames
    rows = [("c", f, 0, "pedestrian", 1.0 + 0.1 * f, 2.0) for f in range(n_frames)]
    rows += [("c", f, 1, "vehicle", -20.0 + 0.5 * f, 6.0) for f in vf]
    t = pd.DataFrame(rows, columns=["clip", "frame", "agent_id", "agent_type", "x", "y"])
    return t.sort_values(["frame", "agent_id"]).reset_index(drop=True)


def raises(exc, call, *patterns) -> str:
    with pytest.raises(exc) as info:
        call()
    for p in patterns:
        assert re.search(p, str(info.value)), f"{p!r} not in: {info.value}"
    return str(info.value)


# -- PredictConfig and predict ---------------------------------------------------------------------------------

@pytest.mark.parametrize("kwargs, exc, name", [
    (dict(n_samples=0), ValueError, "n_samples"), (dict(n_samples=-5), ValueError, "n_samples"),
    (dict(n_samples=2.5), TypeError, "n_samples"), (dict(n_samples=True), TypeError, "n_samples"),
    (dict(n_samples=100_000), ValueError, "n_samples"), (dict(seed=2 ** 70), ValueError, "seed"),
    (dict(seed=-1), ValueError, "seed"), (dict(seed="0"), TypeError, "seed"),
    (dict(vehicles="plan"), ValueError, "vehicles"), (dict(options=[1]), TypeError, "options"),
])
def test_predict_config_names_the_field(kwargs, exc, name):
    raises(exc, lambda: PredictConfig(**kwargs), rf"PredictConfig: {name}")


def test_predict_config_limit_is_the_noise_bank_and_the_cli_bound():
    from inference.cli.args import MAX_SAMPLES as CLI_MAX
    from inference.types import MAX_SAMPLES
    from inference.util.noise import BANK_ROWS
    assert MAX_SAMPLES == BANK_ROWS == CLI_MAX
    assert PredictConfig(n_samples=MAX_SAMPLES, seed=2 ** 63 - 1).n_samples == MAX_SAMPLES


@pytest.fixture(scope="module")
def windows():
    return make_windows(scene_table())


def test_predict_checks_every_argument_first(windows):
    P = get_params("anderson2020-ind")
    raises(TypeError, lambda: predict("osp", scene_table(), P), r"predict: windows", r"make_windows")
    raises(TypeError, lambda: predict("osp", windows, {"u": [0.5]}), r"predict: params", "dict")
    raises(TypeError, lambda: predict("osp", windows, P, {"n_samples": 5}), r"predict: config")
    raises(ValueError, lambda: predict("ospx", windows, P), r"predict: method 'ospx'")
    raises(TypeError, lambda: predict(3, windows, P), r"predict: method")
    raises(TypeError, lambda: get_params(None), r"get_params: name_or_path", "NoneType")
    # a preset name is taken where OSPParams is, as forecast takes it
    assert predict("osp", windows, "anderson2020-ind", PredictConfig(n_samples=4)).samples.shape[1] == 4


def test_forecast_checks_every_argument_first(windows):
    P = get_params("anderson2020-ind")
    raises(TypeError, lambda: forecast("plan.csv", P), r"forecast: data")
    raises(ValueError, lambda: forecast(windows, P, chunk_size=0), r"forecast: chunk_size")
    raises(TypeError, lambda: forecast(windows, P, config=dict(n_samples=3)), r"forecast: config")
    twice = pd.concat([scene_table(), scene_table().iloc[[5]]])
    raises(DataError, lambda: forecast(twice, P), r"clip c, agent \d, frame \d+: duplicate \(agent, frame\) row")


# -- one table check: validate, run by load and by every entry taking a DataFrame --------------------------------

def test_a_duplicate_row_is_refused_not_overwritten():
    t = scene_table()
    moved = pd.concat([t, t.iloc[[5]].assign(x=t.iloc[5].x + 50)]).reset_index(drop=True)
    for entry in (make_windows, lambda d: make_live_windows(d, at="last"), lambda d: validate(d, "t", CORE_COLUMNS)):
        raises(DataError, lambda entry=entry: entry(moved), r"clip c, agent \d+, frame \d+: duplicate \(agent, frame\) row")


@pytest.mark.parametrize("kind", ["Pedestrian", "car", "ped"])
def test_an_unknown_agent_type_is_refused_not_dropped(kind):
    t = scene_table()
    t.loc[t["agent_id"] == 0, "agent_type"] = kind
    raises(DataError, lambda: make_windows(t), rf"unknown agent_type '{kind}'", "pedestrian, vehicle, bicycle")


@pytest.mark.parametrize("column, value, pattern", [
    ("frame", 0.5, r"frame 0.5 is not a whole number"), ("x", np.inf, r"non-finite x"),
    ("x", "a", r"column 'x' holds object values"), ("frame", -3, r"negative frame"),
])
def test_bad_cells_are_refused(column, value, pattern):
    t = scene_table()
    t[column] = t[column].astype(object if isinstance(value, str) else float)
    t.loc[3, column] = value
    raises(DataError, lambda: make_windows(t), pattern)


def test_a_gap_says_how_long_it_is():
    t = scene_table()
    t.loc[t["frame"] > 50, "frame"] += 10 ** 6
    raises(DataError, lambda: make_windows(t), r"track has a gap of 1000000 frame\(s\) after frame 50 "
                                                  r"\(next frame 1000051\)")


def test_make_windows_refuses_what_is_not_a_table():
    raises(TypeError, lambda: make_windows("now.csv"), "make_windows: table", "str")
    raises(DataError, lambda: make_windows(scene_table().drop(columns="agent_type")), r"missing column")


def test_live_table_summarised_not_refused():
    """A table of 3 s: no evaluation window (NoWindows, a DataError), live windows at its last frame."""
    from osp_pyro.data import NoWindows
    short = scene_table(30)
    raises(NoWindows, lambda: make_windows(short), r"no pedestrian is present in 80 consecutive frames",
           "make_live_windows")
    assert len(make_live_windows(short)) == 1


# -- live windows: the vehicle plan and the exclusions ---------------------------------------------------------

def test_a_vehicle_seen_in_only_some_observed_frames_is_listed():
    """A moving vehicle in 26 of the 30 observed frames, gone at the last one: dropped and said."""
    t = scene_table(100, vehicle_frames=range(0, 96))
    w = make_live_windows(t, at=99)
    ex = w.exclusions
    assert (w.vehicle_mask.sum() == 0) and ((ex["agent_type"] == "vehicle") & (ex["n_agents"] == 1)).any(), ex
    assert "only some of the 30 observed frames" in " ".join(ex["reason"])


def plan(t: pd.DataFrame, end: int, shift=0.0, scale=1.0) -> pd.DataFrame:
    frames = np.arange(end + 1, end + 51)
    return pd.DataFrame({"clip": "c", "frame": frames, "agent_id": 1, "agent_type": "vehicle",
                         "x": (-20.0 + 0.5 * frames) * scale + shift, "y": 6.0 * scale})


def test_vehicle_future_is_checked_as_a_table():
    t = scene_table(80)
    assert make_live_windows(t, at=79, vehicle_future=plan(t, 79)).has_vehicle_future
    raises(TypeError, lambda: make_live_windows(t, at=79, vehicle_future="plan.csv"),
           r"make_live_windows: vehicle_future must be a table", "str")
    half = plan(t, 79).astype({"frame": float})
    half.loc[0, "frame"] = 80.5
    raises(DataError, lambda: make_live_windows(t, at=79, vehicle_future=half), r"vehicle_future.*frame 80.5 is not "
                                                                                r"a whole number")
    raises(DataError, lambda: make_live_windows(t, at=79, vehicle_future=plan(t, 79, shift=1000.0)),
           r"vehicle_future clip c, agent 1, frame 80: the plan starts 1000 m from")
    raises(DataError, lambda: make_live_windows(t, at=79, vehicle_future=plan(t, 79, scale=1000.0)),
           r"agent 1, frame 80: the plan starts .* m from .*other units")


# -- parameter files ---------------------------------------------------------------------------------------------

def test_a_duplicate_json_key_is_refused_and_a_bom_read_past(tmp_path):
    path = tmp_path / "p.json"
    get_params("anderson2020-ind").to_json(path)
    text = path.read_text()
    (tmp_path / "twice.json").write_text(text.replace("{", '{"sigma_v": 9.0, ', 1))
    raises(ValueError, lambda: OSPParams.load(tmp_path / "twice.json"), r"twice.json: key\(s\) \['sigma_v'\] given "
                                                                         r"more than once")
    (tmp_path / "bom.json").write_bytes(b"\xef\xbb\xbf" + text.encode())
    assert OSPParams.load(tmp_path / "bom.json") == OSPParams.load(path)


def test_a_near_equal_dt_is_no_mismatch():
    P = get_params("anderson2020-ind")
    P.check_dt(0.1 * (1 + 1e-8))                         # float noise of a frame rate: accepted
    msg = raises(ValueError, lambda: P.check_dt(0.1 + 1e-3), r"dt = 0.1 s but the data has dt = 0.101 s")
    assert "0.1 s but the data has dt = 0.1 s" not in msg


# -- properties: the API's table entry, as the loaders' ------------------------------------------------------------

cells = st.one_of(st.integers(-3, 120), st.floats(allow_nan=True, allow_infinity=True, width=32),
                  st.sampled_from(["pedestrian", "vehicle", "bicycle", "Pedestrian", "car", "", None, True]))


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(edits=st.lists(st.tuples(st.integers(0, 179), st.sampled_from(["clip", "frame", "agent_id", "agent_type",
                                                                      "x", "y"]), cells), max_size=4),
       drop=st.lists(st.integers(0, 179), max_size=5), extra=st.integers(0, 3))
def test_property_make_windows_on_edited_tables(edits, drop, extra):
    """Any edit of a valid table: Windows whose positions are the table's, or a ValueError / TypeError."""
    t = scene_table(90).astype({c: object for c in CORE_COLUMNS})
    for row, col, value in edits:
        t.at[row, col] = value
    t = t.drop(index=[r for r in drop if r in t.index])
    t = pd.concat([t, t.iloc[:extra]]) if extra else t
    t = t.infer_objects()
    try:
        w = make_windows(t)
    except (ValueError, TypeError):
        return
    assert isinstance(w, Windows) and torch.isfinite(w.observed).all() and torch.isfinite(w.future).all()
    ped = t[t["agent_type"] == "pedestrian"]
    first = w.index.iloc[0]
    rows = ped[(ped["clip"] == first["clip"]) & (ped["agent_id"] == first["agent_id"])].set_index("frame")
    assert float(rows.loc[first["start_frame"], "x"]) == float(w.observed[0, 0, 0])


@settings(max_examples=40, deadline=None)
@given(n=st.integers(1, 120), types=st.lists(st.sampled_from(["pedestrian", "vehicle", "bicycle"]), min_size=1,
                                                max_size=4), at=st.one_of(st.just("last"), st.integers(0, 130)))
def test_property_live_windows_on_valid_tables(n, types, at):
    """Valid tables of any length and mix: live windows or a ValueError (none to predict), never another error;
    and every agent seen in the observed frames is used or listed among the exclusions."""
    rows = [("c", f, i, kind, 0.3 * f * (kind == "vehicle") + i, 1.0 + 0.02 * f) for i, kind in enumerate(types)
            for f in range(n)]
    t = pd.DataFrame(rows, columns=["clip", "frame", "agent_id", "agent_type", "x", "y"])
    try:
        w = make_live_windows(t, at=at)
    except ValueError:
        return
    end = n - 1 if at == "last" else at
    count = lambda kind: int(w.exclusions.loc[w.exclusions["agent_type"] == kind, "n_agents"].sum())
    # every track spans frames 0..n-1: a pedestrian at the last observed frame is predicted or listed
    assert len(w) + count("pedestrian") == types.count("pedestrian") * (end <= n - 1)
    # a vehicle seen in the observed frames (all move at 0.3 m/frame = 3 m/s) is used or listed
    seen = end - 29 <= n - 1
    assert int(w.vehicle_mask.sum()) + count("vehicle") == types.count("vehicle") * seen
    assert count("bicycle") == types.count("bicycle") * (end <= n - 1)


def test_load_and_make_windows_share_the_check(tmp_path):
    """A table written by load reads back and passes validate unchanged (load runs it on what it read)."""
    t = scene_table().assign(t=lambda d: d["frame"] * 0.1, heading=np.nan, speed=np.nan, source_id=lambda d: d["agent_id"])
    path = tmp_path / "now.csv"
    t.to_csv(path, index=False)
    back = load(path, "table", 10)
    assert validate(back) is back and len(make_windows(back)) == len(make_windows(t))
    assert json.loads(json.dumps(make_windows(back).summary())) == make_windows(t).summary()
