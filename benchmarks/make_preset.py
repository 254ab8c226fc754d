"""Regenerate the ``osp-pyro-dut`` preset (``osp_pyro/presets/osp-pyro-dut.json``): this project's default fit
(``osp-pyro fit``, no options) on all of DUT (the 10 Hz copy, format tt), stamped with its provenance.

    python benchmarks/make_preset.py        # from the project root, after set-up (about a minute)

It runs the CLI exactly as a user would (``python -m inference.cli.main fit --data DUT --format tt --out TMP``),
then writes the fitted JSON with ``extra["provenance"]``: the command, the package version, the git commit
(``-dirty`` when osp_pyro/ or inference/ differ from it), the data (its path under OSP_DATA_DIR, its files'
count and SHA-256) and the date. The fit's own record (counts, the scale step, seconds) stays in ``extra``.
"""
from __future__ import annotations

import datetime
import hashlib
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "osp_pyro" / "presets" / "osp-pyro-dut.json"
DATA_UNDER_ROOT = Path("osp_sample_data") / "tt_format" / "10hz" / "dut"


def git(*args: str) -> str:
    return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True).stdout.strip()


def data_digest(folder: Path) -> dict:
    files = sorted(f for f in folder.rglob("*") if f.is_file())
    h = hashlib.sha256()
    for f in files:
        h.update(str(f.relative_to(folder)).encode() + b"\0" + f.read_bytes())
    return {"files": len(files), "sha256": h.hexdigest()}


def main() -> None:
    sys.path.insert(0, str(ROOT))
    from importlib.metadata import version

    from osp_pyro.data import data_root
    root = data_root()
    data = root / DATA_UNDER_ROOT
    commit = git("rev-parse", "HEAD") + ("-dirty" if git("status", "--porcelain", "--untracked-files=no", "--",
                                                          "osp_pyro", "inference") else "")
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d) / "params.json"
        args = ["fit", "--data", str(data), "--format", "tt", "--out", str(tmp)]
        subprocess.run([sys.executable, "-m", "inference.cli.main", *args], cwd=ROOT, env=env, check=True)
        fitted = json.loads(tmp.read_text())
    extra = fitted.setdefault("extra", {})
    extra.get("data", {})["path"] = f"$OSP_DATA_DIR/{DATA_UNDER_ROOT.as_posix()}"    # no machine's absolute path
    extra["provenance"] = {
        "command": f"osp-pyro fit --data $OSP_DATA_DIR/{DATA_UNDER_ROOT.as_posix()} --format tt",
        "regenerate": "python benchmarks/make_preset.py",
        "package": f"osp-pyro {version('osp-pyro')}", "commit": commit,
        "data": {"path": f"$OSP_DATA_DIR/{DATA_UNDER_ROOT.as_posix()}", "format": "tt", **data_digest(data)},
        "date": datetime.date.today().isoformat(),
    }
    fitted["source"] = f"osp-pyro-dut preset: {fitted.get('source', 'osp-pyro fit')} (osp-pyro fit defaults, all of DUT)"
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(json.dumps(fitted, indent=2) + "\n")
    print(f"wrote {OUT.relative_to(ROOT)}")


if __name__ == "__main__":
    main()
