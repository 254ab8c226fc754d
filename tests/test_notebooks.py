"""The notebooks run top to bottom in a fresh kernel, in smoke mode, on real DUT clips (a failing cell fails).

Each is executed with nbclient with ``OSP_SMOKE=1`` and the kernel's working directory ``notebooks/`` (as
Jupyter does). The stored notebooks carry no outputs. Their rendered copies in ``docs/notebooks/`` (made by
``python notebooks/render.py``: a full-mode run with its outputs and figures, to be read) are checked to be the
same cells, under 2 MB, error-free and from full mode.
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = sorted((ROOT / "notebooks").glob("*.ipynb"))
SMOKE_BUDGET_S = 240          # each notebook is designed for < 2 min in smoke mode; 2x headroom for busy machines


def test_the_three_notebooks_exist():
    assert [p.name for p in NOTEBOOKS] == ["01_quickstart.ipynb", "02_posterior_inspection.ipynb",
                                           "03_inference_comparison.ipynb"]


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_is_stored_without_outputs(path):
    text = path.read_text()
    assert '"output_type"' not in text, f"{path.name} is stored with outputs: clear them"
    nb = json.loads(text)
    for cell in nb["cells"]:
        if cell["cell_type"] == "code":
            assert cell.get("outputs", []) == [] and cell.get("execution_count") is None


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_runs_in_smoke_mode(path, monkeypatch, data_root):
    import nbformat
    from nbclient import NotebookClient

    monkeypatch.setenv("OSP_SMOKE", "1")
    monkeypatch.setenv("OSP_DATA_DIR", str(data_root))
    monkeypatch.setenv("MPLBACKEND", "Agg")
    nb = nbformat.read(path, as_version=4)
    client = NotebookClient(nb, timeout=600, kernel_name="python3",
                            resources={"metadata": {"path": str(path.parent)}})
    t0 = time.perf_counter()
    client.execute()                       # raises CellExecutionError on the first failing cell
    seconds = time.perf_counter() - t0
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []) if o.output_type == "error"]
    assert not errors
    text = "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])
                   if o.output_type == "stream")
    assert "smoke mode: True" in text
    images = sum("image/png" in o.get("data", {}) for c in nb.cells if c.cell_type == "code"
                 for o in c.get("outputs", []))
    assert images >= 1, "every notebook shows at least one figure"
    print(f"{path.name}: {seconds:.1f} s in smoke mode, {images} figures")
    assert seconds < SMOKE_BUDGET_S, f"{path.name} took {seconds:.0f} s in smoke mode"


# The rendered copies: each notebook executed in full mode by ``notebooks/render.py``, stored with its outputs in
# docs/notebooks/ to be read with its figures. They must be small, clean, in full mode, and the source's cells.
RENDERED = ROOT / "docs" / "notebooks"
RENDERED_MAX_BYTES = 2_000_000


def _code_outputs(nb):
    return [o for c in nb["cells"] if c["cell_type"] == "code" for o in c.get("outputs", [])]


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_rendered_copy_is_a_full_run_of_the_source(path):
    copy = RENDERED / path.name
    assert copy.is_file(), f"no rendered copy {copy.relative_to(ROOT)}: run python notebooks/render.py {path.stem}"
    size = copy.stat().st_size
    assert size < RENDERED_MAX_BYTES, f"{copy.name} is {size / 1e6:.2f} MB (limit 2 MB)"
    rendered, source = json.loads(copy.read_text()), json.loads(path.read_text())
    # the same cells, so the copy cannot drift from the source: code (re-render) and prose (render.py --prose)
    assert [(c["cell_type"], "".join(c["source"])) for c in rendered["cells"]] == \
           [(c["cell_type"], "".join(c["source"])) for c in source["cells"]], \
        f"{copy.relative_to(ROOT)} has other cells than {path.relative_to(ROOT)}: run python notebooks/render.py {path.stem}"
    outputs = _code_outputs(rendered)
    assert not [o for o in outputs if o["output_type"] == "error"]
    code = [c for c in rendered["cells"] if c["cell_type"] == "code"]
    assert all(c.get("execution_count") for c in code), "every code cell of the copy was executed"
    images = sum("image/png" in o.get("data", {}) for o in outputs)
    assert images >= 1, f"{copy.name} shows no figure"
    text = "".join("".join(o.get("text", "")) for o in outputs if o["output_type"] == "stream")
    assert "smoke mode: False" in text and "smoke mode: True" not in text, f"{copy.name} is not a full-mode run"
