"""What every subcommand shares: the data arguments and the one table loader, argument types that refuse bad
values at parse time, the ``--options`` parser and the checks of ``--out`` before any work (writable, not an
input, and replacing nothing but an earlier output of the same kind)."""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

MAX_SAMPLES = 1 << 14     # = inference.types.MAX_SAMPLES (the noise bank's rows), here without torch; tested equal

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
samples = integer_in(1, MAX_SAMPLES + 1, f"1 <= K <= {MAX_SAMPLES}, the samples per window")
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
    """Comma-separated names, at least one, none twice (a name given twice would double its rows)."""
    items = [s.strip() for s in text.split(",") if s.strip()]
    if not items:
        raise argparse.ArgumentTypeError(f"{text!r} names nothing (expected comma-separated names)")
    twice = sorted({s for s in items if items.count(s) > 1})
    if twice:
        raise argparse.ArgumentTypeError(f"{text!r} names {', '.join(twice)} more than once")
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
                        "table (the canonical columns: docs/guide/own_data.md)")
    p.add_argument("--fps", type=positive_float, default=None, help="native frame rate (vci and table formats)")


FPS_FORMATS = ("dut", "vci", "table")        # the formats whose frame rate --fps gives (tt and ind carry theirs)


def load_table(args):
    """(path, format, canonical table) of ``--data`` (default: the 10 Hz DUT copy)."""
    from osp_pyro.data import dut_10hz_path, load
    path = Path(args.data) if args.data else dut_10hz_path()
    fmt = args.format or "tt"
    if args.fps is not None and fmt not in FPS_FORMATS:
        raise ValueError(f"--fps {args.fps:g} with --format {fmt}: the {fmt} format carries its own frame rate; "
                         f"--fps is for the {', '.join(FPS_FORMATS)} formats")
    return path, fmt, load(path, fmt, args.fps)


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
    options = args.options or {}
    check_options(methods, options, args.paper_compat)
    return options


def predict_config(args, options: dict):
    """The ``PredictConfig`` of ``--samples``, ``--seed``, ``--paper-compat`` and the options, before any work."""
    from inference.types import PredictConfig
    return PredictConfig(n_samples=args.samples, seed=args.seed, paper_compat=args.paper_compat, options=options)


def check_scheduler(address: str | None, timeout: float = 5.0) -> None:
    """A ``tcp://host:port`` scheduler that refuses or does not answer within ``timeout`` s: a ValueError now,
    not after the client's own retries (a minute)."""
    if not address or address.startswith("local:"):
        return
    import socket
    from urllib.parse import urlsplit
    parts = urlsplit(address)
    try:
        host, port = parts.hostname, parts.port
    except ValueError:
        raise ValueError(f"--scheduler {address}: not host:port") from None
    if not host or not port:
        return                                   # another protocol: the client checks it
    try:
        socket.create_connection((host, port), timeout=timeout).close()
    except OSError as e:
        raise ValueError(f"--scheduler {address}: cannot connect ({e.strerror or e}); is the scheduler "
                         "running (dask scheduler), or use --scheduler local:N") from None


# -- outputs ---------------------------------------------------------------------------------------------------

# What an earlier output of each kind looks like: --out replaces only such a file (or store), never anything else.
def is_zarr_store(path: Path) -> bool:
    return any((path / name).exists() for name in (".zgroup", ".zmetadata", "zarr.json"))


def looks_like(path: Path, kind: str) -> bool:
    """``path`` (existing) is an earlier output of ``kind``: 'zarr', 'csv:<first column>', 'parquet', 'json:<key>'
    or 'png'."""
    if kind == "zarr":
        return path.is_dir() and is_zarr_store(path)
    if path.is_dir():                                   # a Parquet dataset written by --scheduler: its parts
        parts = [f for f in path.rglob("*") if f.is_file()]
        return kind == "parquet" and bool(parts) and all(f.suffix == ".parquet" for f in parts)
    head = path.read_bytes()[:4096] if path.stat().st_size else b""
    if kind == "png":
        return head.startswith(b"\x89PNG")
    if kind == "parquet":
        return head.startswith(b"PAR1")
    if kind.startswith("csv:"):                         # pyarrow quotes the header's names, pandas does not
        return head.split(b"\n", 1)[0].split(b",", 1)[0].strip(b'"') == kind[4:].encode()
    if kind.startswith("json:"):
        try:
            return kind[5:] in json.loads(path.read_text())
        except (ValueError, UnicodeDecodeError, TypeError):
            return False
    raise AssertionError(kind)


def check_output(path, kind: str, inputs=(), what: str = "--out") -> Path:
    """``check_writable``, and: ``path`` is none of ``inputs`` (files or folders read by this run) nor inside
    an input folder, and if it exists it is an earlier output of ``kind`` (``looks_like``), so that replacing
    it loses nothing of the user's."""
    path = check_writable(path, what)
    target = path.resolve()
    for given in inputs:
        if given is None:
            continue
        source = Path(given).resolve()
        if target == source or source in target.parents:
            raise ValueError(f"{what} {path}: is {'the input' if target == source else 'inside the input folder'} "
                             f"{given}; write the output elsewhere")
    if path.exists() and not looks_like(path, kind):
        shown = "an existing folder that is not a zarr store" if path.is_dir() else "an existing file that is not " \
                "an earlier osp-pyro output of this kind"
        raise ValueError(f"{what} {path}: {shown}; it would be replaced: choose another path or remove it yourself")
    return path


def check_writable(path: Path, what: str = "--out") -> Path:
    """Refuse an output path that cannot be written, before any work: a directory, a parent that is a file, or
    a nearest existing folder in which a file cannot be created (tried with a temporary file, so permissions,
    read-only mounts and pseudo file systems all count)."""
    path = Path(path)
    if path.is_dir() and path.suffix not in (".zarr", ".parquet"):   # a zarr store, a Parquet dataset: folders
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
