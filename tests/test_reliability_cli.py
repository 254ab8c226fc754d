"""Reliability, round two, the command line (issue 27): no user file lost, no silent switch, faults (SIGTERM, a
full disk) handled like Ctrl-C, one line and exit 2 (143 for SIGTERM) with no temporary path left; and its typed
configuration (issue 29): one dataclass per command holding every default."""
from __future__ import annotations

import argparse
import ast
import errno
import os
import signal
from pathlib import Path

import pandas as pd
import pytest

CLIP = "intersection_12.txt"
ROOT = Path(__file__).resolve().parent.parent


def cli(argv, capsys):
    from inference.cli.main import main
    try:
        code = main([str(a) for a in argv])
    except SystemExit as e:                     # argparse's own errors and --version exit through SystemExit
        code = e.code
    captured = capsys.readouterr()
    assert "Traceback" not in captured.err
    return code, captured.err.strip().splitlines(), captured.out


def leftovers(folder: Path) -> list[str]:
    return [p.name for p in folder.rglob("*") if "partial" in p.name or p.name.endswith(".old")]


@pytest.fixture
def table(tmp_path, tt_dut) -> Path:
    """One DUT clip as a table-format CSV (a user's file)."""
    from osp_pyro.data import load
    path = tmp_path / "now.csv"
    load(tt_dut / CLIP, "tt").to_csv(path, index=False)
    return path


# -- --out never loses a user's file -----------------------------------------------------------------------------

def test_out_onto_a_folder_that_is_not_a_zarr_store_is_refused(tmp_path, capsys):
    mine = tmp_path / "precious.zarr"
    mine.mkdir()
    (mine / "notes.txt").write_text("mine\n")
    code, err, _ = cli(["predict", "--no-progress", "--out", mine], capsys)
    assert code == 2 and len(err) == 1 and "not a zarr store" in err[0], err
    assert (mine / "notes.txt").read_text() == "mine\n"


def test_out_onto_the_input_is_refused(table, capsys):
    before = table.read_bytes()
    code, err, _ = cli(["predict", "--data", table, "--format", "table", "--fps", "10", "--out", table], capsys)
    assert code == 2 and len(err) == 1 and "is the input" in err[0], err
    assert table.read_bytes() == before


@pytest.mark.parametrize("command", ["evaluate", "predict"])
def test_out_onto_a_file_that_is_no_earlier_output_is_refused(command, tmp_path, tt_dut, capsys):
    mine = tmp_path / "notes.csv"
    mine.write_text("my,own\n1,2\n")
    code, err, _ = cli([command, "--data", tt_dut / CLIP, "--method", "cv", "--no-progress", "--out", mine], capsys)
    assert code == 2 and len(err) == 1 and "not an earlier osp-pyro output" in err[0], err
    assert mine.read_text() == "my,own\n1,2\n"


def test_evaluate_writes_parquet_and_replaces_its_own_earlier_output(tmp_path, tt_dut, capsys):
    out = tmp_path / "r.parquet"
    for _ in range(2):                          # the second run replaces the first's output: same kind
        code, err, _ = cli(["evaluate", "--data", tt_dut / CLIP, "--method", "cv", "--no-progress", "--out", out],
                           capsys)
        assert code == 0, err
    df = pd.read_parquet(out)
    assert list(df["method"].unique()) == ["cv"] and len(df) == 5 and not leftovers(tmp_path)
    code, err, _ = cli(["evaluate", "--data", tt_dut / CLIP, "--out", tmp_path / "r.txt"], capsys)
    assert code == 2 and ".csv or .parquet" in err[0]


def test_evaluate_calibration_onto_a_folder_is_refused_before_any_work(tmp_path, tt_dut, capsys):
    folder = tmp_path / "ev"
    folder.mkdir()
    out = tmp_path / "r.csv"
    code, err, _ = cli(["evaluate", "--data", tt_dut / CLIP, "--method", "cv", "--calibration", folder,
                        "--out", out], capsys)
    assert code == 2 and len(err) == 1 and "--calibration" in err[0] and "directory" in err[0], err
    assert not out.exists() and not out.with_name("r.calibration.csv").exists() and not leftovers(tmp_path)


def test_plot_out_png_is_a_file(tmp_path, tt_dut, capsys):
    png = tmp_path / "r.png"
    code, err, _ = cli(["plot", "risk", "--data", tt_dut / CLIP, "--params", "anderson2020-ind", "--out", png], capsys)
    assert code == 0 and png.is_file() and png.read_bytes()[:4] == b"\x89PNG", err
    code, err, _ = cli(["plot", "risk,influence", "--out", png], capsys)
    assert code == 2 and "one PNG file holds one figure" in err[0]


# -- no silent switch, no duplicate ------------------------------------------------------------------------------

@pytest.mark.parametrize("args, says", [
    (["evaluate", "--method", "cv,cv"], "names cv more than once"),
    (["evaluate", "--subset", "all,all"], "names all more than once"),
    (["evaluate", "--samples", "100000"], "argument --samples: 100000 is not allowed"),
    (["evaluate", "--fps", "25"], "--fps 25 with --format tt"),
    (["predict", "--method", "cv", "--at", "last", "--vehicle-future", "plan.csv"], "--vehicle-future with --method cv"),
    (["evaluate", "--method", "cv", "--scheduler", "tcp://127.0.0.1:1"], "--scheduler tcp://127.0.0.1:1: cannot connect"),
])
def test_cli_refuses_before_any_work(args, says, tmp_path, tt_dut, capsys):
    out = tmp_path / ("r.csv" if args[0] == "evaluate" else "p.zarr")
    code, err, _ = cli([*args, "--data", tt_dut / CLIP, "--no-progress", "--out", out], capsys)
    assert code == 2 and len(err) == 1 and says in err[0], err
    assert not out.exists()


def test_osp_with_a_vehicle_future_says_it_becomes_osp_av(tmp_path, tt_dut, capsys):
    from osp_pyro.data import load
    t = load(tt_dut / CLIP, "tt")
    now = tmp_path / "now.csv"
    t[t["frame"] <= 30].to_csv(now, index=False)
    future = t[(t["frame"] > 30) & (t["frame"] <= 80) & (t["agent_type"] == "vehicle")]
    plan = tmp_path / "plan.csv"
    future.to_csv(plan, index=False)
    out = tmp_path / "p.zarr"
    code, err, _ = cli(["predict", "--data", now, "--format", "table", "--fps", "10", "--at", "30", "--samples", "4",
                        "--vehicle-future", plan, "--workers", "1", "--no-progress", "--out", out], capsys)
    assert code == 0, err
    assert any("predicting with osp-av" in line for line in err), err
    import xarray as xr
    assert xr.open_zarr(out).attrs["method"] == "osp-av"


# -- faults: SIGTERM and a full disk, like Ctrl-C -------------------------------------------------------------------

def test_sigterm_keeps_the_old_store_and_removes_the_partial(tmp_path, tt_dut, capsys, monkeypatch):
    """A real SIGTERM to this process while the second batch is predicted: the handler unwinds like Ctrl-C."""
    import inference.prediction.forecast as fc
    out = tmp_path / "X.zarr"
    run = ["predict", "--data", tt_dut / CLIP, "--samples", "4", "--workers", "1", "--no-progress", "--out", out]
    code, err, _ = cli(run, capsys)
    assert code == 0, err
    before = sorted((p.relative_to(out), p.read_bytes()) for p in out.rglob("*") if p.is_file())
    real = fc.batch_arrays                  # each batch's arrays (the store's sink builds no Dataset)
    calls = []

    def batch_arrays(*a, **k):
        calls.append(1)
        if len(calls) == 2:
            os.kill(os.getpid(), signal.SIGTERM)
        return real(*a, **k)

    monkeypatch.setattr(fc, "batch_arrays", batch_arrays)
    monkeypatch.setattr("inference.cli.predict.CHUNK", 8)           # several batches
    code, err, _ = cli([*run, "--seed", "2"], capsys)
    errors = [line for line in err if line.startswith("osp-pyro")]      # the others: notes (exclusions ...)
    assert code == 143 and len(errors) == 1 and "terminated (SIGTERM" in err[-1], err
    assert sorted((p.relative_to(out), p.read_bytes()) for p in out.rglob("*") if p.is_file()) == before
    assert not leftovers(tmp_path)
    assert signal.getsignal(signal.SIGTERM) is not None and len(calls) == 2


@pytest.mark.parametrize("command", ["predict", "evaluate"])
def test_a_full_disk_is_one_line_with_the_free_space(command, tmp_path, tt_dut, capsys, monkeypatch):
    import inference.util.atomic as atomic

    real = atomic.os.replace

    def full(src, dst):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(atomic.os, "replace", full)
    out = tmp_path / ("p.csv" if command == "predict" else "r.csv")
    code, err, _ = cli([command, "--data", tt_dut / CLIP, "--method", "cv", "--no-progress", "--out", out], capsys)
    monkeypatch.setattr(atomic.os, "replace", real)
    errors = [line for line in err if line.startswith("osp-pyro")]      # the others: notes (exclusions ...)
    assert code == 2 and len(errors) == 1 and errors[0] == err[-1], err
    assert "no space left on the device writing" in err[-1] and "MiB free there" in err[-1] and str(out) in err[-1]
    assert not out.exists() and not leftovers(tmp_path)


# -- help, version, data on a live table -----------------------------------------------------------------------------

def test_predict_help_documents_method_samples_seed(capsys):
    code, _, out = cli(["predict", "--help"], capsys)
    flat = " ".join(out.split())
    assert code == 0
    for flag, words in (("--method", "osp-av"), ("--samples", "samples per pedestrian-window"),
                        ("--seed", "seed of the keyed noise")):
        assert f"{flag}" in flat and words in flat, flag


def test_version(capsys):
    code, _, out = cli(["--version"], capsys)
    assert code == 0 and out.startswith("osp-pyro ")


def test_data_summarises_a_live_table(tmp_path, tt_dut, capsys):
    from osp_pyro.data import load
    t = load(tt_dut / CLIP, "tt")
    now = tmp_path / "now.csv"
    t[t["frame"] <= 35].to_csv(now, index=False)                  # 3.6 s: shorter than an evaluation window
    code, err, out = cli(["data", "--data", now, "--format", "table", "--fps", "10", "--json"], capsys)
    assert code == 0, err
    import json
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["windows_kind"] == "live" and summary["pedestrian_windows"] > 0


def test_a_table_read_as_tt_hints_at_the_format(table, capsys):
    code, err, _ = cli(["data", "--data", table], capsys)
    assert code == 2 and "missing column(s)" in err[0] and "--format table --fps N" in err[0], err


# -- typed configuration: one dataclass per command, every default there ---------------------------------------

def test_every_flag_is_a_field_and_every_default_comes_from_the_dataclass():
    from inference.cli.config import COMMANDS, defaults
    from inference.cli.main import build_parser
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    assert set(sub.choices) == set(COMMANDS)
    for name, p in sub.choices.items():
        dests = {a.dest for a in p._actions if a.dest not in ("help",)}
        fields = defaults(COMMANDS[name])
        assert dests == set(fields), (name, dests ^ set(fields))
        for a in p._actions:
            if a.dest in fields:
                assert a.default == fields[a.dest], (name, a.dest)


def test_no_attribute_lookup_with_a_fallback_in_the_cli():
    """``getattr(args, ...)`` hides a missing option behind a second default: none in the commands converted to
    the typed configuration (bench.py and model_bench.py: the speed work's files, still to follow)."""
    pending = {"bench.py", "model_bench.py"}
    found = [f"{f.name}:{n.lineno}" for f in (ROOT / "inference").rglob("*.py") if f.name not in pending
             for n in ast.walk(ast.parse(f.read_text())) if isinstance(n, ast.Call)
             and getattr(n.func, "id", None) == "getattr" and n.args and getattr(n.args[0], "id", None) == "args"]
    assert not found, found


def test_functions_of_the_cli_and_data_layers_stay_short():
    """No function over 80 lines in the modules of this work (the brief's rule; build_parser, make_windows and
    make_live_windows were 116, 89 and 86)."""
    files = [*(ROOT / "inference" / "cli").glob("*.py"), *(ROOT / "osp_pyro" / "data").glob("*.py"),
             ROOT / "inference" / "evaluation" / "evaluate.py", *(ROOT / "inference" / "prediction").glob("*.py"),
             ROOT / "inference" / "types.py", *(ROOT / "inference" / "util").glob("*.py")]
    long = [f"{f.name}:{n.name} ({n.end_lineno - n.lineno + 1})" for f in files if f.name not in ("bench.py",)
            for n in ast.walk(ast.parse(f.read_text())) if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef))
            and n.end_lineno - n.lineno + 1 > 80]
    assert not long, long


def test_no_print_in_evaluate_below_the_cli():
    text = (ROOT / "inference" / "evaluation" / "evaluate.py").read_text()
    assert not [n for n in ast.walk(ast.parse(text)) if isinstance(n, ast.Call) and getattr(n.func, "id", None) == "print"]


def test_a_second_run_replaces_its_own_outputs(tmp_path, tt_dut, capsys):
    """The earlier-output rule recognises each output this run writes: results, comparison, calibration, PNG."""
    out = tmp_path / "r.csv"
    args = ["evaluate", "--data", tt_dut / CLIP, "--method", "cv,cv-recent", "--compare", "cv,cv-recent",
            "--calibration", tmp_path / "cal.png", "--no-progress", "--out", out]
    for _ in range(2):
        code, err, stdout = cli(args, capsys)
        assert code == 0, err
    assert "n/a (1 clip)" in stdout and "at least 5 clips" in stdout
    compared = pd.read_csv(tmp_path / "r.compare.csv")
    assert compared.filter(regex="_(lo|hi)$").isna().all().all()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cal.png", "r.calibration.csv", "r.compare.csv", "r.csv"]


def test_pareto_k_of_too_few_draws_is_undefined_not_an_index_error():
    """``predict --method osp-guide --samples 1`` ended in an IndexError in pareto_k: K < 50 has no tail to fit."""
    import math

    import torch

    from inference.posterior.guide_proposal import pareto_k
    for K in (1, 2, 40):                                  # a tail of M = ceil(0.2 K) < 10 draws
        assert all(math.isnan(k) for k in pareto_k(torch.randn(3, K)).tolist())
    assert torch.isfinite(pareto_k(torch.randn(3, 100))).all()
