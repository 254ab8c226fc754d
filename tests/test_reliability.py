"""Bad input is refused with an error that says where: loaders, parameter files, the model API.

One test per case of ``docs/errors.md``: each asserts the exception type and that the message names the
file (and line, column) or the field / argument. Then property-based tests: whatever bytes or table a
file holds, a loader returns a valid canonical table or raises DataError, never another exception.
All inputs are small files written here (no shared data needed).
"""
from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from osp_pyro.data import COLUMNS, DataError, load, make_windows, validate
from osp_pyro.model import osp_model
from osp_pyro.params import OSPParams, get_params

# --------------------------------------------------------------------------- small valid files

TT_HEADER = "frame_id,agent_id,x,y,type_id\n"
PED_HEADER = "id,frame,label,x_est,y_est,vx_est,vy_est\n"
VEH_HEADER = "id,frame,label,x_est,y_est,psi_est,vel_est\n"


def tt_lines():
    """A pedestrian (agent 0) and a vehicle (agent 1), 100 frames each: line 2 + i is row i."""
    return [f"{f},{a},{1.0 + 0.1 * f},{2.0 + a},{a}" for a in (0, 1) for f in range(100)]


def write(path: Path, text: str | bytes) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(text if isinstance(text, bytes) else text.encode())
    return path


def write_tt(tmp: Path, lines=None, header=TT_HEADER) -> Path:
    return write(tmp / "clip.txt", header + "\n".join(tt_lines() if lines is None else lines) + "\n")


def ped_lines():
    return [f"{i},{f},ped,{1.0 + 0.05 * f},{2.0 + i},0,0" for i in (0, 1) for f in range(1, 40)]


def veh_lines():
    return [f"3,{f},veh,{10.0 + 0.2 * f},5.0,0.0,5.0" for f in range(2, 30)]


def write_vci(folder: Path, ped=None, veh=None, veh_header=VEH_HEADER) -> dict[str, Path]:
    """One clip ``c1``; in the DUT layout when ``folder`` is ``<root>/data/trajectories_filtered``."""
    return {"ped": write(folder / "c1_traj_ped_filtered.csv", PED_HEADER + "\n".join(ped or ped_lines()) + "\n"),
            "veh": write(folder / "c1_traj_veh_filtered.csv", veh_header + "\n".join(veh or veh_lines()) + "\n")}


def write_ind(folder: Path, frame_rate=25.0, meta_rows=None) -> dict[str, Path]:
    """Recording 07: a pedestrian (track 0) and a car (track 1), 250 frames at 25 Hz."""
    tracks = "recordingId,trackId,frame,xCenter,yCenter,heading,xVelocity,yVelocity\n" + "".join(
        f"7,{t},{f},{1.0 + 0.05 * f},{2.0 + 5 * t},90.0,1.25,0.0\n" for t in (0, 1) for f in range(250))
    meta = "recordingId,trackId,class\n" + "".join(f"7,{t},{c}\n" for t, c in (meta_rows or [(0, "pedestrian"),
                                                                                         (1, "car")]))
    return {"tracks": write(folder / "07_tracks.csv", tracks),
            "meta": write(folder / "07_tracksMeta.csv", meta),
            "rec": write(folder / "07_recordingMeta.csv", f"recordingId,frameRate\n7,{frame_rate}\n")}


def raises(exc, call, *patterns) -> str:
    """Run ``call``, check it raises ``exc`` and that the message matches every regex; return the message."""
    with pytest.raises(exc) as info:
        call()
    msg = str(info.value)
    for pattern in patterns:
        assert re.search(pattern, msg), f"{pattern!r} not in: {msg}"
    return msg


def test_valid_files_load(tmp_path):
    """The fixtures above are valid: every failure below comes from the one corruption it makes."""
    assert len(load(write_tt(tmp_path / "tt"), "tt")) == 200
    write_vci(tmp_path / "vci")
    assert set(load(tmp_path / "vci", "vci", fps=25.0)["agent_type"]) == {"pedestrian", "vehicle"}
    write_vci(tmp_path / "dut" / "data" / "trajectories_filtered")
    assert load(tmp_path / "dut", "dut")["clip"].unique().tolist() == ["c1"]
    write_ind(tmp_path / "ind")
    assert len(make_windows(load(tmp_path / "ind", "ind"))) == 21


# --------------------------------------------------------------------------- loaders: the file, line and column

def test_tt_non_numeric_cell(tmp_path):
    lines = tt_lines()
    lines[6] = "6,0,abc,2.0,0"                                       # row 6 = line 8
    path = write_tt(tmp_path, lines)
    raises(DataError, lambda: load(path, "tt"), re.escape(f"file {path}, line 8, column 'x'"), "'abc' is not a number")


def test_tt_line_numbers_skip_blank_lines(tmp_path):
    """pandas skips blank lines; the line reported is still the file's."""
    lines = tt_lines()
    lines[3] = "3,0,1.3,oops,0"
    path = write(tmp_path / "clip.txt", TT_HEADER + "\n\n" + "\n".join(lines) + "\n")    # line 7
    raises(DataError, lambda: load(path, "tt"), re.escape(f"file {path}, line 7, column 'y'"))


def test_tt_bool_is_not_a_number(tmp_path):
    lines = [f"{f},0,True,2.0,0" for f in range(100)]
    path = write_tt(tmp_path, lines)
    raises(DataError, lambda: load(path, "tt"), re.escape(f"file {path}, line 2, column 'x'"), "True is not a number")


def test_tt_fractional_frame(tmp_path):
    lines = tt_lines()
    lines[10] = "10.5,0,2.0,2.0,0"
    path = write_tt(tmp_path, lines)
    raises(DataError, lambda: load(path, "tt"), re.escape(f"file {path}, line 12, column 'frame_id'"),
           "not a whole number")


def test_tt_huge_id(tmp_path):
    lines = tt_lines()
    lines[0] = "0,1e300,2.0,2.0,0"
    path = write_tt(tmp_path, lines)
    raises(DataError, lambda: load(path, "tt"), re.escape(f"file {path}, line 2, column 'agent_id'"), r"2\^53")


def test_tt_ragged_row(tmp_path):
    lines = tt_lines()
    lines[4] = "4,0,1.4,2.0,0,99"
    path = write_tt(tmp_path, lines)
    raises(DataError, lambda: load(path, "tt"),
           re.escape(f"file {path}, line 6: not a valid CSV table (Expected 5 fields, saw 6)"))


def test_tt_trailing_comma(tmp_path):
    """Rows wider than the header: pandas would take the first field as an index and shift every column."""
    path = write(tmp_path / "clip.txt", TT_HEADER + "".join(line + ",\n" for line in tt_lines()))
    raises(DataError, lambda: load(path, "tt"),
           re.escape(f"file {path}, line 2: more fields than the 5 of the header"))


def test_binary_file_renamed_csv(tmp_path):
    path = write(tmp_path / "clip.csv", b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR" + bytes(range(256)))
    raises(DataError, lambda: load(path, "tt"), re.escape(f"file {path}, line 3: binary data"))


def test_non_utf8_file(tmp_path):
    text = (TT_HEADER + "\n".join(tt_lines()) + "\n").encode()
    text = text.replace(b"0,0,1.0,", "0,0,1.0,\u00e9".encode("latin-1"), 1)     # line 2: é in Latin-1
    path = write(tmp_path / "clip.txt", text)
    raises(DataError, lambda: load(path, "tt"), re.escape(f"file {path}, line 2: not UTF-8 text (byte 0xe9)"))


def test_vci_non_numeric_heading(tmp_path):
    veh = veh_lines()
    veh[2] = "3,4,veh,10.8,5.0,north,5.0"
    files = write_vci(tmp_path, veh=veh)
    raises(DataError, lambda: load(tmp_path, "vci", fps=25.0),
           re.escape(f"file {files['veh']}, line 4, column 'psi_est'"))


def test_dut_vehicle_file_without_frame(tmp_path):
    files = write_vci(tmp_path / "data" / "trajectories_filtered", veh_header=VEH_HEADER.replace("frame", "time"))
    raises(DataError, lambda: load(tmp_path, "dut"), re.escape(f"file {files['veh']}"), r"missing column.*'frame'")


def test_dut_vehicle_non_numeric_frame(tmp_path):
    veh = veh_lines()
    veh[5] = "3,seven,veh,11.4,5.0,0.0,5.0"
    files = write_vci(tmp_path / "data" / "trajectories_filtered", veh=veh)
    raises(DataError, lambda: load(tmp_path, "dut"), re.escape(f"file {files['veh']}, line 7, column 'frame'"),
           "'seven' is not a number")


def test_ind_duplicate_track_in_meta(tmp_path):
    files = write_ind(tmp_path, meta_rows=[(0, "pedestrian"), (1, "car"), (1, "bicycle")])
    raises(DataError, lambda: load(tmp_path, "ind"), re.escape(f"file {files['meta']}, line 4, column 'trackId'"),
           r"track 1 is listed more than once \(lines 3, 4\)")


@pytest.mark.parametrize("fps", [1e-9, 0.4, 1001.0, float("inf")])
def test_vci_fps_bounded(tmp_path, fps):
    files = write_vci(tmp_path)
    raises(DataError, lambda: load(tmp_path, "vci", fps=fps), re.escape(f"file {files['ped']}"),
           re.escape("frame rate must be positive, in [0.5, 1000] Hz"))


def test_ind_frame_rate_bounded(tmp_path):
    files = write_ind(tmp_path, frame_rate=1e-9)
    raises(DataError, lambda: load(tmp_path, "ind"), re.escape(f"file {files['rec']}"),
           re.escape("frameRate must be positive, in [0.5, 1000] Hz"))


def test_folder_named_like_a_data_file_is_skipped(tmp_path):
    write_tt(tmp_path)
    (tmp_path / "notes.txt").mkdir()
    assert len(load(tmp_path, "tt")) == 200


# --------------------------------------------------------------------------- parameter files

def complete_params() -> dict:
    return json.loads(get_params("anderson2020-ind").to_json())


def without(*names):
    return lambda d: {k: v for k, v in d.items() if k not in names}


def setting(**changes):
    return lambda d: {**d, **changes}


PARAMS_FILE_CASES = {
    # name: (edit of a complete file's dict, or the file's raw text; patterns besides the file name)
    "empty object": ("{}", [r"missing field\(s\) \['u', 'beta', 'sigma_v', 'sigma_x', 'dt'\]",
                            r"the others default to u_max = 6 m, l = 2 m, min_vehicle_speed = 0.5 m/s"]),
    "no beta": (without("beta"), [r"missing field\(s\) \['beta'\]"]),
    "no u": (without("u"), [r"missing field\(s\) \['u'\]"]),
    "no dt": (without("dt"), [r"missing field\(s\) \['dt'\]"]),
    "negative l": (setting(l=-1.0), [re.escape("l = -1.0 is out of range: must be in [0, inf) m")]),
    "negative min_vehicle_speed": (setting(min_vehicle_speed=-0.5),
                                   [re.escape("min_vehicle_speed = -0.5 is out of range: must be in [0, inf) m/s")]),
    "negative alpha_u": (setting(alpha_u=-0.1), [re.escape("alpha_u = -0.1 is out of range: must be in (0, inf)")]),
    "sigma_v true": (setting(sigma_v=True), [re.escape("sigma_v must be a number in (0, inf) m/s"), r"True \(bool\)"]),
    "sigma_x string": (setting(sigma_x="0.05"), [re.escape("sigma_x must be a number in (0, inf) m"), "'0.05'"]),
    "u null": (setting(u=None), [r"u must be a list of numbers", "None"]),
    "u out of range": (setting(u=[0.0, 1.5, 0.0]), [re.escape("u[1] = 1.5 is out of range"), re.escape("[-1, 1]")]),
    "beta wrong length": (setting(beta=[0.0] * 6), [r"beta must have 1 \+ n_b\^2 entries", "got 6"]),
    "unknown field": (setting(sigma=0.1), [r"unknown parameter field\(s\) \['sigma'\]"]),
    "future_scales wrong length": (setting(velocity_scales=[1.0, 3.0], scale_probs=[0.5, 0.5], future_scales=[1.0]),
                                   [re.escape("future_scales must be empty or have one entry per scale class (2), got 1")]),
    "future_scales zero": (setting(future_scales=[0.0]), [re.escape("future_scales[0] = 0.0 is out of range")]),
    "ahead_scale_probs wrong length": (setting(velocity_scales=[1.0, 3.0], scale_probs=[0.5, 0.5],
                                               ahead_scale_probs=[1.0]),
                                       [re.escape("ahead_scale_probs must be empty or have one entry per scale class "
                                                  "(2), got 1")]),
    "ahead_scale_probs not a distribution": (setting(velocity_scales=[1.0, 3.0], scale_probs=[0.5, 0.5],
                                                     ahead_scale_probs=[0.5, 0.6]),
                                             [re.escape("ahead_scale_probs must sum to 1"), "got 1.1"]),
    "a JSON array": ("[0.1, 0.2]", [r"expected a JSON object", "got an array"]),
    "a JSON number": ("0.1", [r"expected a JSON object", "got a number"]),
    "not JSON": ('{"u": [1, 2,\n  "beta": }', [r", line 2, column 9: not valid JSON"]),
    "binary": (b"\x89PNG\r\n\x1a\n\x00\xff", [r"not UTF-8 text \(byte 0x89 at offset 0\)"]),
}


@pytest.mark.parametrize("name", list(PARAMS_FILE_CASES))
def test_params_file(tmp_path, name):
    content, patterns = PARAMS_FILE_CASES[name]
    text = json.dumps(content(complete_params())) if callable(content) else content
    path = write(tmp_path / "params.json", text)
    raises(ValueError, lambda: get_params(str(path)), re.escape(f"file {path}"), *patterns)


def test_params_file_complete_round_trip(tmp_path):
    params = get_params("anderson2020-dut")
    path = tmp_path / "params.json"
    params.to_json(path)
    assert get_params(str(path)) == params
    minimal = {k: complete_params()[k] for k in ("u", "beta", "sigma_v", "sigma_x", "dt")}
    assert OSPParams.load(write(tmp_path / "minimal.json", json.dumps(minimal))).l == 2.0   # documented default


def test_params_folder(tmp_path):
    raises(ValueError, lambda: get_params(str(tmp_path)), re.escape(f"file {tmp_path}: is a folder"))


def test_params_constructor_names_the_field():
    raises(ValueError, lambda: OSPParams(u=None), r"\bu must be a list of numbers")
    raises(ValueError, lambda: OSPParams(beta=3), r"\bbeta must be a list of numbers")
    raises(ValueError, lambda: OSPParams(dt=None), r"\bdt must be a number in \(0, inf\) s")
    raises(ValueError, lambda: OSPParams(grid_lo=2.0), re.escape("grid_hi = 1.6 must exceed grid_lo = 2.0"))


def test_params_check_dt():
    params = OSPParams()
    params.check_dt(0.1)
    params.check_dt(1 / 10)
    raises(ValueError, lambda: params.check_dt(0.04, "file clip.txt"),
           re.escape("parameters have dt = 0.1 s but file clip.txt has dt = 0.04 s"))


# --------------------------------------------------------------------------- model API: argument and shape

B, T_OBS, V = 2, 3, 1


def model_args(**changes):
    args = {"observed": torch.zeros(B, T_OBS, 2, dtype=torch.float64),
            "vehicles": torch.zeros(B, V, T_OBS + 2, 2, dtype=torch.float64),
            "vehicle_mask": torch.ones(B, V, dtype=torch.bool), "params": OSPParams(), "n_free": 2}
    return {**args, **changes}


def test_osp_model_valid_arguments_run():
    assert osp_model(**model_args()).shape == (B, 2, 2)


OSP_MODEL_CASES = {
    "n_free negative": (dict(n_free=-5), ValueError, r"n_free must be a whole number >= 0, got -5"),
    "n_free float": (dict(n_free=2.5), ValueError, r"n_free must be a whole number >= 0, got 2.5"),
    "num_samples 0": (dict(num_samples=0), ValueError, r"num_samples must be a whole number >= 1"),
    "observed 2-d": (dict(observed=torch.zeros(B, 2)), ValueError,
                     re.escape("observed must be a tensor [B, T_obs >= 1, 2] (float), got shape (2, 2)")),
    "observed 3 coordinates": (dict(observed=torch.zeros(B, T_OBS, 3)), ValueError, r"observed must be .* \(2, 3, 3\)"),
    "observed integer": (dict(observed=torch.zeros(B, T_OBS, 2, dtype=torch.long)), ValueError, r"torch.int64"),
    "observed numpy": (dict(observed=np.zeros((B, T_OBS, 2))), TypeError, r"observed must be a tensor .* ndarray"),
    "vehicles too short": (dict(vehicles=torch.zeros(B, V, T_OBS + 1, 2)), ValueError,
                           re.escape("vehicles must be a tensor [B=2, V, T >= T_obs + n_free = 5, 2]")),
    "vehicles wrong batch": (dict(vehicles=torch.zeros(B + 1, V, T_OBS + 2, 2)), ValueError,
                             r"vehicles .* \(3, 1, 5, 2\)"),
    "vehicle_mask wrong shape": (dict(vehicle_mask=torch.ones(B, V + 1, dtype=torch.bool)), ValueError,
                                 re.escape("vehicle_mask must be a tensor [B=2, V=1] (bool), got shape (2, 2)")),
    "mask wrong shape": (dict(mask=torch.ones(B, T_OBS + 1, dtype=torch.bool)), ValueError,
                         re.escape("mask must be a tensor [B=2] or [B=2, T_obs=3] (bool)")),
    "x0 wrong shape": (dict(observed=None, x0=torch.zeros(B, 3)), ValueError, r"x0 must be a tensor \[B, 2\]"),
    "params a dict": (dict(params={"u": [1.0]}), TypeError, r"params must be an OSPParams, got dict"),
}


@pytest.mark.parametrize("name", list(OSP_MODEL_CASES))
def test_osp_model_arguments(name):
    changes, exc, pattern = OSP_MODEL_CASES[name]
    raises(exc, lambda: osp_model(**model_args(**changes)), "^osp_model: ", pattern)


def test_make_windows_arguments(tmp_path):
    table = load(write_tt(tmp_path), "tt")
    assert len(make_windows(table)) == 21
    for kwargs, pattern in [({"n_obs": 0}, r"n_obs must be a whole number of 10 Hz frames >= 1, got 0"),
                            ({"n_pred": 2.5}, r"n_pred must be .* got 2.5"),
                            ({"stride": -1}, r"stride must be .* got -1"),
                            ({"min_vehicle_speed": -1.0},
                             re.escape("min_vehicle_speed must be a number in [0, inf) m/s")),
                            ({"min_vehicle_speed": True}, r"min_vehicle_speed .* got True")]:
        raises(ValueError, lambda: make_windows(table, **kwargs), "^make_windows: ", pattern)  # noqa: B023
    raises(DataError, lambda: make_windows(table.drop(columns="agent_type")), r"missing column.*'agent_type'")
    raises(TypeError, lambda: make_windows(table.to_numpy()), r"table must be a canonical table .* got ndarray")


def test_make_windows_refuses_a_clip_too_large_to_hold(tmp_path):
    path = write_tt(tmp_path, [f"{f},0,1.0,2.0,0" for f in range(80)] + ["1000000000,1,1.0,2.0,0"])
    raises(DataError, lambda: make_windows(load(path, "tt")), r"clip clip: 2 agents over 1000000001 frames",
           "split it into shorter clips")


# --------------------------------------------------------------------------- property-based: DataError or a valid table

# Each example writes a small file and loads it (a few ms, ~50 ms for a vci clip, which is resampled): the
# example counts keep the module at a few seconds (each property passed 1500 examples, 500 for vci, once).
PROPERTY = settings(max_examples=60, deadline=None, database=None, suppress_health_check=[HealthCheck.too_slow])


def assert_canonical(table: pd.DataFrame) -> None:
    assert list(table.columns) == COLUMNS and len(table) > 0
    validate(table)


def load_or_data_error(path: Path, fmt: str, **kwargs) -> pd.DataFrame | None:
    """The loaded table, checked canonical; None when the loader refused the input with a DataError."""
    try:
        table = load(path, fmt, **kwargs)
    except DataError as e:
        assert str(path) in str(e) or str(path.parent) in str(e), str(e)    # names the file (or its folder)
        return None
    assert_canonical(table)
    return table


# Cells a corrupted table may hold: in-range and out-of-range numbers, special values, text, blanks.
CELLS = st.one_of(
    st.integers(-3, 120).map(str),
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.sampled_from(["", "nan", "inf", "-inf", "NA", "abc", "1e400", "-1e300", "True", "False", " 3 ", "0x1f",
                     "9223372036854775808", "1,5", '"', "é", "\t"]),
)


def table_text(header: list[str], rows: list[list[str]]) -> str:
    return ",".join(header) + "\n" + "".join(",".join(r) + "\n" for r in rows)


@PROPERTY
@given(data=st.binary(max_size=400))
def test_property_tt_random_bytes(tmp_path_factory, data):
    path = tmp_path_factory.getbasetemp() / "bytes.txt"
    path.write_bytes(data)
    load_or_data_error(path, "tt")


@PROPERTY
@given(header=st.permutations(["frame_id", "agent_id", "x", "y", "type_id"]),
       rows=st.lists(st.lists(CELLS, min_size=4, max_size=6), min_size=0, max_size=25))
def test_property_tt_random_tables(tmp_path_factory, header, rows):
    path = tmp_path_factory.getbasetemp() / "table.txt"
    path.write_text(table_text(list(header), rows), encoding="utf-8")
    load_or_data_error(path, "tt")


@PROPERTY
@given(corrupt=st.lists(st.tuples(st.integers(0, 99), st.integers(0, 4), CELLS), max_size=3))
def test_property_tt_corrupted_cells(tmp_path_factory, corrupt):
    """A valid table with a few cells replaced: it loads, or the error names the line of a replaced cell."""
    rows = [line.split(",") for line in tt_lines()]
    for row, col, cell in corrupt:
        rows[row][col] = cell
    path = tmp_path_factory.getbasetemp() / "corrupted.txt"
    path.write_text(table_text(TT_HEADER.strip().split(","), rows), encoding="utf-8")
    try:
        table = load(path, "tt")
    except DataError as e:
        line = re.search(r", line (\d+)", str(e))
        if line:
            assert int(line.group(1)) - 2 in {r for r, _, _ in corrupt}, str(e)
        return
    assert_canonical(table)


@settings(PROPERTY, max_examples=30)
@given(ped=st.lists(st.lists(CELLS, min_size=7, max_size=7), min_size=1, max_size=20),
       veh=st.lists(st.lists(CELLS, min_size=7, max_size=7), min_size=1, max_size=20),
       fps=st.sampled_from([0.0, 1e-9, 0.5, 10.0, 23.98, 1000.0, 1e9]))
def test_property_vci_random_tables(tmp_path_factory, ped, veh, fps):
    folder = tmp_path_factory.getbasetemp() / "vci"
    write(folder / "c1_traj_ped_filtered.csv", table_text(PED_HEADER.strip().split(","), ped))
    write(folder / "c1_traj_veh_filtered.csv", table_text(VEH_HEADER.strip().split(","), veh))
    load_or_data_error(folder, "vci", fps=fps)


JSON_VALUES = st.recursive(st.none() | st.booleans() | st.floats() | st.integers() | st.text(max_size=5),
                           lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=5), inner,
                                                                                        max_size=4), max_leaves=10)


@PROPERTY
@given(edits=st.dictionaries(st.sampled_from(sorted(OSPParams.__dataclass_fields__) + ["beta_bias", "beta_grid"]),
                             JSON_VALUES, max_size=3),
       drop=st.sets(st.sampled_from(sorted(OSPParams.__dataclass_fields__)), max_size=2))
def test_property_params_files(tmp_path_factory, edits, drop):
    """A complete file with a few fields replaced by any JSON value or removed: OSPParams, or a ValueError
    naming the file (never a TypeError, KeyError, ...)."""
    content = {k: v for k, v in {**complete_params(), **edits}.items() if k not in drop}
    path = tmp_path_factory.getbasetemp() / "params.json"
    path.write_text(json.dumps(content))
    try:
        params = get_params(str(path))
    except ValueError as e:
        assert str(e).startswith(f"file {path}"), str(e)
        return
    assert isinstance(params, OSPParams)


# ------------------------------------------------------------------------------------------------------------
# The command line: every bad argument is exit 2 with one line naming it, before any work, and no output file
# ------------------------------------------------------------------------------------------------------------

def _cli(argv, capsys):
    from inference.cli.main import main
    try:
        code = main(argv)
    except SystemExit as e:                     # argparse's own errors exit through SystemExit
        code = e.code
    err = capsys.readouterr().err.strip().splitlines()
    return code, err


CLIP = "intersection_12.txt"


@pytest.mark.parametrize("args, names", [
    (["--samples", "0"], "--samples"), (["--samples", "-5"], "--samples"), (["--every", "0"], "--every"),
    (["--every", "-3"], "--every"), (["--chunk-size", "0"], "--chunk-size"), (["--seed", str(2 ** 70)], "--seed"),
    (["--options", "null"], "--options"), (["--options", "{bad"], "--options"), (["--method", ""], "--method"),
    (["--options", '{"dtype": "float16"}', "--method", "osp"], "dtype"),
    (["--options", '{"sampler": "nope"}', "--method", "osp"], "sampler"),
    (["--options", '{"m": -1}', "--method", "cv-recent"], "'m'"),
    (["--options", '{"refine_fraction": 5}', "--method", "osp"], "refine_fraction"),
    (["--options", '{"workers": 0}', "--method", "osp"], "workers"),
    (["--params", "cv:1"], "cv:1"), (["--params", "cv:foo"], "cv:foo"), (["--format", "nope"], "nope"),
])
def test_cli_refuses_bad_arguments(args, names, tmp_path, tt_dut, capsys):
    out = tmp_path / "r.csv"
    code, err = _cli(["evaluate", "--data", str(tt_dut / CLIP), "--no-progress", "--out", str(out), *args], capsys)
    assert code == 2 and len(err) == 1 and names in err[0] and "Traceback" not in err[0], err
    assert not out.exists()


def test_cli_bounds_the_frame_rate(tmp_path, data_root, capsys):
    out = tmp_path / "r.csv"
    code, err = _cli(["evaluate", "--data", str(data_root / "dut"), "--format", "dut", "--fps", "1e-9",
                      "--out", str(out)], capsys)
    assert code == 2 and len(err) == 1 and "frame rate" in err[0] and not out.exists(), err


@pytest.mark.parametrize("target", ["/proc/nope/x.csv", "DIR", "FILE/x.csv"])
def test_cli_refuses_an_unwritable_out_before_any_work(target, tmp_path, tt_dut, capsys):
    (tmp_path / "FILE").write_text("a file")
    out = {"DIR": str(tmp_path), "FILE/x.csv": str(tmp_path / "FILE" / "x.csv")}.get(target, target)
    code, err = _cli(["evaluate", "--method", "cv", "--data", str(tt_dut / CLIP), "--out", out], capsys)
    assert code == 2 and len(err) == 1 and "--out" in err[0], err


def test_cli_refuses_bad_parameter_files_and_folders(tmp_path, tt_dut, capsys):
    (tmp_path / "p.json").write_text("{}")
    for params in (str(tmp_path / "p.json"), str(tmp_path)):
        code, err = _cli(["evaluate", "--method", "osp", "--data", str(tt_dut / CLIP), "--params", params,
                          "--out", str(tmp_path / "r.csv")], capsys)
        assert code == 2 and len(err) == 1 and str(tmp_path) in err[0], err
    code, err = _cli(["fit", "--restarts", "0", "--out", str(tmp_path / "f.json")], capsys)
    assert code == 2 and "--restarts" in err[0] and not (tmp_path / "f.json").exists()


def test_cli_huge_coordinates_are_an_error_not_nan(tmp_path, tt_dut, capsys):
    lines = (tt_dut / CLIP).read_text().splitlines()
    rows = [lines[0]] + [",".join(f[:2] + [repr(float(f[2]) * 1e300), repr(float(f[3]) * 1e300), f[4]])
                         for f in (line.split(",") for line in lines[1:])]
    (tmp_path / "d").mkdir()
    (tmp_path / "d" / CLIP).write_text("\n".join(rows) + "\n")
    out = tmp_path / "r.csv"
    code, err = _cli(["evaluate", "--method", "osp", "--params", "anderson2020-ind", "--data", str(tmp_path / "d"),
                      "--no-progress", "--out", str(out)], capsys)
    assert code == 2 and "non-finite" in err[-1] and not out.exists(), err
