"""What every subcommand shares: the data arguments and the one table loader, argument types that refuse bad
values at parse time, the ``--options`` parser and the check that ``--out`` can be written before any work."""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path



# -- argument types: a bad value is an argparse error (exit 2, one line naming the argument) -----------------

def integer_in(lo: int, hi: int | None, allowed: str):
    """An argparse type: a whole number in [lo, hi) (``hi`` None: unbounded), ``allowed`` saying which."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer (expected {allowed})") from None
        if value < lo or (hi is not None and value >= hi):
            raise argparse.ArgumentTypeError(f"{value} is not allowed (expected {allowed})")
        return value
    return parse


positive_int = integer_in(1, None, "an integer >= 1")
seed = integer_in(0, 2 ** 63, "0 <= seed < 2**63")             # what torch's generators accept


def positive_float(text: str) -> float:
    """A finite number > 0."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number (expected a number > 0)") from None
    if not (value > 0 and value != float("inf")):
        raise argparse.ArgumentTypeError(f"{value} is not allowed (expected a finite number > 0)")
    return value


def json_object(text: str) -> dict:
    """A JSON object (``--options``, ``--fit-options``)."""
    try:
        value = json.loads(text)
    except json.JSONDecodeError as e:
        raise argparse.ArgumentTypeError(f"{text!r} is not valid JSON ({e.msg} at character {e.pos})") from None
    if not isinstance(value, dict):
        raise argparse.ArgumentTypeError(f"{text!r} is not a JSON object (expected {{\"key\": value, ...}})")
    return value


def comma_list(text: str) -> list[str]:
    """Comma-separated names, at least one."""
    items = [s.strip() for s in text.split(",") if s.strip()]
    if not items:
        raise argparse.ArgumentTypeError(f"{text!r} names nothing (expected comma-separated names)")
    return items


def int_list(text: str) -> list[int]:
    """Comma-separated integers >= 0, at least one."""
    items = comma_list(text)
    try:
        values = [int(s) for s in items]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a list of integers (e.g. 40,160,640)") from None
    if min(values) < 0:
        raise argparse.ArgumentTypeError(f"{text!r}: negative values are not allowed")
    return values


# -- data ------------------------------------------------------------------------------------------------------

def add_data_args(p: argparse.ArgumentParser, required: bool = False,
                  default: str = "the 10 Hz DUT copy under $OSP_DATA_DIR") -> None:
    p.add_argument("--data", default=None, required=required,
                   help=f"dataset file or folder (default: {default})")
    # no choices= here: the one list is osp_pyro.data.FORMATS, checked by load() before any work (importing it
    # would load torch for --help)
    p.add_argument("--format", default=None,
                   help="tt (original 10 Hz), dut (native DUT, correct vehicle timing), vci (filtered CSV), ind, "
                        "table (the canonical columns: README, 'Your own data')")
    p.add_argument("--fps", type=positive_float, default=None, help="native frame rate (vci and table formats)")


def load_table(args):
    """(path, format, canonical table) of ``--data`` (default: the 10 Hz DUT copy)."""
    from osp_pyro.data import dut_10hz_path, load
    path = Path(args.data) if getattr(args, "data", None) else dut_10hz_path()
    fmt = getattr(args, "format", None) or "tt"
    return path, fmt, load(path, fmt, getattr(args, "fps", None))


def windows_of(table, quiet: bool = False, from_windows: bool = False):
    """The evaluation windows of a table (or, ``from_windows``, windows already made), with what was excluded
    printed to stderr."""
    from osp_pyro.data import make_windows
    windows = table if from_windows else make_windows(table)
    if not quiet and len(windows.exclusions):
        ex = windows.exclusions.groupby(["agent_type", "reason"])["n_agents"].sum()
        for (kind, reason), n in ex.items():
            print(f"excluded: {n} {kind}(s): {reason}", file=sys.stderr)
    return windows


def method_options(args, methods: list[str]) -> dict:
    """``--options`` checked against ``methods`` (keys none of them reads, values not allowed: ValueError)."""
    from inference.evaluation.methods import check_options
    options = getattr(args, "options", None) or {}
    check_options(methods, options, bool(getattr(args, "paper_compat", False)))
    return options


# -- outputs ---------------------------------------------------------------------------------------------------

def check_writable(path: Path, what: str = "--out") -> Path:
    """Refuse an output path that cannot be written, before any work: a directory, a parent that is a file, or
    a nearest existing folder in which a file cannot be created (tried with a temporary file, so permissions,
    read-only mounts and pseudo file systems all count)."""
    path = Path(path)
    if path.is_dir() and path.suffix != ".zarr":        # an earlier zarr store is a folder, replaced on success
        raise ValueError(f"{what} {path}: is a directory (expected a file path)")
    nearest = next(p for p in [path.parent, *path.parent.parents] if p.exists())
    if not nearest.is_dir():
        raise ValueError(f"{what} {path}: {nearest} is a file, not a folder")
    try:
        with tempfile.TemporaryFile(dir=nearest):
            pass
    except OSError as e:
        raise ValueError(f"{what} {path}: cannot write in {nearest} ({e.strerror})") from None
    return path
