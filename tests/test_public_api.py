"""The README's Python API script runs as written, using only the public API, and prints what it says."""
import os
import re
import subprocess
import sys
from pathlib import Path

import inference
import osp_pyro

ROOT = Path(__file__).resolve().parent.parent


def readme_script() -> str:
    text = (ROOT / "README.md").read_text()
    section = text[text.index("## Python API"):]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


def test_the_readme_script_is_short_and_public():
    script = readme_script()
    assert len(script.strip().splitlines()) <= 15
    for module, names in re.findall(r"^from (\w+) import (.+)$", script, re.M):
        exported = {"osp_pyro": osp_pyro.__all__, "inference": inference.__all__}[module]
        assert set(n.strip() for n in names.split(",")) <= set(exported), names


def test_the_readme_script_runs(data_root):
    out = subprocess.run([sys.executable, "-c", readme_script()], capture_output=True, text=True, timeout=600,
                         env={**os.environ, "OSP_DATA_DIR": str(data_root)}, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith("samples (10, 100, 50, 2) ESS")
    att, yld = re.search(r"P\(r_t = vehicle\):(.*)P\(q_t = 0\):(.*)", out.stdout, re.S).groups()
    for text in (att, yld):
        p = [float(x) for x in re.findall(r"\d+\.\d*", text)]
        assert len(p) == 29 and all(0.0 <= x <= 1.0 for x in p), text
    assert max(float(x) for x in re.findall(r"\d+\.\d*", yld)) > 0.1       # it is the window that yields most


def test_public_names_resolve():
    for module in (osp_pyro, inference):
        for name in module.__all__:
            assert getattr(module, name) is not None, name
