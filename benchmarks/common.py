"""Shared pieces of the results scripts: run a command, stamp its numbers, write and read the JSON.

A results script (``benchmarks/<name>.py``) has two functions: ``measure()`` runs the measurement and returns
a dict of numbers, ``render(data) -> str`` turns that dict into the Markdown of ``docs/results/<name>.md``.
``python benchmarks/<name>.py`` measures and writes ``docs/results/<name>.json`` (stamped with the command,
the git commit and the core count), then renders; ``python benchmarks/render.py`` re-renders every page from
the committed JSON, and ``tests/test_docs.py`` checks that the committed pages equal their re-rendering.
"""
from __future__ import annotations

import json
import os
import shlex
import subprocess
import sys
import tempfile
from pathlib import Path

import pandas as pd

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "docs" / "results"
CLI = [sys.executable, "-m", "inference.cli.main"]


def git_version() -> str:
    """The commit measured, with ``-dirty`` when the work tree differs from it (the numbers then belong to no
    commit, and the page says so)."""
    run = lambda *a: subprocess.run(["git", *a], cwd=ROOT, capture_output=True, text=True).stdout.strip()
    dirty = run("status", "--porcelain", "--untracked-files=no", "--", "osp_pyro", "inference")
    return run("rev-parse", "--short=12", "HEAD") + ("-dirty" if dirty else "")


def osp_pyro(args: list[str], capture: bool = False) -> str:
    """Run ``osp-pyro ARGS`` with this checkout's code first on the path, raising if it fails; its standard
    output with ``capture`` (else it passes through, and "" is returned)."""
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    done = subprocess.run([*CLI, *args], cwd=ROOT, env=env, check=True, capture_output=capture, text=True)
    return done.stdout if capture else ""


def evaluate(args: list[str]) -> tuple[str, dict[str, pd.DataFrame]]:
    """Run ``osp-pyro evaluate ARGS --out <tmp>/results.csv``; return the command as typed and every CSV it
    wrote, by suffix ("results", "compare", "calibration", "headroom")."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "results.csv"
        osp_pyro(["evaluate", *args, "--no-progress", "--out", str(out)])
        tables = {p.stem.split(".", 1)[1] if "." in p.stem else "results": pd.read_csv(p)
                  for p in Path(tmp).glob("results*.csv")}
    return "osp-pyro evaluate " + shlex.join(args), tables


def stamp(commands: list[str], numbers: dict) -> dict:
    return {"commands": commands, "version": git_version(), "cores": os.cpu_count(), **numbers}


def write(name: str, data: dict) -> Path:
    path = RESULTS / f"{name}.json"
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(data, indent=1, sort_keys=True) + "\n")
    tmp.replace(path)
    return path


def read(name: str) -> dict | None:
    path = RESULTS / f"{name}.json"
    return json.loads(path.read_text()) if path.exists() else None


def records(frame: pd.DataFrame) -> list[dict]:
    """A DataFrame as JSON records, floats rounded to 6 digits (the pages print at most 3)."""
    return json.loads(frame.round(6).to_json(orient="records"))


def row(values, digits: int = 3) -> str:
    """Five horizons in one table cell: ``0.197 0.419 0.657 0.904 1.154``."""
    return " ".join(f"{v:.{digits}f}" for v in values)


def provenance(data: dict) -> str:
    """The stamp as the page's first lines: what was run, on which commit, on how many cores."""
    commands = "\n".join(data["commands"])
    return (f"Measured by `benchmarks/{{script}}` at commit `{data['version']}` on a {data['cores']}-core "
            f"machine:\n\n```bash\n{commands}\n```")


def page_texts(pages: dict, json_name: str) -> dict[Path, str]:
    """The Markdown of each page of a results script, ``pages = {page: (title, render)}``, rendered from its
    JSON; with no JSON yet, a page that says so and names the command that measures it."""
    data = read(json_name)
    texts = {}
    for page, (title, render) in pages.items():
        if data is None:
            body = (f"Not yet measured by this script: run `.venv/bin/python benchmarks/{json_name}.py` to "
                    "measure it and write this page.\n")
        else:
            body = render(data).replace("{script}", f"{json_name}.py")
        texts[RESULTS / f"{page}.md"] = f"# {title}\n\n{body}"
    return texts
